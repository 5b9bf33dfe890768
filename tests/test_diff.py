"""`cangrip diff`: synthetic logs built with the codec, differing by known amounts in known signals and ticks."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import can
import pytest

from cangrip import dbc
from cangrip.dbc.candump import format_line
from cangrip.hil_sim import cli

P = dbc.load_protocol()
LSB_RAD = 1e-4  # Encoders.Q* resolution, from docs/protocol.md (the DBC's scale)


def _frames(n_ticks: int = 5, *, q2_change: dict[int, float] | None = None, state_at: dict[int, int] | None = None,
            target_x: float = 0.03, q3_none_at: int | None = None) -> list[can.Message]:
    """SYNC(k), Encoders_F1, Status_F1 and the host's TipTarget_F1 + HostTick for k < n_ticks."""
    enc = {b: P.encoder(b, 1 if b not in ("SYNC", "HostTick") else None)
           for b in ("SYNC", "Encoders", "Status", "TipTarget", "HostTick")}
    out: list[can.Message] = []
    for k in range(n_ticks):
        t = k * 0.004
        out.append(enc["SYNC"].encode({"Tick": k}, timestamp=t))
        q2 = -0.5 + 0.001 * k + (q2_change or {}).get(k, 0.0)
        out.append(enc["Encoders"].encode({"Q1": 0.3, "Q2": q2, "Q3": None if k == q3_none_at else 0.2,
                                           "Transducer1": 0, "Transducer2": 0, "Transducer3": 0}, timestamp=t))
        out.append(enc["Status"].encode({"State": (state_at or {}).get(k, 2), "IkStatus": 0, "Faults": 0, "Limits": 0,
                                         "MovedPattern": 7, "BlockedMask": 0, "TargetSeq": k % 256, "Distance": 0.0},
                                        timestamp=t))
        out.append(enc["TipTarget"].encode({"X": target_x, "Y": 0.05, "Phi": None}, timestamp=t))
        out.append(enc["HostTick"].encode({"Tick": k}, timestamp=t))
    return out


def _write(path: Path, frames: list[can.Message], extra: list[str] = ()) -> Path:  # type: ignore[assignment]
    path.write_text("".join(format_line(m) + "\n" for m in frames) + "".join(x + "\n" for x in extra))
    return path


def _diff(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(["diff", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _json(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, Any]]:
    rc, out, _ = _diff(*argv, "--json", capsys=capsys)
    return rc, json.loads(out)


def test_identical_logs_exit_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames())
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 0
    assert "no signal out of tolerance" in out
    rc, js = _json(str(a), str(b), capsys=capsys)
    # responses only: SYNC, Encoders, Status per tick (TipTarget and HostTick are the host's)
    assert rc == 0 and js["pairs"] == 3 * 5 and js["failing"] == []
    by = {s["signal"]: s for s in js["signals"]}
    assert by["Encoders_F1.Q2"]["compared"] == 5 and by["Encoders_F1.Q2"]["tolerance"] == pytest.approx(LSB_RAD)
    assert by["Status_F1.State"]["tolerance"] == 0
    assert "TipTarget_F1.X" not in by


def test_one_signal_beyond_tolerance_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(q2_change={2: 3 * LSB_RAD, 4: -2 * LSB_RAD}))
    rc, out, _ = _diff(str(a), str(b), capsys=capsys)
    assert rc == 1
    lines = out.splitlines()
    # the headline: tick 2, 2 x the DBC's 4 ms (no scenario.yaml beside the logs), the signal, A, B, the tolerance
    assert lines[0].startswith("first divergence: tick 2 (0.008 s) at 250 Hz from the DBC's ControlPeriodMs")
    assert "Encoders_F1.Q2 A=-0.498 B=-0.4977 (tol 0.0001 rad)" in lines[0]
    rows = [line.split() for line in lines[2:] if "out of tolerance" not in line and "(tol" in line]
    assert len(rows) == 1 and rows[0][:3] == ["2", "0.008", "Encoders_F1.Q2"] and "2 of 5 frames" in lines[2]
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert js["failing"] == ["Encoders_F1.Q2"]
    q2 = next(s for s in js["signals"] if s["signal"] == "Encoders_F1.Q2")
    assert q2["max_diff"] == pytest.approx(3 * LSB_RAD, abs=1e-12)
    assert q2["first_tick"] == 2 and q2["out_of_tolerance"] == 2


def test_one_lsb_is_within_the_default_tolerance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(q2_change={1: LSB_RAD, 3: -LSB_RAD}))
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert rc == 0
    q2 = next(s for s in js["signals"] if s["signal"] == "Encoders_F1.Q2")
    assert q2["max_diff"] == pytest.approx(LSB_RAD, abs=1e-12)  # seen, but allowed
    # a tighter tolerance given three ways, each catches it; a looser one lets 3 LSB through
    for key in ("Q2", "Encoders.Q2", "Encoders_F1.Q2"):
        rc, js = _json(str(a), str(b), "--tol", f"{key}=0", capsys=capsys)
        assert rc == 1 and js["failing"] == ["Encoders_F1.Q2"], key
    c = _write(tmp_path / "c.log", _frames(q2_change={2: 3 * LSB_RAD}))
    assert _json(str(a), str(c), capsys=capsys)[0] == 1
    assert _json(str(a), str(c), "--tol", "Encoders.Q2=0.00035", capsys=capsys)[0] == 0
    # the most specific key wins; a unit covers every signal in it, below any signal name
    assert _json(str(a), str(c), "--tol", "Q2=1", "--tol", "Encoders_F1.Q2=0", capsys=capsys)[0] == 1
    assert _json(str(a), str(c), "--tol", "unit:rad=0.00035", capsys=capsys)[0] == 0
    assert _json(str(a), str(c), "--tol", "unit:rad=1", "--tol", "Q2=0", capsys=capsys)[0] == 1
    assert _json(str(a), str(c), "--tol", "unit:m=1", capsys=capsys)[0] == 1


def test_enum_change_is_never_tolerated_by_default(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(state_at={3: 3}))  # operational -> fault at tick 3
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert rc == 1 and js["failing"] == ["Status_F1.State"]
    st = next(s for s in js["signals"] if s["signal"] == "Status_F1.State")
    assert st["first_tick"] == 3 and st["first_values"] == [2, 3]


def test_no_value_differs_from_any_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(q3_none_at=1))
    rc, js = _json(str(a), str(b), "--tol", "Q3=10", capsys=capsys)
    assert rc == 1 and js["failing"] == ["Encoders_F1.Q3"]


def test_order_inside_a_tick_does_not_matter(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frames = _frames()
    shuffled: list[can.Message] = []
    rng = random.Random(3)
    for k in range(5):  # keep each SYNC first, shuffle the rest of its tick
        tick = frames[5 * k: 5 * k + 5]
        rest = tick[1:]
        rng.shuffle(rest)
        shuffled += [tick[0], *rest]
    assert [m.arbitration_id for m in shuffled] != [m.arbitration_id for m in frames]
    a = _write(tmp_path / "a.log", frames)
    b = _write(tmp_path / "b.log", shuffled)
    assert _json(str(a), str(b), "--all", capsys=capsys)[0] == 0
    # moving a frame to another tick is a difference: drop tick 2's Status from B
    moved = [m for i, m in enumerate(frames) if i != 5 * 2 + 2]
    c = _write(tmp_path / "c.log", moved)
    rc, js = _json(str(a), str(c), capsys=capsys)
    assert rc == 1 and js["failing"] == ["Status_F1"]
    assert js["unmatched"] == [{"name": "Status_F1", "only_in_a": 1, "only_in_b": 0, "first_tick": 2,
                                "first_s": 0.008, "first_side": "A", "event": False,
                                "first_frame": "State=operational IkStatus=ok Faults=0 Limits=0 MovedPattern=7 "
                                               "BlockedMask=0 TargetSeq=2 Distance=0.0"}]


def test_host_frames_compared_only_with_all(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(target_x=0.031))
    assert _json(str(a), str(b), capsys=capsys)[0] == 0
    rc, js = _json(str(a), str(b), "--all", capsys=capsys)
    assert rc == 1 and js["failing"] == ["TipTarget_F1.X"]


def test_rejected_frames_compare_raw_bytes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    foreign_a = can.Message(arbitration_id=0x7F0, is_extended_id=False, data=b"\x01\x02", timestamp=0.001)
    foreign_b = can.Message(arbitration_id=0x7F0, is_extended_id=False, data=b"\x01\x03", timestamp=0.001)
    base = _frames(1)
    a = _write(tmp_path / "a.log", [*base, foreign_a])
    b = _write(tmp_path / "b.log", [*base, foreign_b])
    rc, js = _json(str(a), str(b), capsys=capsys)
    assert rc == 1 and js["failing"] == ["0x7F0.<raw>"]
    c = _write(tmp_path / "c.log", [*base, foreign_a])
    assert _json(str(a), str(c), capsys=capsys)[0] == 0


def test_bad_lines_reported_not_fatal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames())
    b = _write(tmp_path / "b.log", _frames(), extra=["garbage line", "(0.000000) vcan0 123#0"])
    rc, _, err = _diff(str(a), str(b), capsys=capsys)
    assert rc == 0
    # the bad lines come after 5 ticks x 5 frames
    assert f"{b}:26:" in err and f"{b}:27:" in err and "odd number of hex digits" in err


@pytest.mark.parametrize(("argv", "needle"), [
    (["--tol", "NoSuchSignal=1"], "no signal 'NoSuchSignal'"),
    (["--tol", "Q1"], "expected SIGNAL=VALUE"),
    (["--tol", "Q1=abc"], "'abc' is not a number"),
    (["--tol", "Q1=-1"], ">= 0"),
    (["--tol", "unit:furlong=1"], "no signal 'unit:furlong'"),
])
def test_bad_tolerance_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str) -> None:
    a = _write(tmp_path / "a.log", _frames(1))
    rc, _, err = _diff(str(a), str(a), *argv, capsys=capsys)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_unreadable_input_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _write(tmp_path / "a.log", _frames(1))
    rc, _, err = _diff(str(a), str(tmp_path / "missing.log"), capsys=capsys)
    assert rc == 2 and "missing.log" in err
    binary = tmp_path / "bin.log"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    rc, _, err = _diff(str(a), str(binary), capsys=capsys)
    assert rc == 2 and "bin.log" in err
    empty = tmp_path / "empty.log"
    empty.write_text("not a frame\n")
    rc, _, err = _diff(str(empty), str(empty), capsys=capsys)
    assert rc == 2 and "no frame" in err


def test_memory_does_not_grow_with_the_length_of_the_logs(tmp_path: Path) -> None:
    """The logs stream through the comparison one SYNC tick at a time: the peak of Python allocations for
    logs four times as long stays within a small margin of the shorter ones' (tracemalloc counts bytes,
    not time; 200 MB logs peaked at 5.3 GB when both were indexed whole)."""
    import tracemalloc

    from cangrip.hil_sim.diff import diff_logs

    def peak(n_ticks: int) -> tuple[int, int]:
        a = _write(tmp_path / f"a{n_ticks}.log", _frames(n_ticks))
        b = _write(tmp_path / f"b{n_ticks}.log", _frames(n_ticks, q2_change={n_ticks - 1: 0.01}))
        diff_logs(a, b, proto=P)  # warm the caches (DBC lookups) outside the measurement
        tracemalloc.start()
        try:
            result, _ = diff_logs(a, b, proto=P)
            return tracemalloc.get_traced_memory()[1], result.pairs
        finally:
            tracemalloc.stop()

    small, pairs_small = peak(250)
    large, pairs_large = peak(1000)
    assert pairs_large == 4 * pairs_small  # the long logs were compared whole
    assert large < 1.25 * small + 64_000, (small, large)
