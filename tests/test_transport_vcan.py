"""AsyncBus over a real SocketCAN vcan0 (fd mode: loop.add_reader); run only where vcan0 exists (-m vcan)."""

from __future__ import annotations

import can
import pytest

from dbc.transport import AsyncBus, make_bus
from hil_sim.faultbus import Drop, FaultBus

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("no_leaks")]


def frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x321, data=i.to_bytes(4, "little"), is_extended_id=False)


async def test_vcan_frames_arrive_in_order_through_add_reader() -> None:
    async with AsyncBus(make_bus("socketcan:vcan0")) as a, AsyncBus(make_bus("socketcan:vcan0")) as b:
        assert a.mode == b.mode == "fd"
        for i in range(200):
            assert await a.send(frame(i), timeout_s=0.5)
        got = [await b.recv(2.0) for _ in range(200)]
        assert [int.from_bytes(m.data, "little") for m in got if m is not None] == list(range(200))


async def test_vcan_faultbus_drops_are_seen_by_the_receiver() -> None:
    async with (
        AsyncBus(FaultBus(make_bus("socketcan:vcan0"), [Drop(at={3, 4})], seed=0)) as a,
        AsyncBus(make_bus("socketcan:vcan0")) as b,
    ):
        for i in range(10):
            await a.send(frame(i), timeout_s=0.5)
        got = [await b.recv(2.0) for _ in range(8)]
        assert [int.from_bytes(m.data, "little") for m in got if m is not None] == [0, 1, 2, 5, 6, 7, 8, 9]
        assert await b.recv(0.05) is None
