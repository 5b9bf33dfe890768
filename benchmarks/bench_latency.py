"""Command latency (host command -> the MCU's frame reflecting it) per bus, and the per-frame send/receive path cost.

    .venv/bin/python benchmarks/bench_latency.py [--frames 5000] [--duration-s 2] [--no-remote] [--vcan]

Part 1, path cost per frame, measured in the same run: the project's whole path (``Encoder.encode`` with its
checks and E2E, ``AsyncBus.send`` over a python-can virtual bus, ``AsyncBus.recv``, ``Receiver.receive`` with
every check) beside bare cantools ``encode(strict=True)`` + ``can.Message`` + python-can virtual ``send`` +
``recv`` + cantools ``decode_message``, and beside python-can's own asyncio path (``can.Notifier`` +
``AsyncBufferedReader``). One frame in flight at a time.

Part 2, latency: a whole lockstep system run (3 fingers, no faults) records every frame with the time it
entered the bus; from the log, for each host ``TipTarget_Fn`` (E2E counter c), the first ``Status_Fn`` whose
``TargetSeq`` is c; and for each ``ConfigWrite_Fn`` its ``ConfigAck_Fn`` (same ParamId and Index). Ticks are
SYNCs between them, µs wall time. Buses: virtual in one process (the launcher's run with wall stamps);
python-can-remote with one OS process per node (``hil_sim.multiproc.run_processes``: stamps are the server's,
when each frame entered its channel); socketcan vcan0 between processes when vcan0 exists (``--vcan`` forces
it; in the VM: ``bash hil_sim/vcan/run-tests.sh`` style, see docs/vcan.md).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
import uuid
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim import launcher
from cangrip.hil_sim.scenario import Scenario, Trajectory

PROTO = dbc.load_protocol()
VALUES: dict[str, float] = {"T1": 0.1, "T2": -0.2, "T3": 0.3}


# ---------------------------------------------------------------- part 1: path cost per frame


async def ours_path_us(n: int) -> float:
    """µs per frame: Encoder.encode -> AsyncBus.send -> AsyncBus.recv -> Receiver.receive (all checks)."""
    ch = f"bench-lat-{uuid.uuid4().hex[:8]}"
    enc = PROTO.encoder("ActuatorTorque", 1)
    rec = PROTO.receiver(max_age_s={"ActuatorTorque": None})
    async with AsyncBus(make_bus(f"virtual:{ch}"), poll_interval_s=None) as tx, \
            AsyncBus(make_bus(f"virtual:{ch}"), poll_interval_s=None) as rx:
        t0 = time.perf_counter()
        for _ in range(n):
            await tx.send(enc.encode(VALUES))
            msg = await rx.recv(1.0)
            assert msg is not None and isinstance(rec.receive(msg), dbc.Accepted)
        return (time.perf_counter() - t0) / n * 1e6


def bare_path_us(n: int) -> float:
    """µs per frame: cantools encode(strict) -> can.Message -> virtual send -> recv -> cantools decode."""
    ch = f"bench-lat-{uuid.uuid4().hex[:8]}"
    cmsg = PROTO.db.get_message_by_name("ActuatorTorque_F1")
    vals = dict(VALUES, CRC=0, Counter=0)
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            tx.send(can.Message(arbitration_id=cmsg.frame_id, data=cmsg.encode(vals, strict=True),
                                is_extended_id=False, check=True))
            msg = rx.recv(1.0)
            assert msg is not None
            PROTO.db.decode_message(msg.arbitration_id, cast(bytes, msg.data))
        return (time.perf_counter() - t0) / n * 1e6
    finally:
        tx.shutdown()
        rx.shutdown()


async def notifier_path_us(n: int) -> float:
    """µs per frame: cantools encode -> virtual send -> can.Notifier thread -> AsyncBufferedReader -> decode."""
    ch = f"bench-lat-{uuid.uuid4().hex[:8]}"
    cmsg = PROTO.db.get_message_by_name("ActuatorTorque_F1")
    vals = dict(VALUES, CRC=0, Counter=0)
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    reader = can.AsyncBufferedReader()
    notifier = can.Notifier(rx, [reader], timeout=0.1, loop=asyncio.get_running_loop())
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            tx.send(can.Message(arbitration_id=cmsg.frame_id, data=cmsg.encode(vals, strict=True),
                                is_extended_id=False, check=True))
            msg = await asyncio.wait_for(reader.get_message(), 1.0)
            PROTO.db.decode_message(msg.arbitration_id, cast(bytes, msg.data))
        return (time.perf_counter() - t0) / n * 1e6
    finally:
        notifier.stop()
        tx.shutdown()
        rx.shutdown()


def path_table(n: int, repeat: int = 3) -> list[str]:
    """Best of ``repeat`` per row, rows interleaved so that machine load hits them alike."""
    ours, bare, notif = [], [], []
    for _ in range(repeat):
        bare.append(bare_path_us(n))
        ours.append(asyncio.run(ours_path_us(n)))
        notif.append(asyncio.run(notifier_path_us(max(n // 5, 200))))
    b = min(bare)
    rows = [f"### Per-frame send + receive path, ActuatorTorque_F1 (8 bytes, E2E), best of {repeat} x {n} frames, "
            f"one in flight; load average {os.getloadavg()[0]:.1f}", "",
            "| path | µs/frame | / bare |", "|---|---:|---:|",
            f"| bare: cantools encode(strict) + can.Message(check) + virtual send + recv + cantools decode (peer) "
            f"| {b:.1f} | 1.00 |",
            f"| ours: Encoder.encode (E2E) + AsyncBus.send + AsyncBus.recv + Receiver.receive (all checks) "
            f"| {min(ours):.1f} | {min(ours) / b:.2f} |",
            f"| python-can asyncio: cantools encode + send + Notifier thread + AsyncBufferedReader + decode "
            f"| {min(notif):.1f} | {min(notif) / b:.2f} |",
            "", f"goal: ours within 2x of bare: {'met' if min(ours) <= 2 * b else 'NOT met'}"]
    return rows


# ---------------------------------------------------------------- part 2: command latency from a run log


@dataclass
class Latency:
    """Latencies extracted from one run log."""

    target_ticks: list[int] = field(default_factory=list)
    target_us: list[float] = field(default_factory=list)
    config_ticks: list[int] = field(default_factory=list)
    config_us: list[float] = field(default_factory=list)
    tick_us: list[float] = field(default_factory=list)  # SYNC to SYNC, wall µs
    unmatched_targets: int = 0  # TipTargets superseded before any Status reflected them (or never answered)


def latencies(log: Path) -> Latency:
    """TipTarget -> Status(TargetSeq) and ConfigWrite -> ConfigAck, per finger, from a wall-stamped log."""
    out = Latency()
    tick = -1
    last_sync: float | None = None
    pending_target: dict[int, dict[int, tuple[int, float]]] = defaultdict(dict)  # finger -> counter -> (tick, stamp)
    pending_cfg: dict[tuple[int, int, int], deque[tuple[int, float]]] = defaultdict(deque)
    for item in read_log(log):
        if not isinstance(item, LogFrame):
            continue
        d = PROTO.decode(item.msg)
        if not isinstance(d, dbc.Accepted):
            continue
        ts = item.msg.timestamp
        if d.base == "SYNC":
            tick = int(d.values["Tick"] or 0)
            if last_sync is not None:
                out.tick_us.append((ts - last_sync) * 1e6)
            last_sync = ts
        elif d.base == "TipTarget" and d.finger is not None and d.counter is not None:
            out.unmatched_targets += d.counter in pending_target[d.finger]  # its counter wrapped unanswered
            pending_target[d.finger][d.counter] = (tick, ts)
        elif d.base == "Status" and d.finger is not None:
            waiting = pending_target[d.finger]
            hit = waiting.get(int(d.values["TargetSeq"] or 0))
            if hit is not None and tick > hit[0]:  # a command takes effect at the SYNC after it, not before
                t0, s0 = hit
                out.target_ticks.append(tick - t0)
                out.target_us.append((ts - s0) * 1e6)
                for c in [c for c, (t, _) in waiting.items() if t <= t0]:
                    out.unmatched_targets += waiting[c][0] < t0  # superseded before any Status showed it
                    del waiting[c]
        elif d.base == "ConfigWrite" and d.finger is not None:
            pending_cfg[(d.finger, int(d.values["ParamId"] or 0), int(d.values["Index"] or 0))].append((tick, ts))
        elif d.base == "ConfigAck" and d.finger is not None:
            q = pending_cfg.get((d.finger, int(d.values["ParamId"] or 0), int(d.values["Index"] or 0)))
            if q:
                t0, s0 = q.popleft()
                out.config_ticks.append(tick - t0)
                out.config_us.append((ts - s0) * 1e6)
    return out


def scenario(duration_s: float) -> Scenario:
    """3 fingers move a disc 5 mm, no faults, lockstep."""
    return Scenario(name="latency", duration_s=duration_s, seed=1,
                    trajectory=Trajectory(kind="line", delta=(0.005, 0.0, 0.0), start_s=0.2), faults=[])


class _WallTap(launcher.SimTimeTap):
    """The launcher's tap, keeping each frame's wall stamp (the virtual bus's send time)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["sim_time"] = False
        super().__init__(*args, **kwargs)


def run_virtual(sc: Scenario, out: Path) -> Latency:
    """Every node a task of this process on one virtual channel (``cangrip run``), wall-stamped log."""
    saved = launcher.SimTimeTap
    launcher.SimTimeTap = _WallTap  # type: ignore[misc]
    try:
        asyncio.run(launcher.run_inprocess(sc, out, progress=False, proto=PROTO))
    finally:
        launcher.SimTimeTap = saved  # type: ignore[misc]
    return latencies(out / "run.log")


def run_procs(sc: Scenario, out: Path, spec: str) -> Latency:
    """One OS process per node on ``spec`` (``cangrip run --processes --bus SPEC``)."""
    from cangrip.hil_sim.multiproc import run_processes

    summaries, _ = run_processes(sc, "latency", out, bus_spec=spec)
    if "error" in summaries:
        raise RuntimeError(f"bench_latency: run on {spec} failed: {summaries['error']}")
    return latencies(out / "run.log")


def _pct(xs: list[float] | list[int], q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if xs else float("nan")


def latency_rows(label: str, lat: Latency) -> list[str]:
    tick = statistics.median(lat.tick_us) if lat.tick_us else float("nan")
    rows = []
    for what, ticks, us in (("TipTarget -> Status.TargetSeq", lat.target_ticks, lat.target_us),
                            ("ConfigWrite -> ConfigAck (boot)", lat.config_ticks, lat.config_us)):
        if not ticks:
            rows.append(f"| {label} | {what} | 0 | - | - | - | - | - | {tick:.0f} |")
            continue
        rows.append(f"| {label} | {what} | {len(ticks)} | {min(ticks)}..{max(ticks)} | {_pct(us, 50):.0f} | "
                    f"{_pct(us, 99):.0f} | {max(us):.0f} | {_pct(us, 50) / tick:.2f} | {tick:.0f} |")
    return rows


def vcan_available() -> bool:
    return os.path.exists("/sys/class/net/vcan0")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000, help="frames per path-cost row (default 5000)")
    ap.add_argument("--duration-s", type=float, default=2.0, help="simulated seconds per latency run (default 2)")
    ap.add_argument("--no-remote", action="store_true", help="skip the python-can-remote process run")
    ap.add_argument("--vcan", action="store_true", help="run the vcan0 row (fails if vcan0 is missing)")
    ap.add_argument("--skip-path", action="store_true", help="only the latency table")
    a = ap.parse_args()
    if not a.skip_path:
        print("\n".join(path_table(a.frames)))
        print()
    sc = scenario(a.duration_s)
    results: list[tuple[str, Latency]] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        root = Path(tmp)
        results.append(("virtual, one process", run_virtual(sc, root / "virtual")))
        if not a.no_remote:
            results.append(("python-can-remote, a process per node", run_procs(sc, root / "remote", "remote")))
        if a.vcan or vcan_available():
            results.append(("socketcan vcan0, a process per node",
                            run_procs(sc, root / "vcan", "socketcan:vcan0")))
        else:
            notes.append("vcan0 row skipped: no /sys/class/net/vcan0 on this machine (its kernel has no CAN); "
                         "run `benchmarks/bench_latency.py --vcan` inside the VM (docs/vcan.md)")
    print(f"### Command latency, lockstep, 3 fingers, {a.duration_s:g} simulated s per bus; load average "
          f"{os.getloadavg()[0]:.1f}")
    print()
    print("| bus | command -> reflecting frame | pairs | ticks | p50 µs | p99 µs | max µs | p50 / tick | "
          "tick (SYNC to SYNC) p50 µs |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, lat in results:
        print("\n".join(latency_rows(label, lat)))
    print()
    print("The tick counts are the protocol's (docs/runtime.md): a TipTarget sent in host tick k is applied at "
          "SYNC(k+1) and reported by the Status of the next host tick, k+5; a ConfigWrite is acknowledged at the "
          "SYNC after it. Lockstep runs as fast as the nodes answer, so the µs are those ticks' wall time; the "
          "ConfigWrites all go out in the first host ticks, whose wall time includes the nodes' warm-up (first calls, "
          "JIT).")
    for n in notes:
        print(n)


if __name__ == "__main__":
    main()
