"""Cost of the MCU node per control tick: McuProgram (frames -> core -> frames) vs FingerCore.tick alone, and a
lockstep tick over a virtual bus (plant driver <-> McuNode), all measured in the same run."""

from __future__ import annotations

import asyncio
import statistics
import time

import numpy as np

from cangrip import dbc
from cangrip.dbc import Accepted, NodeCommand
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode, McuProgram
from cangrip.firmware_py.statemachine import CommandKind, FingerCore

P = dbc.load_protocol()
N = 2000


def frames() -> tuple[dict[str, dbc.Encoder], dict[str, float | None]]:
    enc = {b: P.encoder(b, None if b == "SYNC" else 1) for b in ("SYNC", "Encoders", "NodeCommand", "TipTarget")}
    q: dict[str, float | None] = {"Q1": 0.3, "Q2": 0.6, "Q3": 0.5, "Transducer1": 0, "Transducer2": 0,
                                  "Transducer3": 0}
    return enc, q


def acc(enc: dict[str, dbc.Encoder], base: str, values: dict[str, float | None]) -> Accepted:
    r = P.decode(enc[base].encode(values))
    assert isinstance(r, Accepted)
    return r


def bench_program() -> list[float]:
    prog = McuProgram(P, 1)
    enc, q = frames()
    prog.boot()
    for k in range(3):
        prog.on_accepted(acc(enc, "SYNC", {"Tick": k}))
        prog.on_accepted(acc(enc, "Encoders", q))
    prog.on_accepted(acc(enc, "NodeCommand", {"Command": int(NodeCommand.START)}))
    syncs = [acc(enc, "SYNC", {"Tick": k}) for k in range(3, 3 + N)]
    encs = [acc(enc, "Encoders", q) for _ in range(N)]
    tgts = [acc(enc, "TipTarget", {"X": 0.08257, "Y": 0.06987, "Phi": None}) for k in range(N)]  # = FK(q)
    times = []
    for k in range(N):
        t0 = time.perf_counter()
        prog.on_accepted(syncs[k])
        if (k + 3) % 5 == 0:
            prog.on_accepted(tgts[k])
        prog.on_accepted(encs[k])
        times.append(time.perf_counter() - t0)
    return times


def bench_core() -> list[float]:
    core = FingerCore(0.004)
    core.boot(0.0)
    q = np.array([0.3, 0.6, 0.5])
    tr = np.zeros(3, dtype=bool)
    for k in range(3):
        core.tick(k * 0.004, q, tr)
    core.on_command(CommandKind.CONFIGURE, None, 0.012)
    core.on_command(CommandKind.START, None, 0.012)
    times = []
    for k in range(3, 3 + N):
        t0 = time.perf_counter()
        if k % 5 == 0:
            core.on_command(CommandKind.TARGET, q, k * 0.004)
        core.tick(k * 0.004, q, tr)
        times.append(time.perf_counter() - t0)
    return times


async def bench_lockstep(channel: str) -> list[float]:
    enc, q = frames()
    enc["Encoders"] = P.encoder("Encoders", 1)
    nb, rb = make_bus(f"virtual:{channel}"), make_bus(f"virtual:{channel}")
    node = McuNode(nb, 1)
    task = asyncio.create_task(node.run())
    await node.ready.wait()
    abus = AsyncBus(rb)
    tid = P.info("ActuatorTorque", 1).frame_id
    times = []
    for k in range(N + 10):
        t0 = time.perf_counter()
        abus.send_nowait(enc["SYNC"].encode({"Tick": k}))
        abus.send_nowait(enc["Encoders"].encode(q))
        if k == 5:
            abus.send_nowait(enc["NodeCommand"].encode({"Command": int(NodeCommand.START)}))
        elif k > 5 and k % 5 == 0:
            abus.send_nowait(enc["TipTarget"].encode({"X": 0.08257, "Y": 0.06987, "Phi": None}))
        while True:
            m = await abus.recv(timeout_s=2)
            assert m is not None
            if m.arbitration_id == tid:
                break
        if k >= 10:
            times.append(time.perf_counter() - t0)
    node.stop()
    await task
    await abus.aclose()
    nb.shutdown()
    return times


def main() -> None:
    rows: list[list[list[float]]] = [[], [], []]
    for rep in range(3):  # interleaved, so load changes hit every row alike
        for i, t in enumerate((bench_core(), bench_program(), asyncio.run(bench_lockstep(f"bench-{rep}")))):
            rows[i].append(t)
    names = ["FingerCore.tick (filterpy), on its own",
             "McuProgram: SYNC + Encoders (+ TipTarget /5) -> frames",
             "lockstep tick, virtual bus: SYNC+Encoders -> torque"]
    print(f"{'part (per control tick)':<56} {'median us':>9} {'mean us':>8} {'mean % of 4 ms':>14}")
    stats = []
    for name, runs in zip(names, rows, strict=True):
        med = statistics.median(statistics.median(r) for r in runs) * 1e6
        mean = statistics.median(statistics.fmean(r) for r in runs) * 1e6
        stats.append(med)
        print(f"{name:<56} {med:9.1f} {mean:8.1f} {mean / 40:13.2f}%")
    print(f"medians: node program over the bare core +{stats[1] - stats[0]:.1f} us/tick "
          f"({stats[1] / stats[0]:.2f}x); bus round trip + asyncio shell over the program "
          f"+{stats[2] - stats[1]:.1f} us/tick (the means carry the scheduler's preemptions on the shared cores)")


if __name__ == "__main__":
    main()
