"""Tests of dbc/transport.py, dbc/virtual.py and dbc/asyncbus.py over real buses: the project's in-process
channel, python-can's own VirtualBus as the independent truth, and a real python-can-remote server."""

from __future__ import annotations

import asyncio
import threading

import can
import pytest
from can.interfaces.virtual import VirtualBus

from cangrip.dbc.asyncbus import AsyncBus, TransportClosed
from cangrip.dbc.faultbus import Delay, FaultBus
from cangrip.dbc.remote import start_remote_server
from cangrip.dbc.transport import make_bus, parse_bus_spec
from cangrip.dbc.virtual import ChannelBus, open_channels

pytestmark = pytest.mark.usefixtures("no_leaks")


def frame(i: int, arb: int = 0x100, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb, data=i.to_bytes(4, "little"), is_extended_id=extended)


def index(msg: can.Message) -> int:
    return int.from_bytes(msg.data, "little")


# ---------------------------------------------------------------------------------------- make_bus


@pytest.mark.parametrize(
    "spec",
    [
        "",
        "virtual:",
        "virtual:a b",
        "udp_multicast:239.0.0.1",
        "socketcan",
        "socketcan:",
        "socketcan:name_longer_than_15",
        "remote:http://127.0.0.1:54701",
        "remote:ws://127.0.0.1",
        "remote:ws://127.0.0.1:99999",
        "remote:ws://10.0.0.1:54701",
        "remote:ws://example.com:54701",
    ],
)
def test_bad_spec_raises_one_line_value_error_naming_it(spec: str) -> None:
    with pytest.raises(ValueError) as info:
        make_bus(spec)
    text = str(info.value)
    assert repr(spec) in text and "\n" not in text


def test_specs_map_to_python_can_interfaces() -> None:
    assert parse_bus_spec("socketcan:vcan0") == {"interface": "socketcan", "channel": "vcan0"}
    assert parse_bus_spec("remote:ws://127.0.0.1:54701")["interface"] == "remote"
    assert parse_bus_spec("remote:ws://localhost:54701/")["channel"] == "ws://localhost:54701/"
    assert parse_bus_spec("virtual")["channel"] == parse_bus_spec("virtual:cangrip")["channel"]


def test_virtual_bus_does_not_receive_its_own_frames(vchannel: str) -> None:
    a, b = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    try:
        assert isinstance(a, ChannelBus) and not isinstance(a, VirtualBus)
        a.send(frame(7))
        got = b.recv(timeout=1.0)
        assert got is not None and index(got) == 7
        assert a.recv(timeout=0.0) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_remote_without_server_is_a_can_error() -> None:
    handle = start_remote_server(0, "virtual:probe")
    port = handle.port
    handle.stop()  # the port is now free: nobody listens
    with pytest.raises(can.CanError, match="cannot open"):
        make_bus(f"remote:ws://127.0.0.1:{port}/")


def test_remote_server_on_a_busy_port_names_the_port() -> None:
    with start_remote_server(0, "virtual:busy") as handle, pytest.raises(OSError, match=f":{handle.port}: "):
        start_remote_server(handle.port, "virtual:busy")


# ---------------------------------------------------------------------------------------- AsyncBus


async def test_doorbell_alone_delivers_every_frame_in_order(vchannel: str) -> None:
    # no poll: only the doorbell rung by the sender can deliver
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as a,
        AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as b,
    ):
        assert a.mode == b.mode == "doorbell"
        for i in range(100):
            assert await a.send(frame(i))
        got = [await b.recv(1.0) for _ in range(100)]
        assert [index(m) for m in got if m is not None] == list(range(100))
        assert b.stats.doorbells == 100 and b.stats.received == 100
        assert a.stats.sent == 100 and a.pending() == 0


async def test_several_buses_on_one_channel_each_get_the_others_frames(vchannel: str) -> None:
    buses = [AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) for _ in range(3)]
    try:
        for k, ab in enumerate(buses):
            await ab.send(frame(k, arb=0x200 + k))
        for k, ab in enumerate(buses):
            got = {m.arbitration_id for m in [ab.recv_nowait(), ab.recv_nowait(), ab.recv_nowait()] if m}
            assert got == {0x200 + j for j in range(3) if j != k}
    finally:
        for ab in buses:
            await ab.aclose()


async def test_frames_from_a_raw_bus_and_a_thread_ring_the_reader_without_a_poll(vchannel: str) -> None:
    raw = make_bus(f"virtual:{vchannel}")
    try:
        async with AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as ab:
            raw.send(frame(1))  # this thread: drained inside the send
            assert ab.pending() == 1
            t = threading.Thread(target=lambda: raw.send(frame(2)))  # another thread: via the loop
            t.start()
            t.join()
            first, second = await ab.recv(2.0), await ab.recv(2.0)
            assert first is not None and second is not None
            assert [index(first), index(second)] == [1, 2]
            assert ab.stats.doorbells == 2
    finally:
        raw.shutdown()


async def test_python_cans_own_virtual_bus_still_works_under_asyncbus(vchannel: str) -> None:
    """python-can's VirtualBus (no wake-up hook): peers rung by an AsyncBus sender, a raw sender by the
    poll, and its own filters applied to every waiting frame (not only up to the first rejected one)."""
    raw = VirtualBus(channel=vchannel)
    try:
        async with (
            AsyncBus(VirtualBus(channel=vchannel), poll_interval_s=None) as tx,
            AsyncBus(VirtualBus(channel=vchannel, can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}]),
                     poll_interval_s=0.001) as rx,
        ):
            assert tx.mode == rx.mode == "doorbell"
            for i, arb in enumerate([0x100, 0x101, 0x102, 0x101]):
                await tx.send(frame(i, arb))
            assert [index(m) for m in [rx.recv_nowait(), rx.recv_nowait()] if m] == [1, 3]
            raw.send(frame(7, 0x101))
            got = await rx.recv(2.0)
            assert got is not None and index(got) == 7
    finally:
        raw.shutdown()


async def test_async_iteration_ends_when_closed(vchannel: str) -> None:
    tx = AsyncBus(make_bus(f"virtual:{vchannel}"))
    rx = AsyncBus(make_bus(f"virtual:{vchannel}"))
    seen: list[int] = []

    async def reader() -> None:
        async for msg in rx:
            seen.append(index(msg))
            if len(seen) == 5:
                await rx.aclose()

    task = asyncio.create_task(reader())
    for i in range(5):
        await tx.send(frame(i))
    await asyncio.wait_for(task, 5.0)
    assert seen == [0, 1, 2, 3, 4]
    await tx.aclose()


async def test_recv_timeout_returns_none(vchannel: str) -> None:
    async with AsyncBus(make_bus(f"virtual:{vchannel}")) as ab:
        assert await ab.recv(0.02) is None
        assert await ab.recv(0) is None
        assert ab.recv_nowait() is None


async def test_cancelled_recv_loses_no_frame(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
        AsyncBus(make_bus(f"virtual:{vchannel}")) as rx,
    ):
        waiting = asyncio.create_task(rx.recv(None))
        await asyncio.sleep(0)
        waiting.cancel()
        await tx.send(frame(42))  # arrives while the cancellation is being delivered
        with pytest.raises(asyncio.CancelledError):
            await waiting
        got = await rx.recv(1.0)
        assert got is not None and index(got) == 42


async def test_recv_under_repeated_wait_for_cancellation_keeps_all_frames_in_order(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
        AsyncBus(make_bus(f"virtual:{vchannel}")) as rx,
    ):
        async def producer() -> None:
            for i in range(300):
                await tx.send(frame(i))
                if i % 7 == 0:
                    await asyncio.sleep(0.0005)

        prod = asyncio.create_task(producer())
        got: list[int] = []
        while len(got) < 300:
            try:
                msg = await asyncio.wait_for(rx.recv(None), 0.0003)
            except TimeoutError:
                continue
            assert msg is not None
            got.append(index(msg))
        await prod
        assert got == list(range(300))


async def test_two_readers_share_frames_without_duplicates(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
        AsyncBus(make_bus(f"virtual:{vchannel}")) as rx,
    ):
        got: list[int] = []

        async def reader() -> None:
            while (m := await rx.recv(0.2)) is not None:
                got.append(index(m))
                await asyncio.sleep(0)

        readers = [asyncio.create_task(reader()) for _ in range(2)]
        await asyncio.sleep(0)
        for i in range(50):
            await tx.send(frame(i))
            if i % 5 == 0:
                await asyncio.sleep(0)
        await asyncio.gather(*readers)
        assert sorted(got) == list(range(50))


@pytest.mark.parametrize(
    ("policy", "kept"), [("drop-oldest", list(range(6, 10))), ("drop-newest", list(range(4)))]
)
async def test_overflow_policy_keeps_the_right_frames_and_counts_the_rest(
    vchannel: str, policy: str, kept: list[int]
) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
        AsyncBus(make_bus(f"virtual:{vchannel}"), rx_queue_size=4, overflow=policy) as rx,  # type: ignore[arg-type]
    ):
        for i in range(10):
            await tx.send(frame(i))
        assert rx.stats.rx_overflow == 6 and rx.pending() == 4 and rx.stats.rx_max_depth == 4
        assert [index(m) for m in [rx.recv_nowait() for _ in range(4)] if m] == kept
        assert rx.recv_nowait() is None


async def test_a_reader_that_never_reads_does_not_stall_the_sender(vchannel: str) -> None:
    # python-can's own bounded queue blocks a sender with timeout=None; AsyncBus sends with timeout 0
    stalled = make_bus(f"virtual:{vchannel}", rx_queue_size=1)
    try:
        async with (
            AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
            AsyncBus(make_bus(f"virtual:{vchannel}"), rx_queue_size=2) as slow_async,
            AsyncBus(make_bus(f"virtual:{vchannel}")) as rx,
        ):
            results = await asyncio.wait_for(asyncio.gather(*[tx.send(frame(i)) for i in range(20)]), 5.0)
            assert results == [True] + [False] * 19  # the raw bus's one-slot queue is full after frame 0
            assert tx.stats.send_failed == 19
            assert [index(m) for m in [rx.recv_nowait() for _ in range(20)] if m] == list(range(20))
            assert slow_async.stats.rx_overflow == 18
    finally:
        stalled.shutdown()


async def test_close_shuts_the_bus_wakes_readers_and_refuses_use(vchannel: str) -> None:
    ab = AsyncBus(make_bus(f"virtual:{vchannel}"))
    peer = AsyncBus(make_bus(f"virtual:{vchannel}"))
    waiter = asyncio.create_task(ab.recv(None))
    await asyncio.sleep(0)
    await peer.send(frame(1))
    await peer.send(frame(2))
    await ab.aclose()
    first = await waiter
    assert first is not None and index(first) == 1
    second = await ab.recv(1.0)  # still queued after close
    assert second is not None and index(second) == 2
    with pytest.raises(TransportClosed):
        await ab.recv(1.0)
    with pytest.raises(TransportClosed):
        await ab.send(frame(3))
    await ab.aclose()  # idempotent
    await peer.aclose()
    assert vchannel not in open_channels()


async def test_pending_reader_gets_transport_closed(vchannel: str) -> None:
    ab = AsyncBus(make_bus(f"virtual:{vchannel}"))
    waiter = asyncio.create_task(ab.recv(None))
    await asyncio.sleep(0)
    await ab.aclose()
    with pytest.raises(TransportClosed):
        await waiter


async def test_failing_bus_is_counted_not_raised(vchannel: str) -> None:
    raw = make_bus(f"virtual:{vchannel}")
    ab = AsyncBus(raw, poll_interval_s=0.001)
    raw.shutdown()  # behind the AsyncBus's back: every recv now raises CanOperationError
    assert ab.recv_nowait() is None  # drains, which meets the error
    assert ab.stats.recv_errors >= 1 and "CanOperationError" in ab.stats.last_error
    assert await ab.send(frame(1)) is False and ab.stats.send_failed == 1
    await ab.aclose()


async def test_thread_mode_delivers_and_its_thread_ends(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}"), mode="thread") as rx,
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
    ):
        # this bus' own reader (another test's bus in this worker may have one of the same name)
        (reader,) = [t for t in threading.enumerate() if t is rx._thread]
        assert reader.name == "asyncbus-reader" and reader.is_alive()
        for i in range(20):
            await tx.send(frame(i))
        got = [await rx.recv(2.0) for _ in range(20)]
        assert [index(m) for m in got if m is not None] == list(range(20))
    assert not reader.is_alive() and reader not in threading.enumerate()


async def test_doorbell_across_event_loops_in_two_threads(vchannel: str) -> None:
    received: list[int] = []
    ready = threading.Event()

    def other_loop() -> None:
        async def main() -> None:
            async with AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as rx:
                ready.set()
                while len(received) < 10:
                    m = await rx.recv(2.0)
                    if m is None:
                        return
                    received.append(index(m))

        asyncio.run(main())

    t = threading.Thread(target=other_loop)
    t.start()
    for _ in range(5000):
        if ready.is_set():
            break
        await asyncio.sleep(0.001)
    async with AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as tx:
        for i in range(10):
            await tx.send(frame(i))
        for _ in range(5000):
            if not t.is_alive():
                break
            await asyncio.sleep(0.001)
    t.join()
    assert received == list(range(10))


async def test_faultbus_frames_released_by_time_reach_an_async_reader(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}")) as tx,
        AsyncBus(FaultBus(make_bus(f"virtual:{vchannel}"), [Delay(at={0}, seconds=0.01, direction="recv")]),
                 poll_interval_s=0.002) as rx,
    ):
        await tx.send(frame(0))
        await tx.send(frame(1))
        first, second = await rx.recv(2.0), await rx.recv(2.0)
        assert first is not None and second is not None
        assert [index(first), index(second)] == [1, 0]  # frame 0 was held back


# ---------------------------------------------------------------------------------------- remote


async def test_two_remote_clients_exchange_frames_through_a_loopback_server() -> None:
    handle = start_remote_server(0, "virtual:remote-test")
    try:
        assert handle.url.startswith("ws://127.0.0.1:")
        async with AsyncBus(make_bus(handle.spec)) as c1, AsyncBus(make_bus(handle.spec)) as c2:
            assert c1.mode == "thread"
            assert await c1.send(frame(1, arb=0x123))
            assert await c2.send(frame(2, arb=0x1ABCDEF0, extended=True))
            m2 = await c2.recv(5.0)
            m1 = await c1.recv(5.0)
            assert m2 is not None and m1 is not None
            assert (m2.arbitration_id, index(m2), m2.is_extended_id) == (0x123, 1, False)
            assert (m1.arbitration_id, index(m1), m1.is_extended_id) == (0x1ABCDEF0, 2, True)
            assert await c1.recv(0.05) is None  # a client does not get its own frame back
    finally:
        handle.stop()


async def test_a_reader_cancelled_after_being_woken_passes_the_frame_on(vchannel: str) -> None:
    async with (
        AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as tx,
        AsyncBus(make_bus(f"virtual:{vchannel}"), poll_interval_s=None) as rx,
    ):
        first = asyncio.create_task(rx.recv(None))
        second = asyncio.create_task(rx.recv(None))
        await asyncio.sleep(0)  # both wait, first in line
        await tx.send(frame(5))  # wakes the first reader only
        first.cancel()  # ... which is cancelled before it runs
        got = await asyncio.wait_for(second, 2.0)
        assert got is not None and index(got) == 5
        with pytest.raises(asyncio.CancelledError):
            await first


async def test_timed_out_receives_leave_no_waiters_behind(vchannel: str) -> None:
    async with AsyncBus(make_bus(f"virtual:{vchannel}")) as rx:
        for _ in range(20):
            assert await rx.recv(0.0005) is None
        assert len(rx._waiters) == 0


async def test_clients_close_cleanly_after_the_server_is_gone() -> None:
    handle = start_remote_server(0, "virtual:remote-gone")
    c1 = AsyncBus(make_bus(handle.spec))
    c2 = AsyncBus(make_bus(handle.spec))
    assert await c1.send(frame(1))
    assert await c2.recv(5.0) is not None
    handle.stop()
    await c1.aclose()  # python-can-remote's own shutdown raises OSError here; ours must not
    await c2.aclose()
    assert c1.bus._is_shutdown and c2.bus._is_shutdown


# ---------------------------------------------------------------------------------------- ChannelBus

FILTER_SETS = [
    # exact standard ids (the nodes' filters: the fast path)
    [{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x245, "can_mask": 0x7FF, "extended": False}],
    # masks, an extended filter and one without "extended" (python-can's general rule)
    [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}, {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00,
                                                              "extended": True}, {"can_id": 0x045, "can_mask": 0x0FF}],
]


def mixed_frames() -> list[can.Message]:
    ids = [(0x101, False), (0x102, False), (0x10F, False), (0x245, False), (0x045, False), (0x145, False),
           (0x101, True), (0x1ABCDE17, True), (0x1ABCDF17, True), (0x245, True), (0x7FF, False)]
    return [frame(i, arb, ext) for i in range(3) for arb, ext in ids]


def drain_all(bus: can.BusABC) -> list[tuple[int, bool, bytes]]:
    """Every frame the bus lets through now (a python-can VirtualBus's recv(0) returns None at a frame its
    filters reject, with more queued: its queue says when it is empty)."""
    out = []
    while (m := bus.recv(0.0)) is not None or (isinstance(bus, VirtualBus) and bus.queue.qsize()):
        if m is not None:
            out.append((m.arbitration_id, m.is_extended_id, bytes(m.data)))
    return out


@pytest.mark.parametrize("filters", FILTER_SETS)
def test_channel_bus_gets_what_python_cans_own_filter_lets_through_and_queues_nothing_else(
        vchannel: str, filters: list) -> None:
    tx = make_bus(f"virtual:{vchannel}")
    filtered = make_bus(f"virtual:{vchannel}", can_filters=filters)
    # the truth: python-can's VirtualBus world (its own registry), which copies every frame, filters in recv
    truth_tx, truth = VirtualBus(channel=vchannel), VirtualBus(channel=vchannel, can_filters=filters)
    try:
        frames = mixed_frames()
        for m in frames:
            tx.send(m)
            truth_tx.send(m)
        assert truth.queue.qsize() == len(frames)
        want = drain_all(truth)
        assert 0 < len(want) < len(frames)
        assert isinstance(filtered, ChannelBus)
        assert filtered.pending() == len(want)  # the rejected frames were never copied
        assert drain_all(filtered) == want
    finally:
        for b in (tx, filtered, truth_tx, truth):
            b.shutdown()


def test_filters_changed_later_apply_to_later_frames_and_unfiltered_peers_get_everything(vchannel: str) -> None:
    tx = make_bus(f"virtual:{vchannel}")
    rx = make_bus(f"virtual:{vchannel}", can_filters=FILTER_SETS[0])
    peer = make_bus(f"virtual:{vchannel}")
    other_world = VirtualBus(channel=vchannel)  # python-can's registry: never sees the channel
    try:
        tx.send(frame(1, 0x101))
        tx.send(frame(2, 0x102))
        rx.set_filters(None)
        tx.send(frame(3, 0x102))
        assert [index(m) for m in iter(lambda: rx.recv(0.0), None)] == [1, 3]
        assert [index(m) for m in iter(lambda: peer.recv(0.0), None)] == [1, 2, 3]
        rx.set_filters(FILTER_SETS[0])
        peer.send(frame(4, 0x102))
        peer.send(frame(5, 0x101))
        assert drain_all(rx) == [(0x101, False, (5).to_bytes(4, "little"))]
        assert other_world.recv(0.0) is None
    finally:
        for b in (tx, rx, peer, other_world):
            b.shutdown()


def test_recorder_sees_each_frame_once_in_send_order_with_the_receivers_timestamp(vchannel: str) -> None:
    a, b = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    rec_bus = make_bus(f"virtual:{vchannel}")
    listener = make_bus(f"virtual:{vchannel}")
    seen: list[tuple[int, bytes, float]] = []
    try:
        assert isinstance(rec_bus, ChannelBus)
        rec_bus.start_recording(lambda m, ts: seen.append((m.arbitration_id, bytes(m.data), ts)))
        sent = [frame(i, 0x100 + i) for i in range(6)]
        for i, m in enumerate(sent):
            (a if i % 2 else b).send(m)
        rec_bus.stop_recording()
        a.send(frame(9))
        got = [(m.arbitration_id, bytes(m.data), m.timestamp) for m in iter(lambda: listener.recv(0.0), None)]
        assert [(s, d) for s, d, _ in seen] == [(m.arbitration_id, bytes(m.data)) for m in sent]
        assert seen == got[:6] and len(got) == 7
        assert rec_bus.pending() == 0  # a recorder takes no copies
        with pytest.raises(TypeError):
            rec_bus.start_recording(None)  # type: ignore[arg-type]
    finally:
        for bus in (a, b, rec_bus, listener):
            bus.shutdown()


@pytest.mark.parametrize("payload", [bytearray(b"\x01\x02\x03"), b"\x01\x02\x03"])
def test_channel_bus_copies_are_python_cans_copies(vchannel: str, payload: bytes) -> None:
    """Every slot of a receiver's copy equals the copy python-can's VirtualBus makes of the same frame
    (both senders keep the frame's timestamp), and each copy owns its payload."""
    tx = make_bus(f"virtual:{vchannel}", preserve_timestamps=True)
    rx = make_bus(f"virtual:{vchannel}")
    plain_tx, plain = VirtualBus(channel=vchannel, preserve_timestamps=True), VirtualBus(channel=vchannel)
    try:
        for msg in (can.Message(arbitration_id=0x123, data=payload, is_extended_id=False, timestamp=12.5),
                    can.Message(arbitration_id=0x1ABCDE, data=b"\xff" * 12, is_fd=True, bitrate_switch=True),
                    can.Message(arbitration_id=0x55, is_remote_frame=True, dlc=4, is_extended_id=False)):
            msg.data = payload if msg.arbitration_id == 0x123 else msg.data  # type: ignore[assignment]
            tx.send(msg)
            plain_tx.send(msg)
            got, want = rx.recv(0.0), plain.recv(0.0)
            assert got is not None and want is not None
            for slot in can.Message.__slots__:
                assert getattr(got, slot) == getattr(want, slot), slot
            assert type(got.data) is bytearray and got.data is not want.data and got.data is not msg.data
    finally:
        for b in (tx, rx, plain_tx, plain):
            b.shutdown()


def test_notify_hook_runs_once_per_frame_queued_for_the_bus(vchannel: str) -> None:
    tx = make_bus(f"virtual:{vchannel}")
    rx = make_bus(f"virtual:{vchannel}", can_filters=FILTER_SETS[0])
    assert isinstance(rx, ChannelBus)
    calls: list[int] = []
    try:
        rx.set_notify(lambda: calls.append(rx.pending()))
        for arb in (0x101, 0x102, 0x245, 0x300):
            tx.send(frame(0, arb))
        assert calls == [1, 2]  # the accepted frames, each announced once it is queued
        assert [m.arbitration_id for m in rx.recv_batch()] == [0x101, 0x245] and rx.recv_batch() == []
        rx.set_notify(None)
        tx.send(frame(1, 0x101))
        assert calls == [1, 2] and rx.pending() == 1
        with pytest.raises(TypeError):
            rx.set_notify(3)  # type: ignore[arg-type]
    finally:
        tx.shutdown()
        rx.shutdown()


def test_sink_takes_this_threads_frames_directly_and_keeps_each_senders_order(vchannel: str) -> None:
    """A sink gets the filtered copies of this thread's sends (nothing queued, no notify); another thread's
    frames are queued and announced, and while they wait, this thread's frames queue behind them."""
    tx = make_bus(f"virtual:{vchannel}")
    rx = make_bus(f"virtual:{vchannel}", can_filters=FILTER_SETS[0])
    assert isinstance(rx, ChannelBus)
    sunk: list[can.Message] = []
    calls: list[int] = []
    try:
        rx.set_notify(lambda: calls.append(rx.pending()))
        rx.set_sink(sunk.append)
        for arb in (0x101, 0x102, 0x245):
            tx.send(frame(7, arb))
        assert [m.arbitration_id for m in sunk] == [0x101, 0x245] and rx.pending() == 0 and calls == []
        assert all(m.is_rx and m.channel == vchannel and m.data == frame(7).data for m in sunk)
        t = threading.Thread(target=lambda: tx.send(frame(8, 0x101)))
        t.start()
        t.join()
        assert rx.pending() == 1 and calls == [1] and len(sunk) == 2  # another thread: queued
        tx.send(frame(9, 0x101))  # this thread, but an older frame waits: behind it in the queue
        assert [index(m) for m in rx.recv_batch()] == [8, 9] and len(sunk) == 2
        rx.set_sink(None)
        tx.send(frame(10, 0x101))
        assert rx.pending() == 1 and len(sunk) == 2
        with pytest.raises(TypeError):
            rx.set_sink(3)  # type: ignore[arg-type]
    finally:
        tx.shutdown()
        rx.shutdown()
    bounded = make_bus(f"virtual:{vchannel}b", rx_queue_size=4)
    try:
        with pytest.raises(ValueError, match="bounded queue"):
            bounded.set_sink(sunk.append)  # type: ignore[attr-defined]
    finally:
        bounded.shutdown()


def test_routes_follow_filter_changes_new_buses_and_recorders(vchannel: str) -> None:
    """The channel's per-id routes are rebuilt on every change: after a first send of an id fixed its
    route, a filter change, a bus that joins, a recorder that starts and a bus that leaves all apply to the
    next send of that id (each receiver's queue is the truth)."""
    tx = make_bus(f"virtual:{vchannel}")
    a = make_bus(f"virtual:{vchannel}", can_filters=FILTER_SETS[0])  # takes 0x101, 0x245
    b = make_bus(f"virtual:{vchannel}")
    assert isinstance(a, ChannelBus) and isinstance(b, ChannelBus)
    late: ChannelBus | None = None
    try:
        tx.send(frame(0, 0x101))
        assert (a.pending(), b.pending()) == (1, 1)
        a.set_filters([{"can_id": 0x300, "can_mask": 0x7FF, "extended": False}])
        tx.send(frame(1, 0x101))
        assert (a.pending(), b.pending()) == (1, 2)  # a no longer takes 0x101
        late = ChannelBus(vchannel)  # joins after the route was fixed
        tx.send(frame(2, 0x101))
        assert (a.pending(), b.pending(), late.pending()) == (1, 3, 1)
        seen: list[int] = []
        b.start_recording(lambda m, _t: seen.append(index(m)))
        tx.send(frame(3, 0x101))
        assert (b.pending(), late.pending(), seen) == (3, 2, [3])  # a recorder gets no copy
        late.shutdown()
        tx.send(frame(4, 0x101))
        assert seen == [3, 4] and late.pending() == 0
        a.set_filters(None)  # takes everything again
        tx.send(frame(5, 0x101))
        assert a.pending() == 2
    finally:
        for bus in (tx, a, b, late):
            if bus is not None:
                bus.shutdown()


def test_blocking_recv_is_woken_by_a_send_from_another_thread(vchannel: str) -> None:
    rx = make_bus(f"virtual:{vchannel}")
    tx = make_bus(f"virtual:{vchannel}")
    started = threading.Event()

    def later() -> None:
        started.wait(5.0)
        tx.send(frame(5))

    t = threading.Thread(target=later)
    t.start()
    try:
        started.set()
        got = rx.recv(timeout=10.0)
        assert got is not None and index(got) == 5 and got.is_rx and got.channel == vchannel
    finally:
        t.join()
        rx.shutdown()
        tx.shutdown()


def test_bounded_queue_refuses_at_once_with_timeout_0_and_waits_for_room_otherwise(vchannel: str) -> None:
    small = make_bus(f"virtual:{vchannel}", rx_queue_size=1)
    other = make_bus(f"virtual:{vchannel}")
    tx = make_bus(f"virtual:{vchannel}")
    try:
        tx.send(frame(0), timeout=0)
        with pytest.raises(can.CanOperationError, match="one or more recipients"):
            tx.send(frame(1), timeout=0)  # small is full; other still got it
        assert [index(m) for m in iter(lambda: other.recv(0.0), None)] == [0, 1]
        t = threading.Thread(target=lambda: tx.send(frame(2), timeout=30.0))  # waits for small to have room
        t.start()
        first = small.recv(5.0)
        t.join()
        second = small.recv(5.0)
        assert first is not None and second is not None and [index(first), index(second)] == [0, 2]
        with pytest.raises(ValueError, match="rx_queue_size"):
            ChannelBus(vchannel, rx_queue_size=-1)
    finally:
        for b in (small, other, tx):
            b.shutdown()


def test_shut_down_bus_refuses_use_and_the_last_one_ends_the_channel(vchannel: str) -> None:
    a, b = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    assert vchannel in open_channels() and a.state is can.BusState.ACTIVE
    a.shutdown()
    a.shutdown()  # idempotent
    with pytest.raises(can.CanOperationError):
        a.recv(0.0)
    with pytest.raises(can.CanOperationError):
        a.send(frame(0))
    assert vchannel in open_channels()
    b.shutdown()
    assert vchannel not in open_channels()
