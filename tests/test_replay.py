"""`cangrip replay` open loop: frames received by a second bus, in order and byte for byte; schedule, loop, filters."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import can
import pytest

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import format_line
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim import cli
from cangrip.hil_sim.replay import ReplayError, parse_ids, replay, schedule

P = dbc.load_protocol()


def _log_frames(n: int = 50, span_s: float = 0.5) -> list[can.Message]:
    """n frames over span_s seconds: SYNC, TipTarget_F1 (E2E), Encoders_F2 in turn, plus an extended frame."""
    sync, tgt, enc = P.encoder("SYNC"), P.encoder("TipTarget", 1), P.encoder("Encoders", 2)
    out: list[can.Message] = []
    for i in range(n):
        t = 1000.0 + span_s * i / (n - 1)
        if i % 4 == 0:
            m = sync.encode({"Tick": i}, timestamp=t)
        elif i % 4 == 1:
            m = tgt.encode({"X": 0.0001 * i, "Y": 0.05, "Phi": None}, timestamp=t)
        elif i % 4 == 2:
            m = enc.encode({"Q1": 0.001 * i, "Q2": -0.5, "Q3": None, "Transducer1": 0, "Transducer2": 1,
                            "Transducer3": 0}, timestamp=t)
        else:
            m = can.Message(arbitration_id=0x1234567, is_extended_id=True, data=bytes([i & 0xFF, 0xAA]), timestamp=t)
        out.append(m)
    return out


def _write(path: Path, frames: list[can.Message], *, bad_after: dict[int, str] | None = None) -> Path:
    lines = []
    for i, m in enumerate(frames):
        lines.append(format_line(m))
        if bad_after and i in bad_after:
            lines.append(bad_after[i])
    path.write_text("\n".join(lines) + "\n")
    return path


def _key(m: can.Message) -> tuple[int, bool, bool, bytes]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, bytes(m.data))


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (m := bus.recv(timeout=0)) is not None:
        got.append(m)
    return got


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(["replay", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_schedule_closed_form() -> None:
    ts = [10.0, 10.1, 10.1, 10.35, 10.30, 12.35]
    assert schedule(ts) == pytest.approx([0, 0.1, 0.1, 0.35, 0.35, 2.35])
    assert schedule(ts, speed=2) == pytest.approx([0, 0.05, 0.05, 0.175, 0.175, 1.175])
    # pauses above 0.2 s shortened to 0.2 s (after the speed), every pause at least 0.01 s
    assert schedule(ts, skip_s=0.2, gap_s=0.01) == pytest.approx([0, 0.1, 0.11, 0.31, 0.32, 0.52])
    with pytest.raises(ReplayError, match="--speed"):
        schedule(ts, speed=0)
    with pytest.raises(ReplayError, match="--gap"):
        schedule(ts, gap_s=-1)


def test_parse_ids_names_and_hex() -> None:
    tt = {P.info("TipTarget", f).frame_id for f in range(1, P.max_fingers + 1)}
    assert parse_ids(["TipTarget"], P) == tt
    assert parse_ids(["TipTarget_F1,0x001", "1234567"], P) == {0x025, 0x001, 0x1234567}
    with pytest.raises(ReplayError, match="'Nope' is neither"):
        parse_ids(["Nope"], P)


@pytest.mark.parametrize("pace", [["--speed", "4"], ["--fast"]])
def test_cli_sends_every_good_frame_in_order(tmp_path: Path, vchannel: str, capsys: pytest.CaptureFixture[str],
                                             pace: list[str]) -> None:
    frames = _log_frames()
    log = _write(tmp_path / "a.log", frames, bad_after={3: "not a line", 20: "(1000.100000) vcan0 12#00"})
    rx = make_bus(f"virtual:{vchannel}")
    try:
        rc, out, err = _cli([str(log), "--bus", f"virtual:{vchannel}", *pace, "--json"], capsys)
        got = _drain(rx)
    finally:
        rx.shutdown()
    assert rc == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames]
    # the E2E frames still pass the codec's CRC check after the trip (bytes unchanged)
    assert all(isinstance(P.decode(m), dbc.Accepted) for m in got if not m.is_extended_id)
    # bad lines named by line number (the first bad line is line 5, the second line 23) and skipped
    assert f"{log}:5: not '(<sec>.<usec>)" in err and f"{log}:23: id '12'" in err
    summary = json.loads(out.strip().splitlines()[-1])["summary"]
    assert summary["sent"] == 50 and summary["bad_lines"] == 2 and summary["loops"] == 1
    assert summary["frames_per_s"] > 0


def test_loop_and_ids_filter(tmp_path: Path, vchannel: str, capsys: pytest.CaptureFixture[str]) -> None:
    frames = _log_frames(20)
    log = _write(tmp_path / "a.log", frames)
    rx = make_bus(f"virtual:{vchannel}")
    try:
        rc, out, _ = _cli([str(log), "--bus", f"virtual:{vchannel}", "--fast", "--loop", "3",
                           "--ids", "TipTarget", "0x1234567", "--json"], capsys)
        got = _drain(rx)
    finally:
        rx.shutdown()
    want = [_key(m) for m in frames if m.arbitration_id in (0x025, 0x1234567)]
    assert rc == 0 and len(want) == 10
    assert [_key(m) for m in got] == want * 3
    summary = json.loads(out)["summary"]
    assert summary["sent"] == 30 and summary["filtered"] == 10 and summary["loops"] == 3


def test_count_stops_across_loops(tmp_path: Path, vchannel: str, capsys: pytest.CaptureFixture[str]) -> None:
    frames = _log_frames(5, span_s=0.02)
    log = _write(tmp_path / "a.log", frames)
    rx = make_bus(f"virtual:{vchannel}")
    try:
        rc, out, _ = _cli([str(log), "--bus", f"virtual:{vchannel}", "--loop", "3", "--count", "7", "--json"], capsys)
        got = _drain(rx)
    finally:
        rx.shutdown()
    assert rc == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames + frames[:2]]
    assert json.loads(out)["summary"]["sent"] == 7


def test_error_frames_skipped_unless_asked(tmp_path: Path, vchannel: str, capsys: pytest.CaptureFixture[str]) -> None:
    frames = _log_frames(8)
    err_frame = can.Message(arbitration_id=0x80, is_error_frame=True, data=bytes(8), timestamp=1000.2)
    log = _write(tmp_path / "a.log", [*frames[:4], err_frame, *frames[4:]])
    rx = make_bus(f"virtual:{vchannel}")
    try:
        rc, out, _ = _cli([str(log), "--bus", f"virtual:{vchannel}", "--fast", "--json"], capsys)
        got = _drain(rx)
        rc2, _, _ = _cli([str(log), "--bus", f"virtual:{vchannel}", "--fast", "--json", "--error-frames"], capsys)
        got2 = _drain(rx)
    finally:
        rx.shutdown()
    assert rc == rc2 == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames]
    assert json.loads(out)["summary"]["error_frames_skipped"] == 1
    assert [m.is_error_frame for m in got2] == [False] * 4 + [True] + [False] * 4


def test_same_frames_as_python_can_player(tmp_path: Path, vchannel: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The frames can.player would send for the log (its reader and MessageSync, run here) are ours."""
    frames = _log_frames(30)
    log = _write(tmp_path / "a.log", frames)
    with can.CanutilsLogReader(log) as reader:
        reference = [_key(m) for m in can.MessageSync(reader, timestamps=False, gap=0.0) if not m.is_error_frame]
    rx = make_bus(f"virtual:{vchannel}")
    try:
        rc, _, _ = _cli([str(log), "--bus", f"virtual:{vchannel}", "--fast"], capsys)
        got = _drain(rx)
    finally:
        rx.shutdown()
    assert rc == 0 and [_key(m) for m in got] == reference


async def test_fast_keeps_in_process_receivers_fed(vchannel: str) -> None:
    """--fast yields between frames: an asyncio reader with a 16-frame queue misses none of 400."""
    frames = _log_frames(400)
    tx = AsyncBus(make_bus(f"virtual:{vchannel}"))
    rx = AsyncBus(make_bus(f"virtual:{vchannel}"), rx_queue_size=16)
    got: list[can.Message] = []

    async def reader() -> None:
        async for m in rx:
            got.append(m)

    task = asyncio.create_task(reader())
    try:
        stats = await replay(tx, frames, fast=True, loops=2)
        for _ in range(5):
            await asyncio.sleep(0)
    finally:
        await rx.aclose()
        await tx.aclose()
        await asyncio.gather(task, return_exceptions=True)
    assert stats.sent == 800 and stats.send_failed == 0
    assert rx.stats.rx_overflow == 0
    assert [_key(m) for m in got] == [_key(m) for m in frames] * 2


async def test_stop_ends_an_endless_loop(vchannel: str) -> None:
    frames = _log_frames(10, span_s=0.01)
    tx = AsyncBus(make_bus(f"virtual:{vchannel}"))
    stop = asyncio.Event()
    seen = 0

    def on_send(_m: can.Message) -> None:
        nonlocal seen
        seen += 1
        if seen == 35:
            stop.set()

    try:
        stats = await replay(tx, frames, fast=True, loops=0, on_send=on_send, stop=stop)
    finally:
        await tx.aclose()
    assert stats.sent == 35 and stats.loops == 3


@pytest.mark.parametrize(("argv", "needle"), [
    (["--speed", "0"], "--speed must be a finite number > 0"),
    (["--ids", "Bogus"], "'Bogus' is neither"),
    (["--loop", "-1"], "--loop must be >= 0"),
    (["--count", "-2"], "--count must be >= 0"),
    ([], "--bus SPEC is needed"),
])
def test_bad_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str) -> None:
    log = _write(tmp_path / "a.log", _log_frames(4))
    bus = [] if not argv else ["--bus", "virtual:unused-bad-args"]
    rc, _, err = _cli([str(log), *bus, *argv], capsys)
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_missing_log_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _cli([str(tmp_path / "nope.log"), "--bus", "virtual:unused"], capsys)
    assert rc == 2 and "nope.log" in err


def test_replay_process_over_python_can_remote(tmp_path: Path, vchannel: str) -> None:
    """`cangrip replay` as its own OS process onto a python-can-remote server: every frame, in order."""
    import subprocess
    import sys
    import time

    from cangrip.dbc.remote import start_remote_server

    frames = _log_frames(60, span_s=0.2)
    log = _write(tmp_path / "a.log", frames)
    with start_remote_server(0, f"virtual:{vchannel}") as server:
        rx = make_bus(f"virtual:{vchannel}")  # the server's side of the channel
        try:
            proc = subprocess.run([sys.executable, "-m", "cangrip", "replay", str(log), "--bus", server.spec,
                                   "--speed", "2", "--json"], capture_output=True, text=True, timeout=60,
                                  cwd=Path(__file__).resolve().parents[1])
            got: list[can.Message] = []
            deadline = time.monotonic() + 5.0
            while len(got) < len(frames) and time.monotonic() < deadline:
                m = rx.recv(timeout=0.1)
                if m is not None:
                    got.append(m)
        finally:
            rx.shutdown()
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["summary"]["sent"] == 60
    assert [_key(m) for m in got] == [_key(m) for m in frames]
