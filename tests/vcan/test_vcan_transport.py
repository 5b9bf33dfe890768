"""dbc.transport (make_bus, AsyncBus) on a real SocketCAN vcan: fd mode, external senders, overflow."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable

import can
import pytest

from cangrip.dbc.asyncbus import AsyncBus, OverflowPolicy
from cangrip.dbc.transport import make_bus

pytestmark = pytest.mark.vcan

RX_TIMEOUT_S = 10.0  # s to wait for a frame that must arrive (generous: software emulation is slow)
OpenBus = Callable[..., can.BusABC]


@pytest.fixture
async def pair(vcan0: str) -> AsyncIterator[tuple[AsyncBus, AsyncBus]]:
    """Two AsyncBuses on vcan0, each on its own socket from make_bus("socketcan:vcan0")."""
    a = AsyncBus(make_bus(f"socketcan:{vcan0}"))
    b = AsyncBus(make_bus(f"socketcan:{vcan0}"))
    yield a, b
    await a.aclose()
    await b.aclose()


async def _recv(bus: AsyncBus) -> can.Message:
    msg = await bus.recv(timeout_s=RX_TIMEOUT_S)
    assert msg is not None, f"no frame within {RX_TIMEOUT_S} s"
    return msg


async def test_make_bus_gives_a_socketcan_bus_read_through_its_file_descriptor(
    pair: tuple[AsyncBus, AsyncBus],
) -> None:
    a, b = pair
    assert type(a.bus).__name__ == "SocketcanBus" and a.mode == b.mode == "fd"


async def test_frames_cross_between_two_async_buses_in_order(pair: tuple[AsyncBus, AsyncBus]) -> None:
    a, b = pair
    frames = [(0x100 + i, bytes([i, 255 - i])) for i in range(20)]
    for arb_id, data in frames:
        assert await a.send(can.Message(arbitration_id=arb_id, is_extended_id=False, data=data))
    got = [await _recv(b) for _ in frames]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames
    assert (a.stats.sent, b.stats.received, b.stats.rx_overflow) == (20, 20, 0)
    # socketcan does not echo a socket's own frames back to it by default
    assert await a.recv(timeout_s=0.3) is None


async def test_frame_from_another_process_wakes_the_async_reader(
    vcan0: str, pair: tuple[AsyncBus, AsyncBus]
) -> None:
    _, b = pair
    proc = await asyncio.create_subprocess_exec(
        "cansend", vcan0, "1F334455#1122334455667788", stdin=asyncio.subprocess.DEVNULL
    )
    assert await proc.wait() == 0
    msg = await _recv(b)
    assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (
        0x1F334455, True, bytes.fromhex("1122334455667788"))


@pytest.mark.parametrize(
    ("policy", "kept"),
    [("drop-oldest", list(range(0x10 + 6, 0x10 + 10))), ("drop-newest", list(range(0x10, 0x10 + 4)))],
)
async def test_full_receive_queue_applies_its_policy_and_counts(
    vcan0: str, open_bus: OpenBus, policy: OverflowPolicy, kept: list[int]
) -> None:
    rx = AsyncBus(make_bus(f"socketcan:{vcan0}"), rx_queue_size=4, overflow=policy)
    try:
        tx = open_bus(vcan0)
        # ten frames while the event loop cannot run: the kernel socket holds them until the reader drains
        for i in range(10):
            tx.send(can.Message(arbitration_id=0x10 + i, is_extended_id=False, data=b""))
        got = [(await _recv(rx)).arbitration_id for _ in range(4)]
        assert got == kept
        assert (rx.stats.rx_overflow, rx.stats.received) == (6, 4 + (6 if policy == "drop-oldest" else 0))
        assert await rx.recv(timeout_s=0.3) is None
    finally:
        await rx.aclose()
