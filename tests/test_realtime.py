"""Real-time mode's guards against stalls: the garbage collector policy (:class:`RealtimePolicy`), the rebase of
the schedule after an overrun, the new summary fields, the launcher's lockstep warm-up and its decisions
in a worker process.

What is asserted is load-independent: the collector's state inside and after a run, where collections
happen (never inside a node's work), counts consistent with the log, and lower bounds that follow from a
blocking sleep (a 40 ms block always makes the next tick start at least 36 ms late).
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.hil_sim import launcher
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.plant_node import PlantNode, RealtimePolicy
from cangrip.hil_sim.scenario import Scenario, ScheduledFault, Trajectory
from tests.test_plant_node import DELTA_NM, Driver, holding, run_node, scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

PROTO = dbc.load_protocol()


def collector_state() -> tuple[bool, tuple[int, int, int], int, float]:
    return gc.isenabled(), gc.get_threshold(), gc.get_freeze_count(), sys.getswitchinterval()


async def test_the_policy_is_active_during_a_realtime_run_and_restored_after(vchannel: str) -> None:
    before = collector_state()
    seen: list[tuple[bool, int, float]] = []

    async def look(_k: int) -> bool:
        seen.append((gc.isenabled(), gc.get_freeze_count(), sys.getswitchinterval()))
        return True

    sc = scenario(0.06)
    s = await run_node(vchannel, sc, Driver(holding(sc) + DELTA_NM), mode="realtime", before_tick=look)
    assert len(seen) == 15
    assert all(not enabled and frozen > 0 and interval == 0.0005 for enabled, frozen, interval in seen)
    assert collector_state() == before
    assert s.gc["policy"] == "slack" and s.gc["switch_interval_s"] == 0.0005


@pytest.mark.parametrize("kw", [{}, {"mode": "realtime", "gc_policy": False}], ids=["lockstep", "opted-out"])
async def test_lockstep_or_opting_out_leaves_the_collector_alone(vchannel: str, kw: dict[str, object]) -> None:
    before = collector_state()
    seen: list[tuple[bool, tuple[int, int, int], int, float]] = []

    async def look(_k: int) -> bool:
        seen.append(collector_state())
        return True

    sc = scenario(0.04)
    s = await run_node(vchannel, sc, Driver(holding(sc) + DELTA_NM), before_tick=look, **kw)  # type: ignore[arg-type]
    assert seen == [before] * 10 and s.gc == {}


async def test_collections_happen_between_the_ticks_work_never_inside_it(vchannel: str) -> None:
    # each tick's hook allocates 8000 cyclic containers (over 10 times gen 0's threshold of 700): with automatic
    # collection on, collections would fire inside the hook; under the policy they run in the plant's wait,
    # in its slack or, without slack, forced (over 10 thresholds): never while the hook works, once per tick
    in_hook = [False]
    inside: list[int] = []
    every: list[int] = []

    def watch(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            every.append(info["generation"])
            if in_hook[0]:
                inside.append(info["generation"])

    async def allocate(_k: int) -> bool:
        in_hook[0] = True
        junk: list[list[Any]] = []
        for i in range(8000):
            a: list[Any] = [i]
            a.append(a)  # a cycle: only the collector frees it
            junk.append(a)
        del junk
        in_hook[0] = False
        return True

    gc.callbacks.append(watch)
    try:
        sc = scenario(0.08)
        s = await run_node(vchannel, sc, Driver(holding(sc) + DELTA_NM), mode="realtime", before_tick=allocate)
    finally:
        gc.callbacks.remove(watch)
    assert inside == []
    n = sum(s.gc["collections"])
    assert n == s.ticks
    assert n == len(every) - 1  # the policy saw every collection but its own first, full one (on entry)
    assert s.gc["max_s"] <= s.gc["total_s"] and s.gc["forced"] <= n


def test_the_policy_nests_and_the_outermost_restores() -> None:
    before = collector_state()
    with RealtimePolicy():
        inner = collector_state()
        with RealtimePolicy():
            assert collector_state() == inner
        assert collector_state() == inner
        assert not inner[0] and inner[2] > 0
    assert collector_state() == before


def test_a_collector_that_was_off_stays_off() -> None:
    was = gc.isenabled()
    gc.disable()
    try:
        with RealtimePolicy() as p:
            junk: list[list[int]] = [[] for _ in range(5000)]
            del junk
            p.idle(1.0)
            assert p.collections == [0, 0, 0] and p.figures()["policy"] == "off"
        assert not gc.isenabled()
    finally:
        if was:
            gc.enable()


async def test_a_stall_rebases_the_schedule_once(vchannel: str) -> None:
    sc = scenario(0.1)

    async def stall(k: int) -> bool:
        if k == 10:
            time.sleep(0.040)  # blocks the loop: the wait of tick 10 ends >= 36 ms after its deadline
        return True

    s = await run_node(vchannel, sc, Driver(holding(sc) + DELTA_NM), mode="realtime", before_tick=stall)
    assert s.ticks == 25 and s.missing_torque == [0, 0, 0]
    assert s.rebased >= 1 and s.rebased_s >= 0.036
    assert s.worst_ticks[0]["tick"] == 11 and s.worst_ticks[0]["late_s"] >= 0.036
    assert s.worst_ticks[0]["late_s"] == s.lateness_s["max"]
    assert [w["late_s"] for w in s.worst_ticks] == sorted((w["late_s"] for w in s.worst_ticks), reverse=True)


async def test_catch_up_keeps_the_absolute_deadlines(vchannel: str) -> None:
    sc = scenario(0.1)

    async def stall(k: int) -> bool:
        if k == 10:
            time.sleep(0.040)
        return True

    s = await run_node(vchannel, sc, Driver(holding(sc) + DELTA_NM), mode="realtime", before_tick=stall,
                       overrun="catch_up")
    assert s.ticks == 25 and s.rebased == 0 and s.rebased_s == 0.0
    # the lost ticks are made up: the ticks after the stall all start late (the 40 ms are 10 periods)
    assert s.late_ticks >= 5


def test_overrun_must_be_rebase_or_catch_up() -> None:
    from cangrip.dbc.transport import make_bus

    bus = make_bus("virtual:overrun-check")
    try:
        with pytest.raises(ValueError, match="overrun"):
            PlantNode(bus, scenario(0.1), overrun="skip")  # type: ignore[arg-type]
    finally:
        bus.shutdown()


def small_realtime(duration_s: float = 0.2) -> Scenario:
    return Scenario(name="rt", duration_s=duration_s, seed=1, mode="realtime", faults=[],
                    trajectory=Trajectory(kind="line", delta=(0.001, 0.0, 0.0), start_s=0.05))


def syncs(log: Path) -> list[int]:
    sync_id = PROTO.info("SYNC").frame_id
    return [int.from_bytes(x.msg.data, "little") for x in read_log(log)
            if isinstance(x, LogFrame) and x.msg.arbitration_id == sync_id]


async def test_a_realtime_run_in_process_is_warmed_up_first_and_logs_only_itself(tmp_path: Path,
                                                                                 monkeypatch: pytest.MonkeyPatch
                                                                                 ) -> None:
    calls: list[tuple[str, float]] = []
    real = launcher.warm_up

    async def spy(sc: Scenario, **kw: Any) -> float:
        calls.append((sc.mode, kw["duration_s"]))
        return await real(sc, **kw)

    monkeypatch.setattr(launcher, "warm_up", spy)
    summaries, _ = await run_inprocess(small_realtime(), tmp_path / "rt", progress=False, proto=PROTO)
    assert calls == [("realtime", launcher.WARM_UP_S)]  # handed the real-time scenario; runs it in lockstep
    assert syncs(tmp_path / "rt" / "run.log") == list(range(50))  # the warm-up's frames are not in the log
    p = summaries["plant"]
    assert p["mode"] == "realtime" and p["ticks"] == 50 and p["gc"]["policy"] == "slack"
    assert len(p["worst_ticks"]) == 5 and max(w["late_s"] for w in p["worst_ticks"]) == p["lateness_s"]["max"]
    lockstep = dataclasses.replace(small_realtime(0.1), mode="lockstep")
    await run_inprocess(lockstep, tmp_path / "ls", progress=False, proto=PROTO)
    assert len(calls) == 1  # a lockstep run is never warmed up


async def test_warm_up_runs_the_nodes_in_lockstep_without_faults() -> None:
    sc = small_realtime(1.0)
    wall = await launcher.warm_up(sc, proto=PROTO, duration_s=0.1)
    assert np.isfinite(wall) and wall > 0
    assert asyncio.all_tasks() == {asyncio.current_task()}  # nothing left running


async def test_a_realtime_run_computes_the_hosts_decisions_in_a_worker_process(tmp_path: Path,
                                                                               monkeypatch: pytest.MonkeyPatch
                                                                               ) -> None:
    made: list[launcher.DecisionOffload] = []

    class Recorded(launcher.DecisionOffload):
        def __init__(self) -> None:
            super().__init__()
            made.append(self)

    monkeypatch.setattr(launcher, "DecisionOffload", Recorded)
    loop = asyncio.get_running_loop()
    before = getattr(loop, "_default_executor", None)
    sc = dataclasses.replace(small_realtime(0.5), faults=[ScheduledFault(at_s=0.2, kind="seize", finger=2, joint=2)])
    summaries, _ = await run_inprocess(sc, tmp_path / "rt", progress=False, proto=PROTO, warm_up_s=0.0)
    decisions = summaries["host"]["decisions"]
    assert decisions and all(d["applied_tick"] is not None for d in decisions)  # delivered and applied
    assert len(made) == 1 and made[0].procs is not None
    assert made[0].offloaded == len(decisions)  # every decision went to the worker process
    assert getattr(loop, "_default_executor", None) is before  # the loop's executor as it was


def test_decision_offload_sends_other_work_to_threads() -> None:
    import threading

    ex = launcher.DecisionOffload()
    try:
        assert ex.submit(threading.get_ident).result() != threading.get_ident()  # a thread of this process
        assert ex.offloaded == 0
    finally:
        ex.shutdown()
