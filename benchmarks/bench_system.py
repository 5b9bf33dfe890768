"""Whole-system speed: simulated s per wall and CPU s for 1-8 fingers; per-tick cost by node and layer.

Runs the default scenario in one process (``hil_sim.launcher.run_inprocess``, lockstep, python-can virtual
bus, the candump tap included) for a short simulated time per finger count, after a warm-up run that pays
the imports and numba's compilation. The fault of the default scenario (finger 2, joint 2 seizes) is kept
at half the run; a 1-finger run has none.

Measured beside each row, in the same run: the **peer**, python-can and cantools alone moving the frames
that run put on the bus (``peer_ms``: per frame, cantools encodes it, a python-can ``VirtualBus`` per DBC
node sends it, every other node's bus is read and cantools decodes what it returns), and the ratio of the
run's CPU per tick to the peer's; and a fixed pure-Python busy loop, timed as wall and CPU, which gives the
machine's load factor (wall / CPU: 1.0 on an idle core; the 2 cores here are shared), so the wall figures
can be read against it; the CPU figures are what the code costs.

The breakdown profiles one run with pyinstrument (sampling, 0.5 ms) and sorts every sample by the node
task it belongs to (plant, MCUs, host, log tap, transport poll; the log tap records inside each sender's
bus send, ``SimTimeTap._record``, and gets those samples) and by layer: ``codec`` (dbc/codec.py,
dbc/e2e.py, cantools), ``bus`` (dbc/virtual.py, dbc/asyncbus.py, dbc/transport.py and python-can),
``asyncio`` (the event loop itself), ``compute`` (everything else: estimator, control law, IK,
QP, plant). Shares are scaled to the CPU time per tick of the unprofiled run.

    .venv/bin/python benchmarks/bench_system.py                 # 1,2,3,5,8 fingers, 2 s simulated each
    .venv/bin/python benchmarks/bench_system.py --fingers 3 --sim-s 6
    .venv/bin/python benchmarks/bench_system.py --fingers 3 --repeat 3 --profile-fingers 0   # least-CPU of 3

Last, issue #17's goals in one table, measured in the same run: the default scenario's loop at its full
length (sim s per CPU s, and the ratio to the peer), the whole ``cangrip run`` command cold (the first run
after install: empty caches) and warm (``bench_command.command_times``; skip with ``--no-command``), and
the default campaign on 2 workers (``bench_campaign.run``; skip with ``--no-campaign``). The loop and the
command rows are the least-CPU run of ``GOAL_REPEAT`` (3) each, as ``--repeat`` does for the tables.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import can

from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import Scenario, load_scenario
from cangrip.hil_sim.wiring import Wiring

NODES = {
    "McuNode.run": "MCUs",
    "PlantNode.run": "plant",
    "PlantNode._reader": "plant",
    "HostNode.run": "host",
    "SimTimeTap.run": "log tap",
    "AsyncBus._poll": "bus poll",
}
LAYERS = ("compute", "codec", "bus", "asyncio")
#: runs of the default scenario's loop and of the whole command (cold and warm) in the goals table; each row
#: shows the one with the least CPU
GOAL_REPEAT = 3


def scenario_for(fingers: int, sim_s: float) -> Scenario:
    """The default scenario with ``fingers`` fingers and ``sim_s`` s simulated (its fault at half the run)."""
    sc = load_scenario("default")
    faults = [dataclasses.replace(f, at_s=sim_s / 2) for f in sc.faults if f.finger <= fingers]
    return dataclasses.replace(sc, duration_s=sim_s, faults=faults,
                               fingers=dataclasses.replace(sc.fingers, count=fingers))


def load_factor(n: int = 300_000) -> float:
    """Wall / CPU time of a fixed pure-Python loop (1.0 = this process had a core to itself)."""
    w0, c0 = time.perf_counter(), time.process_time()
    acc = 0
    for i in range(n):
        acc += i * i % 7
    return (time.perf_counter() - w0) / max(time.process_time() - c0, 1e-9)


def run_once(sc: Scenario, out: Path, keep: list[can.Message] | None = None) -> tuple[float, float, float, int]:
    """(loop wall s, loop CPU s, whole-run CPU s, frames) of one in-process run; ``keep`` gets the run's
    frames in log order. The loop is the plant's run, from its first tick to its last (every node runs in
    it: they are tasks of the same loop); the rest of the run is building the nodes and the outputs."""
    loop_cpu: list[float] = []
    plain = Wiring.run_plant

    async def timed(self: Wiring) -> tuple[Any, float]:
        c0 = time.process_time()
        try:
            return await plain(self)
        finally:
            loop_cpu.append(time.process_time() - c0)

    Wiring.run_plant = timed  # type: ignore[method-assign]  # a measurement around the real method
    try:
        c0 = time.process_time()
        _, wall = asyncio.run(run_inprocess(sc, out, progress=False, frames=keep))
        cpu = time.process_time() - c0
    finally:
        Wiring.run_plant = plain  # type: ignore[method-assign]
    frames = len((out / "run.log").read_text("ascii").splitlines())
    return wall, loop_cpu[0], cpu, frames


def peer_ms(frames: list[can.Message], fingers: int, ticks: int, repeat: int = 3) -> float:
    """CPU ms per tick of a bare python-can + cantools peer moving the run's frames (least of ``repeat``).

    One python-can ``VirtualBus`` per node of the DBC (Plant, Host, Finger1..n), each with acceptance
    filters on the ids the DBC names it a receiver of; per frame, in the run's order: cantools encodes the
    frame's signal values (decoded from the run's frame beforehand, outside the timing), the sender's bus
    sends it, every other bus is read with ``recv(0)`` until it is empty, and cantools decodes each frame
    a bus returns. No computation, no log, no asyncio: what the run's traffic costs the two libraries.
    """
    from cangrip import dbc

    db = dbc.load_protocol().db
    nodes = ["Plant", "Host", *(f"Finger{i}" for i in range(1, fingers + 1))]
    channel = f"peer-{time.perf_counter_ns()}"
    filters = {n: [{"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False}
                   for m in db.messages if n in m.receivers] for n in nodes}
    buses = {n: can.Bus(interface="virtual", channel=channel, can_filters=filters[n]) for n in nodes}
    try:
        plan = []
        for msg in frames:
            m = db.get_message_by_frame_id(msg.arbitration_id)
            values = m.decode(bytes(msg.data), decode_choices=False)
            sender = buses[m.senders[0]]
            plan.append((m, values, sender, [b for b in buses.values() if b is not sender]))
        best = float("inf")
        for _ in range(repeat):
            c0 = time.process_time()
            for m, values, sender, others in plan:
                sender.send(can.Message(arbitration_id=m.frame_id, data=m.encode(values),
                                        is_extended_id=False))
                for b in others:
                    while (got := b.recv(0.0)) is not None:
                        db.decode_message(got.arbitration_id, bytes(got.data), decode_choices=False)
            best = min(best, time.process_time() - c0)
        return best / ticks * 1e3
    finally:
        for b in buses.values():
            b.shutdown()


def _name(ident: str) -> str:
    """'Class.function' (or 'function') of a pyinstrument frame identifier."""
    fn, _, rest = ident.partition("\x00")
    cls = next((a[1:] for a in rest.split("\x01")[1:] if a.startswith("c")), "")
    return f"{cls}.{fn}" if cls else fn


def _layer(stack: list[str]) -> str:
    """The layer of one sample: the first codec/bus frame from the node's root down, else asyncio/compute."""
    for ident in stack:
        path = ident.split("\x00")[1]
        if path.endswith(("dbc/codec.py", "dbc/e2e.py")) or "/cantools/" in path:
            return "codec"
        if path.endswith(("dbc/transport.py", "dbc/virtual.py", "dbc/asyncbus.py")) or "/can/" in path:
            return "bus"
    leaf_path = stack[-1].split("\x00")[1] if stack else ""
    return "asyncio" if "/asyncio/" in leaf_path or "selectors" in leaf_path else "compute"


def breakdown(sc: Scenario, out: Path) -> tuple[dict[tuple[str, str], float], float, float]:
    """Profile one run: {(node, layer): share of samples}, CPU s of that run, profiled wall s."""
    from pyinstrument import Profiler

    prof = Profiler(interval=0.0005)
    prof.start()
    asyncio.run(run_inprocess(sc, out, progress=False))
    session = prof.stop()
    shares: dict[tuple[str, str], float] = defaultdict(float)
    total = 0.0
    for stack, dt in session.frame_records:
        node = "other"
        rec = next((k for k, ident in enumerate(stack) if _name(ident) == "SimTimeTap._record"), None)
        if rec is not None:  # the tap records inside the sender's bus send: its own row, as a receiver had
            shares[("log tap", _layer(stack[rec + 1:]) if stack[rec + 1:] else "compute")] += dt
            total += dt
            continue
        for k, ident in enumerate(stack):
            name = _name(ident)
            if name in NODES:
                node = NODES[name]
                sub = stack[k + 1:]
                break
        else:
            sub = stack[-1:]
        if node == "other":
            leaf = stack[-1]
            if "/asyncio/" in leaf or "selectors" in leaf or "epoll" in leaf:
                node = "event loop"
        layer = _layer(sub) if node != "event loop" else "asyncio"
        shares[(node, layer)] += dt
        total += dt
    return {k: v / total for k, v in shares.items()}, session.cpu_time, session.duration


def calls_per_tick(sc: Scenario, out: Path) -> float:
    """Python function calls per tick of one run's loop (cProfile's count, C functions included): the same
    on an idle and on a loaded machine, so two trees can be compared on shared cores."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    plain = Wiring.run_plant

    async def counted(self: Wiring) -> tuple[Any, float]:
        prof.enable()
        try:
            return await plain(self)
        finally:
            prof.disable()

    Wiring.run_plant = counted  # type: ignore[method-assign]  # a measurement around the real method
    try:
        asyncio.run(run_inprocess(sc, out, progress=False))
    finally:
        Wiring.run_plant = plain  # type: ignore[method-assign]
    total: int = pstats.Stats(prof).total_calls  # type: ignore[attr-defined]
    return total / round(sc.duration_s * sc.control_rate_hz)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fingers", default="1,2,3,5,8", help="comma-separated finger counts")
    ap.add_argument("--sim-s", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--profile-fingers", type=int, default=3, help="finger count of the profiled run (0: none)")
    ap.add_argument("--no-command", action="store_true",
                    help="skip the whole `cangrip run` command, cold and warm (benchmarks/bench_command.py)")
    ap.add_argument("--no-campaign", action="store_true",
                    help="skip the default campaign on 2 workers (benchmarks/bench_campaign.py)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per finger count; the row shows the one with the least CPU (a loaded machine)")
    args = ap.parse_args()
    counts = [int(x) for x in args.fingers.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        run_once(scenario_for(3, 0.1), root / "warm")  # imports, numba compile, DBC parse
        print(f"simulated {args.sim_s} s per run at {scenario_for(3, 1).control_rate_hz:g} Hz, lockstep, "
              "one process, python-can virtual bus + candump tap")
        print(f"{'fingers':>7} {'frames/tick':>11} {'wall s':>7} {'CPU s':>6} {'setup s':>7} {'sim/wall':>8} "
              f"{'sim/CPU':>7} {'CPU ms/tick':>11} {'ms/tick/finger':>14} {'peer ms/tick':>12} "
              f"{'ours/peer':>9} {'load':>5}")
        per_tick: dict[int, float] = {}
        for n in counts:
            lf = load_factor()
            sc = scenario_for(n, args.sim_s)
            ticks = round(sc.duration_s * sc.control_rate_hz)
            runs = []
            for k in range(max(args.repeat, 1)):
                keep: list[can.Message] = []
                runs.append((*run_once(sc, root / f"f{n}-{k}", keep), keep))
            wall, cpu, whole, frames, keep = min(runs, key=lambda r: r[1])
            per_tick[n] = cpu / ticks * 1e3
            peer = peer_ms(keep, n, ticks)
            print(f"{n:>7} {frames / ticks:>11.1f} {wall:>7.2f} {cpu:>6.2f} {whole - cpu:>7.2f} "
                  f"{args.sim_s / wall:>8.2f} "
                  f"{args.sim_s / cpu:>7.2f} {per_tick[n]:>11.3f} {per_tick[n] / n:>14.3f} {peer:>12.3f} "
                  f"{per_tick[n] / peer:>9.2f} {lf:>5.2f}")
        print("wall s, CPU s: the loop (the plant's first tick to its last, every node in it); setup s: the CPU "
              "of the rest of the run (building the nodes, the outputs)")
        print("peer: python-can VirtualBus + cantools alone moving the run's frames (encode, send, recv(0) on "
              "every other node's bus with the DBC's receivers as filters, decode); ours/peer: the loop's CPU "
              "per tick (nodes' computation and the log included) over the peer's")
        if 8 in counts:
            print("8 fingers: more frames per 4 ms tick than a 1 Mbit/s bus carries in real time; in lockstep "
                  "on the virtual bus the run still completes (simulated time just runs slower)")
        if args.profile_fingers:
            n = args.profile_fingers
            sc = scenario_for(n, args.sim_s)
            ticks = round(sc.duration_s * sc.control_rate_hz)
            _, _, cpu, frames = run_once(sc, root / "ref")
            shares, _, _ = breakdown(sc, root / "prof")
            ms = cpu / ticks * 1e3
            print(f"\nper-tick CPU cost by node and layer, {n} fingers (pyinstrument shares x {ms:.3f} ms/tick "
                  "unprofiled), ms")
            nodes = sorted({k[0] for k in shares}, key=lambda x: -sum(v for k, v in shares.items() if k[0] == x))
            print(f"{'node':>10} " + " ".join(f"{la:>8}" for la in LAYERS) + f" {'total':>8}")
            for node in nodes:
                row = [shares.get((node, la), 0.0) * ms for la in LAYERS]
                print(f"{node:>10} " + " ".join(f"{v:>8.3f}" for v in row) + f" {sum(row):>8.3f}")
            tot = [sum(shares.get((nd, la), 0.0) for nd in nodes) * ms for la in LAYERS]
            print(f"{'all':>10} " + " ".join(f"{v:>8.3f}" for v in tot) + f" {sum(tot):>8.3f}")
            need = 1e3 / sc.control_rate_hz / 5
            print(f"5x real time needs <= {need:.3f} ms CPU per tick (one core)")
            calls = calls_per_tick(sc, root / "calls")
            print(f"function calls per tick of the loop, {n} fingers (cProfile; independent of the load): "
                  f"{calls:.0f}")
        goals(root, args)


def goals(root: Path, args: argparse.Namespace) -> None:
    """Issue #17's goals in one table: the default scenario's loop (its full length, 3 fingers), the ratio to
    the peer, the whole command cold and warm, the campaign on 2 workers; each measured here, now."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    rows: list[tuple[str, str, str, str]] = []
    sc = load_scenario("default")
    ticks = round(sc.duration_s * sc.control_rate_hz)
    runs = []
    for k in range(GOAL_REPEAT):  # the least CPU of a few: what the code costs on a shared machine
        keep: list[can.Message] = []
        runs.append((*run_once(sc, root / f"default-{k}", keep), keep))
    wall, cpu, _, _, keep = min(runs, key=lambda r: r[1])
    ms = cpu / ticks * 1e3
    peer = peer_ms(keep, sc.fingers.count, ticks)
    rows.append((f"loop, default scenario ({sc.fingers.count} fingers, {sc.duration_s:g} s): sim s per CPU s",
                 f"{sc.duration_s / cpu:.2f} ({ms:.3f} ms CPU/tick; {sc.duration_s / wall:.2f} per wall s)",
                 ">= 5 (aim 10)", _met(sc.duration_s / cpu >= 5)))
    rows.append(("loop CPU per tick / bare python-can + cantools peer's", f"{ms / peer:.2f} (peer {peer:.3f} ms)",
                 "aim 2", _met(ms / peer <= 2)))
    if not args.no_command:
        from bench_command import command_times

        times = command_times(root / "command", GOAL_REPEAT)
        for kind in ("cold", "warm"):
            w, c = times[kind]
            what = ("first run after install: no .pyc of cangrip, empty caches" if kind == "cold"
                    else "caches filled")
            rows.append((f"whole `cangrip run default` ({what}), wall s", f"{w:.2f} (CPU {c:.2f} s)", "<= 3",
                         _met(w <= 3)))
    if not args.no_campaign:
        from bench_campaign import run as campaign

        campaign(["--out", str(root / "camp-warm"), "--no-progress", "--workers", "1", "--limit", "1"])
        w, c, res = campaign(["--out", str(root / "camp"), "--no-progress", "--workers", "2"])
        cases = res["rows"]
        assert isinstance(cases, list)
        rows.append((f"`cangrip campaign` default grid ({len(cases)} cases), 2 workers, wall s",
                     f"{w:.1f} (CPU {c:.1f} s)", "<= 30", _met(w <= 30)))
    print(f"\nissue #17's goals, measured in this run (least CPU of {GOAL_REPEAT} for the loop and the command; "
          f"machine load factor {load_factor():.2f}; "
          "real time: benchmarks/bench_realtime.py; the guest: the vcan system test's time in CI)")
    print()
    print("| goal | measured | target | |")
    print("|---|---:|---:|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def _met(ok: bool) -> str:
    return "met" if ok else "not met"


if __name__ == "__main__":
    main()
