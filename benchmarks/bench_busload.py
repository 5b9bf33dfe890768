"""Bus load measured from recorded run logs beside ``cangrip busload``'s DBC prediction and the 1 Mbit/s limit.

    .venv/bin/python benchmarks/bench_busload.py [--fingers 1 3 8] [--duration-s 2.0] [--keep DIR]

For each finger count, one lockstep run of every node in one process (``hil_sim.launcher.run_inprocess``,
the engine of ``cangrip run``; no faults, a 5 mm line) writes its candump -L log; the log is read back
with ``dbc.candump.read_log`` and every frame costs its worst-case bit-stuffed length, 55 + 10 n bits for
an 11-bit id and n data bytes (``hil_sim.busload.frame_bits``). The rates are per simulated second (the
SYNC count / the control rate): that is the time a real bus would take. The prediction is
``hil_sim.busload.bus_load`` from the DBC's cycle times. Rows are per message; event-driven frames (config,
node commands, plant events) have no predicted load, and the boot-up Heartbeats are extra Heartbeat frames.
The summary's "cyclic frames only" counts the messages with a cycle time (Heartbeat at most at its cycle's
load, so without the boot-up frames) against the prediction.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.hil_sim.busload import BusLoad, bus_load, frame_bits
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import FingerSetup, Scenario, Trajectory


@dataclass(frozen=True)
class Measured:
    """What one run's log put on the bus."""

    fingers: int
    seconds: float  # simulated seconds covered (SYNC frames / control rate)
    frames: Counter[str]  # frames by message base name
    bits: Counter[str]  # worst-case stuffed bits by message base name
    unknown: int  # frames whose id is not in the DBC
    decisions: tuple[str, ...] = ()  # the host's decisions ("RELEASE at tick 15", ...)


def scenario_for(fingers: int, duration_s: float) -> Scenario:
    """A fault-free run: ``fingers`` fingers hold a disc and move it 5 mm."""
    return Scenario(name=f"busload-{fingers}", duration_s=duration_s, seed=1,
                    fingers=FingerSetup(count=fingers),
                    trajectory=Trajectory(kind="line", delta=(0.005, 0.0, 0.0), start_s=0.2),
                    faults=[])


def measure_log(log: Path, proto: dbc.Protocol, fingers: int) -> Measured:
    """Count frames and worst-case stuffed bits per message base in a candump -L log."""
    by_id = {m.frame_id: m for m in proto.messages.values()}
    frames: Counter[str] = Counter()
    bits: Counter[str] = Counter()
    unknown = 0
    for item in read_log(log):
        if not isinstance(item, LogFrame):
            continue
        msg = item.msg
        info = by_id.get(msg.arbitration_id) if not msg.is_extended_id else None
        if info is None:
            unknown += 1
            continue
        frames[info.base] += 1
        bits[info.base] += frame_bits(len(msg.data), extended=msg.is_extended_id)
    rate = 1.0 / proto.control_period_s
    return Measured(fingers, frames["SYNC"] / rate, frames, bits, unknown)


def record(fingers: int, duration_s: float, out: Path, proto: dbc.Protocol) -> Measured:
    """Run the system once (lockstep, one process) and measure its log."""
    summaries, _ = asyncio.run(run_inprocess(scenario_for(fingers, duration_s), out, progress=False, proto=proto))
    m = measure_log(out / "run.log", proto, fingers)
    decisions = tuple(f"{d['action']} at tick {d['tick']}" for d in summaries.get("host", {}).get("decisions", []))
    return Measured(m.fingers, m.seconds, m.frames, m.bits, m.unknown, decisions)


def table(m: Measured, pred: BusLoad) -> tuple[list[str], float, float, float]:
    """Markdown rows per message; returns them with (measured bit/s, measured cyclic bit/s, predicted)."""
    dec = f"; host decisions: {', '.join(m.decisions)}" if m.decisions else ""
    rows = [f"### {m.fingers} finger(s): {m.seconds:g} simulated s, {pred.bitrate / 1e6:g} Mbit/s bus{dec}", "",
            "| message | predicted frames/s | measured frames/s | predicted kbit/s | measured kbit/s | "
            "measured / predicted | note |",
            "|---|---:|---:|---:|---:|---:|---|"]
    cyclic_bps = 0.0
    for r in pred.rows:
        fps_p = r.instances * r.rate_hz
        fps_m = m.frames[r.base] / m.seconds
        bps_m = m.bits[r.base] / m.seconds
        if r.rate_hz == 0 and m.frames[r.base] == 0:
            continue
        if r.rate_hz:
            cyclic_bps += min(bps_m, r.bps) if r.base == "Heartbeat" else bps_m
        ratio = f"{bps_m / r.bps:.3f}" if r.bps else "event"
        note = ""
        if r.rate_hz == 0:
            note = f"event frames: {m.frames[r.base]} in the run"
        elif r.base == "Heartbeat" and m.frames[r.base] > round(fps_p * m.seconds):
            note = f"+{m.frames[r.base] - round(fps_p * m.seconds)} beyond the cycle (boot-up frames)"
        elif r.base in ("TipTarget", "ForceSetpoint") and fps_m < 0.97 * fps_p:
            note = "host sends set-points only to operational fingers, after boot (and none after a RELEASE)"
        rows.append(f"| {r.base} | {fps_p:g} | {fps_m:.1f} | {r.bps / 1e3:.2f} | {bps_m / 1e3:.2f} | {ratio} | "
                    f"{note} |")
    total_m = sum(m.bits.values()) / m.seconds
    rows.append(f"| **total** | {sum(r.instances * r.rate_hz for r in pred.rows):g} | "
                f"{sum(m.frames.values()) / m.seconds:.1f} | {pred.total_bps / 1e3:.2f} | {total_m / 1e3:.2f} | "
                f"{total_m / pred.total_bps:.3f} | |")
    return rows, total_m, cyclic_bps, pred.total_bps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fingers", type=int, nargs="+", default=[1, 3, 8], help="finger counts (default 1 3 8)")
    ap.add_argument("--duration-s", type=float, default=2.0, help="simulated seconds per run (default 2)")
    ap.add_argument("--keep", type=Path, default=None, help="write the run folders here (default: a temp dir)")
    a = ap.parse_args()
    proto = dbc.load_protocol()
    summary = ["| fingers | predicted load % | measured load % | measured / predicted | cyclic frames only / "
               "predicted | event + boot-up kbit/s | fits 60 % of 1 Mbit/s |", "|---:|---:|---:|---:|---:|---:|---|"]
    with tempfile.TemporaryDirectory(prefix="bench-busload-") as tmp:
        root = a.keep or Path(tmp)
        for n in a.fingers:
            m = record(n, a.duration_s, root / f"fingers{n}", proto)
            pred = bus_load(proto, n)
            rows, total_m, cyclic_m, total_p = table(m, pred)
            print("\n".join(rows))
            if m.unknown:
                print(f"\n{m.unknown} frames with ids outside the DBC")
            print()
            verdict = "yes" if total_m <= 0.6 * pred.bitrate else (
                "no" if total_m <= pred.bitrate else "**no: over the bit rate**")
            summary.append(f"| {n} | {100 * pred.load:.2f} | {100 * total_m / pred.bitrate:.2f} | "
                           f"{total_m / total_p:.3f} | {cyclic_m / total_p:.4f} | {(total_m - cyclic_m) / 1e3:.2f} | "
                           f"{verdict} |")
    print(f"### Summary: measured (recorded run logs, {a.duration_s:g} simulated s each) vs predicted "
          "(`cangrip busload`)")
    print()
    print("\n".join(summary))
    print()
    print("The virtual bus has no bit rate: it carries an over-full schedule; a real 1 Mbit/s bus would not.")


if __name__ == "__main__":
    main()
