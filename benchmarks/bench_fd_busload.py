"""Bus load of the CAN FD profile and of the split classic layout, measured from run logs beside `cangrip
busload`'s prediction and the 60 % limit: 8 fingers at 500 Hz on one FD bus (fd8), 8 fingers at 250 Hz on a
control bus and a plant I/O bus (split8), and 3 fingers at 1 kHz on one FD bus (fd3k: fd8 with 3 fingers at
control_rate_hz 1000).

    .venv/bin/python benchmarks/bench_fd_busload.py [--duration-s 3.0] [--keep DIR]

Each scenario (shipped, shortened to --duration-s with its seizure at 60 % of it) runs once in one process
(lockstep, ``cangrip run``'s engine); each log is read back with ``dbc.candump.read_log`` and every frame
costs its worst-case wire time (``hil_sim.busload.message_s``: FD with its arbitration phase at 1 Mbit/s and
its data phase at 5 Mbit/s; classic 55 + 10 n bits). "whole run" counts every frame (boot, config writes,
commands); "steady" counts the cyclic frames of the second half (every finger operational), which is what
the prediction (the DBC's cycle times) describes.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import tempfile
from pathlib import Path

import can

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.dbc.codec import load_profile
from cangrip.hil_sim.busload import BusLoad, bus_load, message_s, split_loads
from cangrip.hil_sim.launcher import IO_LOG, run_inprocess
from cangrip.hil_sim.scenario import Scenario, load_scenario


def shortened(name: str, duration_s: float) -> Scenario:
    sc = load_scenario(name)
    return dataclasses.replace(sc, duration_s=duration_s,
                               trajectory=dataclasses.replace(sc.trajectory, start_s=0.2, end_s=duration_s - 0.1),
                               faults=[dataclasses.replace(f, at_s=0.6 * duration_s) for f in sc.faults])


def measure(frames: list[can.Message], proto: dbc.Protocol, sc: Scenario) -> tuple[float, float]:
    """(whole-run load, steady-state cyclic load) as fractions of the bus time."""
    rate, ticks = sc.control_rate_hz, round(sc.duration_s * sc.control_rate_hz)
    half = ticks // 2
    tick, whole, steady = -1, 0.0, 0.0
    for m in frames:
        info = proto.by_id(m.arbitration_id)
        if info is None:
            continue
        if info.base == "SYNC":
            tick = int.from_bytes(m.data, "little")
        t = message_s(m, sc.bus.bitrate, sc.bus.data_bitrate)
        whole += t
        if tick >= half and info.cycle_time_s:
            steady += t
    return whole / (ticks / rate), steady / ((ticks - half) / rate)


def row(label: str, pred: BusLoad, whole: float, steady: float) -> str:
    return (f"| {label} | {100 * pred.load:.1f} | {100 * whole:.1f} | {100 * steady:.1f} | "
            f"{steady / pred.load:.3f} | {'yes' if pred.load <= 0.6 and steady <= 0.6 else 'NO'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=3.0, help="simulated seconds per run (default 3)")
    ap.add_argument("--keep", type=Path, default=None, help="write the run folders here (default: a temp dir)")
    a = ap.parse_args()
    rows = ["| run, bus | predicted load % | measured, whole run % | measured, steady % | steady / predicted | "
            "within 60 % |", "|---|---:|---:|---:|---:|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        root = a.keep or Path(tmp)
        for name in ("fd8", "split8", "fd3k"):
            if name == "fd3k":  # issue 19's other FD goal: 3 fingers at 1 kHz (fd8's bus and seizure)
                sc = shortened("fd8", a.duration_s)
                sc = dataclasses.replace(sc, name="fd3k", control_rate_hz=1000.0,
                                         fingers=dataclasses.replace(sc.fingers, count=3))
            else:
                sc = shortened(name, a.duration_s)
            proto = load_profile(sc.bus.protocol)
            out = root / name
            summaries, _ = asyncio.run(run_inprocess(sc, out, progress=False, proto=proto))
            decisions = ", ".join(d["action"] for d in summaries.get("host", {}).get("decisions", [])) or "none"
            logs = {"": out / "run.log"} if sc.bus.layout == "single" else \
                {"control": out / "run.log", "io": out / IO_LOG}
            preds = {"": bus_load(proto, sc.fingers.count, sc.control_rate_hz)} if sc.bus.layout == "single" \
                else split_loads(proto, sc.fingers.count, sc.control_rate_hz)
            for bus, log in logs.items():
                frames = [i.msg for i in read_log(log) if isinstance(i, LogFrame)]
                whole, steady = measure(frames, proto, sc)
                label = (f"{name}: {sc.fingers.count} fingers, {sc.control_rate_hz:g} Hz, "
                         + (f"FD {sc.bus.bitrate / 1e6:g}/{sc.bus.data_bitrate / 1e6:g} Mbit/s" if proto.is_fd
                            else f"classic {sc.bus.bitrate / 1e6:g} Mbit/s, {bus} bus")
                         + f" (decisions: {decisions})")
                rows.append(row(label, preds[bus], whole, steady))
    print(f"### CAN FD and split layout: {a.duration_s:g} simulated s per run\n")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
