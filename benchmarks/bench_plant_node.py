"""Timings of the plant node: lockstep tick cost against the bare plant, real-time tick lateness (tables).

Run: ``.venv/bin/python benchmarks/bench_plant_node.py [--ticks N] [--realtime-s S]``. Every row is
measured in the same run; wall and CPU (process) time per tick, so load from other jobs on the shared
cores shows as wall > CPU.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import time

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode
from cangrip.hil_sim.plant_map import build_plant
from cangrip.hil_sim.plant_node import PlantNode, PlantSummary
from cangrip.hil_sim.scenario import Scenario

PROTO = dbc.load_protocol()


async def _driver(buses: list[can.BusABC], tau: np.ndarray) -> None:
    """Plays 3 MCUs (ActuatorTorque on each Encoders) and the host (HostTick on host ticks)."""
    enc = [PROTO.encoder("ActuatorTorque", f) for f in (1, 2, 3)]
    host = PROTO.encoder("HostTick")
    abuses = [AsyncBus(b, shutdown_bus=False) for b in buses]
    ctl = abuses[0]
    enc_ids = {PROTO.info("Encoders", f).frame_id: f - 1 for f in (1, 2, 3)}
    sync_id = PROTO.info("SYNC").frame_id
    values = [{"T1": t[0], "T2": t[1], "T3": t[2]} for t in tau]

    async def serve(ab: AsyncBus) -> None:
        async for m in ab:
            fid = m.arbitration_id
            if fid == sync_id:
                k = int.from_bytes(m.data[:4], "little")
                if k % 5 == 0:
                    ctl.send_nowait(host.encode({"Tick": k}))
            elif fid in enc_ids:
                i = enc_ids[fid]
                ab.send_nowait(enc[i].encode(values[i]))

    try:
        await asyncio.gather(*(serve(ab) for ab in abuses))
    finally:
        for ab in abuses:
            await ab.aclose()


async def _node_row(label: str, sc: Scenario, *, split: bool = False, mcus: bool = False,
                    mode: str = "lockstep") -> tuple[str, PlantSummary, float]:
    ch = f"bench-{label}-{os.getpid()}"
    nb, db = make_bus(f"virtual:{ch}"), make_bus(f"virtual:{ch}")
    io = (make_bus(f"virtual:{ch}-io"), make_bus(f"virtual:{ch}-io")) if split else None
    extra: list[can.BusABC] = []
    tasks: list[asyncio.Task[object]] = []
    try:
        mcu_nodes: list[McuNode] = []
        if mcus:
            extra = [make_bus(f"virtual:{ch}") for _ in range(3)]
            mcu_nodes = [McuNode(b, i + 1) for i, b in enumerate(extra)]
            tasks += [asyncio.create_task(m.run()) for m in mcu_nodes]
            await asyncio.gather(*(m.ready.wait() for m in mcu_nodes))
        else:
            tau = build_plant(sc)[1].holding_torques + 0.002
            tasks.append(asyncio.create_task(_driver([db, *([io[1]] if io else [])], tau)))
        node = PlantNode(nb, sc, io_bus=io[0] if io else None, mode=mode,  # type: ignore[arg-type]
                         expect_host=not mcus)
        c0 = time.process_time()
        s = await node.run()
        cpu = time.process_time() - c0
        for m in mcu_nodes:
            m.stop()
        for t in tasks:
            if not mcus:
                t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return label, s, cpu
    finally:
        for b in (nb, db, *(io or ()), *extra):
            b.shutdown()


def _bare_plant(sc: Scenario, ticks: int) -> tuple[float, float]:
    plant, grasp, _ = build_plant(sc)
    tau = list(grasp.holding_torques + 0.002)
    warm, _, _ = build_plant(sc)
    for _ in range(20):  # load the compiled kernel outside the timed part
        warm.step(tau)
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        for i in range(plant.n):
            plant.sensors(i)
        if plant.tick % 5 == 0:
            _ = plant.state  # the node reads the truth on host ticks
        plant.step(tau)
    return time.perf_counter() - w0, time.process_time() - c0


async def _bare_sleeps(n: int, period_s: float) -> list[float]:
    """The peer of the real-time row: asyncio.sleep to absolute deadlines and nothing else."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    late = []
    for k in range(1, n + 1):
        target = t0 + k * period_s
        d = target - loop.time()
        await asyncio.sleep(d if d > 0 else 0)
        late.append(loop.time() - target)
    return late


async def main_async(ticks: int, realtime_s: float) -> None:
    sc = Scenario(duration_s=ticks / 250.0, seed=1)
    bare_w, bare_c = _bare_plant(sc, ticks)
    rows = [await _node_row("driver", sc), await _node_row("split", sc, split=True),
            await _node_row("mcus", sc, mcus=True)]
    print(f"lockstep, {ticks} ticks (3 fingers, 250 Hz); load average {os.getloadavg()[0]:.1f}")
    print()
    print("| what | wall us/tick | CPU us/tick | simulated s per wall s | missing | deadline waits |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| bare plant: step + 3 sensor readings + state (peer) | {bare_w / ticks * 1e6:.0f} | "
          f"{bare_c / ticks * 1e6:.0f} | {ticks / 250.0 / bare_w:.1f} | - | - |")
    names = {"driver": "PlantNode + one task playing 3 MCUs and the host, one virtual bus",
             "split": "same, split layout (control + plant I/O bus)",
             "mcus": "PlantNode + 3 real McuNode (preop), no host"}
    for label, s, cpu in rows:
        print(f"| {names[label]} | {s.wall_s / s.ticks * 1e6:.0f} | {cpu / s.ticks * 1e6:.0f} | "
              f"{s.sim_time_s / s.wall_s:.1f} | {sum(s.missing_torque)} | {s.deadline_waits} |")
    print()
    rt = Scenario(duration_s=realtime_s, seed=1)
    _, s, cpu = await _node_row("realtime", rt, mode="realtime")
    lat = s.lateness_s
    peer = np.asarray(await _bare_sleeps(s.ticks, 0.004))
    print(f"real time, {s.ticks} ticks of 4 ms; load average {os.getloadavg()[0]:.1f}")
    print()
    print("| what | tick start - deadline p50 | p99 | max | late ticks (> 2 ms) | missing torque frames | CPU |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    print(f"| PlantNode + driver | {lat['p50'] * 1e6:.0f} us | {lat['p99'] * 1e6:.0f} us | "
          f"{lat['max'] * 1e3:.2f} ms | {s.late_ticks} of {s.ticks} | {sum(s.missing_torque)} | "
          f"{cpu / s.wall_s * 100:.0f} % |")
    print(f"| bare asyncio.sleep to the same deadlines (peer) | {np.percentile(peer, 50) * 1e6:.0f} us | "
          f"{np.percentile(peer, 99) * 1e6:.0f} us | {peer.max() * 1e3:.2f} ms | "
          f"{int((peer > 0.002).sum())} of {len(peer)} | - | - |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--realtime-s", type=float, default=4.0)
    a = ap.parse_args()
    asyncio.run(main_async(a.ticks, a.realtime_s))


if __name__ == "__main__":
    main()
