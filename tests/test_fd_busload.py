"""`cangrip busload` on the CAN FD profile: the FD frame length against a bit-level build of real frames
(ISO 11898-1:2015 fields, dynamic stuffing counted on the actual bits, fixed stuff bits in the CRC field), the
load against hand sums, and the goals: 8 fingers at 500 Hz and 3 at 1 kHz within 60 % of one FD bus."""

from __future__ import annotations

import random

import pytest

from cangrip.dbc.codec import FD_SIZES, load_profile
from cangrip.hil_sim import cli
from cangrip.hil_sim.busload import bus_load, fd_frame_bits

FD = load_profile("fd")


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def _stuffed_count(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts into ``bits``: after 5 equal bits (stuff bits count in the run)."""
    count, run, last = 0, 0, None
    for b in bits:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the complement bit starts a new run
    return count


_DLC = {n: i for i, n in enumerate(FD_SIZES)}


def _real_frame(can_id: int, data: bytes) -> tuple[int, int]:
    """(nominal bits, data-phase bits) of one real FD frame with BRS, built field by field."""
    arb = [0, *_bits(can_id, 11), 0, 0, 1, 0, 1]  # SOF, id, RRS, IDE, FDF, res, BRS
    data_fields = [0, *_bits(_DLC[len(data)], 4)]  # ESI (error active), DLC
    for byte in data:
        data_fields += _bits(byte, 8)
    stuff_arb = _stuffed_count(arb)
    stuff_total = _stuffed_count(arb + data_fields)
    crc_len = 17 if len(data) <= 16 else 21
    crc_field = 4 + crc_len  # stuff count (3 Gray + parity) + CRC
    fixed = 1 + (crc_field - 1) // 4  # a fixed stuff bit before the stuff count and after every 4 bits
    nominal = len(arb) + stuff_arb + 1 + 1 + 7 + 3  # ACK slot, ACK delimiter, EOF, intermission
    data_phase = len(data_fields) + (stuff_total - stuff_arb) + crc_field + fixed + 1  # CRC delimiter
    return nominal, data_phase


@pytest.mark.parametrize("n", FD_SIZES)
def test_fd_frame_bits_bounds_every_real_frame_and_is_reached_in_length(n: int) -> None:
    """The model's (nominal, data) is at least that of real frames (random and adversarial payloads), the
    fixed part is exact (a frame without stuff bits differs only by the stuff bits), and the worst case is
    the model's bound on the stuff bits."""
    nominal, data = fd_frame_bits(n)
    rng = random.Random(n)
    payloads = [bytes(rng.randrange(256) for _ in range(n)) for _ in range(200)]
    payloads += [bytes([0x00] * n), bytes([0xFF] * n), bytes([0x0F, 0x83, 0xE0, 0xF8, 0x3E] * 13)[:n]]
    worst = 0
    for data_bytes in payloads:
        for can_id in (0x000, 0x021, 0x7FF, rng.randrange(0x800)):
            real_nom, real_data = _real_frame(can_id, data_bytes)
            assert real_nom <= nominal and real_data <= data + (nominal - real_nom)
            worst = max(worst, real_nom + real_data)
    # without stuff bits: the fixed structure is exactly the model's minus its stuff bits
    max_stuff = (17 + 5 + 8 * n - 1) // 4
    assert nominal + data - max_stuff == 17 + 12 + 5 + 8 * n + (21 if n <= 16 else 25) + \
        (6 if n <= 16 else 7) + 1
    assert worst <= nominal + data


def test_fd_frame_bits_without_brs_and_bad_sizes() -> None:
    assert fd_frame_bits(8, brs=False) == (sum(fd_frame_bits(8)), 0)
    with pytest.raises(ValueError, match="CAN FD frame has one of"):
        fd_frame_bits(9)


def _t(n: int) -> float:
    nominal, data = fd_frame_bits(n)
    return nominal / 1e6 + data / 5e6


def test_eight_fingers_at_500_hz_fit_60_percent_of_one_fd_bus_hand_sum() -> None:
    load = bus_load(FD, fingers=8, rate_hz=500)
    tick = _t(4) + 8 * (_t(8) + _t(12))  # SYNC, ActuatorTorque, Sensors (Encoders + TipForce)
    host = 8 * (_t(24) + _t(32)) + _t(20) + _t(6)  # Command, Report per finger; HostTick, ObjectPose
    heartbeat = 8 * _t(3)
    expected = tick * 500 + host * 50 + heartbeat * 10
    assert load.load == pytest.approx(expected)
    assert load.fits and load.load <= 0.60
    assert bus_load(FD, fingers=3, rate_hz=1000).load <= 0.60


def test_fd_busload_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["busload", "--protocol", "fd", "--fingers", "8", "--rate", "500", "--check"]) == 0
    out = capsys.readouterr().out
    assert "CAN FD 1 Mbit/s arbitration, 5 Mbit/s data" in out and "fits: 59.0 %" in out
    for base in ("Sensors", "Command", "Report", "ActuatorTorque", "SYNC"):
        assert base in out
    assert cli.main(["busload", "--protocol", "fd", "--fingers", "8", "--rate", "500", "--data-bitrate",
                     "2000000", "--check"]) == 1
    assert "DOES NOT FIT" in capsys.readouterr().out
