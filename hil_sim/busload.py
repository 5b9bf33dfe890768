"""`cangrip busload`: worst-case bus load of the DBC's cyclic traffic for n fingers and a control rate.

Each frame costs its worst-case bit-stuffed length on the wire, 55 + 10 n bits for an 11-bit id and n data
bytes (80 + 10 n for a 29-bit id), as can-utils' ``canframelen.h`` counts it: 34 + 8n stuffable bits
(SOF, id, RTR, IDE, r0, DLC, data, CRC) plus at most one stuff bit per 4 of them after the first, plus 13
unstuffed bits (CRC and ACK delimiters, ACK slot, EOF, intermission). Message rates come from the DBC's
``GenMsgCycleTime``; messages whose cycle time is the control period (``ControlPeriodMs``: SYNC and the
per-tick sensor and actuator frames) run at ``--rate`` instead. Event-driven frames are listed with no load.

CAN FD frames (the FD profile, ``--protocol fd``) cost an arbitration phase at the nominal bit rate and,
with bit-rate switching, a data phase at the data bit rate (:func:`fd_frame_bits`): SOF, the 11-bit id, RRS,
IDE, FDF, res and BRS (17 bits, dynamically stuffed) then ACK slot, ACK delimiter, EOF and intermission (12)
are nominal; ESI, DLC and the data (dynamically stuffed, continuing the arbitration's stuffing), the stuff
count and the CRC-17 (up to 16 data bytes) or CRC-21 with their fixed stuff bits (one before the stuff
count and one after every 4 bits), and the CRC delimiter are at the data bit rate.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import can

from cangrip import dbc
from cangrip.dbc.codec import FD_DBC, SPLIT_IO_BUS
from cangrip.hil_sim.scenario import MAX_RATE_HZ, MIN_RATE_HZ, rate_problem

HELP = "worst-case bus load of the DBC's cyclic frames for --fingers N at --rate HZ, and whether it fits"


def frame_bits(n_bytes: int, *, extended: bool = False) -> int:
    """Worst-case bit-stuffed length of a classic CAN data frame with ``n_bytes`` (0..8) data bytes."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"frame_bits: a classic CAN frame has 0..8 data bytes, got {n_bytes}")
    return (80 if extended else 55) + 10 * n_bytes


#: the data-phase part of the FD CRC field: stuff count (3 bits Gray + parity) and CRC, with fixed stuff bits
def _fd_crc_field_bits(n_bytes: int) -> int:
    crc = 17 if n_bytes <= 16 else 21
    field_bits = 4 + crc
    fixed_stuff = 1 + (field_bits - 1) // 4  # before the stuff count, then after every 4 bits
    return field_bits + fixed_stuff


FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FD_ARBITRATION_BITS = 17  # SOF, 11-bit id, RRS, IDE, FDF, res, BRS
FD_TAIL_BITS = 12  # ACK slot, ACK delimiter, 7 EOF, 3 intermission


def fd_frame_bits(n_bytes: int, *, brs: bool = True) -> tuple[int, int]:
    """Worst-case length of a CAN FD data frame with an 11-bit id and ``n_bytes`` (an FD size 0..64) data
    bytes: (bits at the nominal bit rate, bits at the data bit rate); without bit-rate switching every bit is
    nominal, ``(total, 0)``.

    The dynamically stuffed region (SOF .. the last data bit, 22 + 8n bits) has at most one stuff bit after
    the first 5 and then one every 4 more; the arbitration phase's 17 bits take at most 4 of them (the worst
    case for the time: as many as possible at the slow rate).
    """
    if n_bytes not in FD_SIZES:
        raise ValueError(f"fd_frame_bits: a CAN FD frame has one of {FD_SIZES} data bytes, got {n_bytes}")
    dynamic = FD_ARBITRATION_BITS + 5 + 8 * n_bytes
    stuff = (dynamic - 1) // 4
    arb_stuff = (FD_ARBITRATION_BITS - 1) // 4
    nominal = FD_ARBITRATION_BITS + arb_stuff + FD_TAIL_BITS
    data = 5 + 8 * n_bytes + (stuff - arb_stuff) + _fd_crc_field_bits(n_bytes) + 1  # + CRC delimiter
    return (nominal + data, 0) if not brs else (nominal, data)


@dataclass(frozen=True, slots=True)
class LoadRow:
    """One message (all its finger instances): rate, wire bits and load."""

    base: str
    instances: int  # frame ids (1 for system messages, one per finger otherwise)
    length: int  # data bytes
    bits: int  # worst-case stuffed bits per frame (FD: both phases)
    rate_hz: float  # frames per second per instance (0 = event-driven)
    tick: bool  # sent each control tick
    data_bits: int = 0  # of ``bits``, those at the data bit rate (FD with bit-rate switching)

    @property
    def bps(self) -> float:
        """Worst-case bits per second of all instances."""
        return self.instances * self.bits * self.rate_hz

    def frame_s(self, bitrate: float, data_bitrate: float) -> float:
        """Wire time of one frame, s."""
        return (self.bits - self.data_bits) / bitrate + self.data_bits / data_bitrate


@dataclass(frozen=True, slots=True)
class BusLoad:
    """The load table and its verdict."""

    rows: tuple[LoadRow, ...]
    fingers: int
    rate_hz: float  # control rate
    bitrate: int  # bit/s
    limit: float  # fraction of the bit rate allowed
    data_bitrate: int = 0  # FD data phase, bit/s (0: classic, the nominal bit rate)
    fd: bool = False

    @property
    def data_rate(self) -> int:
        """The bit rate of the data phase, bit/s."""
        return self.data_bitrate or self.bitrate

    def row_load(self, r: LoadRow) -> float:
        """Fraction of the bus time one row takes."""
        if not r.data_bits:
            return r.bps / self.bitrate
        return r.instances * r.rate_hz * r.frame_s(self.bitrate, self.data_rate)

    @property
    def total_bps(self) -> float:
        """Worst-case bits per second of everything (FD: nominal-rate equivalent, load x bit rate)."""
        if not self.fd:
            return sum(r.bps for r in self.rows)
        return self.load * self.bitrate

    @property
    def load(self) -> float:
        """Fraction of the bit rate used (worst case): the fraction of the bus time."""
        if not self.fd:
            return self.total_bps / self.bitrate
        return sum(self.row_load(r) for r in self.rows)

    @property
    def fits(self) -> bool:
        """Whether the load is within the limit."""
        return self.load <= self.limit

    @property
    def max_rate_hz(self) -> float:
        """Highest control rate at which the load stays within the limit (0 if none)."""
        if self.fd:
            tick_s = sum(r.instances * r.frame_s(self.bitrate, self.data_rate) for r in self.rows if r.tick)
            spare_s = self.limit - sum(self.row_load(r) for r in self.rows if not r.tick)
            return max(0.0, spare_s / tick_s) if tick_s else float("inf")
        tick_bits = sum(r.instances * r.bits for r in self.rows if r.tick)
        other = sum(r.bps for r in self.rows if not r.tick)
        spare = self.limit * self.bitrate - other
        return max(0.0, spare / tick_bits) if tick_bits else float("inf")

    def max_scenario_rate_hz(self, step_hz: float) -> float:
        """Highest control rate a scenario accepts (``MIN_RATE_HZ`` .. ``MAX_RATE_HZ``, a multiple of
        ``step_hz``, the host rate) at which the load stays within the limit; 0 if none does."""
        top = min(MAX_RATE_HZ, self.max_rate_hz)
        rate = math.floor(top / step_hz + 1e-9) * step_hz
        return rate if rate >= MIN_RATE_HZ and not rate_problem(rate) else 0.0


def bus_load(proto: dbc.Protocol, fingers: int = 3, rate_hz: float | None = None, bitrate: int | None = None,
             limit: float = 0.6, data_bitrate: int | None = None,
             bases: frozenset[str] | None = None) -> BusLoad:
    """The worst-case load of ``fingers`` fingers at control rate ``rate_hz`` (default: the DBC's).

    :param data_bitrate: FD data phase, bit/s (default: the DBC's BaudrateCANFD); ignored on classic.
    :param bases: only these messages (base names), e.g. one bus of the split layout.
    """
    if not 1 <= fingers <= proto.max_fingers:
        raise ValueError(f"busload: fingers must be 1..{proto.max_fingers} (the DBC's), got {fingers}")
    rate = 1.0 / proto.control_period_s if rate_hz is None else float(rate_hz)
    if not rate > 0:
        raise ValueError(f"busload: rate must be > 0 Hz, got {rate_hz}")
    rows: dict[str, LoadRow] = {}
    for info in sorted(proto.messages.values(), key=lambda m: m.frame_id):
        if info.finger is not None and info.finger > fingers:
            continue
        if bases is not None and info.base not in bases:
            continue
        if info.base in rows:
            old = rows[info.base]
            rows[info.base] = LoadRow(old.base, old.instances + 1, old.length, old.bits, old.rate_hz,
                                      old.tick, old.data_bits)
            continue
        cycle = info.cycle_time_s
        tick = cycle is not None and abs(cycle - proto.control_period_s) < 1e-9
        hz = rate if tick else (1.0 / cycle if cycle else 0.0)
        if info.is_fd:
            nominal, data = fd_frame_bits(info.length, brs=info.bitrate_switch)
            rows[info.base] = LoadRow(info.base, 1, info.length, nominal + data, hz, tick, data)
        else:
            rows[info.base] = LoadRow(info.base, 1, info.length, frame_bits(info.length), hz, tick)
    ordered = sorted(rows.values(), key=lambda r: (not r.tick, r.rate_hz == 0, -r.rate_hz, r.base))
    if proto.is_fd:
        return BusLoad(tuple(ordered), fingers, rate, bitrate or proto.bitrate, limit,
                       data_bitrate or proto.data_bitrate, fd=True)
    return BusLoad(tuple(ordered), fingers, rate, bitrate or proto.bitrate, limit)


def split_loads(proto: dbc.Protocol, fingers: int = 3, rate_hz: float | None = None, bitrate: int | None = None,
                limit: float = 0.6) -> dict[str, BusLoad]:
    """The split layout's two buses: "control" (everything but the plant I/O, and SYNC) and "io"
    (``SPLIT_IO_BUS``: SYNC, Encoders, ActuatorTorque)."""
    every = frozenset(m.base for m in proto.messages.values())
    control = (every - SPLIT_IO_BUS) | {"SYNC"}
    return {"control": bus_load(proto, fingers, rate_hz, bitrate, limit, bases=control),
            "io": bus_load(proto, fingers, rate_hz, bitrate, limit, bases=SPLIT_IO_BUS)}


def message_s(msg: can.Message, bitrate: float, data_bitrate: float) -> float:
    """Worst-case wire time of one frame as sent (classic or FD, with or without bit-rate switching), s."""
    if msg.is_fd:
        nominal, data = fd_frame_bits(len(msg.data), brs=msg.bitrate_switch)
        return nominal / bitrate + data / data_bitrate
    return frame_bits(len(msg.data), extended=msg.is_extended_id) / bitrate


def format_table(load: BusLoad, host_rate_hz: float = 50.0) -> str:
    """The table ``cangrip busload`` prints (``host_rate_hz``: the DBC's HostTick rate, the step of the
    control rates a scenario accepts)."""
    if load.fd:
        lines = [f"bus load, {load.fingers} finger(s), control rate {load.rate_hz:g} Hz, CAN FD "
                 f"{load.bitrate / 1e6:g} Mbit/s arbitration, {load.data_rate / 1e6:g} Mbit/s data, worst-case "
                 "stuffed frames",
                 f"{'message':<16}{'ids':>4}{'bytes':>6}{'bits':>6}{'data':>6}{'us':>7}{'rate Hz':>9}{'load %':>8}"]
        for r in load.rows:
            rate = f"{r.rate_hz:g}" if r.rate_hz else "event"
            lines.append(f"{r.base:<16}{r.instances:>4}{r.length:>6}{r.bits - r.data_bits:>6}{r.data_bits:>6}"
                         f"{1e6 * r.frame_s(load.bitrate, load.data_rate):>7.1f}{rate:>9}"
                         f"{100 * load.row_load(r):>8.2f}")
        lines.append(f"{'total':<16}{sum(r.instances for r in load.rows):>4}{'':>34}{100 * load.load:>8.2f}")
        speed = f"CAN FD {load.bitrate / 1e6:g}/{load.data_rate / 1e6:g} Mbit/s"
    else:
        lines = [f"bus load, {load.fingers} finger(s), control rate {load.rate_hz:g} Hz, "
                 f"{load.bitrate / 1e6:g} Mbit/s, worst-case stuffed frames (55 + 10*n bits)",
                 f"{'message':<16}{'ids':>4}{'bytes':>6}{'bits':>6}{'rate Hz':>9}{'kbit/s':>10}{'load %':>8}"]
        for r in load.rows:
            rate = f"{r.rate_hz:g}" if r.rate_hz else "event"
            lines.append(f"{r.base:<16}{r.instances:>4}{r.length:>6}{r.bits:>6}{rate:>9}{r.bps / 1e3:>10.2f}"
                         f"{100 * r.bps / load.bitrate:>8.2f}")
        lines.append(f"{'total':<16}{sum(r.instances for r in load.rows):>4}{'':>21}"
                     f"{load.total_bps / 1e3:>10.2f}{100 * load.load:>8.2f}")
        speed = f"{load.bitrate / 1e6:g} Mbit/s"
    verdict = "fits" if load.fits else "DOES NOT FIT"
    lines.append(f"{verdict}: {100 * load.load:.1f} % of {speed}, limit "
                 f"{100 * load.limit:g} %; highest control rate within the limit: {load.max_rate_hz:.0f} Hz")
    best = load.max_scenario_rate_hz(host_rate_hz)
    lines.append(f"a scenario can run at up to {best:g} Hz (control_rate_hz: {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz in "
                 f"steps of {host_rate_hz:g} Hz)" if best else
                 f"no control rate a scenario accepts ({MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz in steps of "
                 f"{host_rate_hz:g} Hz) fits within the limit")
    return "\n".join(lines)


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip busload``."""
    parser.add_argument("--fingers", type=int, default=3, help="number of fingers (default 3)")
    parser.add_argument("--rate", type=float, default=None, help="control rate, Hz (default: the DBC's, 250)")
    parser.add_argument("--bitrate", type=int, default=None, help="bit rate, bit/s (default: the DBC's, 1e6)")
    parser.add_argument("--protocol", choices=("classic", "fd"), default="classic",
                        help="classic: gripper.dbc; fd: the CAN FD profile gripper_fd.dbc (default classic)")
    parser.add_argument("--layout", choices=("single", "split"), default="single",
                        help="single: one bus; split (classic): a control bus and a plant I/O bus, each printed")
    parser.add_argument("--data-bitrate", type=int, default=None,
                        help="CAN FD data-phase bit rate, bit/s (default: the FD DBC's, 5e6)")
    parser.add_argument("--limit", type=float, default=60.0, help="allowed load in percent (default 60)")
    parser.add_argument("--dbc", default=None, help="DBC file (default: the --protocol's DBC)")
    parser.add_argument("--check", action="store_true", help="exit status 1 when the load does not fit")


def main(args: argparse.Namespace) -> int:
    """Print the load table; 0 (or 1 with --check when it does not fit, 2 on bad arguments)."""
    try:
        path = args.dbc or (FD_DBC if args.protocol == "fd" else None)
        proto = dbc.load_protocol(path)
        if args.layout == "split" and proto.is_fd:
            raise ValueError("--layout split is a classic layout (FD carries every finger on one bus)")
        if args.layout == "split":
            loads = split_loads(proto, args.fingers, args.rate, args.bitrate, args.limit / 100)
        else:
            loads = {"": bus_load(proto, args.fingers, args.rate, args.bitrate, args.limit / 100,
                                  args.data_bitrate)}
    except (dbc.ProtocolError, ValueError) as exc:
        print(f"cangrip busload: {exc}", file=sys.stderr)
        return 2
    host_s = proto.info("HostTick").cycle_time_s
    tables = []
    for name, load in loads.items():
        head = f"{name} bus (split layout)\n" if name else ""
        tables.append(head + format_table(load, 1.0 / host_s if host_s else 50.0))
    print("\n\n".join(tables))
    return 1 if args.check and not all(load.fits for load in loads.values()) else 0
