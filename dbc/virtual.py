"""The in-process channel: the project's own python-can bus (:class:`ChannelBus`, on ``can.BusABC``'s
public contract), with each receiver's acceptance filters applied by the sender, a recorder (the log tap
that sees every frame as it is sent) and a wake-up hook for asyncio readers (:meth:`ChannelBus.set_notify`).

``can.Bus(interface="cangrip", channel="ch")`` opens one once the package is installed (the ``can.interface``
entry point in pyproject.toml); ``make_bus("virtual:ch")`` always does.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

import can
from can.typechecking import AutoDetectedConfig

from cangrip.dbc.codec import new_message

__all__ = [
    "ChannelBus",
    "FilteringVirtualBus",
    "Notify",
    "Recorder",
    "Sink",
    "open_channels",
]

Recorder = Callable[[can.Message, float], None]
#: called with no argument, in the sender's thread, after a frame was queued for the bus
Notify = Callable[[], None]
#: takes a frame delivered to the bus by a sender in the sink's own thread (instead of the bus's queue)
Sink = Callable[[can.Message], None]


class _Channel:
    """One named channel: its buses in the order they were opened, its recorders (copy-on-write tuples),
    and its routes: (arbitration id, extended) -> the receiving buses whose filters take such a frame, in
    opening order (filled as frames are sent; a new dict whenever a bus joins, leaves, changes its filters
    or starts or stops recording, so a send that read the old one only fills the old one)."""

    __slots__ = ("buses", "name", "recorders", "routes")

    def __init__(self, name: str) -> None:
        self.name = name
        self.buses: tuple[ChannelBus, ...] = ()
        self.recorders: tuple[ChannelBus, ...] = ()
        self.routes: dict[tuple[int, bool], tuple[ChannelBus, ...]] = {}

    def route(self, routes: dict[tuple[int, bool], tuple[ChannelBus, ...]], arbitration_id: int,
              extended: bool) -> tuple[ChannelBus, ...]:
        """The buses a frame of that id goes to (every bus but recorders, by its filters), stored in
        ``routes`` (the dict the sender read: never a newer one)."""
        probe = can.Message(arbitration_id=arbitration_id, is_extended_id=extended, check=False)
        out = []
        for bus in self.buses:
            if bus._recorder is not None:
                continue
            ids = bus._accept_ids
            if ids is not None:
                if extended or arbitration_id not in ids:
                    continue
            elif bus._filters is not None and not bus._matches_filters(probe):
                continue
            out.append(bus)
        routes[(arbitration_id, extended)] = found = tuple(out)
        return found


#: channel name -> its _Channel, while at least one bus is open on it
_channels: dict[str, _Channel] = {}
_channels_lock = threading.Lock()


def open_channels() -> frozenset[str]:
    """Names of the channels that have at least one open :class:`ChannelBus` (a leak check for tests)."""
    with _channels_lock:
        return frozenset(_channels)


def _exact_ids(filters: Any) -> frozenset[int] | None:
    """The standard ids of filters that are all exact 11-bit matches, else None."""
    ids: set[int] = set()
    for f in filters or ():
        if f.get("extended") is False and f["can_mask"] & 0x7FF == 0x7FF and 0 <= f["can_id"] <= 0x7FF:
            ids.add(f["can_id"])
        else:
            return None
    return frozenset(ids) if filters else None


class ChannelBus(can.BusABC):
    """An in-process CAN channel: every bus opened on the same ``channel`` name gets the others' frames.

    What a CAN bus with hardware acceptance filters does, in one process:

    * **Filters at the sender.** ``can_filters`` / :meth:`set_filters` (python-can's rule: ``can_id`` /
      ``can_mask`` / optional ``extended``) are applied when a frame is sent, as a controller's hardware
      filter or SocketCAN's kernel filter applies them on arrival: a receiver whose filters reject a frame
      is skipped, and the frame costs it nothing. Frames queued before a filter change stay queued. A set
      of exact standard ids (the nodes' DBC ids) is checked as one set lookup. The receivers of each
      (id, extended) pair are worked out once and kept until a bus joins, leaves, changes its filters or
      records (the channel's routes): a send costs per receiver, not per bus on the channel. (Filters
      depend on the id and the extended flag only, python-can's rule.)
    * **Copies.** Each receiver gets its own ``can.Message``: the sender's slots, ``timestamp`` = the send
      time (``time.time()``, or the frame's own with ``preserve_timestamps``), ``channel`` = the channel
      name, ``is_rx`` True (False on a sender's own copy with ``receive_own_messages``), a ``bytearray``
      payload of its own.
    * **Order.** One sender's frames arrive in send order; receivers are served in the order they opened.
    * **Bounded queues.** ``rx_queue_size`` > 0 bounds a receiver's queue; a send into a full queue waits
      up to ``timeout`` (s; None: until there is room) and then raises ``can.CanOperationError`` after
      delivering to every receiver it could (as python-can's ``VirtualBus``).
    * **Recorder** (:meth:`start_recording`): the bus then receives nothing, and every frame sent on the
      channel is handed to ``callback(msg, timestamp)`` once, before it is delivered (``timestamp`` is the
      one the receivers' copies get). The callback must not keep or change ``msg`` (the sender's frame).
    * **Wake-up hook** (:meth:`set_notify`) and :meth:`recv_batch`: how an asyncio reader
      (:class:`cangrip.dbc.asyncbus.AsyncBus`) learns of frames without a thread or a poll.

    ``recv()`` is python-can's (it blocks up to ``timeout``); there is no ``fileno()``. python-can's
    ``VirtualBus`` buses are a separate world: they do not see these channels.

    :param channel: the channel name (any value; its ``str()`` names the channel).
    :param can_filters: python-can acceptance filters, see ``can.BusABC.set_filters``.
    :param receive_own_messages: also queue this bus's own frames for itself.
    :param preserve_timestamps: keep the sent frame's ``timestamp`` instead of the send time.
    :param rx_queue_size: bound of this bus's receive queue, frames (0: unbounded).
    :param kwargs: other python-can options (``bitrate``, ``fd``, ...): accepted and ignored, as a virtual
        bus has no bit timing.
    """

    def __init__(self, channel: Any = "cangrip", can_filters: Any = None, receive_own_messages: bool = False,
                 preserve_timestamps: bool = False, rx_queue_size: int = 0, **kwargs: Any) -> None:
        if not isinstance(rx_queue_size, int) or rx_queue_size < 0:
            raise ValueError(f"ChannelBus: rx_queue_size must be an int >= 0, got {rx_queue_size!r}")
        name = str(channel)
        self._accept_ids: frozenset[int] | None = None
        self._recorder: Recorder | None = None
        self._notify: Notify | None = None
        self._sink: Sink | None = None
        self._sink_thread = 0
        self._rx: collections.deque[can.Message] = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._waiting = 0  # threads blocked in recv or in a send waiting for room
        self._open = False
        self.channel_name = name
        self.channel_info = f"cangrip channel {name}"
        self.receive_own_messages = bool(receive_own_messages)
        self.preserve_timestamps = bool(preserve_timestamps)
        self.rx_queue_size = rx_queue_size
        kwargs.pop("interface", None)
        kwargs.pop("bustype", None)
        super().__init__(channel=name, can_filters=can_filters)
        with _channels_lock:
            chan = _channels.get(name)
            if chan is None:
                chan = _channels[name] = _Channel(name)
            chan.buses = (*chan.buses, self)
            chan.routes = {}
            self._chan = chan
            self._open = True

    # ---------------------------------------------------------------- filters

    def _apply_filters(self, filters: Any) -> None:
        """Precompute a set of exact standard ids when every filter is one (the common case: a node's DBC
        ids); the channel's routes are computed afresh."""
        self._accept_ids = _exact_ids(filters)
        chan = getattr(self, "_chan", None)  # (None while BusABC.__init__ sets the first filters)
        if chan is not None:
            chan.routes = {}

    def _matches_filters(self, msg: can.Message) -> bool:
        ids = self._accept_ids
        if ids is not None:
            return not msg.is_extended_id and msg.arbitration_id in ids
        return super()._matches_filters(msg)

    # ---------------------------------------------------------------- recorder and wake-up hook

    def start_recording(self, callback: Recorder) -> None:
        """Hand every frame sent on the channel to ``callback(msg, timestamp)`` instead of this bus' queue."""
        self._check_if_open()
        if not callable(callback):
            raise TypeError(f"start_recording: callback must be callable, got {type(callback).__name__}")
        self._recorder = callback
        with _channels_lock:
            chan = self._chan
            chan.recorders = (*(b for b in chan.recorders if b is not self), self)
            chan.routes = {}

    def stop_recording(self) -> None:
        """Stop handing frames to the recorder (idempotent); the bus stays out of the channel's deliveries."""
        with _channels_lock:
            chan = self._chan
            chan.recorders = tuple(b for b in chan.recorders if b is not self)
            chan.routes = {}

    def set_notify(self, callback: Notify | None) -> None:
        """Call ``callback()`` after each frame queued for this bus (None: no more calls).

        It runs in the sending thread, inside ``send``, once per frame delivered here (not for frames the
        filters rejected); it must be quick and must not raise. The usual callback drains the bus with
        :meth:`recv_batch` (or ``recv(0)``) when it runs in the reader's thread, or schedules that drain
        on the reader's event loop (``loop.call_soon_threadsafe``) when it does not.
        """
        if callback is not None and not callable(callback):
            raise TypeError(f"set_notify: callback must be callable or None, got {type(callback).__name__}")
        self._notify = callback

    def set_sink(self, callback: Sink | None) -> None:
        """Hand the frames sent to this bus by senders in the calling thread to ``callback(msg)`` directly.

        The direct delivery of a reader in one thread (an asyncio reader and its event loop): a frame sent
        to this bus from the thread that set the sink, while the bus's queue is empty, is handed to
        ``callback`` inside the sender's ``send`` (the copy a queued frame would be, after the filters)
        instead of being queued and announced; so a node gets every frame of a tick in its own queue
        without a drain per frame. Frames from other threads, and any frame while older ones are queued,
        go through the queue and :meth:`set_notify` as before, so each sender's order is kept. Only for
        an unbounded queue (``rx_queue_size`` 0): the reader bounds its own. None: no sink.
        """
        if callback is not None and not callable(callback):
            raise TypeError(f"set_sink: callback must be callable or None, got {type(callback).__name__}")
        if callback is not None and self.rx_queue_size:
            raise ValueError(f"set_sink: {self.channel_info} has a bounded queue ({self.rx_queue_size})")
        self._sink_thread = threading.get_ident()
        self._sink = callback

    @property
    def sink(self) -> Sink | None:
        """The direct receiver :meth:`set_sink` set (None: none)."""
        return self._sink

    @property
    def notify(self) -> Notify | None:
        """The wake-up hook :meth:`set_notify` set (None: none)."""
        return self._notify

    # ---------------------------------------------------------------- python-can interface

    def _check_if_open(self) -> None:
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver a copy of ``msg`` to every other bus of the channel whose filters accept it (the
        recorders first); ``timeout`` only matters for a bounded receive queue that is full."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        chan = self._chan
        for rec in chan.recorders:
            callback = rec._recorder
            if callback is not None:
                callback(msg, timestamp)
        name = chan.name
        data = msg.data
        all_sent = True
        tid = threading.get_ident()
        routes = chan.routes
        key = (msg.arbitration_id, msg.is_extended_id)
        receivers = routes.get(key)
        if receivers is None:
            receivers = chan.route(routes, *key)
        if not receivers:
            return
        # what can.Message(timestamp=..., channel=name, dlc=msg.dlc, data=bytearray(data), ...) makes
        arb, ext, rtr, err = msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame
        fd, brs, esi = msg.is_fd, msg.bitrate_switch, msg.error_state_indicator
        dlc = msg.dlc
        if dlc is None:
            dlc = 0 if data is None or rtr else len(data)
        for bus in receivers:
            if bus is self and not self.receive_own_messages:
                continue
            copy = new_message(timestamp, arb, ext, rtr, err, name, dlc,
                               bytearray() if data is None or rtr else bytearray(data), fd, bus is not self, brs,
                               esi)
            sink = bus._sink
            if sink is not None and bus._sink_thread == tid and not bus._rx:
                sink(copy)  # the reader's own thread, nothing older queued: straight into its queue
                continue
            if not bus._put(copy, timeout):
                all_sent = False
                continue
            notify = bus._notify
            if notify is not None:
                notify()
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def _put(self, msg: can.Message, timeout: float | None) -> bool:
        """Queue one frame for this bus; False when a bounded queue stayed full for ``timeout`` s."""
        rx = self._rx
        limit = self.rx_queue_size
        if limit and len(rx) >= limit:
            if timeout is not None and timeout <= 0:
                return False
            deadline = None if timeout is None else time.monotonic() + timeout
            with self._cond:
                self._waiting += 1
                try:
                    while len(rx) >= limit and self._open:
                        left = None if deadline is None else deadline - time.monotonic()
                        if left is not None and left <= 0:
                            return False
                        self._cond.wait(left)
                finally:
                    self._waiting -= 1
                if not self._open:
                    return False
        rx.append(msg)
        if self._waiting:
            with self._cond:
                self._cond.notify_all()
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The oldest queued frame (already filtered at the sender), waiting up to ``timeout`` s for one."""
        self._check_if_open()
        rx = self._rx
        if rx:
            msg = rx.popleft()
            if self._waiting:
                with self._cond:
                    self._cond.notify_all()
            return msg, True
        if timeout is not None and timeout <= 0:
            return None, True
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiting += 1  # before looking at the queue again: a sender that queues now sees it
            try:
                while not rx and self._open:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None, True
                    self._cond.wait(left)
            finally:
                self._waiting -= 1
            self._check_if_open()
            msg = rx.popleft()
            if self._waiting:
                self._cond.notify_all()
        return msg, True

    def recv_batch(self) -> list[can.Message]:
        """Every frame queued for this bus now, oldest first, removed from the queue (never waits).

        The frames passed the filters in force when they were sent. Raises ``can.CanOperationError``
        once the bus is shut down.
        """
        self._check_if_open()
        rx = self._rx
        if not rx:
            return []
        frames = []
        popleft = rx.popleft
        try:
            while True:
                frames.append(popleft())
        except IndexError:
            pass
        if self._waiting:
            with self._cond:
                self._cond.notify_all()
        return frames

    def pending(self) -> int:
        """Frames queued for this bus, not yet received."""
        return len(self._rx)

    @property
    def state(self) -> can.BusState:
        """``ACTIVE`` while open (an in-process channel has no error states)."""
        return can.BusState.ACTIVE

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        if new_state is not can.BusState.ACTIVE:
            raise NotImplementedError(f"{self.channel_info}: only BusState.ACTIVE is supported")

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: a send delivers at once."""

    def shutdown(self) -> None:
        """Leave the channel (the last bus to leave ends it), drop queued frames, wake blocked threads."""
        if self._open:
            self._open = False
            self._notify = None
            self._sink = None
            self.stop_recording()
            with _channels_lock:
                chan = self._chan
                chan.buses = tuple(b for b in chan.buses if b is not self)
                chan.routes = {}
                if not chan.buses and _channels.get(chan.name) is chan:
                    del _channels[chan.name]
            with self._cond:
                self._cond.notify_all()
            self._rx.clear()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        with _channels_lock:
            return [{"interface": "cangrip", "channel": name} for name in _channels]


#: the former name (a subclass of python-can's VirtualBus until the channel became its own bus)
FilteringVirtualBus = ChannelBus

# python-can's table of interfaces (the one its ``can.interface`` entry points fill): with it,
# ``can.Bus(interface="cangrip", channel=..., ignore_config=True)`` works before the package's entry point is
# installed (python-can-remote's server opens its buses so); ``can.Bus(interface="cangrip")`` with python-can's
# configuration checks ``can.VALID_INTERFACES``, which only the installed entry point extends
can.interfaces.BACKENDS.setdefault("cangrip", (__name__, "ChannelBus"))
