"""A fault-injecting python-can bus wrapper: seeded, counted, logged drops, duplicates, delays and corruption.

``FaultBus(inner, rules, seed=...)`` is a ``can.BusABC``, so a node is simply handed it instead of the real
bus. Each rule is a frozen dataclass that says what to do (``Drop``, ``Duplicate``, ``Delay``,
``BitFlip``, ``WrongLength``, ``Foreign``, ``Masquerade``, ``BusOff``), how often (probability ``p`` per
matching frame and/or the 0-based indices ``at`` of matching frames), to which frames (``ids``:
arbitration ids, None = all) and in which direction (``"send"``, ``"recv"`` or ``"both"``). Rules act in
the order given; frames a rule creates (duplicates, foreign frames, released delayed frames) go out as they
are, untouched by later rules.

Determinism: each direction draws from its own ``random.Random`` seeded from ``seed``, one draw per rule per
matching frame, so the same seed and the same frames in the same order give the same faults. Every
injected fault is counted in ``counts`` (a ``collections.Counter`` by kind) and logged in ``log`` as a
``FaultEvent`` with its time (``clock``, s), direction, kind, arbitration id and detail.

Bus-off (ISO 11898 error confinement has to be emulated: neither the virtual bus nor vcan make error
frames): while bus-off, ``send`` raises ``can.CanOperationError`` (or, with ``silent=True``, returns and
the frame is lost), received frames are lost too (``drop_rx``), ``state`` is ``can.BusState.ERROR``;
after ``duration_s`` the bus recovers by itself (kind ``"recovered"`` in the log).
"""

from __future__ import annotations

import collections
import random
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import can

__all__ = [
    "BitFlip",
    "BusOff",
    "Delay",
    "Drop",
    "Duplicate",
    "FaultBus",
    "FaultEvent",
    "FaultRule",
    "Foreign",
    "Masquerade",
    "WrapperBus",
    "WrongLength",
]

Direction = Literal["send", "recv", "both"]
_DIRECTIONS = ("send", "recv", "both")


@dataclass(frozen=True)
class FaultRule:
    """Common trigger and filter of every rule.

    :param p: probability (0..1) that a matching frame triggers the fault.
    :param at: 0-based indices of matching frames (per direction) that always trigger it.
    :param ids: arbitration ids the rule applies to; None applies it to every frame.
    :param direction: ``"send"``, ``"recv"`` or ``"both"`` (each direction keeps its own count and state).
    :param window: ``(start, end)`` in the bus's clock (s): the rule triggers only while
        ``start <= now < end``; None = always. A drop burst started inside the window runs to its end.
    """

    p: float = 0.0
    at: frozenset[int] = field(default_factory=frozenset)
    ids: frozenset[int] | None = None
    direction: Direction = "send"
    window: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"{name}: p must be within 0..1, got {self.p}")
        if self.direction not in _DIRECTIONS:
            raise ValueError(f"{name}: direction must be send, recv or both, got {self.direction!r}")
        object.__setattr__(self, "at", frozenset(self.at))
        if self.ids is not None:
            object.__setattr__(self, "ids", frozenset(self.ids))
        if self.window is not None and not (len(self.window) == 2 and self.window[0] <= self.window[1]):
            raise ValueError(f"{name}: window must be (start, end) with start <= end, got {self.window!r}")

    def active(self, now: float) -> bool:
        """True if the rule may trigger at time ``now`` (the bus's clock, s)."""
        return self.window is None or self.window[0] <= now < self.window[1]

    def matches(self, msg: can.Message) -> bool:
        """True if the rule applies to this frame."""
        return self.ids is None or msg.arbitration_id in self.ids


@dataclass(frozen=True)
class Drop(FaultRule):
    """Lose the frame, and the next ``burst - 1`` matching frames with it (``burst`` frames in all)."""

    burst: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.burst < 1:
            raise ValueError(f"Drop: burst must be >= 1, got {self.burst}")


@dataclass(frozen=True)
class Duplicate(FaultRule):
    """Send/deliver the frame ``copies`` extra times right after it."""

    copies: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.copies < 1:
            raise ValueError(f"Duplicate: copies must be >= 1, got {self.copies}")


@dataclass(frozen=True)
class Delay(FaultRule):
    """Hold the frame back; release it right after ``frames`` later matching frames, or after ``seconds``.

    Exactly one of ``frames`` (e.g. 16 to alias a 4-bit counter) and ``seconds`` must be given. A frame
    released by time goes out at the next call into the bus (an ``AsyncBus`` polls it).
    """

    frames: int | None = None
    seconds: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.frames is None) == (self.seconds is None):
            raise ValueError("Delay: give exactly one of frames= and seconds=")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"Delay: frames must be >= 1, got {self.frames}")
        if self.seconds is not None and not self.seconds > 0:
            raise ValueError(f"Delay: seconds must be > 0, got {self.seconds}")


@dataclass(frozen=True)
class BitFlip(FaultRule):
    """Flip ``min_bits``..``max_bits`` distinct random bits of the data (frames without data are skipped)."""

    min_bits: int = 1
    max_bits: int = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.min_bits <= self.max_bits:
            raise ValueError(f"BitFlip: need 1 <= min_bits <= max_bits, got {self.min_bits}..{self.max_bits}")


@dataclass(frozen=True)
class WrongLength(FaultRule):
    """Truncate or extend (random bytes) the data to a length drawn from ``lengths`` other than its own.

    Lengths above 8 make frames python-can only builds with ``check=False``; that is the point.
    """

    lengths: tuple[int, ...] = tuple(range(16))

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "lengths", tuple(self.lengths))
        if len(self.lengths) < 2 or any(not 0 <= n <= 64 for n in self.lengths):
            raise ValueError(f"WrongLength: lengths needs >= 2 values within 0..64, got {self.lengths}")


@dataclass(frozen=True)
class Masquerade(FaultRule):
    """Send/deliver the frame under another arbitration id ``to_id`` (finger A's frame on finger B's id)."""

    to_id: int = 0
    to_extended: bool | None = None  #: id format of the new id; None keeps the frame's

    def __post_init__(self) -> None:
        super().__post_init__()
        limit = 0x7FF if self.to_extended is False else 0x1FFFFFFF
        if not 0 <= self.to_id <= limit:
            raise ValueError(f"Masquerade: to_id {self.to_id:#x} out of range 0..{limit:#x}")


ForeignKind = Literal["random_id", "remote", "error", "mixed"]


@dataclass(frozen=True)
class Foreign(FaultRule):
    """Inject ``count`` foreign frames after the matching frame (a flood when ``count`` is large).

    ``kind``: ``random_id`` (random id and 0-8 random bytes), ``remote`` (remote frames), ``error`` (error
    frames) or ``mixed`` (each frame one of the three at random). Ids come from ``id_pool`` if given, else
    random 11-bit (or 29-bit with ``extended``).
    """

    count: int = 1
    kind: ForeignKind = "random_id"
    id_pool: tuple[int, ...] | None = None
    extended: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.count < 1:
            raise ValueError(f"Foreign: count must be >= 1, got {self.count}")
        if self.kind not in ("random_id", "remote", "error", "mixed"):
            raise ValueError(f"Foreign: kind must be random_id, remote, error or mixed, got {self.kind!r}")
        if self.id_pool is not None:
            object.__setattr__(self, "id_pool", tuple(self.id_pool))
            if not self.id_pool:
                raise ValueError("Foreign: id_pool must not be empty")


@dataclass(frozen=True)
class BusOff(FaultRule):
    """The node goes bus-off for ``duration_s`` seconds when a matching *sent* frame triggers the rule.

    The triggering frame is itself lost. ``silent``: sends are lost without an error instead of raising
    ``can.CanOperationError``. ``drop_rx``: frames arriving while bus-off are lost too.
    """

    duration_s: float = 0.1
    silent: bool = False
    drop_rx: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.duration_s > 0:
            raise ValueError(f"BusOff: duration_s must be > 0, got {self.duration_s}")
        if self.direction != "send":
            raise ValueError("BusOff: bus-off is caused by transmit errors: direction must be 'send'")


@dataclass(frozen=True)
class FaultEvent:
    """One injected fault: time (clock, s), direction, kind, the frame's arbitration id and data, detail.

    ``data`` is the frame's data as it was before this fault (so a test can tell which frame it was).
    """

    t_s: float
    direction: Literal["send", "recv"]
    kind: str
    arbitration_id: int
    detail: str = ""
    data: bytes = b""


def _clone(msg: can.Message, data: bytes | bytearray | None = None) -> can.Message:
    """A copy of msg (optionally with other data, any length: check=False)."""
    payload = bytes(msg.data) if data is None else bytes(data)
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=len(payload) if data is not None or not msg.is_remote_frame else msg.dlc,
        data=payload,
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        check=False,
    )


class _RuleState:
    __slots__ = ("burst_left", "held", "seen")

    def __init__(self) -> None:
        self.seen = 0  # matching original frames seen
        self.burst_left = 0
        # held frames: [message, later matching frames still to pass (or None), release time (or None)]
        self.held: list[list[Any]] = []


class _Pipe:
    """The rules of one direction with their state and random generator (pure: no I/O)."""

    def __init__(self, direction: Literal["send", "recv"], rules: Sequence[FaultRule], seed: int,
                 emit: Callable[[str, str, int, str, bytes], None]) -> None:
        self.direction = direction
        self.rules = [r for r in rules if r.direction in (direction, "both") and not isinstance(r, BusOff)]
        self.states = [_RuleState() for _ in self.rules]
        self.rng = random.Random(f"cangrip-faultbus/{seed}/{direction}")
        self._emit = emit

    def _log(self, kind: str, msg: can.Message, detail: str = "") -> None:
        self._emit(self.direction, kind, msg.arbitration_id, detail, bytes(msg.data or b""))

    def _trigger(self, rule: FaultRule, st: _RuleState) -> bool:
        hit = st.seen in rule.at
        if rule.p > 0.0:
            hit = (self.rng.random() < rule.p) or hit  # always draw: keeps the sequence seed-stable
        st.seen += 1
        return hit

    def next_release(self) -> float | None:
        """Earliest clock time (s) at which a frame held by time is due, or None."""
        times = [h[2] for st in self.states for h in st.held if h[2] is not None]
        return min(times) if times else None

    def due(self, now: float) -> list[can.Message]:
        """Frames held by time whose release time has come (in hold order per rule)."""
        out: list[can.Message] = []
        for st in self.states:
            keep = []
            for h in st.held:
                if h[2] is not None and h[2] <= now:
                    out.append(h[0])
                    self._log("release", h[0], "by time")
                else:
                    keep.append(h)
            st.held = keep
        return out

    def process(self, msg: can.Message, now: float) -> list[can.Message]:
        """The frames that go out in place of msg (none, itself, altered, or more)."""
        frames: list[tuple[can.Message, bool]] = [(msg, True)]  # (frame, still subject to rules)
        for rule, st in zip(self.rules, self.states, strict=True):
            out: list[tuple[can.Message, bool]] = []
            for f, live in frames:
                if not live or not rule.matches(f) or not (rule.active(now) or st.burst_left > 0):
                    out.append((f, live))
                    continue
                out.extend(self._apply(rule, st, f, now))
            frames = out
        return [f for f, _ in frames]

    def _apply(self, rule: FaultRule, st: _RuleState, f: can.Message,
               now: float) -> list[tuple[can.Message, bool]]:
        rng = self.rng
        if isinstance(rule, Drop):
            if st.burst_left > 0:
                st.seen += 1
                st.burst_left -= 1
                self._log("drop", f, "burst")
                return []
            if self._trigger(rule, st):
                st.burst_left = rule.burst - 1
                self._log("drop", f, f"burst start, {rule.burst} frame(s)" if rule.burst > 1 else "")
                return []
            return [(f, True)]
        if isinstance(rule, Delay):
            out: list[tuple[can.Message, bool]] = []
            if rule.frames is not None:  # this frame counts as "later" for those held before it
                released = []
                for h in st.held:
                    h[1] -= 1
                    if h[1] <= 0:
                        released.append(h)
                st.held = [h for h in st.held if h[1] > 0]
                for h in released:
                    out.append((h[0], False))
                    self._log("release", h[0], f"after {rule.frames} frame(s)")
            if self._trigger(rule, st):
                if rule.frames is not None:
                    st.held.append([f, rule.frames, None])
                    self._log("delay", f, f"{rule.frames} frame(s)")
                else:
                    assert rule.seconds is not None
                    st.held.append([f, None, now + rule.seconds])
                    self._log("delay", f, f"{rule.seconds} s")
                return out
            return [(f, True), *out]
        if not self._trigger(rule, st):
            return [(f, True)]
        if isinstance(rule, Duplicate):
            self._log("duplicate", f, f"{rule.copies} extra")
            return [(f, True)] + [(_clone(f), False) for _ in range(rule.copies)]
        if isinstance(rule, BitFlip):
            nbits = len(f.data) * 8
            if nbits == 0 or f.is_remote_frame:
                return [(f, True)]
            n = min(rng.randint(rule.min_bits, rule.max_bits), nbits)
            bits = sorted(rng.sample(range(nbits), n))
            data = bytearray(f.data)
            for b in bits:
                data[b // 8] ^= 1 << (b % 8)
            self._log("bitflip", f, "bits " + ",".join(map(str, bits)))
            return [(_clone(f, data), True)]
        if isinstance(rule, Masquerade):
            g = _clone(f)
            g.arbitration_id = rule.to_id
            if rule.to_extended is not None:
                g.is_extended_id = rule.to_extended
            self._log("masquerade", f, f"{f.arbitration_id:#x} -> {rule.to_id:#x}")
            return [(g, True)]
        if isinstance(rule, WrongLength):
            if f.is_remote_frame or f.is_error_frame:
                return [(f, True)]
            choices = [n for n in rule.lengths if n != len(f.data)]
            n = rng.choice(choices)
            resized = bytes(f.data[:n]) + bytes(rng.randrange(256) for _ in range(max(0, n - len(f.data))))
            self._log("wrong_length", f, f"{len(f.data)} -> {n} bytes")
            return [(_clone(f, resized), True)]
        if isinstance(rule, Foreign):
            out = [(f, True)]
            for _ in range(rule.count):
                g = self._foreign(rule)
                self._log("foreign", g, "remote" if g.is_remote_frame else "error" if g.is_error_frame
                          else "random_id")
                out.append((g, False))
            return out
        raise TypeError(f"FaultBus: unknown rule type {type(rule).__name__}")

    def _foreign(self, rule: Foreign) -> can.Message:
        rng = self.rng
        kind = rule.kind if rule.kind != "mixed" else rng.choice(("random_id", "remote", "error"))
        if rule.id_pool is not None:
            arb = rng.choice(rule.id_pool)
            ext = rule.extended or arb > 0x7FF
        else:
            ext = rule.extended
            arb = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        if kind == "remote":
            return can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=True,
                               dlc=rng.randint(0, 8), check=False)
        if kind == "error":
            return can.Message(arbitration_id=0, is_error_frame=True, dlc=8,
                               data=bytes(rng.randrange(256) for _ in range(8)), check=False)
        n = rng.randint(0, 8)
        return can.Message(arbitration_id=arb, is_extended_id=ext, dlc=n,
                           data=bytes(rng.randrange(256) for _ in range(n)), check=False)


class WrapperBus(can.BusABC):
    """A ``can.BusABC`` in front of another one, ``inner`` (which ``asyncbus.innermost_bus`` looks through):
    its file descriptor is the inner bus's, and it shuts the inner bus down with itself unless
    ``_owns_inner`` is false. A subclass sets ``inner`` (and ``_owns_inner`` False for a bus it does not own)."""

    inner: can.BusABC
    _owns_inner: bool = True

    def fileno(self) -> int:
        """The inner bus's file descriptor."""
        return self.inner.fileno()

    def shutdown(self) -> None:
        """Shut down; also the inner bus if owned."""
        if self._is_shutdown:
            return
        super().shutdown()
        if self._owns_inner:
            self.inner.shutdown()


class FaultBus(WrapperBus):
    """A ``can.BusABC`` that forwards to ``inner`` through seeded fault rules (see the module docstring).

    :param inner: the real bus; ``shutdown()`` shuts it down too unless ``owns_inner=False``.
    :param rules: fault rules, applied in order.
    :param seed: seed of the fault sequence (same seed, same frames -> same faults).
    :param clock: time source for delays and bus-off, seconds (default ``time.monotonic``).

    Its ``fileno()`` is the inner bus's: frames held back by time (delay, release) still need a periodic recv.
    """

    def __init__(
        self,
        inner: can.BusABC,
        rules: Iterable[FaultRule] = (),
        *,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        owns_inner: bool = True,
        **kwargs: Any,
    ) -> None:
        rules = tuple(rules)
        for r in rules:
            if not isinstance(r, FaultRule):
                raise TypeError(f"FaultBus: rules must be FaultRule instances, got {type(r).__name__}")
        self.inner = inner
        self.rules = rules
        self.seed = seed
        self._clock = clock
        self._owns_inner = owns_inner
        self._lock = threading.RLock()
        #: injected faults by kind (drop, duplicate, delay, release, bitflip, wrong_length, foreign,
        #: masquerade, bus_off, bus_off_tx, bus_off_rx, recovered)
        self.counts: collections.Counter[str] = collections.Counter()
        #: every injected fault in order
        self.log: list[FaultEvent] = []
        self._pipes = {d: _Pipe(d, rules, seed, self._emit) for d in ("send", "recv")}
        self._busoff_rules = [r for r in rules if isinstance(r, BusOff)]
        self._busoff_states = [_RuleState() for _ in self._busoff_rules]
        self._busoff_rng = random.Random(f"cangrip-faultbus/{seed}/busoff")
        self._bus_off_until: float | None = None
        self._bus_off_silent = False
        self._bus_off_drop_rx = True
        self._rx_out: collections.deque[can.Message] = collections.deque()
        self._can_protocol = inner.protocol
        self.channel_info = f"FaultBus(seed={seed}) over {inner.channel_info}"
        super().__init__(channel=self.channel_info, **kwargs)

    # ---------------------------------------------------------------- bookkeeping

    def _emit(self, direction: str, kind: str, arbitration_id: int, detail: str, data: bytes = b"") -> None:
        self.counts[kind] += 1
        self.log.append(FaultEvent(self._clock(), direction, kind, arbitration_id, detail, data))  # type: ignore[arg-type]

    def events(self, kind: str | None = None, direction: str | None = None) -> list[FaultEvent]:
        """Logged faults, optionally only of one kind and/or direction."""
        return [e for e in self.log if (kind is None or e.kind == kind)
                and (direction is None or e.direction == direction)]

    @property
    def bus_off(self) -> bool:
        """True while the emulated node is bus-off."""
        with self._lock:
            self._check_recovery(self._clock())
            return self._bus_off_until is not None

    @property
    def state(self) -> can.BusState:
        """``can.BusState.ERROR`` while bus-off, else the inner bus's state."""
        return can.BusState.ERROR if self.bus_off else self.inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.inner.state = new_state

    def go_bus_off(self, duration_s: float, *, silent: bool = False, drop_rx: bool = True) -> None:
        """Put the node bus-off now for duration_s seconds (as a triggered ``BusOff`` rule would)."""
        if not duration_s > 0:
            raise ValueError(f"FaultBus.go_bus_off: duration_s must be > 0, got {duration_s}")
        with self._lock:
            self._enter_bus_off(self._clock(), duration_s, silent, drop_rx, -1)

    def flood(self, count: int, kind: ForeignKind = "random_id", *,
              direction: Literal["send", "recv"] = "send", id_pool: Sequence[int] | None = None,
              extended: bool = False) -> None:
        """Inject ``count`` foreign frames now, on a quiet bus too (``send``: onto the bus; ``recv``: to this
        node's reader). Drawn from that direction's generator, logged and counted as ``foreign``."""
        rule = Foreign(count=count, kind=kind, id_pool=None if id_pool is None else tuple(id_pool),
                       extended=extended, direction=direction)
        with self._lock:
            pipe = self._pipes[direction]
            frames = [pipe._foreign(rule) for _ in range(count)]
            for g in frames:
                pipe._log("foreign", g, "flood")
            if direction == "recv":
                self._rx_out.extend(frames)
                return
        for g in frames:
            self.inner.send(g)

    def _enter_bus_off(self, now: float, duration_s: float, silent: bool, drop_rx: bool, arb: int) -> None:
        self._bus_off_until = now + duration_s
        self._bus_off_silent = silent
        self._bus_off_drop_rx = drop_rx
        self._emit("send", "bus_off", arb, f"{duration_s} s{' silent' if silent else ''}")

    def _check_recovery(self, now: float) -> None:
        if self._bus_off_until is not None and now >= self._bus_off_until:
            self._bus_off_until = None
            self._emit("send", "recovered", -1, "")

    def _service(self, now: float) -> None:
        """Bus-off recovery and release of frames held by time (both directions). Holds the lock."""
        self._check_recovery(now)
        if self._bus_off_until is None:
            for f in self._pipes["send"].due(now):
                self.inner.send(f)
        self._rx_out.extend(self._pipes["recv"].due(now))

    # ---------------------------------------------------------------- python-can interface

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send msg through the send-direction rules; raises ``can.CanOperationError`` while bus-off."""
        with self._lock:
            now = self._clock()
            self._service(now)
            if self._bus_off_until is None:
                for rule, st in zip(self._busoff_rules, self._busoff_states, strict=True):
                    if not rule.matches(msg):
                        continue
                    hit = st.seen in rule.at
                    if rule.p > 0.0:
                        hit = (self._busoff_rng.random() < rule.p) or hit
                    st.seen += 1
                    if hit:
                        self._enter_bus_off(now, rule.duration_s, rule.silent, rule.drop_rx,
                                            msg.arbitration_id)
                        break
            if self._bus_off_until is not None:
                self._emit("send", "bus_off_tx", msg.arbitration_id, "lost" if self._bus_off_silent
                           else "refused", bytes(msg.data or b""))
                if self._bus_off_silent:
                    return
                raise can.CanOperationError(
                    f"FaultBus: node is bus-off, frame {msg.arbitration_id:#x} not sent"
                )
            frames = self._pipes["send"].process(msg, now)
        for f in frames:
            self.inner.send(f, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        start = time.monotonic()
        while True:
            with self._lock:
                now = self._clock()
                self._service(now)
                if self._rx_out:
                    return self._rx_out.popleft(), False
                nxt = self._pipes["recv"].next_release()
            left = None if timeout is None else max(0.0, timeout - (time.monotonic() - start))
            if nxt is not None:
                wait = max(0.0, min(nxt - now, 0.05))
                left = wait if left is None else min(left, wait)
            msg = self.inner.recv(left)
            if msg is None:
                if timeout is not None and time.monotonic() - start >= timeout:
                    with self._lock:
                        self._service(self._clock())
                        if self._rx_out:
                            return self._rx_out.popleft(), False
                    return None, False
                continue
            with self._lock:
                now = self._clock()
                self._check_recovery(now)
                if self._bus_off_until is not None and self._bus_off_drop_rx:
                    self._emit("recv", "bus_off_rx", msg.arbitration_id, "lost", bytes(msg.data or b""))
                    continue
                self._rx_out.extend(self._pipes["recv"].process(msg, now))

