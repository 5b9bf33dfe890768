"""Real-time mode: control-tick period jitter and late ticks, 3 fingers in one process, in a process per node, and
with the plant node alone in its process.

    .venv/bin/python benchmarks/bench_realtime.py [--duration-s 6] [--no-processes]

The whole system (host, 3 MCUs, plant) runs a fault-free scenario with ``mode: realtime`` (the plant paces
ticks by the wall clock, 4 ms): once as asyncio tasks of one process on a virtual channel
(``hil_sim.launcher.run_inprocess``: a short lockstep warm-up, then the run), once with one OS process per
node over python-can-remote (``hil_sim.multiproc.run_processes``), and once with the plant node alone in
its process (``cangrip plant --mode realtime``, what a bench whose MCUs are real boards runs) and the host
and the 3 MCUs as tasks of one other process, over python-can-remote (its server in this process). Per row:

- tick period jitter: the SYNC-to-SYNC interval minus 4 ms, from the run log's wall stamps (virtual: when
  the plant sent each SYNC; remote: when the server's channel got it, so the websocket hop is included);
  median, p99 and maximum of its absolute value;
- tick start lateness (the plant's own summary: tick start minus its deadline), p50 / p99 / max;
- late ticks: the plant's count of ticks starting more than 2 ms after their deadline, as a fraction, and
  how many of them were more than a period late (the schedule then moves to now: ``rebased``);
- missing torque frames: ticks whose ActuatorTorque had not come when the plant integrated;
- CPU: user + system seconds of every node (this process, or the reaped node processes and the remote
  server thread) over the run's wall time: above 100 % of a core the nodes need more than one core.

A second table gives, per system row, the plant's 5 latest tick starts (which ticks: 1 or 2 is the boot's
configuration), its rebases and the garbage collector's figures under the real-time policy.

A short lockstep run first pays the imports, numba's kernel load and the nodes' first calls in this
process (the node processes are forked from it). The peer, measured in the same run just before each
system row: a bare loop of ``asyncio.sleep`` to the same
absolute 4 ms deadlines, doing nothing else, in this process; same statistics.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import multiprocessing
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import Scenario, Trajectory

PROTO = dbc.load_protocol()
SYNC_ID = PROTO.info("SYNC").frame_id
LATE_S = 0.002  # the plant node's late_threshold_s


def scenario(duration_s: float) -> Scenario:
    """3 fingers move a disc 5 mm in real time, no faults."""
    return Scenario(name="realtime", duration_s=duration_s, seed=1, mode="realtime",
                    trajectory=Trajectory(kind="line", delta=(0.005, 0.0, 0.0), start_s=0.2), faults=[])


def sync_stamps(log: Path) -> np.ndarray:
    """Wall stamps of the SYNC frames of a run log, s."""
    return np.asarray([x.msg.timestamp for x in read_log(log)
                       if isinstance(x, LogFrame) and x.msg.arbitration_id == SYNC_ID and not x.msg.is_extended_id])


async def bare_sleeps(n: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The peer: asyncio.sleep to absolute deadlines; returns (wake-up times, lateness), s."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    wake, late = [], []
    for k in range(1, n + 1):
        target = t0 + k * period_s
        d = target - loop.time()
        await asyncio.sleep(d if d > 0 else 0)
        now = loop.time()
        wake.append(now)
        late.append(now - target)
    return np.asarray(wake), np.asarray(late)


def _row(label: str, stamps: np.ndarray, period_s: float, late: dict[str, float] | None, n_late: int,
         ticks: int, missing: str, peer_p99: float | None, cpu: str = "-", rebased: str = "") -> str:
    jit = np.abs(np.diff(stamps) - period_s) * 1e6
    lat = (f"{late['p50'] * 1e6:.0f} / {late['p99'] * 1e6:.0f} / {late['max'] * 1e6:.0f}" if late else "-")
    p99 = float(np.percentile(jit, 99))
    ratio = f"{p99 / peer_p99:.1f}" if peer_p99 else "1.0"
    return (f"| {label} | {ticks} | {np.median(jit):.0f} | {p99:.0f} | {jit.max():.0f} | {ratio} | {lat} | "
            f"{n_late} ({100 * n_late / max(ticks, 1):.1f} %){rebased} | {missing} | {cpu} |")


def peer_row(ticks: int, period_s: float) -> tuple[str, float]:
    wake, late = asyncio.run(bare_sleeps(ticks, period_s))
    jit = np.abs(np.diff(wake) - period_s) * 1e6
    lat = {"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max())}
    n_late = int((late > LATE_S).sum())
    return (_row("bare asyncio.sleep loop (peer)", wake, period_s, lat, n_late, ticks, "-", None),
            float(np.percentile(jit, 99)))


def system_row(label: str, plant: dict[str, Any], log: Path, period_s: float, peer_p99: float,
               cpu_s: float) -> str:
    """``cpu_s``: CPU seconds every node used (user + system), over the plant's wall time of the run."""
    stamps = sync_stamps(log)
    missing = plant.get("missing_torque", [])
    wall = float(plant.get("wall_s", 0.0))
    cpu = f"{100 * cpu_s / wall:.0f} % over {wall:.1f} s" if wall else "-"
    n = int(plant.get("rebased", 0))
    return _row(label, stamps, period_s, plant.get("lateness_s") or None, int(plant.get("late_ticks", 0)),
                int(plant.get("ticks", len(stamps))), f"{sum(missing)}", peer_p99, cpu,
                f", {n} > 1 period" if n else "")


def _cpu_self() -> float:
    t = os.times()
    return t.user + t.system


def _cpu_children() -> float:
    t = os.times()
    return t.children_user + t.children_system


def _host_and_mcus(spec: str, sc: Scenario, ready: Any, stop: Any) -> None:
    """A forked child: the host and the MCUs as asyncio tasks of this process, each on its own connection to
    the bus ``spec``, until ``stop`` is set (the plant's process is the other end). It stands for the real
    boards, so it is made as responsive as this process can be: its heap frozen once the nodes are built,
    threads switched every 0.5 ms (each remote bus has a reader thread)."""
    import logging

    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.wiring import PLANT, node_makers

    logging.disable(logging.WARNING)  # the host's decisions are in its summary; no log lines in the table

    async def serve() -> None:
        makers = node_makers(sc, proto=PROTO)
        nodes, buses = [], []
        for name, make in makers.items():
            if name == PLANT:
                continue
            bus = make_bus(spec)
            node = make(bus)
            bus.set_filters(getattr(node, "can_filters", None))
            nodes.append(node)
            buses.append(bus)
        gc.freeze()  # what the nodes built is never traversed again by the collector
        sys.setswitchinterval(0.0005)  # the remote buses' reader threads get the interpreter within 0.5 ms
        tasks = [asyncio.create_task(n.run()) for n in nodes]
        for n in nodes:
            ev = getattr(n, "ready", None)
            if ev is not None:
                await ev.wait()
        ready.set()
        while not stop.is_set():
            await asyncio.sleep(0.05)
        for n in nodes:
            n.stop()
        await asyncio.gather(*tasks, return_exceptions=True)
        for b in buses:
            b.shutdown()

    asyncio.run(serve())


def plant_alone(sc: Scenario, root: Path) -> tuple[dict[str, Any], np.ndarray, float]:
    """The plant node alone in its process (``cangrip plant --mode realtime``), the host and the MCUs in one
    other (forked) process, over python-can-remote; its server and a tap (SYNC arrival stamps) here.
    Returns the plant's summary, the SYNC stamps and the CPU s of both node processes and this one."""
    from cangrip.dbc.remote import start_remote_server
    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.multiproc import _preload, node_summary, spawn_node, stop_nodes, wait_ready
    from cangrip.hil_sim.scenario import write_scenario

    _preload()
    root.mkdir(parents=True, exist_ok=True)
    sc_path = write_scenario(sc, root / "scenario.yaml")
    c0 = _cpu_self() + _cpu_children()
    stamps: list[float] = []
    done = threading.Event()
    with start_remote_server(0) as server:
        tap = make_bus(server.spec)
        tap.set_filters([{"can_id": SYNC_ID, "can_mask": 0x7FF, "extended": False}])

        def record() -> None:
            while not done.is_set():
                msg = tap.recv(0.05)
                if msg is not None and msg.arbitration_id == SYNC_ID:
                    stamps.append(msg.timestamp)

        recorder = threading.Thread(target=record, name="sync-tap")
        recorder.start()
        ctx = multiprocessing.get_context("fork")
        ready, stop = ctx.Event(), ctx.Event()
        nodes = ctx.Process(target=_host_and_mcus, args=(server.spec, sc, ready, stop), name="host+mcus")
        plant = None
        try:
            nodes.start()
            if not ready.wait(120):
                raise RuntimeError("the host and MCU process did not become ready")
            plant = spawn_node("plant", ["plant", "--bus", server.spec, "--scenario", str(sc_path),
                                         "--mode", "realtime"])
            wait_ready(plant, time.monotonic() + 120)
            plant.proc.wait(sc.duration_s * 10 + 60)
            time.sleep(0.3)  # the last answers reach the tap
        finally:
            stop.set()
            nodes.join(10)
            if nodes.is_alive():
                nodes.kill()
                nodes.join()
            if plant is not None:
                stop_nodes([plant])
            done.set()
            recorder.join(5)
            tap.shutdown()
    cpu = _cpu_self() + _cpu_children() - c0
    summary = node_summary(plant) if plant is not None else {"error": "not started"}
    return summary, np.asarray(stamps), cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=6.0,
                    help="seconds per run (default 6, the default scenario's length)")
    ap.add_argument("--no-processes", action="store_true", help="skip the process-per-node run")
    a = ap.parse_args()
    sc = scenario(a.duration_s)
    period = 1.0 / sc.control_rate_hz
    ticks = round(a.duration_s / period)
    rows: list[str] = []
    plants: list[tuple[str, dict[str, Any]]] = []  # (row label, the plant's summary) for the second table
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        root = Path(tmp)
        # warm-up: a short lockstep run pays the imports, numba's kernel load and first calls outside the rows
        warm = Scenario(name="warm-up", duration_s=0.2, seed=1, faults=[],
                        trajectory=Trajectory(kind="line", delta=(0.001, 0.0, 0.0), start_s=0.05))
        asyncio.run(run_inprocess(warm, root / "warm", progress=False, proto=PROTO))
        peer, p99 = peer_row(ticks, period)
        rows.append(peer)
        c0 = _cpu_self()
        summaries, _ = asyncio.run(run_inprocess(sc, root / "inproc", progress=False, proto=PROTO))
        rows.append(system_row("one process, virtual bus (host + 3 MCUs + plant tasks)", summaries["plant"],
                               root / "inproc" / "run.log", period, p99, _cpu_self() - c0))
        plants.append(("one process", summaries["plant"]))
        if not a.no_processes:
            from cangrip.hil_sim.multiproc import run_processes

            peer, p99 = peer_row(ticks, period)
            rows.append(peer)
            c0 = _cpu_self() + _cpu_children()
            summaries, _ = run_processes(sc, "realtime", root / "procs", bus_spec="remote")
            cpu = _cpu_self() + _cpu_children() - c0  # the forked nodes are reaped by then; includes the server
            if "error" in summaries:
                rows.append(f"| a process per node, python-can-remote | failed: {summaries['error']} |")
            else:
                rows.append(system_row("a process per node, python-can-remote", summaries["plant"],
                                       root / "procs" / "run.log", period, p99, cpu))
                plants.append(("a process per node", summaries["plant"]))
            peer, p99 = peer_row(ticks, period)
            rows.append(peer)
            label = "plant node alone in its process; host + 3 MCUs in another, python-can-remote"
            plant, stamps, cpu = plant_alone(sc, root / "alone")
            if "error" in plant:
                rows.append(f"| {label} | failed: {plant['error']} |")
            else:
                wall = float(plant.get("wall_s", 0.0))
                n = int(plant.get("rebased", 0))
                rows.append(_row(label, stamps, period, plant.get("lateness_s") or None,
                                 int(plant.get("late_ticks", 0)), int(plant.get("ticks", 0)),
                                 f"{sum(plant.get('missing_torque', []))}", p99,
                                 f"{100 * cpu / wall:.0f} % over {wall:.1f} s" if wall else "-",
                                 f", {n} > 1 period" if n else ""))
                plants.append(("plant node alone", plant))
    print(f"### Real time, 3 fingers, {period * 1e3:g} ms ticks, {a.duration_s:g} s per row; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    print()
    print("| what | ticks | period jitter p50 µs | p99 µs | max µs | p99 / peer p99 | tick start lateness "
          "p50 / p99 / max µs | late ticks (> 2 ms) | missing torque frames | CPU (of one core) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    print("\n".join(rows))
    print()
    print("Where the late ticks are (the plant's summary): its 5 latest tick starts, the ticks after which the "
          "schedule moved to now (more than a period late), and the garbage collector under the real-time policy "
          "(in the plant's process).")
    print()
    print("| what | latest tick starts (tick: ms late) | rebased: ticks, s in all | collections gen 0 / 1 / 2 | "
          "longest collection ms | forced |")
    print("|---|---|---:|---:|---:|---:|")
    for label, p in plants:
        worst = ", ".join(f"{w['tick']}: {w['late_s'] * 1e3:.1f}" for w in p.get("worst_ticks", []))
        g = p.get("gc") or {}
        cols = " / ".join(str(c) for c in g.get("collections", [])) or "-"
        print(f"| {label} | {worst or '-'} | {p.get('rebased', 0)}, {p.get('rebased_s', 0.0):.3f} | {cols} | "
              f"{1e3 * g.get('max_s', 0.0):.2f} | {g.get('forced', '-')} |")


if __name__ == "__main__":
    main()
