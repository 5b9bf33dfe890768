"""PlantNode with the three real finger MCU nodes (firmware_py.node.McuNode) on one virtual bus, no host."""

from __future__ import annotations

import asyncio
import itertools

import can
import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode
from cangrip.hil_sim.plant_node import PlantNode, PlantSummary
from cangrip.hil_sim.scenario import Scenario

pytestmark = pytest.mark.usefixtures("no_leaks")


async def _record(bus: can.BusABC, out: list[tuple[int, bytes]]) -> None:
    async with AsyncBus(bus, shutdown_bus=False) as ab:
        async for m in ab:
            out.append((m.arbitration_id, bytes(m.data)))


async def run_with_mcus(channel: str, sc: Scenario) -> tuple[PlantSummary, list[tuple[int, bytes]]]:
    buses = [make_bus(f"virtual:{channel}") for _ in range(5)]
    frames: list[tuple[int, bytes]] = []
    tasks: list[asyncio.Task[object]] = []
    try:
        tasks.append(asyncio.create_task(_record(buses[4], frames)))
        mcus = [McuNode(buses[1 + i], i + 1) for i in range(3)]
        tasks += [asyncio.create_task(m.run()) for m in mcus]
        await asyncio.gather(*(m.ready.wait() for m in mcus))  # start order: MCUs, then the plant
        s = await PlantNode(buses[0], sc, expect_host=False).run()
        for m in mcus:
            m.stop()
        await asyncio.gather(*tasks[1:])
        tasks[0].cancel()
        await asyncio.gather(tasks[0], return_exceptions=True)
        return s, frames
    finally:
        for b in buses:
            b.shutdown()


async def test_real_mcus_answer_every_tick_and_a_run_repeats_bit_for_bit(vchannel: str) -> None:
    sc = Scenario(duration_s=0.2, seed=5)
    s1, f1 = await run_with_mcus(vchannel + "-a", sc)
    _, f2 = await run_with_mcus(vchannel + "-b", sc)
    # every MCU answered every tick in time, with valid frames
    assert s1.ticks == 50 and s1.missing_torque == [0, 0, 0] and s1.extra_torque == [0, 0, 0]
    assert s1.deadline_waits == 0 and s1.rejected == {}
    assert s1.frames_received == {"ActuatorTorque": 150}
    # the whole bus traffic (plant + 3 MCUs, boot-up frames included) is the same twice
    proto = dbc.load_protocol()
    plant_ids = {m.frame_id for m in proto.messages.values() if m.sender == "Plant"}
    assert len(f1) > 50 * 7 and f1 == f2
    # plant frames: per tick SYNC + 3 x (TipForce, Encoders), ObjectPose every 5th tick, the events
    assert sum(1 for f in f1 if f[0] in plant_ids) == 50 * 7 + 10 + s1.event_frames
    # in preop the MCUs' torque is off: the fingers only spring back from the 1 N squeeze (the tips
    # open their contacts within a few ticks) and stay there
    torques = [proto.decode(can.Message(arbitration_id=i, data=d, is_extended_id=False))
               for i, d in f1 if proto.by_id(i) is not None and proto.by_id(i).base == "ActuatorTorque"]  # type: ignore[union-attr]
    assert len(torques) == 150
    assert all(isinstance(r, dbc.Accepted) and set(r.values.values()) == {0.0} for r in torques)
    q0 = np.array(s1.truth[0].q_rad)
    assert all(np.abs(np.array(r.q_rad) - q0).max() < 0.01 for r in s1.truth)
    lost = {e["finger"] for e in s1.events if e["kind"] == "contact_lost"}
    assert lost == {1, 2, 3}
    # with no host to start them the grasp stays open: after 0.1 s without contact the object is dropped
    first_lost = min(e["tick"] for e in s1.events if e["kind"] == "contact_lost")
    assert s1.dropped and s1.dropped_at_end and s1.dropped_at_tick == first_lost + 25
    # the three symmetric releases cancel in force (the disc stays in place) but not in moment: the tips
    # spring back partly sideways and friction turns the disc before the contacts open
    assert np.allclose(s1.final_object_pose[:2], [0.0, 0.0], atol=1e-12)
    th = [r.object_pose[2] for r in s1.truth] + [s1.final_object_pose[2]]
    assert th[-1] < -0.01 and all(b <= a for a, b in itertools.pairwise(th))
