"""`cangrip replay LOG --bus SPEC`: play a CAN log onto a bus at its recorded timing, or closed-loop.

LOG is any format ``dbc.logs.open_log`` reads: candump -L or classic candump, Vector ASC / BLF, PEAK TRC,
python-can CSV / SQLite, MF4 (``-``: standard input, a text format).

Open loop (like can-utils' ``canplayer`` and python-can's ``python -m can.player``): every frame of the log
is sent at ``t0 + (timestamp - first timestamp) / speed`` (absolute deadlines from one wall clock, so the
error never accumulates), or, with ``--fast``, as fast as the bus takes them (``AsyncBus.send``, no sleep;
the loop yields to the event loop between frames so in-process receivers keep up). ``--loop N`` plays the
log N times (0 = until interrupted), each pass on a fresh time base as canplayer does. Bad lines are
reported with their line number and reason and skipped; error frames are skipped unless
``--error-frames`` (as python -m can.player). ``--gap S`` is a minimum time between frames and ``--skip S``
shortens every pause longer than S seconds to S (can.player ``-g`` / ``-s``, canplayer ``-g`` / ``-s``).

Closed loop (``--drive``): only the host's frames of the log are fed, tick by tick, to fresh MCUs and a
fresh plant in lockstep; see :mod:`hil_sim.drive`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import LogError, LogFrame
from cangrip.dbc.logs import LogReadError, open_log
from cangrip.hil_sim.cli_bus import BUS_HELP, add_bus_argument, configured_cli_bus

HELP = ("play a CAN log (candump, ASC, BLF, TRC, CSV, ...) onto a bus (recorded timing x speed, --fast, --loop), "
        "or --drive it closed-loop")


class ReplayError(ValueError):
    """A bad replay argument (the message names it)."""


@dataclass
class ReplayStats:
    """What a replay did. Times in seconds (wall clock)."""

    sent: int = 0
    """frames the bus took"""
    send_failed: int = 0
    """frames the bus refused (full transmit buffer past the timeout, bus error)"""
    bad_lines: int = 0
    """log lines that could not be read (reported and skipped)"""
    filtered: int = 0
    """frames of the log left out by ``ids`` (per pass)"""
    error_frames_skipped: int = 0
    """error frames of the log not sent (per pass)"""
    loops: int = 0
    """passes completed"""
    wall_s: float = 0.0
    """wall time from the first send to the last"""
    late_max_s: float = 0.0
    """timed mode: the latest a frame went out after its deadline"""
    late_p99_s: float = 0.0
    """timed mode: 99th percentile of lateness"""
    errors: list[str] = field(default_factory=list)
    """one line per bad log line: ``LOG:LINE: reason``"""

    @property
    def frames_per_s(self) -> float:
        """Frames sent per wall-clock second (0 if nothing was sent)."""
        return self.sent / self.wall_s if self.wall_s > 0 else 0.0

    def to_json(self) -> dict[str, object]:
        """A JSON-able dict (the ``errors`` list left out: they are printed as they are found)."""
        d: dict[str, object] = {k: v for k, v in asdict(self).items() if k != "errors"}
        d["frames_per_s"] = round(self.frames_per_s, 1)
        return d


def read_frames(source: str | Path | Iterable[str], *, name: str = "log") -> tuple[list[can.Message], list[str]]:
    """The frames of a log (any format of ``dbc.logs``) and one ``NAME:LINE: reason`` per bad line (never
    raises on a line).

    :raises OSError: the file cannot be read. :raises LogReadError: it is no log at all.
    """
    frames: list[can.Message] = []
    errors: list[str] = []
    for item in open_log(source, name=name):
        if isinstance(item, LogFrame):
            frames.append(item.msg)
        elif isinstance(item, LogError):
            errors.append(f"{item.where(name)}: {item.reason}")
    return frames, errors


def parse_ids(specs: Sequence[str], proto: dbc.Protocol) -> set[int]:
    """Frame ids from ``--ids`` items: hex ids (``0x025``, ``025``, ``25``) or DBC names.

    A name is a full message name (``TipTarget_F1``) or a base name for every finger (``TipTarget``);
    items may be comma-separated. :raises ReplayError: naming an item that is neither.
    """
    ids: set[int] = set()
    by_base: dict[str, set[int]] = {}
    for info in proto.messages.values():
        by_base.setdefault(info.base, set()).add(info.frame_id)
    for spec in specs:
        for item in filter(None, (s.strip() for s in spec.split(","))):
            if item in proto.messages:
                ids.add(proto.messages[item].frame_id)
            elif item in by_base:
                ids |= by_base[item]
            else:
                try:
                    value = int(item, 16)
                except ValueError:
                    raise ReplayError(f"--ids: {item!r} is neither a hex frame id nor a message of the DBC") from None
                if not 0 <= value <= 0x1FFFFFFF:
                    raise ReplayError(f"--ids: {item!r} is outside 0..1FFFFFFF")
                ids.add(value)
    return ids


def schedule(timestamps: Sequence[float], *, speed: float = 1.0, gap_s: float = 0.0,
             skip_s: float | None = None) -> list[float]:
    """Send offsets (s after the start of a pass) of frames recorded at ``timestamps`` (s).

    Offset i = (t_i - t_0) / speed (absolute: rounding never accumulates), as python-can's MessageSync:
    every pause longer than ``skip_s`` (after the speed factor) is shortened to ``skip_s`` and the time
    cut is taken off every later frame; a frame is sent at least ``gap_s`` after the previous one; a
    timestamp that goes backwards (a log of several taps) sends its frame right after the previous one.

    :raises ReplayError: speed not a finite number > 0, or a negative gap / skip.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ReplayError(f"--speed must be a finite number > 0, got {speed!r}")
    if not (math.isfinite(gap_s) and gap_s >= 0):
        raise ReplayError(f"--gap must be >= 0 s, got {gap_s!r}")
    if skip_s is not None and not skip_s >= 0:
        raise ReplayError(f"--skip must be >= 0 s, got {skip_s!r}")
    out: list[float] = []
    t_first: float | None = None
    cut = 0.0
    offset = 0.0
    for t in timestamps:
        if t_first is None:
            t_first = t
            out.append(0.0)
            continue
        pause = (t - t_first) / speed - cut - offset
        if skip_s is not None and pause > skip_s:
            cut += pause - skip_s
            pause = skip_s
        offset += max(pause, gap_s, 0.0)
        out.append(offset)
    return out


def select(frames: Iterable[can.Message], *, ids: set[int] | None = None,
           error_frames: bool = False) -> tuple[list[can.Message], int, int]:
    """(frames to send, filtered out by ids, error frames skipped)."""
    keep: list[can.Message] = []
    filtered = skipped_err = 0
    for m in frames:
        if m.is_error_frame and not error_frames:
            skipped_err += 1
        elif ids is not None and m.arbitration_id not in ids:
            filtered += 1
        else:
            keep.append(m)
    return keep, filtered, skipped_err


def outgoing(m: can.Message) -> can.Message:
    """A copy of a logged frame to send: no channel (python-can's socketcan bus would ``sendto`` the logged
    interface name instead of its own), not marked received."""
    return can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                       is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame, dlc=m.dlc,
                       data=bytes(m.data), is_fd=m.is_fd, bitrate_switch=m.bitrate_switch,
                       error_state_indicator=m.error_state_indicator, channel=None, is_rx=False, check=False)


async def replay(abus: AsyncBus, frames: Sequence[can.Message], *, speed: float = 1.0, fast: bool = False,
                 loops: int = 1, gap_s: float = 0.0, skip_s: float | None = None,
                 send_timeout_s: float = 0.05, yield_every: int = 1, stats: ReplayStats | None = None,
                 on_send: Callable[[can.Message], None] | None = None,
                 stop: asyncio.Event | None = None, count: int | None = None) -> ReplayStats:
    """Send ``frames`` on ``abus`` ``loops`` times (0 = until ``stop`` is set or the task is cancelled), at most
    ``count`` frames in all (canplayer ``-n``).

    Timed: frame i of a pass goes out at the pass start + ``schedule(...)[i]`` (``asyncio.sleep`` to that
    absolute deadline, frames already due sent back to back). ``fast``: no sleeping at all, one yield to the
    event loop every ``yield_every`` frames (1: an in-process reader with a queue of any size keeps up; the
    CLI, whose receivers are in other processes, yields every 32). ``send_timeout_s`` bounds the wait for a
    full transmit buffer per frame. Each frame is copied once, before the first pass, by :func:`outgoing`.
    """
    if loops < 0:
        raise ReplayError(f"--loop must be >= 0, got {loops}")
    if yield_every < 1:
        raise ReplayError(f"yield_every must be >= 1, got {yield_every}")
    if count is not None and count < 0:
        raise ReplayError(f"--count must be >= 0, got {count}")
    st = stats if stats is not None else ReplayStats()
    frames = [outgoing(m) for m in frames]
    offsets = [0.0] * len(frames) if fast else schedule([m.timestamp for m in frames], speed=speed,
                                                         gap_s=gap_s, skip_s=skip_s)
    if not frames or count == 0:
        return st
    loop = asyncio.get_running_loop()
    lateness: deque[float] = deque(maxlen=100_000)  # the last 100k frames (bounded for --loop 0)
    first: float | None = None
    last = 0.0
    n_pass = 0
    while loops == 0 or n_pass < loops:
        if stop is not None and stop.is_set():
            break
        t0 = loop.time()
        for i, (m, off) in enumerate(zip(frames, offsets, strict=True)):
            if fast:
                if i % yield_every == 0:
                    await asyncio.sleep(0)
            else:
                delay = t0 + off - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                lateness.append(max(0.0, loop.time() - (t0 + off)))
            if stop is not None and stop.is_set():
                break
            now = time.perf_counter()
            if first is None:
                first = now
            if await abus.send(m, timeout_s=send_timeout_s):
                st.sent += 1
                if on_send is not None:
                    on_send(m)
            else:
                st.send_failed += 1
            last = time.perf_counter()
            if count is not None and st.sent + st.send_failed >= count:
                break
        else:
            n_pass += 1
            st.loops = n_pass
            continue
        break
    st.wall_s = (last - first) if first is not None else 0.0
    if lateness:
        ordered = sorted(lateness)
        st.late_max_s = ordered[-1]
        st.late_p99_s = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return st


# ---------------------------------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip replay``."""
    parser.add_argument("log", help="log file: .log/.txt (candump -L or classic), .asc, .blf, .trc, .csv, .db, "
                                    ".mf4 (- = standard input, a text format)")
    add_bus_argument(parser, help=f"where to play it. {BUS_HELP}; without --bus and without a python-can "
                     "configuration: --drive is needed")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, metavar="X",
                      help="play at X times the recorded speed (default 1)")
    pace.add_argument("--fast", action="store_true", help="ignore the timestamps: as fast as the bus takes frames")
    parser.add_argument("--loop", type=int, default=1, metavar="N", help="play N times (0 = until Ctrl-C; default 1)")
    parser.add_argument("--count", type=int, default=None, metavar="N", help="stop after N frames (canplayer -n)")
    parser.add_argument("--ids", nargs="+", default=None, metavar="ID",
                        help="send only these frames: hex ids or DBC names (TipTarget_F1, or TipTarget = every finger)")
    parser.add_argument("--gap", type=float, default=0.0, metavar="S", help="minimum time between frames, s")
    parser.add_argument("--skip", type=float, default=None, metavar="S", help="shorten pauses longer than S s to S")
    parser.add_argument("--error-frames", action="store_true", help="also send the log's error frames")
    parser.add_argument("-v", "--verbose", action="store_true", help="print every frame sent")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    parser.add_argument("--drive", action="store_true",
                        help="closed loop: feed only the host's frames, tick by tick, to fresh MCUs and plant")
    parser.add_argument("--scenario", metavar="FILE",
                        help="--drive: the plant's scenario (default: scenario.yaml beside LOG, else the default)")
    parser.add_argument("--out", metavar="DIR", help="--drive: output folder for the new run.log")


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip replay``: 0 when every frame went out (or the drive ran clean), 1 on send failures, 2 bad input."""
    if args.drive:
        from cangrip.hil_sim.drive import drive_main

        return drive_main(args.log, out=args.out, scenario=args.scenario)
    if not args.bus:
        spec = configured_cli_bus("cangrip replay", "--bus SPEC is needed (or --drive, or a python-can configuration)")
        if isinstance(spec, int):
            return spec
        args.bus = spec
    try:
        ids = parse_ids(args.ids, dbc.load_protocol()) if args.ids else None  # the DBC parse only when needed
        if args.loop < 0:
            raise ReplayError(f"--loop must be >= 0, got {args.loop}")
        if args.count is not None and args.count < 0:
            raise ReplayError(f"--count must be >= 0, got {args.count}")
        frames, errors = read_frames(args.log, name="<stdin>" if args.log == "-" else args.log)
        schedule([0.0, 1.0], speed=args.speed, gap_s=args.gap, skip_s=args.skip)  # argument checks
    except (ReplayError, dbc.ProtocolError, LogReadError) as exc:
        print(f"cangrip replay: {exc}", file=sys.stderr)
        return 2
    except (OSError, UnicodeDecodeError) as exc:
        print(f"cangrip replay: cannot read {args.log}: {exc}", file=sys.stderr)
        return 2
    for line in errors:
        print(f"cangrip replay: skipped {line}", file=sys.stderr)
    keep, filtered, err_skipped = select(frames, ids=ids, error_frames=args.error_frames)
    if not keep:  # a replay that sends nothing is an error, never "sent 0 frames" with exit 0
        what = (f"no CAN frame in {args.log} ({len(errors)} bad lines)" if not frames
                else f"nothing to send from {args.log}: {filtered} frames filtered out, {err_skipped} error frames")
        print(f"cangrip replay: {what}", file=sys.stderr)
        return 2
    stats = ReplayStats(bad_lines=len(errors), filtered=filtered, error_frames_skipped=err_skipped, errors=errors)
    interrupted = False
    try:
        stats = asyncio.run(_play(args, keep, stats))
    except KeyboardInterrupt:
        interrupted = True
    except (ValueError, can.CanError, OSError) as exc:
        print(f"cangrip replay: bus {args.bus}: {exc}", file=sys.stderr)
        return 2
    s = stats
    if args.json:
        print(json.dumps({"summary": s.to_json()}))
    else:
        print(f"-- sent {s.sent} frames in {s.loops} pass(es), {s.wall_s:.3f} s wall, {s.frames_per_s:.0f} frames/s; "
              f"skipped {s.bad_lines} bad lines, {s.error_frames_skipped} error frames, {s.filtered} filtered out; "
              f"send failed {s.send_failed}"
              + ("" if args.fast else f"; late p99 {s.late_p99_s * 1e3:.2f} ms, max {s.late_max_s * 1e3:.2f} ms"))
    if interrupted:
        print(f"cangrip replay: interrupted after {s.sent} of {len(keep)} frames", file=sys.stderr)
        return 130
    return 1 if s.send_failed else 0


async def _play(args: argparse.Namespace, frames: list[can.Message], stats: ReplayStats) -> ReplayStats:
    from cangrip.dbc.transport import make_bus

    bus = make_bus(args.bus)
    abus = AsyncBus(bus)
    try:
        on_send = None
        if args.verbose:
            from cangrip.dbc.candump import format_line

            def on_send(m: can.Message) -> None:
                print(format_line(m))
        return await replay(abus, frames, speed=args.speed, fast=args.fast, loops=args.loop, count=args.count,
                            gap_s=args.gap, skip_s=args.skip, yield_every=32, stats=stats, on_send=on_send)
    finally:
        await abus.aclose()
