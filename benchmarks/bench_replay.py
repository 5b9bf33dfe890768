"""Replay timings: `cangrip replay` vs python-can's `can.player` and `cantools decode` on the same log, frames/s.

Run: ``.venv/bin/python benchmarks/bench_replay.py [LOG] [--repeat 3]`` (default LOG: a 2 s run recorded first
with ``cangrip run``). Every row is measured in the same run, the rows interleaved per repeat so load changes
on the shared machine hit them alike; best of the repeats. Four tables:

1. in-process send loops over one python-can virtual bus with no receiver: our ``replay(fast=True)`` through
   ``AsyncBus`` (one event-loop yield per frame, and one per 32), a bare ``bus.send`` loop over the parsed
   frames (the floor: no asyncio), and can.player's own loop (``CanutilsLogReader`` + ``MessageSync(timestamps=False,
   gap=0)`` + ``bus.send``), reading included;
2. whole commands as subprocesses (start-up included, and a bare ``python -c 'import can, cantools'`` as the
   start-up peer): ``cangrip replay --fast``, ``python -m can.player --ignore-timestamps -g 0`` and with its
   default 0.1 ms gap, ``python -m cantools decode`` and ``cangrip decode`` of the log;
3. timed replay of the log's first 0.5 s at --speed 1 (wall time and lateness: the run with the median p99 of
   at least 5) vs can.player's MessageSync with timestamps, in the same process;
4. (when the log is recorded here) ``cangrip run`` of the scenario vs ``cangrip replay --drive`` of its log.
"""

from __future__ import annotations

import argparse
import asyncio
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cangrip.dbc.asyncbus import AsyncBus  # noqa: E402
from cangrip.dbc.transport import make_bus  # noqa: E402
from cangrip.hil_sim.replay import read_frames, replay  # noqa: E402

PY = sys.executable


def _record(tmp: Path) -> tuple[Path, Path]:
    out = tmp / "rec"
    sc = tmp / "bench.yaml"
    sc.write_text("name: bench\nduration_s: 2.0\nseed: 3\n"
                  "trajectory: {kind: line, delta: [0.01, 0.005, 0.0], start_s: 0.3, end_s: 1.8}\n"
                  "faults:\n  - {at_s: 1.0, kind: seize, finger: 2, joint: 2}\n")
    subprocess.run([PY, "-m", "cangrip", "run", str(sc), "--out", str(out), "--no-progress",
                    "--no-plot"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return out / "run.log", sc


async def _ours_inproc(frames: list[can.Message], yield_every: int) -> float:
    bus = make_bus("virtual:bench-replay-ours")
    ab = AsyncBus(bus)
    try:
        t0 = time.perf_counter()
        st = await replay(ab, frames, fast=True, yield_every=yield_every)
        wall = time.perf_counter() - t0
    finally:
        await ab.aclose()
    assert st.sent == len(frames)
    return wall


def _bare_send(frames: list[can.Message]) -> float:
    bus = make_bus("virtual:bench-replay-bare")
    try:
        t0 = time.perf_counter()
        for m in frames:
            bus.send(m)
        return time.perf_counter() - t0
    finally:
        bus.shutdown()


def _player_inproc(log: Path) -> tuple[float, int]:
    bus = can.Bus(interface="virtual", channel="bench-replay-player")
    n = 0
    try:
        t0 = time.perf_counter()
        with can.CanutilsLogReader(log) as reader:
            for m in can.MessageSync(reader, timestamps=False, gap=0.0):
                if m.is_error_frame:
                    continue
                bus.send(m)
                n += 1
        return time.perf_counter() - t0, n
    finally:
        bus.shutdown()


def _run(cmd: list[str], stdin: Path | None = None) -> float:
    t0 = time.perf_counter()
    with open(stdin) if stdin else open("/dev/null") as fin:
        subprocess.run(cmd, cwd=ROOT, check=True, stdin=fin, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _timed_slice(log: Path, tmp: Path, span_s: float) -> tuple[Path, int]:
    frames, _ = read_frames(log)
    t0 = frames[0].timestamp
    lines = [ln for ln in log.read_text().splitlines() if ln.strip()]
    keep = [ln for ln, m in zip(lines, frames, strict=True) if m.timestamp - t0 <= span_s]
    out = tmp / "slice.log"
    out.write_text("\n".join(keep) + "\n")
    return out, len(keep)


async def _ours_timed(frames: list[can.Message]) -> tuple[float, float, float]:
    bus = make_bus("virtual:bench-replay-timed")
    ab = AsyncBus(bus)
    try:
        t0 = time.perf_counter()
        st = await replay(ab, frames, speed=1.0)
        wall = time.perf_counter() - t0
    finally:
        await ab.aclose()
    return wall, st.late_p99_s, st.late_max_s


def _player_timed(frames: list[can.Message]) -> tuple[float, float, float]:
    bus = can.Bus(interface="virtual", channel="bench-replay-player-timed")
    late: list[float] = []
    try:
        t0 = time.perf_counter()
        ts0 = frames[0].timestamp
        for m in can.MessageSync(frames, timestamps=True):
            late.append(max(0.0, time.perf_counter() - (t0 + m.timestamp - ts0)))
            bus.send(m)
        wall = time.perf_counter() - t0
    finally:
        bus.shutdown()
    late.sort()
    return wall, late[int(0.99 * (len(late) - 1))], late[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", help="candump -L log (default: record a 2 s run)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        if args.log:
            log, sc = Path(args.log), None
        else:
            log, sc = _record(tmp)
        frames, errors = read_frames(log)
        frames = [m for m in frames if not m.is_error_frame]
        n = len(frames)
        dbc_path = str(ROOT / "dbc" / "gripper.dbc")
        sub = {
            "python -c 'import can, cantools' (start-up peer)": [PY, "-c", "import can, cantools"],
            "cangrip replay --fast --bus virtual:x": [PY, "-m", "cangrip", "replay", str(log), "--bus",
                                                      "virtual:x", "--fast"],
            "python -m can.player -i virtual --ignore-timestamps -g 0": [PY, "-m", "can.player", "-i", "virtual",
                                                                       "-c", "x", "--ignore-timestamps", "-g", "0",
                                                                       str(log)],
            "python -m can.player -i virtual --ignore-timestamps (default gap 0.1 ms)": [
                PY, "-m", "can.player", "-i", "virtual", "-c", "x", "--ignore-timestamps", str(log)],
            "cangrip decode LOG": [PY, "-m", "cangrip", "decode", str(log)],
        }
        inproc: dict[str, list[float]] = {k: [] for k in ("ours", "ours32", "bare", "player")}
        subt: dict[str, list[float]] = {k: [] for k in sub}
        subt["python -m cantools decode DBC < LOG"] = []
        for _ in range(args.repeat):
            inproc["ours"].append(asyncio.run(_ours_inproc(frames, 1)))
            inproc["ours32"].append(asyncio.run(_ours_inproc(frames, 32)))
            inproc["bare"].append(_bare_send(frames))
            w, sent = _player_inproc(log)
            assert sent == n, (sent, n)
            inproc["player"].append(w)
            for name, cmd in sub.items():
                subt[name].append(_run(cmd))
            subt["python -m cantools decode DBC < LOG"].append(
                _run([PY, "-m", "cantools", "decode", dbc_path], stdin=log))
        print(f"log: {log} ({n} frames, {len(errors)} bad lines); best of {args.repeat}\n")
        print("| in-process send loop, one virtual bus, no receiver | wall s | frames/s |")
        print("|---|---|---|")
        rows = [("cangrip `replay(fast=True)` via AsyncBus, a yield per frame (in-process receivers)", "ours"),
                ("same, a yield every 32 frames (what `cangrip replay --fast` does)", "ours32"),
                ("bare `bus.send` loop over the parsed frames (peer: no asyncio)", "bare"),
                ("can.player loop: CanutilsLogReader + MessageSync(gap=0) + send (reading included)", "player")]
        for label, key in rows:
            b = min(inproc[key])
            print(f"| {label} | {b:.3f} | {n / b:,.0f} |")
        print("\n| command (subprocess, start-up included) | wall s | frames/s of wall |")
        print("|---|---|---|")
        for name, ts in subt.items():
            b = min(ts)
            rate = "-" if "peer" in name else f"{n / b:,.0f}"
            print(f"| `{name}` | {b:.3f} | {rate} |")
        sl, n_sl = _timed_slice(log, tmp, 0.5)
        sl_frames, _ = read_frames(sl)
        ours_t, player_t = [], []
        for _ in range(max(5, args.repeat)):
            ours_t.append(asyncio.run(_ours_timed(sl_frames)))
            player_t.append(_player_timed(sl_frames))
        span = sl_frames[-1].timestamp - sl_frames[0].timestamp
        print(f"\n| timed replay of the first {span:.3f} s ({n_sl} frames), --speed 1 | wall s | late p99 ms "
              "| late max ms |")
        print("|---|---|---|---|")
        for label, res in (("cangrip `replay(speed=1)` (asyncio.sleep to absolute deadlines)", ours_t),
                           ("can.player `MessageSync(timestamps=True)` (time.sleep, 0.1 ms floor)", player_t)):
            med = sorted(res, key=lambda r: r[1])[len(res) // 2]  # the run with the median p99
            print(f"| {label} | {med[0]:.3f} | {med[1] * 1e3:.2f} | {med[2] * 1e3:.2f} |")
        if sc is not None:
            run_t, drive_t = [], []
            for i in range(args.repeat):
                run_t.append(_run([PY, "-m", "cangrip", "run", str(sc), "--out", str(tmp / f"r{i}"),
                                   "--no-progress", "--no-plot"]))
                drive_t.append(_run([PY, "-m", "cangrip", "replay", str(log), "--drive", "--scenario", str(sc),
                                     "--out", str(tmp / f"d{i}")]))
            same = all((tmp / f"d{i}" / "run.log").read_bytes() == log.read_bytes() for i in range(args.repeat))
            print(f"\n| the recorded 2 s scenario ({n} frames) | wall s (best of {args.repeat}) |")
            print("|---|---|")
            print(f"| `cangrip run SCENARIO --no-plot` (host + 3 MCUs + plant, report) | {min(run_t):.2f} |")
            print(f"| `cangrip replay LOG --drive` (feeder + 3 MCUs + plant, report) | {min(drive_t):.2f} |")
            print(f"\ndrive logs byte-identical to the recording: {same}")


if __name__ == "__main__":
    main()
