"""The in-process channel: python-can's virtual bus with each receiver's acceptance filters applied by the
sender, and the channel's recorder (the log tap that sees every frame as it is sent)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

__all__ = [
    "FilteringVirtualBus",
]

#: channel id -> {id(queue): the FilteringVirtualBus owning that queue}
_filtering_owners: dict[Any, dict[int, FilteringVirtualBus]] = {}
#: channel id -> recording buses on that channel (copy-on-write tuples)
_recorders: dict[Any, tuple[FilteringVirtualBus, ...]] = {}
_filtering_lock = threading.Lock()
#: channel id -> (python-can's queues of the channel as last seen, their routes): see ``_routes``
_routes_cache: dict[Any, tuple[tuple[Any, ...], tuple[Any, ...]]] = {}

Recorder = Callable[[can.Message, float], None]


class FilteringVirtualBus(VirtualBus):
    """python-can's ``VirtualBus``, with each receiver's acceptance filters applied when a frame is sent.

    ``VirtualBus.send`` deep-copies every frame into every other bus' queue, and a receiver with
    ``can_filters`` then throws most copies away in ``recv``. Here the sender skips a receiver whose
    filters reject the frame, as a CAN controller's hardware filter or SocketCAN's kernel filter does: the
    receiver gets exactly the frames it got before (python-can's own filter semantics, ``can_id`` /
    ``can_mask`` / ``extended``; checked again on receive), without the copies it would have dropped.
    Channels, queues, deep copies, timestamps and ``receive_own_messages`` are python-can's; a plain
    ``VirtualBus`` on the same channel still gets (and sends) every frame.

    A bus can also become the channel's **recorder** (:meth:`start_recording`): it then receives nothing
    in its queue, and every frame sent on the channel by a ``FilteringVirtualBus`` is handed, once and
    before it is delivered, to ``callback(msg, timestamp)`` (the timestamp the receivers' copies get). The
    callback must not keep or change ``msg`` (the sender's frame): it copies what it needs. Frames that a
    plain ``VirtualBus`` sends are not recorded.
    """

    def __init__(self, channel: Any = "channel-0", receive_own_messages: bool = False, **kwargs: Any) -> None:
        self._accept_ids: frozenset[int] | None = None
        self._recorder: Recorder | None = None
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        with _filtering_lock:
            owners = dict(_filtering_owners.get(self.channel_id, {}))
            owners[id(self.queue)] = self
            _filtering_owners[self.channel_id] = owners
            _routes_cache.pop(self.channel_id, None)

    def _apply_filters(self, filters: Any) -> None:
        """Precompute a set of exact standard ids when every filter is one (the common case: a node's DBC ids)."""
        ids: set[int] = set()
        for f in filters or ():
            if f.get("extended") is False and f["can_mask"] & 0x7FF == 0x7FF and 0 <= f["can_id"] <= 0x7FF:
                ids.add(f["can_id"])
            else:
                self._accept_ids = None
                return
        self._accept_ids = frozenset(ids) if filters else None

    def _matches_filters(self, msg: can.Message) -> bool:
        ids = self._accept_ids
        if ids is not None:
            return not msg.is_extended_id and msg.arbitration_id in ids
        return super()._matches_filters(msg)

    def start_recording(self, callback: Recorder) -> None:
        """Hand every frame sent on the channel to ``callback(msg, timestamp)`` instead of this bus' queue."""
        self._check_if_open()
        if not callable(callback):
            raise TypeError(f"start_recording: callback must be callable, got {type(callback).__name__}")
        self._recorder = callback
        with _filtering_lock:
            rest = tuple(b for b in _recorders.get(self.channel_id, ()) if b is not self)
            _recorders[self.channel_id] = (*rest, self)

    def stop_recording(self) -> None:
        """Stop handing frames to the recorder (idempotent); the queue stays out of the channel's deliveries."""
        with _filtering_lock:
            rest = tuple(b for b in _recorders.get(self.channel_id, ()) if b is not self)
            if rest:
                _recorders[self.channel_id] = rest
            else:
                _recorders.pop(self.channel_id, None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """``VirtualBus.send``, skipping receivers whose filters reject ``msg``, after the recorders saw it."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        for rec in _recorders.get(self.channel_id, ()):
            if rec._recorder is not None:
                rec._recorder(msg, timestamp)
        own = self.queue
        channel_id = self.channel_id
        data = msg.data
        all_sent = True
        for bus_queue, owner in self._routes():
            if bus_queue is own and not self.receive_own_messages:
                continue
            if owner is not None:
                if owner._recorder is not None:
                    continue
                ids = owner._accept_ids
                if ids is not None:
                    if msg.is_extended_id or msg.arbitration_id not in ids:
                        continue
                elif owner._filters is not None and not owner._matches_filters(msg):
                    continue
            # VirtualBus' deepcopy(msg) + its three assignments, in one Message(): the same independent copy
            # (channel and a bytes payload are immutable, shared by deepcopy; the payload becomes the copy's
            # own bytearray; a bytearray payload is copied)
            msg_copy = can.Message(
                timestamp=timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, channel=channel_id,
                dlc=msg.dlc, data=None if data is None else bytearray(data), is_fd=msg.is_fd,
                is_rx=bus_queue is not own, bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator)
            try:
                bus_queue.put(msg_copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def _routes(self) -> tuple[tuple[queue.Queue[can.Message], FilteringVirtualBus | None], ...]:
        """(queue, its FilteringVirtualBus or None for a plain VirtualBus) for every queue of the channel,
        in python-can's order; rebuilt whenever python-can's list of the channel's queues changed."""
        chan = tuple(self.channel)
        cached = _routes_cache.get(self.channel_id)
        if cached is not None and cached[0] == chan:
            return cached[1]
        owners = _filtering_owners.get(self.channel_id, {})
        routes = tuple((q, owners.get(id(q))) for q in chan)
        _routes_cache[self.channel_id] = (chan, routes)
        return routes

    def shutdown(self) -> None:
        if self._open:
            self.stop_recording()
            with _filtering_lock:
                owners = {k: v for k, v in _filtering_owners.get(self.channel_id, {}).items() if v is not self}
                if owners:
                    _filtering_owners[self.channel_id] = owners
                else:
                    _filtering_owners.pop(self.channel_id, None)
                _routes_cache.pop(self.channel_id, None)
        super().shutdown()
