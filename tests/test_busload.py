"""`cangrip busload`: the stuffed frame length against a bit-level count, the load against hand sums."""

from __future__ import annotations

import pytest

from cangrip import dbc
from cangrip.hil_sim import cli
from cangrip.hil_sim.busload import bus_load, format_table, frame_bits
from cangrip.hil_sim.scenario import MAX_RATE_HZ, MIN_RATE_HZ, rate_problem

PROTO = dbc.load_protocol()


def _worst_case_bits(n_bytes: int) -> int:
    """Bit-level worst case of an 11-bit classic data frame: the 34 + 8n bits from SOF to the CRC are
    stuffed (worst case one stuff bit after the first 5 and then every 4 more), then 13 fixed bits
    (CRC delimiter, ACK slot + delimiter, 7 EOF, 3 intermission)."""
    stuffed_region = 1 + 11 + 1 + 1 + 1 + 4 + 8 * n_bytes + 15
    stuff_bits = (stuffed_region - 1) // 4
    return stuffed_region + stuff_bits + 1 + 2 + 7 + 3


@pytest.mark.parametrize("n", range(9))
def test_frame_bits_is_the_worst_case_stuffed_length(n: int) -> None:
    assert frame_bits(n) == _worst_case_bits(n)


def test_frame_bits_rejects_fd_lengths() -> None:
    with pytest.raises(ValueError, match=r"0\.\.8 data bytes"):
        frame_bits(12)


def test_three_fingers_at_default_rates_hand_sum() -> None:
    load = bus_load(PROTO, fingers=3)
    # per tick: SYNC (4 B) + per finger ActuatorTorque (8 B), Encoders (7 B), TipForce (4 B)
    tick = _worst_case_bits(4) + 3 * (_worst_case_bits(8) + _worst_case_bits(7) + _worst_case_bits(4))
    # every 20 ms per finger: TipTarget 8, ForceSetpoint 6, Status 8, JointAngles 6, JointMeasured 6,
    # Elbows 8, TipReport 4; ObjectPose 6 and HostTick 6 (E2E) once; heartbeats (3 B) every 100 ms
    host = 3 * sum(_worst_case_bits(n) for n in (8, 6, 8, 6, 6, 8, 4)) + _worst_case_bits(6) + _worst_case_bits(6)
    expected = tick * 250 + host * 50 + 3 * _worst_case_bits(3) * 10
    assert load.total_bps == pytest.approx(expected)
    assert load.load == pytest.approx(0.4308)
    assert load.fits and load.load <= 0.60
    assert load.max_rate_hz == pytest.approx((0.6e6 - host * 50 - 3 * _worst_case_bits(3) * 10) / tick)


def test_eight_fingers_do_not_fit_at_250_hz_but_at_the_reported_rate() -> None:
    load = bus_load(PROTO, fingers=8)
    assert not load.fits and load.load == pytest.approx(1.09005)
    slower = bus_load(PROTO, fingers=8, rate_hz=load.max_rate_hz)
    assert slower.load == pytest.approx(0.60)
    assert not bus_load(PROTO, fingers=8, rate_hz=load.max_rate_hz * 1.01).fits


def test_busload_cli_prints_the_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["busload"]) == 0
    out = capsys.readouterr().out
    assert "3 finger(s), control rate 250 Hz" in out and "fits: 43.1 %" in out
    for base in ("SYNC", "ActuatorTorque", "Encoders", "TipTarget", "Heartbeat", "NodeCommand"):
        assert base in out
    assert cli.main(["busload", "--fingers", "8", "--check"]) == 1
    out = capsys.readouterr().out
    assert "DOES NOT FIT: 109.0 %" in out and "83 Hz" in out
    assert cli.main(["busload", "--fingers", "9"]) == 2
    assert "fingers must be 1..8" in capsys.readouterr().err


def test_the_highest_rate_a_scenario_can_run_is_one_the_scenario_schema_accepts() -> None:
    """busload's advice is a rate a scenario accepts (a multiple of the host rate in 100..5000 Hz) and fits;
    the next accepted rate up does not fit; when even the lowest does not fit, it says so."""
    for fingers in (1, 3, 5):
        load = bus_load(PROTO, fingers=fingers)
        best = load.max_scenario_rate_hz(50.0)
        assert best and not rate_problem(best) and bus_load(PROTO, fingers=fingers, rate_hz=best).fits
        assert best == MAX_RATE_HZ or not bus_load(PROTO, fingers=fingers, rate_hz=best + 50).fits
    eight = bus_load(PROTO, fingers=8)
    assert eight.max_rate_hz < MIN_RATE_HZ and eight.max_scenario_rate_hz(50.0) == 0.0
    assert "no control rate a scenario accepts" in format_table(eight)
