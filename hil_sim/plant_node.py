"""The plant emulator's bus node: the time master that sends SYNC and sensor frames and integrates on torques.

``PlantNode(bus, scenario).run()`` wraps the pure :class:`hil_sim.plant.Plant` (built by
:mod:`hil_sim.plant_map` in the host's grasp geometry) in the tick protocol of docs/runtime.md. Per
control tick k (t = k / rate, s):

1. apply the scenario faults scheduled for tick k and the FaultInject frames received since tick k-1
   (both take effect in the step k -> k+1: the first sensor reading to show them is that of tick k+1);
2. send SYNC(k), then TipForce_Fi and Encoders_Fi of every finger (the readings of tick k), ObjectPose
   on host ticks (k % host_every == 0; the ground truth), and one PlantEvent per new plant event;
3. lockstep: wait for one ActuatorTorque_Fi per finger and, on host ticks, HostTick(k), or the wall-clock
   ``deadline_s``; a frame that does not come counts as missing and its actuator keeps its last torque;
   real time: sleep to the absolute wall-clock deadline of tick k+1 (late ticks and jitter counted);
4. ``plant.step(torques)``.

Real time guards its clock against stalls (docs/performance.md, "Real time"): :class:`RealtimePolicy`
runs the garbage collector in the slack of a tick (the heap frozen, automatic collection off, a
collection once a tick's work is done and the deadline is far enough) and switches threads every 0.5 ms;
a tick that starts more than a period late moves the schedule to now (``overrun="rebase"``) instead of
sending the lost ticks in a burst.

Every received frame goes through the DBC's receiver with ``now`` = simulated time; rejected frames are
counted by reason and change nothing; valid frames of other nodes (statuses, targets) are ignored.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import gc
import math
import sys
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.codec import SPLIT_IO_BUS
from cangrip.hil_sim.plant import FaultEvent
from cangrip.hil_sim.plant_map import (
    DEFAULT_SQUEEZE_N,
    PlantMapError,
    build_plant,
    event_frame,
    fault_schedule,
    faults_from_frame,
    host_every_ticks,
    wrap_angle,
)
from cangrip.hil_sim.scenario import Scenario

Mode = Literal["lockstep", "realtime"]
#: real time, a tick that starts more than a period late: "rebase" moves the schedule to now (one long
#: period, the lost ticks are not caught up); "catch_up" keeps the absolute deadlines (a burst of short ticks)
Overrun = Literal["rebase", "catch_up"]

#: real time: the longest blocking nap between two event-loop passes of a tick's last ``spin_s``, s
_NAP_S = 1e-4

#: plant event kinds that are faults (the rest are physics: contacts, slips, drops, ...)
_PHYSICS_KINDS = frozenset({"contact_made", "contact_lost", "slip_start", "slip_end", "joint_breakaway",
                            "joint_restick", "dropped", "regrasped", "nonfinite_command"})


class RealtimePolicy:
    """Real time: what else runs in this process kept off the ticks: the garbage collector runs in the
    plant's slack, not inside a tick's work, and a thread (the host's decisions in an executor) holds the
    interpreter for at most ``switch_interval_s`` at a time (``sys.setswitchinterval``; Python's default,
    5 ms, is more than a tick's slack).

    While active (``with RealtimePolicy(): ...``; reentrant, the outermost restores), the heap built so far is
    frozen (``gc.freeze()``: the nodes' long-lived objects are never traversed again) and automatic
    collection is off; :meth:`idle` is called by the plant when a tick's work is done and at least
    ``min_slack_s`` is left to its deadline, and collects the youngest generation whose count is over the
    threshold the collector had (gen 0: its allocations; gen 1 and 2: collections of the one below). So a
    collection never lands in a node's frame handling. A collection due but without slack for more than
    ``force_after`` times its threshold runs anyway (``forced``), so memory stays bounded when ticks have
    no slack. On exit the collector's enabled state and thresholds are restored and the heap unfrozen.

    ``figures()``: collections per generation while active, their total and longest wall time (s), and how
    many were forced; every collection is counted (``gc.callbacks``), also one another thread triggers.
    """

    _depth = 0
    _saved: tuple[bool, tuple[int, int, int], float] = (True, (700, 10, 10), 0.005)

    def __init__(self, *, min_slack_s: float = 0.001, force_after: int = 10,
                 switch_interval_s: float = 0.0005) -> None:
        self.switch_interval_s = switch_interval_s
        self.min_slack_s = min_slack_s
        self.force_after = force_after
        self.collections = [0, 0, 0]
        self.total_s = 0.0
        self.max_s = 0.0
        self.forced = 0
        self._t = 0.0
        self._enabled = True
        self._interval_s = switch_interval_s
        self._thresholds = (700, 10, 10)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t = time.perf_counter()
            return
        d = time.perf_counter() - self._t
        self.collections[info["generation"]] += 1
        self.total_s += d
        self.max_s = max(self.max_s, d)

    def __enter__(self) -> RealtimePolicy:
        if RealtimePolicy._depth == 0:
            RealtimePolicy._saved = (gc.isenabled(), gc.get_threshold(), sys.getswitchinterval())
            gc.collect()
            gc.freeze()
            gc.disable()
            sys.setswitchinterval(min(self.switch_interval_s, RealtimePolicy._saved[2]))
        RealtimePolicy._depth += 1
        self._interval_s = sys.getswitchinterval()
        enabled, t, _ = RealtimePolicy._saved
        self._enabled = enabled and t[0] > 0  # a collector that was off stays off: idle() never collects
        self._thresholds = (max(t[0], 1), max(t[1], 1), max(t[2], 1))
        gc.callbacks.append(self._on_gc)
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._on_gc)
        RealtimePolicy._depth -= 1
        if RealtimePolicy._depth == 0:
            enabled, thresholds, interval = RealtimePolicy._saved
            sys.setswitchinterval(interval)
            gc.set_threshold(*thresholds)
            gc.unfreeze()
            if enabled:
                gc.enable()

    def due(self) -> int:
        """The generation a collection is due for now (-1: none)."""
        c, t = gc.get_count(), self._thresholds
        if c[0] < t[0]:
            return -1
        return 2 if c[2] >= t[2] and c[1] >= t[1] else 1 if c[1] >= t[1] else 0

    def idle(self, slack_s: float) -> None:
        """The plant has ``slack_s`` (s) before its deadline: collect what is due, if the slack allows."""
        gen = self.due() if self._enabled else -1
        if gen < 0:
            return
        if slack_s >= self.min_slack_s:
            gc.collect(gen)
        elif gc.get_count()[0] >= self.force_after * self._thresholds[0]:
            self.forced += 1
            gc.collect(gen)

    def figures(self) -> dict[str, Any]:
        return {"policy": "slack" if self._enabled else "off", "collections": list(self.collections),
                "total_s": self.total_s, "max_s": self.max_s, "forced": self.forced,
                "switch_interval_s": self._interval_s}


@dataclass
class TruthRecord:
    """The true state at one host tick (the moment of that tick's readings), SI units, world frame."""

    tick: int
    time_s: float
    object_pose: list[float]
    """x m, y m, theta rad (counter-clockwise, not wrapped)."""
    q_rad: list[list[float]]
    """(n, 3) true joint angles."""
    tips_w_m: list[list[float]]
    """(n, 2) fingertip positions."""
    normal_force_N: list[float]
    force_on_object_w_N: list[list[float]]
    """(n, 2) force each tip exerts on the object."""
    contact: list[bool]
    slipping: list[bool]
    seized: list[list[bool]]
    dropped: bool


@dataclass
class PlantSummary:
    """What a plant node run did; ``to_json()`` gives the one-line summary (without the truth)."""

    mode: str
    kernel: str = ""
    """The plant's compiled substep kernel that ran: "c" (built at install) or "numba" (the fallback)."""
    ticks: int = 0
    """Control steps integrated."""
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    stopped: bool = False
    """True when ``stop()`` ended the run before the scenario's duration."""
    frames_sent: dict[str, int] = field(default_factory=dict)
    """By message base name (SYNC, Encoders, ...)."""
    send_failed: int = 0
    saturated: dict[str, int] = field(default_factory=dict)
    """Sent values clamped to the DBC's range, by "Message.Signal" (e.g. a spinning finger's Encoders)."""
    frames_received: dict[str, int] = field(default_factory=dict)
    """Accepted frames by base name."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Rejected frames by reason (``dbc.RejectReason`` values; also ``rx_overflow``: frames the receive
    queue dropped, and ``handler_error``: frames whose handling raised, which should never happen)."""
    ignored: int = 0
    """Valid-id frames of other nodes (statuses, targets, ...): not for the plant."""
    missing_torque: list[int] = field(default_factory=list)
    """Per finger (index 0 = finger 1): ticks without an ActuatorTorque frame (last torque held)."""
    extra_torque: list[int] = field(default_factory=list)
    """Per finger: ActuatorTorque frames beyond one per tick (the newest wins)."""
    missing_host_ticks: int = 0
    """Host ticks without HostTick(k) before the deadline (lockstep)."""
    host_tick_mismatch: int = 0
    """HostTick frames whose Tick is not the current tick."""
    host_tick_rejected: int = 0
    """HostTick frames the receiver rejected (E2E CRC, sequence, age, length): they close no tick (also
    counted in ``rejected`` by reason)."""
    deadline_waits: int = 0
    """Lockstep ticks that ended by the wall-clock deadline."""
    silent: list[dict[str, Any]] = field(default_factory=list)
    """When a node went silent (``silent_after`` ticks in a row without its frame: lockstep stops waiting
    for it) or came back: tick, node ("finger1".., "host"), silent."""
    fault_frames: int = 0
    """FaultInject frames accepted."""
    fault_frames_refused: list[str] = field(default_factory=list)
    """FaultInject frames accepted by the codec but not applicable (one line each)."""
    faults_applied: list[dict[str, Any]] = field(default_factory=list)
    """Each fault with the tick it took effect: tick, kind, finger (1-based), joint (1-based), source."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """Every plant event: tick, kind, finger (1-based, 0 = n.a.), joint (1-based, 0 = n.a.), detail."""
    event_frames: int = 0
    collisions: list[dict[str, Any]] = field(default_factory=list)
    """Link collision episodes (``Plant.collisions``): tick, t_s, finger, link, other, depth_m, ticks."""
    late_ticks: int = 0
    """Real time: ticks that started more than ``late_threshold_s`` after their deadline."""
    lateness_s: dict[str, float] = field(default_factory=dict)
    """Real time: p50 / p99 / max of tick start minus its deadline, s."""
    worst_ticks: list[dict[str, float]] = field(default_factory=list)
    """Real time: the (at most 5) latest tick starts, latest first: tick, late_s (what to look at first)."""
    rebased: int = 0
    """Real time, ``overrun="rebase"``: ticks that started more than a period late, after which the
    schedule was moved to now instead of catching up."""
    rebased_s: float = 0.0
    """Real time: the total wall time the schedule was moved by those, s (simulated time lags wall time by
    it)."""
    gc: dict[str, Any] = field(default_factory=dict)
    """Real time: the garbage collector's figures over the run and the switch interval in force
    (:meth:`RealtimePolicy.figures`; empty when ``gc_policy`` is off)."""
    dropped: bool = False
    """The object was dropped (every contact lost for longer than the plant's ``drop_after_s``) at some
    point of the run; ``dropped_at_tick`` is the first time, ``dropped_at_end`` whether it still was."""
    dropped_at_tick: int | None = None
    dropped_at_end: bool = False
    fixture: str = "none"
    """The scenario's boot fixture (``object.fixture``): none, operational or time."""
    fixture_released_tick: int | None = None
    """The tick the fixture released the object (None: no fixture, or still clamped at the end); the
    step from that tick on is the first the object makes free."""
    final_object_pose: list[float] = field(default_factory=list)
    """x m, y m, theta rad (not wrapped) after the last step."""
    truth: list[TruthRecord] = field(default_factory=list)
    """One record per host tick."""

    def to_json(self, truth: bool = False) -> dict[str, Any]:
        """A JSON-ready dict; the truth records only when asked (they are large)."""
        d = asdict(self)
        if not truth:
            d.pop("truth")
        return d


class PlantNode:
    """The plant's bus node.

    :param bus: the control bus (host <-> MCUs, ObjectPose, PlantEvent, FaultInject, HostTick) and, when
        ``io_bus`` is None, also the plant I/O (SYNC, Encoders, TipForce, ActuatorTorque). Never shut down
        here.
    :param scenario: what to simulate (fingers, object, faults, duration, rate, seed).
    :param proto: the protocol (default ``dbc.load_protocol()``).
    :param io_bus: optional second bus for the plant I/O (scenario.bus.layout "split"): SYNC goes on both,
        the messages of ``dbc.codec.SPLIT_IO_BUS`` on it, TipForce on the control bus.
    :param mode: "lockstep" (wait for the nodes each tick) or "realtime" (wall-clock ticks).
    :param deadline_s: lockstep: the longest wall-clock wait for a tick's frames, s.
    :param expect_host: lockstep: wait for HostTick(k) on host ticks (False for runs without a host).
    :param squeeze_N: initial normal force of each tip, N.
    :param late_threshold_s: real time: a tick starting later than this after its deadline is late, s.
    :param spin_s: real time: the last part of each tick, s, waited for by yielding event-loop passes
        rather than a timer (which can wake up to 1 ms late); 0 sleeps on the timer alone.
    :param overrun: real time, a tick starting more than a period late: "rebase" (default) moves the
        schedule to now (counted in ``rebased``), "catch_up" keeps the absolute deadlines.
    :param gc_policy: real time: run the garbage collector in the ticks' slack and shorten the threads'
        switch interval (:class:`RealtimePolicy`) while the node runs; False leaves both as they are.
    :param silent_after: lockstep: after this many consecutive ticks (host ticks for the host) without
        its frame, a node counts as silent and the plant stops waiting for it (its frames still count as
        missing) until it sends again; so a crashed MCU costs ``silent_after`` deadlines, not one per tick.
    """

    def __init__(
        self,
        bus: can.BusABC,
        scenario: Scenario,
        *,
        proto: dbc.Protocol | None = None,
        io_bus: can.BusABC | None = None,
        mode: Mode = "lockstep",
        deadline_s: float = 0.5,
        expect_host: bool = True,
        squeeze_N: float = DEFAULT_SQUEEZE_N,
        late_threshold_s: float = 0.002,
        spin_s: float = 0.0015,
        silent_after: int = 3,
        before_tick: Callable[[int], Awaitable[bool]] | None = None,
        overrun: Overrun = "rebase",
        gc_policy: bool = True,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"PlantNode: mode must be 'lockstep' or 'realtime', got {mode!r}")
        if overrun not in ("rebase", "catch_up"):
            raise ValueError(f"PlantNode: overrun must be 'rebase' or 'catch_up', got {overrun!r}")
        if not (isinstance(silent_after, int) and silent_after >= 1):
            raise ValueError(f"PlantNode: silent_after must be an int >= 1, got {silent_after!r}")
        if not (math.isfinite(deadline_s) and deadline_s > 0):
            raise ValueError(f"PlantNode: deadline_s must be a finite number > 0, got {deadline_s!r}")
        self.bus = bus
        self.io_bus = io_bus
        self.scenario = scenario
        self.mode: Mode = mode
        self.deadline_s = deadline_s
        self.expect_host = expect_host
        self.late_threshold_s = late_threshold_s
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"PlantNode: spin_s must be a finite number >= 0, got {spin_s!r}")
        self.spin_s = spin_s
        self.overrun: Overrun = overrun
        self.gc_policy = gc_policy
        #: the garbage collector policy of the run in progress (real time with ``gc_policy``), else None
        self.rt_gc: RealtimePolicy | None = None
        self.silent_after = silent_after
        #: awaited at the start of each tick k, just before its faults are applied and its SYNC sent (a test
        #: rig holds simulated time there: hil_sim.rig.Gate); False ends the run there, as stop() does
        self.before_tick = before_tick
        self.proto = dbc.load_protocol() if proto is None else proto
        p = self.proto
        self.plant, self.grasp, self.host_grasp = build_plant(scenario, squeeze_N=squeeze_N,
                                                              schedule=False)
        self.n = self.plant.n
        self.rate_hz = scenario.control_rate_hz
        self.dt_s = 1.0 / self.rate_hz
        self.n_ticks = round(scenario.duration_s * self.rate_hz)
        sync_cycle = p.info("SYNC").cycle_time_s
        host_cycle = p.info("HostTick").cycle_time_s
        if sync_cycle is None or host_cycle is None:
            raise PlantMapError("the DBC gives SYNC or HostTick no cycle time")
        self.host_every = host_every_ticks(host_cycle, self.dt_s)  # the DBC's host period at this rate
        self._schedule: list[FaultEvent] = fault_schedule(scenario, self.plant.config.actuator.torque_limit_Nm)
        fingers = range(1, self.n + 1)
        accept = p.names(["ActuatorTorque"], fingers) | {"HostTick", "FaultInject"}
        # the boot fixture (scenario.object.fixture): the object clamped until it releases
        self._fixture = scenario.object.fixture
        self._fixture_s = scenario.object.fixture_s
        self._operational = np.zeros(self.n, dtype=bool)  # each finger's last Status said OPERATIONAL
        self._all_operational_since: int | None = None
        self._status_index: dict[int, int] = {}
        self._state_operational = dbc.NodeState.OPERATIONAL.value
        if self._fixture != "none":
            self.plant.fix_object(True)
        if self._fixture == "operational":  # the rig watches the fingers' Status frames on the bus
            accept |= p.names(["Status"], fingers)
            self._status_index = {p.info("Status", f).frame_id: f - 1 for f in fingers}
        self._rx = p.receiver(accept)
        self._accept_ids = {p.messages[name].frame_id for name in accept}
        #: python-can ``can_filters`` for the plant's bus: the frames it takes (torques, HostTick, FaultInject,
        #: the fingers' Status with the boot fixture), as McuNode.can_filters and HostNode.can_filters
        self.can_filters = p.can_filters(accept)
        self._known_ids = {m.frame_id for m in p.messages.values()}
        self._enc_sync = p.encoder("SYNC")
        self._enc_pose = p.encoder("ObjectPose")
        self._enc_event = p.encoder("PlantEvent")
        #: the per-finger sensor frames (classic: TipForce and Encoders; FD: one Sensors frame each)
        self._packer = p.packer()
        self._torque_index = {p.info("ActuatorTorque", f).frame_id: f - 1 for f in fingers}
        kind_sig = next(s for s in p.info("FaultInject").signals if s.name == "Kind")
        self._kind_names: dict[int, str] = dict(kind_sig.choices)
        ev_info = p.info("PlantEvent")
        self._event_raw = {v: k for k, v in next(s for s in ev_info.signals if s.name == "Event").choices.items()}
        self._ev_kind_raw = {v: k for k, v in next(s for s in ev_info.signals if s.name == "Kind").choices.items()}
        # tick state
        self._tau = np.array(self.grasp.holding_torques, dtype=float)
        # per finger, Python lists (read and written per frame: no numpy call per frame or tick)
        self._got = [False] * self.n
        self._misses = [0] * self.n  # consecutive ticks without ActuatorTorque
        self._silent = [False] * self.n
        self._host_misses = 0
        self._host_silent = False
        self._host_needed = False
        self._host_done = False
        self._tick = 0
        self._now_s = 0.0
        self._pending_frames: list[dict[str, float | None]] = []
        self._done = asyncio.Event()
        self._stop = False
        self._events_sent = 0
        self._received: Counter[str] = Counter()
        self._handler_errors = 0
        self._sent: Counter[str] = Counter()
        self.summary = PlantSummary(mode=mode, kernel=self.plant.kernel, missing_torque=[0] * self.n,
                                    extra_torque=[0] * self.n, fixture=self._fixture)
        self._tasks: set[asyncio.Task[None]] = set()
        self._warm_kernel()

    def _warm_kernel(self) -> None:
        """Step a copy of the plant once, so the compiled kernel (numba: its import and its machine code,
        from the disk cache or compiled) is loaded before the run, not in its first tick: a real-time
        run's first tick is then not late, and a run's wall time is its loop's. The plant itself is not
        touched (a deep copy, its random generator's state included)."""
        copy.deepcopy(self.plant).step(list(self._tau))

    # ------------------------------------------------------------------ public

    def stop(self) -> None:
        """End the run now: a tick being waited for is not integrated (safe from a signal handler in the
        loop's thread)."""
        self._stop = True
        self._done.set()

    async def run(self) -> PlantSummary:
        """Run the scenario (or until :meth:`stop`) and return the summary; never raises on bad frames."""
        wall0 = time.perf_counter()
        ctl = AsyncBus(self.bus, shutdown_bus=False)
        io = ctl if self.io_bus is None else AsyncBus(self.io_bus, shutdown_bus=False)
        buses = [ctl] if io is ctl else [ctl, io]
        for ab in buses:
            task = asyncio.create_task(self._reader(ab), name=f"plant-reader-{len(self._tasks)}")
            self._tasks.add(task)
        rt_gc = RealtimePolicy() if self.mode == "realtime" and self.gc_policy else None
        try:
            with rt_gc if rt_gc is not None else contextlib.nullcontext():
                self.rt_gc = rt_gc
                await self._loop(ctl, io)
        finally:
            self.rt_gc = None
            if rt_gc is not None:
                self.summary.gc = rt_gc.figures()
            for task in self._tasks:
                task.cancel()
            for task in self._tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            self._tasks.clear()
            for ab in buses:
                await ab.aclose()
            self._finish(buses, time.perf_counter() - wall0)
        return self.summary

    # ------------------------------------------------------------------ the tick loop

    async def _sleep_until(self, target: float) -> None:
        """Real time: return at ``time.perf_counter()`` ``target`` (s), serving the other tasks meanwhile.

        asyncio's timers wake up late by up to a millisecond (the selector's timeout is in whole ms), so
        the sleep stops ``spin_s`` short of the deadline and the rest is a yielding wait: one event-loop
        pass at a time (the nodes' frames are handled in between), each followed by a nap of at most
        0.1 ms (so the wait does not take a core from the other processes), until the deadline. It yields at least
        once, also past the deadline (a late tick); the caller then gives the answers to the tick's frames
        that are on their way (the MCUs answered, the plant's reader has not run yet) two more passes."""
        spin = self.spin_s
        left = target - time.perf_counter()
        if self.rt_gc is not None:  # the tick's own work is done: the collector's turn, if there is slack
            self.rt_gc.idle(left)
            left = target - time.perf_counter()
        while True:
            if left > spin:
                await asyncio.sleep(left - spin)
            else:
                await asyncio.sleep(0)
                left = target - time.perf_counter()
                if left > 0:  # a nap of at most 0.1 ms: the core is left to the other processes meanwhile
                    time.sleep(min(left, _NAP_S))
            left = target - time.perf_counter()
            if left <= 0:
                return

    async def _loop(self, ctl: AsyncBus, io: AsyncBus) -> None:
        lateness: list[float] = []
        t0 = time.perf_counter()
        rebase = self.overrun == "rebase"
        split = io is not ctl
        for k in range(self.n_ticks):
            if self._stop:
                self.summary.stopped = True
                break
            self._tick, self._now_s = k, k * self.dt_s
            if self.plant.object_fixed:
                self._update_fixture(k)
            host_tick = k % self.host_every == 0
            self._got = [False] * self.n
            self._host_needed = host_tick and self.expect_host and self.mode == "lockstep"
            self._host_done = False
            self._done.clear()
            if self.before_tick is not None and not await self.before_tick(k):
                self.summary.stopped = True
                break
            self._apply_faults(k)  # scheduled, and FaultInject frames received: before SYNC(k)
            ts = self._now_s
            sync = self._enc_sync.encode({"Tick": k}, timestamp=ts)
            await self._send(io, sync, "SYNC")
            if split:
                await self._send(ctl, sync, "SYNC")
            for i in range(self.n):
                r = self.plant.sensors(i)
                f, q, b = r.tip_force_N.tolist(), r.angles_rad.tolist(), r.blocked
                pk = self._packer
                for label, msg in (
                    *pk.put("TipForce", {"Fx": f[0], "Fy": f[1]}, finger=i + 1, timestamp=ts),
                    *pk.put("Encoders", {"Q1": q[0], "Q2": q[1], "Q3": q[2], "Transducer1": int(b[0]),
                                         "Transducer2": int(b[1]), "Transducer3": int(b[2])},
                            finger=i + 1, timestamp=ts)):
                    await self._send(io if label in SPLIT_IO_BUS else ctl, msg, label)
            if host_tick:
                pose = self.plant.obj_pose
                await self._send(ctl, self._enc_pose.encode(
                    {"X": pose[0], "Y": pose[1], "Theta": wrap_angle(float(pose[2]))}, timestamp=ts),
                    "ObjectPose")
                self._record_truth(k)
            await self._send_events(ctl, ts)
            if self.mode == "lockstep":
                await self._wait_lockstep()
            else:
                target = t0 + (k + 1) * self.dt_s
                await self._sleep_until(target)
                for _ in range(2):  # a late tick: the answers already on their way are taken first
                    if self._complete():
                        break
                    await asyncio.sleep(0)
                late = time.perf_counter() - target
                lateness.append(late)
                if late > self.late_threshold_s:
                    self.summary.late_ticks += 1
                if rebase and late > self.dt_s:  # a stall: tick k+1 starts now, the next one a period later
                    t0 += late
                    self.summary.rebased += 1
                    self.summary.rebased_s += late
            if self._stop:  # stopped while waiting: this tick is not integrated (nor counted missing)
                self.summary.stopped = True
                break
            self._count_missing(host_tick)
            self.plant.step(list(self._tau))
            self.summary.ticks = k + 1
        self.summary.sim_time_s = self.plant.tick * self.dt_s
        if lateness:
            a = np.asarray(lateness)
            self.summary.lateness_s = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                                       "max": float(a.max())}
            worst = np.argsort(-a, kind="stable")[:5]  # lateness[j] is the start of tick j + 1
            self.summary.worst_ticks = [{"tick": int(j) + 1, "late_s": float(a[j])} for j in worst]

    async def _wait_lockstep(self) -> None:
        if self._complete():
            return
        try:
            async with asyncio.timeout(self.deadline_s):
                await self._done.wait()
        except TimeoutError:
            self.summary.deadline_waits += 1

    def _complete(self) -> bool:
        for got, silent in zip(self._got, self._silent, strict=True):
            if not (got or silent):
                return False
        return self._host_done or self._host_silent or not self._host_needed

    def _count_missing(self, host_tick: bool) -> None:
        s = self.summary
        got, misses, silent = self._got, self._misses, self._silent
        for i in range(self.n):
            if got[i]:
                misses[i] = 0
                continue
            s.missing_torque[i] += 1
            misses[i] += 1
            if misses[i] >= self.silent_after and not silent[i]:
                silent[i] = True
                s.silent.append({"tick": self._tick, "node": f"finger{i + 1}", "silent": True})
        if self._host_needed:
            if self._host_done:
                self._host_misses = 0
            else:
                s.missing_host_ticks += 1
                self._host_misses += 1
                if self._host_misses >= self.silent_after and not self._host_silent:
                    self._host_silent = True
                    s.silent.append({"tick": self._tick, "node": "host", "silent": True})

    def _update_fixture(self, k: int) -> None:
        """Release the clamped object at tick k when the scenario's fixture condition holds."""
        if self._fixture == "time":
            release = k * self.dt_s >= self._fixture_s - 1e-9
        elif self._fixture == "operational":
            if not self._operational.all():
                self._all_operational_since = None
                return
            if self._all_operational_since is None:
                self._all_operational_since = k
            release = (k - self._all_operational_since) * self.dt_s >= self._fixture_s - 1e-9
        else:
            return
        if release:
            self.plant.fix_object(False)
            self.summary.fixture_released_tick = k

    def _apply_faults(self, k: int) -> None:
        while self._schedule and self._schedule[0].tick <= k:
            ev = self._schedule.pop(0)
            self.plant.apply_fault(ev)
            self._note_fault(k, ev, "schedule")
        frames, self._pending_frames = self._pending_frames, []
        for values in frames:
            try:
                evs = faults_from_frame(values, self.n, k, self._kind_names)
            except PlantMapError as exc:
                self.summary.fault_frames_refused.append(f"tick {k}: {exc}")
                continue
            for ev in evs:
                self.plant.apply_fault(ev)
                self._note_fault(k, ev, "frame")

    def _note_fault(self, k: int, ev: FaultEvent, source: str) -> None:
        self.summary.faults_applied.append({"tick": k, "kind": ev.kind.value, "finger": ev.finger + 1,
                                            "joint": ev.joint + 1, "source": source})

    def _record_truth(self, k: int) -> None:
        st = self.plant.state
        self.summary.truth.append(TruthRecord(
            tick=k, time_s=k * self.dt_s, object_pose=st.object_pose.tolist(), q_rad=st.q_rad.tolist(),
            tips_w_m=st.tip_w_m.tolist(), normal_force_N=st.normal_force_N.tolist(),
            force_on_object_w_N=st.force_on_object_w_N.tolist(), contact=st.contact.tolist(),
            slipping=st.slipping.tolist(), seized=st.seized.tolist(), dropped=bool(st.dropped)))

    async def _send_events(self, ctl: AsyncBus, ts: float) -> None:
        events = self.plant.events
        while self._events_sent < len(events):
            ev = events[self._events_sent]
            self._events_sent += 1
            self.summary.events.append({"tick": ev.tick, "kind": ev.kind, "finger": ev.finger + 1,
                                        "joint": ev.joint + 1, "detail": ev.detail})
            values = event_frame(ev, self._event_raw, self._ev_kind_raw)
            if values is not None:
                await self._send(ctl, self._enc_event.encode(values, timestamp=ts), "PlantEvent")
                self.summary.event_frames += 1

    async def _send(self, ab: AsyncBus, msg: can.Message, base: str) -> None:
        if ab.send_nowait(msg) or await ab.send_retry(msg):
            self._sent[base] += 1
        else:
            self.summary.send_failed += 1

    # ------------------------------------------------------------------ receiving

    async def _reader(self, ab: AsyncBus) -> None:
        async for msg in ab:
            try:
                self._on_frame(msg)
            except Exception:  # a bad frame must never kill the loop: count it
                self._handler_errors += 1

    def _on_frame(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if fid not in self._accept_ids and fid in self._known_ids:
            self.summary.ignored += 1
            return
        res = self._rx.receive(msg, now=self._now_s)
        if not isinstance(res, dbc.Accepted):
            if res.name == "HostTick":  # a corrupted or stale batch marker closes nothing
                self.summary.host_tick_rejected += 1
            return  # counted by the receiver, by reason
        self._received[res.base] += 1
        v = res.values
        if res.base == "ActuatorTorque":
            i = self._torque_index[fid]
            self._tau[i] = (v["T1"], v["T2"], v["T3"])
            if self._got[i]:
                self.summary.extra_torque[i] += 1
            self._got[i] = True
            if self._silent[i]:
                self._silent[i] = False
                self.summary.silent.append({"tick": self._tick, "node": f"finger{i + 1}", "silent": False})
        elif res.base == "Status":
            self._operational[self._status_index[fid]] = v["State"] == self._state_operational
        elif res.base == "HostTick":
            if v["Tick"] == self._tick:
                self._host_done = True
                if self._host_silent:
                    self._host_silent = False
                    self.summary.silent.append({"tick": self._tick, "node": "host", "silent": False})
            else:
                self.summary.host_tick_mismatch += 1
        else:  # FaultInject
            self.summary.fault_frames += 1
            self._pending_frames.append(v)
        if self._complete():
            self._done.set()

    def _finish(self, buses: list[AsyncBus], wall_s: float) -> None:
        s = self.summary
        s.wall_s = wall_s
        drops = [e.tick for e in self.plant.events if e.kind == "dropped"]
        s.dropped, s.dropped_at_tick = bool(drops), (drops[0] if drops else None)
        s.dropped_at_end = bool(self.plant.state.dropped)
        s.final_object_pose = self.plant.obj_pose.tolist()
        s.collisions = [dict(c) for c in self.plant.collisions]
        s.frames_sent = dict(self._sent)
        s.frames_received = dict(self._received)
        s.rejected = {r.value: c for r, c in self._rx.rejected.items()}
        sensor_encs = sorted(self._packer.encoders, key=lambda e: (e.info.base == "TipForce", e.info.finger))
        encs = [self._enc_sync, self._enc_pose, self._enc_event, *sensor_encs]
        s.saturated = {f"{e.info.name}.{sig}": c for e in encs for sig, c in sorted(e.saturated.items())}
        if self._handler_errors:
            s.rejected["handler_error"] = self._handler_errors
        for ab in buses:
            if ab.stats.rx_overflow:
                s.rejected["rx_overflow"] = s.rejected.get("rx_overflow", 0) + ab.stats.rx_overflow
