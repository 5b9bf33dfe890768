"""The asyncio transport: ``AsyncBus`` moves raw
``can.Message`` frames between such a bus and asyncio code without a thread hop per frame where it can:

* ``doorbell`` mode, the project's in-process channel (:class:`cangrip.dbc.virtual.ChannelBus`, also under
  a wrapper such as ``FaultBus``): the AsyncBus sets the bus's wake-up hook (``ChannelBus.set_notify``), so
  every frame queued for it, whoever sent it (another AsyncBus, a raw bus in a test, a thread, a
  ``FaultBus`` releasing a delayed frame), rings it at once: in the sender's call when the sender runs in
  this event loop's thread (no thread hop, no extra loop iteration), else through
  ``loop.call_soon_threadsafe``. The rung AsyncBus drains the bus (``ChannelBus.recv_batch``, or ``recv(0)``
  through a wrapper) into its own bounded queue and wakes its reader. A wrapper that may release frames by
  time is also polled every ``poll_interval_s`` (default 2 ms).
* python-can's own ``VirtualBus`` (no wake-up hook of its own): an AsyncBus that sends on it rings the
  AsyncBuses of the same channel (same ``channel_info``) in this process after the send; frames from other
  senders arrive by the poll.
* ``fd`` mode (socketcan and anything else python-can gives a selectable ``fileno()``): ``loop.add_reader``.
* ``thread`` mode (remote, slcan, serial and other buses without a usable file descriptor): a reader thread
  hands frames over with ``loop.call_soon_threadsafe`` (one thread hop per batch of frames).

Every ``AsyncBus`` has a bounded receive queue; when it is full the policy ``"drop-oldest"`` (default: the
freshest frame is kept, which is what a controller wants) or ``"drop-newest"`` applies, and every dropped
frame is counted in ``stats.rx_overflow``. A reader that stops reading therefore never blocks a sender.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, Self

import can
from can.interfaces.virtual import VirtualBus

from cangrip.dbc.candump import CandumpWriter
from cangrip.dbc.virtual import ChannelBus

__all__ = [
    "AsyncBus",
    "AsyncBusStats",
    "OverflowPolicy",
    "TransportClosed",
    "innermost_bus",
    "record",
]

OverflowPolicy = Literal["drop-oldest", "drop-newest"]
Mode = Literal["auto", "doorbell", "fd", "thread"]


class TransportClosed(can.CanOperationError):
    """An operation on an ``AsyncBus`` that has been closed."""




def innermost_bus(bus: can.BusABC) -> can.BusABC:
    """The real bus under wrappers that expose the wrapped bus as ``.inner`` (e.g. ``FaultBus``)."""
    seen = 0
    while isinstance(getattr(bus, "inner", None), can.BusABC) and seen < 32:
        bus = bus.inner  # type: ignore[attr-defined]
        seen += 1
    return bus


@dataclass
class AsyncBusStats:
    """Counters of one AsyncBus (frames unless said otherwise)."""

    sent: int = 0  #: frames accepted by the bus
    send_failed: int = 0  #: sends that failed or timed out (the frame was not, or not fully, sent)
    received: int = 0  #: frames put into the receive queue
    rx_overflow: int = 0  #: frames dropped by the receive queue's overflow policy
    rx_max_depth: int = 0  #: highest receive queue depth seen
    recv_errors: int = 0  #: exceptions raised by the bus while reading (counted, never propagated)
    doorbells: int = 0  #: wake-ups: frames the channel announced (ChannelBus), or a peer's send (python-can virtual)
    max_send_block_s: float = 0.0  #: longest time one send attempt held the event loop, s (peer drains too)
    last_error: str = ""  #: text of the last send/receive error


# python-can VirtualBus channel_info -> AsyncBuses in doorbell mode on it (copy-on-write tuples, safe to read anywhere)
_doorbells: dict[Any, tuple[AsyncBus, ...]] = {}
_doorbells_lock = threading.Lock()


class AsyncBus:
    """asyncio transport around a python-can bus: ``await send()``, ``await recv()``, ``async for``.

    Create it inside a running event loop. ``aclose()`` (or leaving ``async with``) stops the reader and,
    if ``shutdown_bus`` (default), shuts the wrapped bus down. Safe to cancel: a cancelled ``recv`` loses
    no frame. Frames are ``can.Message`` objects exactly as the bus returns them.

    :param bus: the python-can bus (or a wrapper such as ``FaultBus``) to move frames on.
    :param rx_queue_size: bound of the receive queue, frames.
    :param overflow: ``"drop-oldest"`` or ``"drop-newest"`` when the receive queue is full.
    :param poll_interval_s: period of the fallback poll for wrapped buses that may release frames by time
        and for python-can's own VirtualBus (frames from non-AsyncBus senders); ``None`` disables it. A
        bare ChannelBus is never polled: it announces every frame.
    :param mode: ``"auto"`` (doorbell for the in-process channel, fd for socketcan, thread otherwise) or a
        forced mode.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        rx_queue_size: int = 1024,
        overflow: OverflowPolicy = "drop-oldest",
        poll_interval_s: float | None = 0.002,
        mode: Mode = "auto",
        shutdown_bus: bool = True,
    ) -> None:
        if not isinstance(bus, can.BusABC):
            raise TypeError(f"AsyncBus: bus must be a can.BusABC, got {type(bus).__name__}")
        if rx_queue_size < 1:
            raise ValueError(f"AsyncBus: rx_queue_size must be >= 1, got {rx_queue_size}")
        if overflow not in ("drop-oldest", "drop-newest"):
            raise ValueError(f"AsyncBus: overflow must be 'drop-oldest' or 'drop-newest', got {overflow!r}")
        if poll_interval_s is not None and not poll_interval_s > 0:
            raise ValueError(f"AsyncBus: poll_interval_s must be > 0 or None, got {poll_interval_s}")
        self._loop = asyncio.get_running_loop()
        self.bus = bus
        self._inner = innermost_bus(bus)
        self._wrapped = self._inner is not bus
        #: a bare python-can VirtualBus: send with an immutable payload (see ``_send_frozen``)
        self._frozen_payload = isinstance(bus, VirtualBus)
        #: the bus itself when it is a bare ChannelBus: drained with its recv_batch()
        self._batch_bus: ChannelBus | None = bus if isinstance(bus, ChannelBus) else None
        self._thread_id = threading.get_ident()
        self._draining = False
        self._drain_again = False
        self.rx_queue_size = rx_queue_size
        self.overflow: OverflowPolicy = overflow
        self.poll_interval_s = poll_interval_s
        self._shutdown_bus = shutdown_bus
        self.stats = AsyncBusStats()
        self._rxq: collections.deque[can.Message] = collections.deque()
        self._waiters: collections.deque[asyncio.Future[None]] = collections.deque()
        self._closed = False
        self._poll_handle: asyncio.TimerHandle | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._thread_stop = threading.Event()
        self._channel_key: Any = None  # python-can VirtualBus only: its channel_info, the peers' doorbell key
        self._ring_self = False
        self._notified_bus: ChannelBus | None = None
        self.mode: Mode = self._pick_mode(mode)
        self._start()

    # ---------------------------------------------------------------- setup / teardown

    def _pick_mode(self, mode: Mode) -> Mode:
        if mode not in ("auto", "doorbell", "fd", "thread"):
            raise ValueError(f"AsyncBus: mode must be auto, doorbell, fd or thread, got {mode!r}")
        inner = self._inner
        if mode == "doorbell" and not isinstance(inner, (ChannelBus, VirtualBus)):
            raise ValueError(f"AsyncBus: doorbell mode needs an in-process bus, got {type(inner).__name__}")
        if mode != "auto":
            return mode
        if isinstance(inner, (ChannelBus, VirtualBus)):
            return "doorbell"
        if type(inner).__name__ == "SocketcanBus":
            return "fd"
        return "thread"

    def _start(self) -> None:
        if self.mode == "doorbell":
            inner = self._inner
            if isinstance(inner, ChannelBus):
                inner.set_notify(self._notified)
                self._notified_bus = inner
                if self._batch_bus is not None and not inner.rx_queue_size:
                    inner.set_sink(self._sunk)  # this loop's senders deliver straight into the queue
            else:
                assert isinstance(inner, VirtualBus)
                self._channel_key = inner.channel_info
                self._ring_self = bool(inner.receive_own_messages)
                with _doorbells_lock:
                    _doorbells[self._channel_key] = (*_doorbells.get(self._channel_key, ()), self)
        elif self.mode == "fd":
            self._fd = self.bus.fileno()
            self._loop.add_reader(self._fd, self._drain)
        else:
            self._thread = threading.Thread(target=self._reader_thread, daemon=True, name="asyncbus-reader")
            self._thread.start()
        # in thread mode only the reader thread touches bus.recv (a wrapper need not be thread-safe)
        if self.mode == "thread":
            return
        # a bare ChannelBus announces every frame: no poll; a wrapper may release frames by time, and
        # python-can's VirtualBus announces nothing itself
        if self.poll_interval_s is not None and (self._wrapped or (self.mode == "doorbell"
                                                                   and self._batch_bus is None)):
            self._poll_handle = self._loop.call_later(self.poll_interval_s, self._poll)
        self._drain()

    @property
    def closed(self) -> bool:
        """True once ``aclose()`` has started."""
        return self._closed

    async def aclose(self) -> None:
        """Stop receiving, wake every waiting reader, join the reader thread, shut the bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._poll_handle is not None:
            self._poll_handle.cancel()
            self._poll_handle = None
        if self._notified_bus is not None and self._notified_bus.notify == self._notified:
            self._notified_bus.set_notify(None)  # (unless another AsyncBus took the bus's hook since)
        if self._notified_bus is not None and self._notified_bus.sink == self._sunk:
            self._notified_bus.set_sink(None)
        if self._channel_key is not None:
            with _doorbells_lock:
                rest = tuple(b for b in _doorbells.get(self._channel_key, ()) if b is not self)
                if rest:
                    _doorbells[self._channel_key] = rest
                else:
                    _doorbells.pop(self._channel_key, None)
        if self._fd is not None:
            self._loop.remove_reader(self._fd)
            self._fd = None
        self._wake_all()
        if self._thread is not None:
            self._thread_stop.set()
            while self._thread.is_alive():  # never join() in the loop: the thread wakes within 50 ms
                await asyncio.sleep(0.005)
            self._thread.join()
            self._thread = None
        if self._shutdown_bus:
            try:
                self.bus.shutdown()
            except Exception as exc:  # a bus that fails to close must not break the caller's shutdown
                self.stats.last_error = f"shutdown: {type(exc).__name__}: {exc}"

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    # ---------------------------------------------------------------- sending

    def send_nowait(self, msg: can.Message) -> bool:
        """Try to send once without waiting; True if the bus took the frame, False (counted) if not."""
        if self._closed:
            raise TransportClosed("AsyncBus.send: bus is closed")
        t0 = time.perf_counter()
        try:
            if self._frozen_payload and type(msg.data) is bytearray:
                self._send_frozen(msg)
            else:
                self.bus.send(msg, timeout=0.0)
        except can.CanError as exc:
            self.stats.send_failed += 1
            self.stats.last_error = f"send {msg.arbitration_id:#x}: {exc}"
            ok = False
        else:
            self.stats.sent += 1
            ok = True
        if self._channel_key is not None:
            self._ring_peers()  # also after a failure: a virtual send fails after delivering where it could
        block = time.perf_counter() - t0
        if block > self.stats.max_send_block_s:
            self.stats.max_send_block_s = block
        return ok

    def _send_frozen(self, msg: can.Message) -> None:
        """VirtualBus.send with the payload as immutable bytes for the duration of the call.

        python-can's VirtualBus deep-copies the frame for every receiver; a bytearray payload is copied
        through pickle's ``__reduce_ex__`` (about 6 µs a copy), immutable bytes are shared by deepcopy and
        turned into each receiver's own bytearray by ``Message.__init__``. Every receiver still gets an
        independent copy, with the same bytes; the caller's frame gets its own bytearray back.
        """
        data = msg.data
        msg.data = bytes(data)  # type: ignore[assignment]  # only while VirtualBus copies it
        try:
            self.bus.send(msg, timeout=0.0)
        finally:
            msg.data = data

    async def send(self, msg: can.Message, timeout_s: float = 0.01) -> bool:
        """Send a frame; retry a full transmit buffer until ``timeout_s`` (s) has passed.

        Never blocks the event loop: each attempt is non-blocking and the wait between attempts is an
        ``asyncio.sleep``. On a virtual bus there is no retry (a partial delivery cannot be undone, and a
        retry would duplicate the frame for the receivers that got it).

        :return: True if sent; False (counted in ``stats.send_failed``) on failure or timeout.
        :raises TransportClosed: the AsyncBus is closed.
        """
        return self.send_nowait(msg) or await self.send_retry(msg, timeout_s)

    async def send_retry(self, msg: can.Message, timeout_s: float = 0.01) -> bool:
        """The rest of :meth:`send` after a ``send_nowait(msg)`` that returned False: retry until
        ``timeout_s`` (s) has passed (never on a virtual bus). ``send_nowait(msg) or await
        send_retry(msg)`` is ``await send(msg)``, without a coroutine per frame when the first try succeeds.

        :raises TransportClosed: the AsyncBus is closed.
        """
        if self.mode == "doorbell" or timeout_s <= 0:
            return False
        deadline = self._loop.time() + timeout_s
        while True:
            left = deadline - self._loop.time()
            if left <= 0:
                return False
            await asyncio.sleep(min(0.001, left))
            if self._closed:
                raise TransportClosed("AsyncBus.send: bus closed while waiting to send")
            try:
                self.bus.send(msg, timeout=0.0)
            except can.CanError as exc:
                self.stats.last_error = f"send {msg.arbitration_id:#x}: {exc}"
                continue
            # the first failed attempt was counted; this one succeeded after all
            self.stats.send_failed -= 1
            self.stats.sent += 1
            return True

    def _ring_peers(self) -> None:
        running = self._loop
        for peer in _doorbells.get(self._channel_key, ()):
            if peer is self and not self._ring_self:
                continue
            if peer._loop is running:
                peer._ring()
            else:  # same channel, other event loop (another thread)
                with contextlib.suppress(RuntimeError):  # that loop is closed
                    peer._loop.call_soon_threadsafe(peer._ring)

    def _ring(self) -> None:
        self.stats.doorbells += 1
        self._drain()

    def _sunk(self, msg: can.Message) -> None:
        """The ChannelBus's direct delivery (a sender in this loop's thread): the frame into the queue."""
        self.stats.doorbells += 1
        self._push(msg)
        if self._waiters:
            self._wake_one()

    def _notified(self) -> None:
        """The ChannelBus's wake-up hook: drain now in this loop's thread, else from this loop."""
        if threading.get_ident() == self._thread_id:
            self._ring()
        else:  # a sender in another thread
            with contextlib.suppress(RuntimeError):  # the loop is closed
                self._loop.call_soon_threadsafe(self._ring)

    # ---------------------------------------------------------------- receiving

    def _poll(self) -> None:
        self._poll_handle = None
        if self._closed:
            return
        self._drain()
        if self.poll_interval_s is not None:
            self._poll_handle = self._loop.call_later(self.poll_interval_s, self._poll)

    def _drain(self) -> None:
        """Move every frame the bus has ready into the receive queue (non-blocking, never raises).

        Re-entered from within (a wrapper's recv that sends, e.g. a ``FaultBus`` releasing a delayed
        frame onto a channel that rings this bus), it only asks the running drain for one more pass.
        """
        if self._closed:
            return
        if self._draining:
            self._drain_again = True
            return
        self._draining = True
        try:
            got = False
            while True:
                self._drain_again = False
                if self._batch_bus is not None:
                    got = self._drain_batch(self._batch_bus) or got
                elif self._frozen_payload:
                    got = self._drain_contract() or got
                else:
                    got = self._drain_recv() or got
                if not self._drain_again or self._closed:
                    break
        finally:
            self._draining = False
        if got:
            self._wake_one()

    def _drain_batch(self, bus: ChannelBus) -> bool:
        try:
            frames = bus.recv_batch()
        except Exception as exc:  # a failing bus is counted, never kills the loop
            self.stats.recv_errors += 1
            self.stats.last_error = f"recv: {type(exc).__name__}: {exc}"
            return False
        for msg in frames:
            self._push(msg)
        return bool(frames)

    def _drain_contract(self) -> bool:
        """A bare python-can bus read through ``can.BusABC``'s implementer contract: ``_recv_internal(0)``
        until it has nothing, each frame through ``_matches_filters`` unless the bus filtered it already
        (what ``recv(0)`` does, without stopping at the first frame the filters reject)."""
        bus = self.bus
        got = False
        try:
            while True:
                msg, filtered = bus._recv_internal(0.0)
                if msg is None:
                    break
                if filtered or bus._matches_filters(msg):
                    self._push(msg)
                    got = True
        except Exception as exc:  # a failing bus is counted, never kills the loop
            self.stats.recv_errors += 1
            self.stats.last_error = f"recv: {type(exc).__name__}: {exc}"
        return got

    def _drain_recv(self) -> bool:
        """Any other bus (a wrapper, an fd bus): ``recv(0)`` until it returns None."""
        bus = self.bus
        got = False
        while True:
            try:
                msg = bus.recv(timeout=0.0)
            except Exception as exc:  # a failing bus is counted, never kills the loop
                self.stats.recv_errors += 1
                self.stats.last_error = f"recv: {type(exc).__name__}: {exc}"
                break
            if msg is None:
                break
            self._push(msg)
            got = True
        return got

    def _push(self, msg: can.Message) -> None:
        q = self._rxq
        if len(q) >= self.rx_queue_size:
            self.stats.rx_overflow += 1
            if self.overflow == "drop-newest":
                return
            q.popleft()
        q.append(msg)
        self.stats.received += 1
        if len(q) > self.stats.rx_max_depth:
            self.stats.rx_max_depth = len(q)

    def _push_batch(self, msgs: list[can.Message]) -> None:
        if self._closed:
            return
        for m in msgs:
            self._push(m)
        self._wake_one()

    def _note_thread_error(self, text: str) -> None:
        self.stats.recv_errors += 1
        self.stats.last_error = text

    def _reader_thread(self) -> None:
        bus, stop, loop = self.bus, self._thread_stop, self._loop
        while not stop.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except Exception as exc:
                if stop.is_set():
                    break
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._note_thread_error, f"recv: {type(exc).__name__}: {exc}")
                stop.wait(0.05)
                continue
            if msg is None:
                continue
            batch = [msg]
            while len(batch) < 256:  # take what is already there, one hop for the lot
                try:
                    more = bus.recv(timeout=0.0)
                except Exception:
                    break
                if more is None:
                    break
                batch.append(more)
            try:
                loop.call_soon_threadsafe(self._push_batch, batch)
            except RuntimeError:  # loop closed
                break

    def _wake_one(self) -> None:
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(None)
                return

    def _wake_all(self) -> None:
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(None)

    def pending(self) -> int:
        """Frames waiting in the receive queue."""
        return len(self._rxq)

    def recv_nowait(self) -> can.Message | None:
        """The oldest queued frame, or None if the queue is empty (never waits)."""
        if not self._rxq and not self._closed and self.mode != "thread":
            self._drain()
        return self._rxq.popleft() if self._rxq else None

    async def recv(self, timeout_s: float | None = None) -> can.Message | None:
        """The next frame, waiting at most ``timeout_s`` seconds (None: forever); None on timeout.

        Queued frames are still returned after ``aclose()``; then it raises ``TransportClosed``.
        """
        while True:
            if self._rxq:
                return self._rxq.popleft()
            if self._closed:
                raise TransportClosed("AsyncBus.recv: bus is closed")
            if timeout_s is not None and timeout_s <= 0:
                return None
            fut: asyncio.Future[None] = self._loop.create_future()
            self._waiters.append(fut)
            handle = None
            if timeout_s is not None:
                handle = self._loop.call_later(timeout_s, _set_if_pending, fut)
            try:
                await fut
            except BaseException:  # cancelled, possibly after being woken: pass the wake-up on
                with contextlib.suppress(ValueError):
                    self._waiters.remove(fut)
                if self._rxq:
                    self._wake_one()
                raise
            finally:
                if handle is not None:
                    handle.cancel()
            if fut in self._waiters:  # timed out: still queued (woken ones were popped)
                # (a membership test first: deque.remove's ValueError would format repr(fut), ~10 µs)
                self._waiters.remove(fut)
            if self._rxq:
                return self._rxq.popleft()
            if handle is not None and handle.when() <= self._loop.time():
                return None
            if self._closed:
                raise TransportClosed("AsyncBus.recv: bus is closed")
            # woken but another reader took the frame: wait again for the rest of the time
            if timeout_s is not None:
                timeout_s = max(0.0, handle.when() - self._loop.time()) if handle is not None else 0.0

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> can.Message:
        try:
            msg = await self.recv(None)
        except TransportClosed:
            raise StopAsyncIteration from None
        assert msg is not None
        return msg


def _set_if_pending(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


async def record(abus: AsyncBus, writer: CandumpWriter, *, flush_every: int = 256) -> int:
    """Write every frame received on abus to writer until abus is closed or the task is cancelled.

    Give the tap its own ``AsyncBus`` on the channel (on a virtual channel it then sees every other
    node's frames). Returns the number of frames written; the writer is flushed, not stopped.
    """
    n = 0
    try:
        async for msg in abus:
            writer.on_message_received(msg)
            n += 1
            if n % flush_every == 0:
                writer.flush()
    except asyncio.CancelledError:
        writer.flush()
        raise
    writer.flush()
    return n
