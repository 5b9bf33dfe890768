"""Transport timings: one-way latency and throughput of AsyncBus (doorbell) vs python-can Notifier + asyncio.

Run: ``.venv/bin/python benchmarks/bench_transport.py [--n 2000]``. Every row is measured in the same run
on python-can virtual buses in one process; latency is half the round trip of a ping-pong between two
asyncio tasks (each hop: send on one bus, wake the reader of the other), so a lockstep tick of k hand-overs
costs about k times the one-way figure.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.faultbus import BitFlip, Drop, Duplicate, FaultBus
from cangrip.dbc.transport import make_bus

Send = Callable[[can.Message], Awaitable[object]]
Recv = Callable[[], Awaitable[can.Message | None]]


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100, data=i.to_bytes(8, "little"), is_extended_id=False)


async def _pingpong(send_a: Send, recv_a: Recv, send_b: Send, recv_b: Recv, n: int) -> list[float]:
    """Round-trip times (s) of n ping-pongs."""

    async def echo() -> None:
        for _ in range(n):
            m = await recv_b()
            assert m is not None
            await send_b(m)

    task = asyncio.create_task(echo())
    rtts = []
    for i in range(n):
        t0 = time.perf_counter()
        await send_a(_frame(i))
        m = await recv_a()
        rtts.append(time.perf_counter() - t0)
        assert m is not None and int.from_bytes(m.data, "little") == i
    await task
    return rtts


async def _throughput(send: Send, recv: Callable[[float], Awaitable[can.Message | None]],
                      n: int) -> tuple[float, int]:
    """(frames received per second, frames received) of n frames sent from one task to another.

    The sender yields to the loop every 64 frames; the receiver stops 0.2 s after the last frame.
    """
    got = 0

    async def consume() -> None:
        nonlocal got
        while got < n and await recv(0.2) is not None:
            got += 1

    task = asyncio.create_task(consume())
    t0 = time.perf_counter()
    for i in range(n):
        await send(_frame(i))
        if i % 64 == 63:
            await asyncio.sleep(0)
    await task
    elapsed = time.perf_counter() - t0 - (0.2 if got < n else 0.0)
    return got / elapsed, got


async def bench_asyncbus(ch: str, n: int, **kw: object) -> tuple[list[float], tuple[float, int]]:
    async with (
        AsyncBus(make_bus(f"virtual:{ch}"), **kw) as a,  # type: ignore[arg-type]
        AsyncBus(make_bus(f"virtual:{ch}"), **kw) as b,  # type: ignore[arg-type]
    ):
        rtts = await _pingpong(a.send, lambda: a.recv(5.0), b.send, lambda: b.recv(5.0), n)
        rate = await _throughput(a.send, b.recv, 10 * n)
    return rtts, rate


async def bench_notifier(ch: str, n: int) -> tuple[list[float], tuple[float, int]]:
    loop = asyncio.get_running_loop()
    bus_a, bus_b = make_bus(f"virtual:{ch}"), make_bus(f"virtual:{ch}")
    ra, rb = can.AsyncBufferedReader(), can.AsyncBufferedReader()
    na = can.Notifier(bus_a, [ra], timeout=0.1, loop=loop)
    nb = can.Notifier(bus_b, [rb], timeout=0.1, loop=loop)

    async def send_a(m: can.Message) -> None:
        bus_a.send(m)

    async def send_b(m: can.Message) -> None:
        bus_b.send(m)

    try:
        rtts = await _pingpong(send_a, ra.get_message, send_b, rb.get_message, n)
        async def recv_b(timeout_s: float) -> can.Message | None:
            try:
                return await asyncio.wait_for(rb.get_message(), timeout_s)
            except TimeoutError:
                return None

        rate = await _throughput(send_a, recv_b, 10 * n)
    finally:
        na.stop()
        nb.stop()
        bus_a.shutdown()
        bus_b.shutdown()
    return rtts, rate


class _Endpoint:
    """send/recv of one node, over an AsyncBus or over a raw bus + Notifier + AsyncBufferedReader."""

    def __init__(self, send: Send, recv: Recv) -> None:
        self.send, self.recv = send, recv


async def _lockstep(plant: _Endpoint, mcus: list[_Endpoint], ticks: int) -> list[float]:
    """Durations (s) of lockstep ticks: the plant sends SYNC, every MCU answers, the plant has all answers."""
    sync_id, act_id = 0x080, 0x200

    async def mcu(k: int, ep: _Endpoint) -> None:
        for _ in range(ticks):
            while True:
                m = await ep.recv()
                if m is not None and m.arbitration_id == sync_id:
                    break
            await ep.send(can.Message(arbitration_id=act_id + k, data=m.data, is_extended_id=False))

    tasks = [asyncio.create_task(mcu(k, ep)) for k, ep in enumerate(mcus)]
    await asyncio.sleep(0)
    out = []
    for t in range(ticks):
        t0 = time.perf_counter()
        sync = can.Message(arbitration_id=sync_id, data=t.to_bytes(4, "little"), is_extended_id=False)
        await plant.send(sync)
        pending = set(range(len(mcus)))
        while pending:
            m = await plant.recv()
            assert m is not None
            if m.arbitration_id >= act_id and int.from_bytes(m.data, "little") == t:
                pending.discard(m.arbitration_id - act_id)
        out.append(time.perf_counter() - t0)
    await asyncio.gather(*tasks)
    return out


async def bench_lockstep_asyncbus(ch: str, ticks: int, n_mcu: int = 3) -> list[float]:
    buses = [AsyncBus(make_bus(f"virtual:{ch}"), poll_interval_s=0.002) for _ in range(n_mcu + 1)]
    try:
        eps = [_Endpoint(b.send, lambda b=b: b.recv(5.0)) for b in buses]  # type: ignore[misc]
        return await _lockstep(eps[0], eps[1:], ticks)
    finally:
        for b in buses:
            await b.aclose()


async def bench_lockstep_notifier(ch: str, ticks: int, n_mcu: int = 3) -> list[float]:
    loop = asyncio.get_running_loop()
    buses = [make_bus(f"virtual:{ch}") for _ in range(n_mcu + 1)]
    readers = [can.AsyncBufferedReader() for _ in buses]
    notifiers = [can.Notifier(b, [r], timeout=0.1, loop=loop) for b, r in zip(buses, readers, strict=True)]

    def endpoint(bus: can.BusABC, reader: can.AsyncBufferedReader) -> _Endpoint:
        async def send(m: can.Message) -> None:
            bus.send(m)

        return _Endpoint(send, reader.get_message)

    try:
        eps = [endpoint(b, r) for b, r in zip(buses, readers, strict=True)]
        return await _lockstep(eps[0], eps[1:], ticks)
    finally:
        for nt in notifiers:
            nt.stop()
        for b in buses:
            b.shutdown()


def bench_sync(ch: str, n: int) -> float:
    """Plain python-can send + recv in one thread (no asyncio): the floor, s per frame."""
    a, b = make_bus(f"virtual:{ch}"), make_bus(f"virtual:{ch}")
    try:
        t0 = time.perf_counter()
        for i in range(n):
            a.send(_frame(i))
            b.recv(0)
        return (time.perf_counter() - t0) / n
    finally:
        a.shutdown()
        b.shutdown()


async def bench_stalled(ch: str, n: int, stalled: bool) -> tuple[list[float], int]:
    """Duration (s) of each of n sends while a second receiver never reads (or reads), and its overflow."""
    async with (
        AsyncBus(make_bus(f"virtual:{ch}")) as tx,
        AsyncBus(make_bus(f"virtual:{ch}"), rx_queue_size=16) as peer,
    ):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            await tx.send(_frame(i))
            times.append(time.perf_counter() - t0)
            if not stalled:
                while peer.recv_nowait() is not None:
                    pass
            if i % 64 == 63:
                await asyncio.sleep(0)
        return times, peer.stats.rx_overflow


def bench_faultbus(ch: str, n: int) -> tuple[float, float]:
    """Send cost (s per frame) of a raw virtual bus and of a FaultBus with three rules over it."""
    rx = make_bus(f"virtual:{ch}")
    raw = make_bus(f"virtual:{ch}")
    fb = FaultBus(make_bus(f"virtual:{ch}"), [Drop(p=0.01), Duplicate(p=0.01), BitFlip(p=0.01)], seed=1)
    try:
        out = []
        for bus in (raw, fb):
            t0 = time.perf_counter()
            for i in range(n):
                bus.send(_frame(i))
            out.append((time.perf_counter() - t0) / n)
            while rx.recv(0) is not None:
                pass
        return out[0], out[1]
    finally:
        for b in (rx, raw, fb):
            b.shutdown()


def _row(name: str, rtts: list[float], rate: tuple[float, int], sent: int) -> str:
    one_way = [r / 2 * 1e6 for r in rtts]
    q = statistics.quantiles(one_way, n=100)
    return (f"| {name:<41} | {statistics.median(one_way):9.1f} | {q[98]:8.1f} | {rate[0]:10.0f} | "
            f"{sent - rate[1]:5d} |")


async def main(n: int) -> None:
    print(f"python-can {can.__version__}, {n} ping-pongs per row, {10 * n} frames for throughput")
    print(f"| {'path (one-way latency)':<41} | median us | p99 us   | frames/s   | lost  |")
    print("|---|---|---|---|---|")
    rows = [
        ("AsyncBus doorbell, poll 2 ms", bench_asyncbus("b1", n)),
        ("AsyncBus doorbell, no poll", bench_asyncbus("b2", n, poll_interval_s=None)),
        ("python-can Notifier + AsyncBufferedReader", bench_notifier("b3", n)),
        ("AsyncBus reader thread (remote's path)", bench_asyncbus("b4", n, mode="thread")),
    ]
    for name, coro in rows:
        rtts, rate = await coro
        print(_row(name, rtts, rate, 10 * n))
    print()
    print(f"| {'lockstep tick: plant SYNC -> 3 MCUs -> plant':<46} | median us | p99 us  | ticks/s |")
    print("|---|---|---|---|")
    for name, ticks_coro in (("AsyncBus doorbell", bench_lockstep_asyncbus("l1", n)),
                             ("python-can Notifier + AsyncBufferedReader", bench_lockstep_notifier("l2", n))):
        tick = [t * 1e6 for t in await ticks_coro]
        q = statistics.quantiles(tick, n=100)
        med = statistics.median(tick)
        print(f"| {name:<46} | {med:9.1f} | {q[98]:7.0f} | {1e6 / statistics.mean(tick):7.0f} |")
    print()
    sync_s = bench_sync("b5", 10 * n)
    floor = "plain send+recv, one thread (floor)"
    print(f"| {floor:<41} | {sync_s * 1e6:9.1f} |          | {1 / sync_s:10.0f} |       |")
    print()
    period_s = 0.004
    print(f"| {'sender (4 ms plant period)':<38} | median us | p99.9 us | max us | sends > period | lost |")
    print("|---|---|---|---|---|---|")
    for name, stalled in (("one receiver never reads", True), ("peer: the receiver reads", False)):
        times, lost = await bench_stalled(f"b6{stalled}", 20 * n, stalled)
        us = sorted(t * 1e6 for t in times)
        over = sum(t > period_s for t in times)
        print(f"| {name:<38} | {statistics.median(us):9.1f} | {us[int(len(us) * 0.999)]:8.1f} | "
              f"{us[-1]:6.0f} | {over:14d} | {lost:4d} |")
    print()
    raw_s, fb_s = bench_faultbus("b7", 10 * n)
    print(f"send cost: raw virtual {raw_s * 1e6:.1f} us/frame, "
          f"FaultBus with 3 rules {fb_s * 1e6:.1f} us/frame")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="ping-pongs per row (default 2000)")
    asyncio.run(main(ap.parse_args().n))
