"""hil_sim.wiring: nodes built on buses from a factory in order, filtered, started and stopped in order."""

from __future__ import annotations

import asyncio
import uuid
from typing import Any

import can
import pytest

from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.wiring import PLANT, Wiring


class FakeNode:
    """A node that logs what happens to it; the plant's run ends by itself, the others' on stop()."""

    def __init__(self, name: str, bus: can.BusABC, log: list[str], *, fail: bool = False) -> None:
        self.name, self.bus, self.log, self.fail = name, bus, log, fail
        self.can_filters = [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}]
        self.ready = asyncio.Event()
        self._stop = asyncio.Event()

    def stop(self) -> None:
        self.log.append(f"stop {self.name}")
        self._stop.set()

    async def run(self) -> dict[str, Any]:
        self.log.append(f"run {self.name}")
        await asyncio.sleep(0)
        self.ready.set()
        self.log.append(f"ready {self.name}")
        if self.name == PLANT:
            return {"who": PLANT}
        await self._stop.wait()
        if self.fail:
            raise RuntimeError("boom")
        return {"who": self.name}


class FakeRecorder:
    def __init__(self, log: list[str]) -> None:
        self.log = log
        self._done = asyncio.Event()

    async def run(self) -> None:
        self.log.append("run recorder")
        await self._done.wait()

    def drain(self) -> None:
        self.log.append("drain recorder")

    async def aclose(self) -> None:
        self.log.append("aclose recorder")
        self._done.set()


def rig(log: list[str], *, filters: bool = True, failing: str = "") -> tuple[Wiring, list[tuple[str, can.BusABC]]]:
    channel = f"wiring-{uuid.uuid4().hex[:8]}"
    opened: list[tuple[str, can.BusABC]] = []

    def bus_for(name: str) -> can.BusABC:
        b = make_bus(f"virtual:{channel}")
        opened.append((name, b))
        return b

    makers = {n: (lambda bus, n=n: FakeNode(n, bus, log, fail=n == failing))
              for n in ("host", "finger1", "finger2", PLANT)}
    return Wiring(makers, bus_for, filters=filters, recorder=FakeRecorder(log)), opened


async def test_a_run_builds_in_order_starts_the_plant_last_and_stops_the_others_after_it() -> None:
    log: list[str] = []
    w, opened = rig(log)
    try:
        w.build_all()
        assert [n for n, _ in opened] == ["host", "finger1", "finger2", PLANT]
        assert all(b.filters == w.nodes[n].can_filters for n, b in opened)  # type: ignore[attr-defined]
        summaries, wall_s = await w.run_to_end()
        assert list(summaries) == [PLANT, "host", "finger1", "finger2"] and wall_s >= 0.0
        assert summaries["finger2"] == {"who": "finger2"}
        # every node but the plant listens before the plant runs; the recorder first, drained after the stops
        assert log.index("run recorder") < log.index("run host")
        assert max(log.index(f"ready {n}") for n in ("host", "finger1", "finger2")) < log.index("run plant")
        assert log[-5:] == ["stop host", "stop finger1", "stop finger2", "drain recorder", "aclose recorder"]
        assert not w.tasks
    finally:
        for _, b in opened:
            b.shutdown()


async def test_unbuilt_nodes_are_built_when_started_and_filters_can_be_left_off() -> None:
    log: list[str] = []
    w, opened = rig(log, filters=False)
    try:
        await w.start(wait_ready=False)
        assert [n for n, _ in opened] == ["host", "finger1", "finger2"]  # the plant's bus joins later
        await asyncio.sleep(0)
        summary, _ = await w.run_plant()
        assert summary == {"who": PLANT} and [n for n, _ in opened][-1] == PLANT
        assert all(b.filters is None for _, b in opened)
        await w.stop()
    finally:
        await w.aclose()
        for _, b in opened:
            b.shutdown()


async def test_a_crashed_node_is_forgotten_and_restarts_on_a_fresh_bus() -> None:
    log: list[str] = []
    w, opened = rig(log)
    try:
        await w.start()
        old_bus, old_node = w.buses["finger1"], w.nodes["finger1"]
        summary = await w.crash("finger1")
        assert summary is None  # the fake keeps no summary: a killed node leaves what it has
        assert "finger1" not in w.tasks and "finger1" not in w.nodes and "stop finger1" not in log
        with pytest.raises(can.CanOperationError):
            old_bus.send(can.Message(arbitration_id=0x100, is_extended_id=False))  # shut down
        w.start_node("finger1")
        assert w.nodes["finger1"] is not old_node and w.buses["finger1"] is not old_bus
        assert list(w.tasks) == ["host", "finger2", "finger1"]
        out = await w.stop()
        assert list(out) == ["host", "finger2", "finger1"]
    finally:
        await w.aclose()
        for _, b in opened:
            b.shutdown()


async def test_stop_notes_a_failing_node_when_asked_and_raises_otherwise() -> None:
    cases: list[list[str] | None] = [[], None]
    for errors in cases:
        log: list[str] = []
        w, opened = rig(log, failing="finger1")
        try:
            await w.start()
            if errors is None:
                with pytest.raises(RuntimeError, match="boom"):
                    await w.stop()
            else:
                out = await w.stop(errors=errors)
                assert list(out) == ["host", "finger2"] and errors == ["finger1: RuntimeError: boom"]
        finally:
            await w.aclose()
            for _, b in opened:
                b.shutdown()


def test_the_makers_need_a_plant() -> None:
    with pytest.raises(ValueError, match="plant"):
        Wiring({"host": lambda bus: FakeNode("host", bus, [])}, lambda name: make_bus("virtual:x"))
