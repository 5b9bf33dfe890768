"""The host coordinator's bus node: arms the fingers, streams tip targets and force set-points every host
tick, supervises heartbeats and statuses, and decides what to do on faults (CONTINUE/REPLAN/HOLD/RELEASE).

Two layers, as every node of the project:

- ``HostCore`` (pure, no I/O, no asyncio): ``on_frame(msg) -> [frames to send]``. Time is the plant's SYNC
  tick (``t = tick / control_rate_hz``, simulated s); on a host tick (``tick % host_every == 0``, host
  period from the DBC's cycle times) it runs node management, the fault decision and the set-points, and
  closes the batch with ``HostTick(tick)``.
- ``HostNode`` (the asyncio shell): handed its bus, moves frames between the bus and the core; in
  real-time mode it runs ``planner.decide`` in an executor while the core repeats the last set-points
  (the object kept still) until the result comes.

Conventions (docs/runtime.md, docs/host.md): set-points are in each finger's base frame (m, N: the force
the tip exerts on the object); a host tick at time t sends the plan's pose at ``t + lead_s`` (one host
period by default: the MCU reaches a target one host period after it gets it, docs/mcu.md).
"""

from __future__ import annotations

import asyncio
import copy
import enum
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, NodeCommand, NodeState, RejectReason
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.hil_sim.geometry import Grasp
from cangrip.hil_sim.scenario import Scenario
from cangrip.host.forces import ForceDistributor
from cangrip.host.planner import TOL_M, Action, Decision, FingerState, FingerStatus, decide, setpoints
from cangrip.host.scenario_map import ConfigItem, Offset, host_setup
from cangrip.host.supervisor import EventKind, Presence, Supervisor, SupervisorEvent
from cangrip.host.trajectory import Hold, Trajectory

LOG = logging.getLogger("cangrip.host")

ClockMode = Literal["lockstep", "realtime"]

#: How close (m) a finger must reach each tip target for the planner to count it as following, in the
#: node: 0.25 mm, the penetration of a 5 N contact (the blocked-finger limit) at the plant's default
#: 2e4 N/m contact stiffness; the planner's own 0.1 mm default is tighter than a compliant contact and
#: the 20 ms-old object pose (measured in closed loop: a seized finger is 0.15 mm off its hold target).
DECIDE_TOL_M = 2.5e-4

#: latched faults after which a finger's MCU drives no torque (docs/mcu.md); with any other fault in FAULT,
#: and in TIMEOUT, it holds its joints where they are under a torque cap
_ZERO_TORQUE_FAULTS = int(dbc.Fault.SENSOR_FAULT | dbc.Fault.INTERNAL)

#: frames the host listens to, per finger
FINGER_FRAMES = ("Status", "JointAngles", "JointMeasured", "Elbows", "TipReport", "ConfigAck", "Heartbeat")
#: system frames the host listens to
SYSTEM_FRAMES = ("SYNC", "ObjectPose", "PlantEvent")


class Arm(enum.Enum):
    """The host's node management of one finger."""

    WAITING = "waiting"  # not heard from (or lost / reset): arm it when it is alive
    CONFIGURING = "configuring"  # stop + clear + ConfigWrites sent, waiting for every ConfigAck
    STARTING = "starting"  # start sent, waiting for the finger to report operational
    RUNNING = "running"  # operational, streamed
    FAILED = "failed"  # refused its configuration or never acked / started: left out
    LOST = "lost"  # heartbeat lost while armed: left out, even when it comes back (no auto-resume)
    RELEASED = "released"  # stopped after a RELEASE


@dataclass
class _Arming:
    arm: Arm = Arm.WAITING
    since_s: float = 0.0
    pending: dict[tuple[int, int], float] = field(default_factory=dict)
    retries: int = 0
    cycles: int = 0
    failure: str = ""


@dataclass(frozen=True)
class DecisionEvent:
    """One fault-handling decision: when (tick, simulated s), what, why, and what triggered it."""

    tick: int
    t_s: float
    action: str
    reason: str
    trigger: str
    scale: float
    active: tuple[bool, ...]
    f_max_n: tuple[float, ...]
    wall_s: float  # wall time planner.decide took, s (diagnostic; not part of the deterministic run)
    applied_tick: int  # the host tick it took effect (= tick in lockstep; later in real-time mode)


@dataclass(frozen=True)
class NodeEvent:
    """A supervision or node-management event of one finger (1..8)."""

    tick: int
    t_s: float
    finger: int
    kind: str
    detail: str


@dataclass
class HostSummary:
    """What the host node did, returned by ``HostNode.run``."""

    host_ticks: int = 0
    last_tick: int | None = None
    frames_received: int = 0
    frames_accepted: int = 0
    frames_sent: dict[str, int] = field(default_factory=dict)
    send_failed: int = 0
    encode_errors: int = 0
    internal_errors: int = 0
    #: rejected frames by reason (frames this node does not listen to are in ``ignored``)
    rejected: dict[str, int] = field(default_factory=dict)
    ignored: int = 0
    #: per finger: host ticks on which the previous host tick's Status had not arrived
    missing_status: dict[int, int] = field(default_factory=dict)
    decisions: list[DecisionEvent] = field(default_factory=list)
    events: list[NodeEvent] = field(default_factory=list)
    fingers: dict[int, dict[str, object]] = field(default_factory=dict)
    setpoints_infeasible: int = 0
    torque_rows_dropped: int = 0
    mode: str = "follow"
    plant_events: dict[str, int] = field(default_factory=dict)
    #: largest |object position - plan position| seen in ObjectPose, m (None: no ObjectPose received)
    max_pose_error_m: float | None = None
    decide_wall_max_s: float = 0.0
    #: host ticks that repeated the last set-points while a decision was under way (real-time mode)
    frozen_ticks: int = 0


@dataclass(frozen=True)
class DecisionRequest:
    """Everything ``planner.decide`` needs, frozen at the host tick that asked (runs anywhere)."""

    tick: int
    t_s: float
    trigger: str
    key: tuple[tuple[FingerState, tuple[bool, bool, bool]], ...]
    grasp: Grasp
    fingers: tuple[FingerStatus, ...]
    plan: Trajectory
    t_rel_s: float
    distributor: ForceDistributor
    period_s: float
    tol_m: float = TOL_M
    #: the plan re-anchored on the measured object pose (None: not available)
    anchored: Trajectory | None = None

    def run(self) -> tuple[Decision, float]:
        """(the decision, the wall time it took in s); a planner error becomes a HOLD at the current
        pose (never raises).

        With an ``anchored`` plan: first only the CONTINUE check on the nominal plan (``decide`` without
        bisection); if every finger can go on with it, that is the decision (the nominal path, no
        measurement lag baked in); otherwise the full decision starts from the measured pose."""
        t0 = time.perf_counter()
        try:
            d = self._decide(self.plan, 0 if self.anchored is not None else 12)
            if self.anchored is not None and d.action is not Action.CONTINUE:
                d = self._decide(self.anchored, 12)
        except Exception as exc:  # the coordinator must keep going: hold instead
            pose = self.plan.sample(self.t_rel_s).pose
            active = tuple(f.state is FingerState.OPERATIONAL for f in self.fingers)
            d = Decision(Action.HOLD, f"planner failed ({type(exc).__name__}: {exc}): holding",
                         Hold((float(pose[0]), float(pose[1]), float(pose[2])), 1e6), active,
                         tuple(float(v) for v in self.distributor.f_max_n), 0.0, ())
        return d, time.perf_counter() - t0

    def _decide(self, plan: Trajectory, bisection_steps: int) -> Decision:
        return decide(self.grasp, self.fingers, plan, self.t_rel_s, self.distributor, period_s=self.period_s,
                      tol_m=self.tol_m, bisection_steps=bisection_steps, first_finger=1)


class HostCore:
    """The host coordinator's logic, pure: frames in, frames out (see the module doc).

    :param scenario: the run (fingers, object, trajectory, rate).
    :param proto: the protocol (default ``dbc.load_protocol()``).
    :param inline_decisions: call ``planner.decide`` inside ``on_frame`` (lockstep); else queue a
        ``DecisionRequest`` for ``take_request`` and apply the result given to ``deliver``.
    :param base_dir: folder of the scenario file (for a trajectory file path).
    :param boot_deadline_s: simulated time after the first SYNC for a finger to appear, s.
    :param config_timeout_s: time to wait for ConfigAcks (and for the start) before resending, s.
    :param config_retries: resends before a finger is left out (FAILED).
    :param release_ramp_s: time to ramp the forces to zero on RELEASE before the stop, s.
    :param lead_s: how far ahead of the tick time the plan is sampled, s (None: one host period).
    :param anchor: "measured": decisions start the plan from the last ObjectPose; "plan": from the plan.
    :param decide_tol_m: the planner's follow tolerance, m (see ``DECIDE_TOL_M``).
    :param rearm_recovered: re-arm a finger whose heartbeat comes back after a loss (default False: it
        stays marked lost, no automatic resume; a finger that resets, i.e. sends a boot-up frame, is
        always re-armed).
    """

    def __init__(self, scenario: Scenario, *, proto: dbc.Protocol | None = None, inline_decisions: bool = True,
                 base_dir: str | Path | None = None, boot_deadline_s: float = 1.0,
                 config_timeout_s: float = 0.2, config_retries: int = 3, release_ramp_s: float = 0.25,
                 lead_s: float | None = None, anchor: str = "measured",
                 decide_tol_m: float = DECIDE_TOL_M, rearm_recovered: bool = False) -> None:
        self.proto = dbc.load_protocol() if proto is None else proto
        self.scenario = scenario
        self.fingers = tuple(range(1, scenario.fingers.count + 1))
        self.rate_hz = float(scenario.control_rate_hz)
        sync_s = self._cycle("SYNC", None)
        self.host_every = max(1, round(self._cycle("HostTick", None) / sync_s))
        self.heartbeat_every = max(1, round(self._cycle("Heartbeat", 1) / sync_s))
        self.host_period_s = self.host_every / self.rate_hz
        self.lead_s = self.host_period_s if lead_s is None else float(lead_s)
        hb_period_s = self.heartbeat_every / self.rate_hz
        setup = host_setup(scenario, base_dir=base_dir, heartbeat_period_s=hb_period_s)
        self.grasp = setup.grasp
        self.distributor = setup.distributor
        self.stops = setup.stops_rad
        self.q0 = setup.q0_rad
        self.config_items: tuple[ConfigItem, ...] = setup.config
        # each finger's whole list (the common items, then its gravity in its base frame when the plane is vertical)
        self.finger_config: dict[int, tuple[ConfigItem, ...]] = setup.finger_config
        self.supervisor = Supervisor(self.fingers, hb_period_s, boot_deadline_s=boot_deadline_s)
        self.inline = inline_decisions
        # decide() runs in another thread in real-time mode: give it its own distributor (solver caches)
        self._plan_dist = self.distributor if inline_decisions else copy.deepcopy(self.distributor)
        self.config_timeout_s = config_timeout_s
        self.config_retries = config_retries
        self.release_ramp_s = release_ramp_s
        if anchor not in ("measured", "plan"):
            raise ValueError(f"HostCore anchor: expected 'measured' or 'plan', got {anchor!r}")
        self.anchor = anchor
        self.decide_tol_m = decide_tol_m
        self.rearm_recovered = rearm_recovered
        self._pose_meas: tuple[float, np.ndarray] | None = None  # (t_s, measured object pose)
        accept = self.proto.names(FINGER_FRAMES, self.fingers) | set(SYSTEM_FRAMES)
        self.rx = self.proto.receiver(accept)
        #: DBC ids the host does not take (sensor and torque frames): counted as the receiver would
        #: (NOT_ACCEPTED) without decoding or building a Rejected
        self._ignored_ids = frozenset(m.frame_id for m in self.proto.messages.values() if m.name not in accept)
        #: python-can ``can_filters`` for the host's bus: the frames it takes (see McuNode.can_filters)
        self.can_filters = self.proto.can_filters(accept)
        self._enc: dict[tuple[str, int | None], dbc.Encoder] = {}
        for f in self.fingers:
            for base in ("NodeCommand", "ConfigWrite", "TipTarget", "ForceSetpoint"):
                self._enc[(base, f)] = self.proto.encoder(base, f)
        self._enc[("HostTick", None)] = self.proto.encoder("HostTick")
        self.arming = {f: _Arming() for f in self.fingers}
        # the plan: plan time = simulated time - plan_t0
        self.plan: Trajectory = setup.trajectory
        self.plan_t0 = 0.0
        self.active: tuple[bool, ...] = tuple(True for _ in self.fingers)
        self.f_max: tuple[float, ...] = tuple(float(v) for v in self.distributor.f_max_n)
        self.mode = "follow"  # follow | hold | release | released
        self.operating = False
        self._decided_key = self._nominal_key()
        self._infeasible_pending = False
        self._request: DecisionRequest | None = None
        self._outstanding = False
        self._delivered: tuple[DecisionRequest, Decision, float] | None = None
        self._last_forces = np.zeros((len(self.fingers), 2))
        self._last_targets = self.grasp.tip_targets(self.plan.sample(0.0).pose)
        self._release_t0 = 0.0
        self._release_forces = np.zeros((len(self.fingers), 2))
        self.tick: int | None = None
        self.t_s = 0.0
        self.s = HostSummary(missing_status={f: 0 for f in self.fingers})
        self._sent: Counter[str] = Counter()
        self._plant_events: Counter[str] = Counter()

    # ---- helpers ----------------------------------------------------------------------------------

    def _cycle(self, base: str, finger: int | None) -> float:
        c = self.proto.info(base, finger).cycle_time_s
        if c is None or not c > 0.0:
            raise dbc.ProtocolError(f"{base}: the DBC gives it no cycle time (GenMsgCycleTime)")
        return c

    def _nominal_key(self) -> tuple[tuple[FingerState, tuple[bool, bool, bool]], ...]:
        return tuple((FingerState.OPERATIONAL, (False, False, False)) for _ in self.fingers)

    def _event(self, finger: int, kind: str, detail: str, level: int = logging.INFO) -> None:
        tick = -1 if self.tick is None else self.tick
        self.s.events.append(NodeEvent(tick, self.t_s, finger, kind, detail))
        LOG.log(level, "tick %d t=%.3f s finger %d %s: %s", tick, self.t_s, finger, kind, detail)

    def _encode(self, out: list[can.Message], base: str, finger: int | None,
                values: dict[str, float | None]) -> None:
        try:
            out.append(self._enc[(base, finger)].encode(values, timestamp=self.t_s))
        except dbc.EncodeError as exc:  # never let one bad value stop the batch
            self.s.encode_errors += 1
            LOG.error("tick %s: %s", self.tick, exc)
            return
        self._sent[base] += 1

    def _command(self, out: list[can.Message], finger: int, cmd: NodeCommand) -> None:
        self._encode(out, "NodeCommand", finger, {"Command": int(cmd)})

    def planner_state(self, finger: int) -> FingerState:
        """What the planner is told about a finger: OPERATIONAL only when running, heard from and in
        state operational; LOST when not armed or not heard from; HOLDING when it reports TIMEOUT, or FAULT
        without a zero-torque fault (its MCU then holds its joints where they are, on the object:
        docs/mcu.md); FAULTED otherwise."""
        a, v = self.arming[finger], self.supervisor.views[finger]
        if a.arm is not Arm.RUNNING or v.presence is not Presence.ALIVE:
            return FingerState.LOST
        if v.state is NodeState.OPERATIONAL:
            return FingerState.OPERATIONAL
        if v.state is NodeState.TIMEOUT or (v.state is NodeState.FAULT and not v.faults & _ZERO_TORQUE_FAULTS):
            return FingerState.HOLDING
        return FingerState.FAULTED

    def planner_q(self, finger: int) -> tuple[float, float, float]:
        """The finger's joint angles for the planner, rad: the IK's planned angles (they belong to the
        target the finger is reaching now), with blocked joints at their measured angle; the initial
        configuration before any report; clamped into the stops."""
        v = self.supervisor.views[finger]
        q = list(self.q0[finger - 1])
        if v.planned_rad is not None and all(math.isfinite(x) for x in v.planned_rad):
            q = list(v.planned_rad)
        elif v.measured_complete is not None:
            q = list(v.measured_complete)
        if v.measured_rad is not None:
            for j, b in enumerate(v.blocked):
                m = v.measured_rad[j]
                if b and m is not None and math.isfinite(m):
                    q[j] = float(m)
        for j, (lo, hi) in enumerate(self.stops):
            q[j] = min(max(q[j], lo), hi)
        return (q[0], q[1], q[2])

    def _key(self) -> tuple[tuple[FingerState, tuple[bool, bool, bool]], ...]:
        out = []
        for f in self.fingers:
            st = self.planner_state(f)
            bl = self.supervisor.views[f].blocked if st is FingerState.OPERATIONAL else (False, False, False)
            out.append((st, bl))
        return tuple(out)

    def _streamed(self, finger: int) -> bool:
        a, v = self.arming[finger], self.supervisor.views[finger]
        return (a.arm in (Arm.STARTING, Arm.RUNNING) and v.presence is Presence.ALIVE
                and v.state not in (NodeState.FAULT, NodeState.TIMEOUT))

    # ---- frames in --------------------------------------------------------------------------------

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Take one received frame; returns the frames to send now, in order (a host tick's batch)."""
        self.s.frames_received += 1
        if msg.arbitration_id in self._ignored_ids:
            self.rx.rejected[RejectReason.NOT_ACCEPTED] += 1
            return []
        res = self.rx.receive(msg, now=self.t_s)
        if not isinstance(res, Accepted):
            return []
        self.s.frames_accepted += 1
        if res.base == "SYNC":
            return self._on_sync(int(res.values["Tick"] or 0))
        if res.base == "ConfigAck":
            self._on_ack(res)
        elif res.base == "ObjectPose":
            self._on_pose(res)
        elif res.base == "PlantEvent":
            ev = res.values.get("Event")
            self._plant_events[dbc.PlantEventKind(int(ev)).name.lower() if ev is not None else "?"] += 1
        else:
            self._supervision(self.supervisor.on_frame(res, self.t_s))
        return []

    def _on_ack(self, res: Accepted) -> None:
        assert res.finger is not None
        a = self.arming.get(res.finger)
        if a is None or a.arm is not Arm.CONFIGURING:
            return
        key = (int(res.values["ParamId"] or 0), int(res.values["Index"] or 0))
        if key not in a.pending:
            return
        want = a.pending[key]
        result = ConfigResult(int(res.values["Result"] or 0))
        got = res.values["Value"]
        if result is not ConfigResult.OK:
            a.failure = f"{dbc.ParamId(key[0]).name.lower()}[{key[1]}] = {want:g} refused: {result.name.lower()}"
        elif got is None or not math.isclose(got, float(np.float32(want)), rel_tol=1e-6, abs_tol=1e-12):
            a.failure = f"{dbc.ParamId(key[0]).name.lower()}[{key[1]}] acked {got} instead of {want:g}"
        else:
            del a.pending[key]

    def _on_pose(self, res: Accepted) -> None:
        if self.mode not in ("follow", "hold") or self.tick is None:
            return
        x, y = res.values.get("X"), res.values.get("Y")
        if x is None or y is None:
            return
        th = res.values.get("Theta")
        self._pose_meas = (self.t_s, np.array([x, y, 0.0 if th is None else th]))
        want = self.plan.sample(max(self.t_s - self.plan_t0, 0.0)).pose
        err = math.hypot(x - want[0], y - want[1])
        if self.s.max_pose_error_m is None or err > self.s.max_pose_error_m:
            self.s.max_pose_error_m = err

    def _supervision(self, events: list[SupervisorEvent]) -> None:
        for e in events:
            lost = e.kind in (EventKind.LOST, EventKind.BOOT_MISSING, EventKind.RESET)
            self._event(e.finger, e.kind.value, e.detail, logging.WARNING if lost else logging.INFO)
            a = self.arming[e.finger]
            armed = a.arm in (Arm.CONFIGURING, Arm.STARTING, Arm.RUNNING)
            if e.kind is EventKind.LOST and armed:
                a.arm = Arm.LOST  # marked; it carries nothing and is not resumed when it comes back
            elif (e.kind is EventKind.RESET and (armed or a.arm is Arm.LOST)) or (
                    e.kind is EventKind.RECOVERED and a.arm is Arm.LOST and self.rearm_recovered):
                a.arm = Arm.WAITING  # re-armed now that it is alive: stop, clear, configure, start
                self._event(e.finger, "rearm", f"after {e.kind.value}: stop, clear, configure, start")

    # ---- the host tick ----------------------------------------------------------------------------

    def _on_sync(self, tick: int) -> list[can.Message]:
        self.tick = tick
        self.t_s = tick / self.rate_hz
        self.supervisor.start(self.t_s)
        self._supervision(self.supervisor.check(self.t_s))
        if tick % self.host_every:
            return []
        out: list[can.Message] = []
        self.s.host_ticks += 1
        self.s.last_tick = tick
        self._count_missing()
        self._manage(out)
        self._faults()
        self._setpoints(out)
        self._encode(out, "HostTick", None, {"Tick": tick})
        return out

    def _count_missing(self) -> None:
        for f in self.fingers:
            v = self.supervisor.views[f]
            if self.arming[f].arm is Arm.RUNNING and (
                    v.last_status_s is None or v.last_status_s < self.t_s - self.host_period_s - 1e-9):
                self.s.missing_status[f] += 1

    def _manage(self, out: list[can.Message]) -> None:
        t = self.t_s
        for f in self.fingers:
            a, v = self.arming[f], self.supervisor.views[f]
            if a.arm is Arm.WAITING and v.presence is Presence.ALIVE and self.mode in ("follow", "hold"):
                self._command(out, f, NodeCommand.STOP)
                self._command(out, f, NodeCommand.CLEAR_FAULTS)
                # a finger latched in TIMEOUT/FAULT refuses the first STOP and CLEAR returns it to where it
                # was (operational): this STOP brings it to PREOP for the ConfigWrites. It also covers a
                # restarted host, whose first command the finger's E2E re-sync drops (docs/reliability.md).
                self._command(out, f, NodeCommand.STOP)
                a.pending = {}
                items = self.finger_config.get(f, self.config_items)
                for it in items:
                    self._encode(out, "ConfigWrite", f,
                                 {"ParamId": int(it.param), "Index": it.index, "Value": it.value})
                    a.pending[(int(it.param), it.index)] = it.value
                a.arm, a.since_s, a.retries, a.failure = Arm.CONFIGURING, t, 0, ""
                a.cycles += 1
                self._event(f, "configure", f"stop, clear, stop, {len(items)} ConfigWrites")
            elif a.arm is Arm.CONFIGURING:
                if a.failure:
                    a.arm = Arm.FAILED
                    self._event(f, "config_failed", a.failure, logging.ERROR)
                elif not a.pending:
                    self._command(out, f, NodeCommand.START)
                    a.arm, a.since_s, a.retries = Arm.STARTING, t, 0
                    self._event(f, "start", "every ConfigAck ok: start")
                elif t - a.since_s > self.config_timeout_s + 1e-9:
                    if a.retries >= self.config_retries:
                        a.arm, a.failure = Arm.FAILED, f"{len(a.pending)} ConfigAcks missing after {a.retries} resends"
                        self._event(f, "config_failed", a.failure, logging.ERROR)
                    else:
                        a.retries += 1
                        a.since_s = t
                        for (pid, idx), val in a.pending.items():
                            self._encode(out, "ConfigWrite", f, {"ParamId": pid, "Index": idx, "Value": val})
                        self._event(f, "config_resend", f"{len(a.pending)} ConfigWrites without ack")
            elif a.arm is Arm.STARTING:
                if v.state is NodeState.OPERATIONAL and v.state_s is not None and v.state_s > a.since_s:
                    a.arm = Arm.RUNNING
                    self._event(f, "running", "reports operational")
                elif t - a.since_s > self.config_timeout_s + 1e-9:
                    if a.retries >= self.config_retries:
                        a.arm, a.failure = Arm.FAILED, f"not operational after {a.retries + 1} starts"
                        self._event(f, "start_failed", a.failure, logging.ERROR)
                    else:
                        a.retries += 1
                        a.since_s = t
                        self._command(out, f, NodeCommand.START)
        if not self.operating and all(
                self.arming[f].arm in (Arm.RUNNING, Arm.FAILED)
                or self.supervisor.views[f].presence is Presence.LOST for f in self.fingers):
            self.operating = True
            self._event(0, "operating", "every finger running or left out")

    def _faults(self) -> None:
        if self._delivered is not None:
            req, d, wall = self._delivered
            self._delivered = None
            self._outstanding = False
            self._apply(req, d, wall)
        if not self.operating or self.mode not in ("follow", "hold") or self._outstanding:
            return
        key = self._key()
        if key == self._decided_key and not self._infeasible_pending:
            return
        trigger = self._describe(self._decided_key, key)
        if self._infeasible_pending:
            trigger = f"{trigger}; " if trigger else ""
            trigger += "force distribution infeasible"
        t_rel = self.t_s - self.plan_t0
        plan = self.plan
        if t_rel > plan.duration_s:
            pose = plan.sample(plan.duration_s).pose
            plan, t_rel = Hold((float(pose[0]), float(pose[1]), float(pose[2])), 1e6), 0.0
            self.plan, self.plan_t0 = plan, self.t_s
        anchored = self._anchored(plan, t_rel)
        statuses = tuple(FingerStatus(st, self.planner_q(f), bl, self.stops)
                         for f, (st, bl) in zip(self.fingers, key, strict=True))
        req = DecisionRequest(self.tick or 0, self.t_s, trigger, key, self.grasp, statuses, plan, max(t_rel, 0.0),
                              self._plan_dist, self.host_period_s, self.decide_tol_m,
                              None if anchored is plan else anchored)
        if self.inline:
            d, wall = req.run()
            self._apply(req, d, wall)
        else:
            self._request = req
            self._outstanding = True

    def _anchored(self, plan: Trajectory, t_rel: float) -> Trajectory:
        """The plan moved so that it passes through the last measured object pose (ObjectPose, no older
        than two host periods) at the decision time (``anchor`` "measured"); else the plan itself. After a
        seizure the object is held where the seized finger stopped it, not where the plan would be."""
        if self.anchor != "measured" or self._pose_meas is None:
            return plan
        t_m, pose = self._pose_meas
        if self.t_s - t_m > 2 * self.host_period_s + 1e-9:
            return plan
        d = pose - plan.sample(t_rel).pose
        d[2] = math.remainder(float(d[2]), 2 * math.pi)
        return Offset(plan, (float(d[0]), float(d[1]), float(d[2])))

    @staticmethod
    def _describe(old: tuple[tuple[FingerState, tuple[bool, bool, bool]], ...],
                  new: tuple[tuple[FingerState, tuple[bool, bool, bool]], ...]) -> str:
        parts = []
        for i, (o, n) in enumerate(zip(old, new, strict=True), 1):
            if o != n:
                def fmt(k: tuple[FingerState, tuple[bool, bool, bool]]) -> str:
                    mask = "".join(str(j + 1) for j, b in enumerate(k[1]) if b)
                    return k[0].value + (f" blocked {mask}" if mask else "")
                parts.append(f"finger {i}: {fmt(o)} -> {fmt(n)}")
        return "; ".join(parts)

    def _apply(self, req: DecisionRequest, d: Decision, wall_s: float) -> None:
        self.s.decide_wall_max_s = max(self.s.decide_wall_max_s, wall_s)
        ev = DecisionEvent(req.tick, req.t_s, d.action.value, d.reason, req.trigger, d.scale, d.active,
                           d.f_max_n, wall_s, req.tick if self.tick is None else self.tick)
        self.s.decisions.append(ev)
        level = logging.INFO if d.action is Action.CONTINUE else logging.WARNING
        LOG.log(level, "tick %d t=%.3f s decision %s (%s): %s", req.tick, req.t_s, d.action.value.upper(),
                req.trigger, d.reason)
        self._decided_key = req.key
        self._infeasible_pending = False
        self.active, self.f_max = d.active, d.f_max_n
        if d.action is Action.RELEASE or d.trajectory is None:
            self.mode = "release"
            self._release_t0 = self.t_s
            self._release_forces = self._last_forces.copy()
            return
        # the plan's t = 0 is the pose at the request; in real time the object was kept there meanwhile,
        # so the plan starts now (in lockstep now is the request's tick)
        self.plan, self.plan_t0 = d.trajectory, self.t_s
        self.mode = "hold" if d.action is Action.HOLD else "follow"

    def _setpoints(self, out: list[can.Message]) -> None:
        if self.mode == "released":
            return
        if self.mode == "release":
            frac = max(0.0, 1.0 - (self.t_s - self._release_t0) / self.release_ramp_s)
            targets, forces = self._last_targets, self._release_forces * frac
            if frac <= 0.0:
                for f in self.fingers:
                    if self.arming[f].arm in (Arm.STARTING, Arm.RUNNING):
                        self._command(out, f, NodeCommand.STOP)
                        self.arming[f].arm = Arm.RELEASED
                self.mode = "released"
                self._event(0, "released", "forces ramped to zero, every finger stopped")
                return
        elif self._outstanding:  # real time, decision under way: the last set-points, the object kept still
            targets, forces = self._last_targets, self._last_forces
            self.s.frozen_ticks += 1
        else:
            targets, forces = self._compute()
        for i, f in enumerate(self.fingers):
            if not self._streamed(f):
                continue
            self._encode(out, "TipTarget", f, {"X": float(targets[i, 0]), "Y": float(targets[i, 1]), "Phi": None})
            self._encode(out, "ForceSetpoint", f, {"Fx": float(forces[i, 0]), "Fy": float(forces[i, 1])})

    def _compute(self) -> tuple[np.ndarray, np.ndarray]:
        t_plan = max(self.t_s + self.lead_s - self.plan_t0, 0.0)
        if self.operating:  # a finger lost since the last decision carries nothing from now on
            act = [a and self.planner_state(f) is FingerState.OPERATIONAL
                   for f, a in zip(self.fingers, self.active, strict=True)]
        else:  # boot: every finger holds its share (the plant starts with the object squeezed)
            act = list(self.active)
        if not any(act):
            self._last_targets = self.grasp.tip_targets(self.plan.sample(t_plan).pose)
            self.s.setpoints_infeasible += 1
            self._infeasible_pending = True
            return self._last_targets, self._last_forces
        qs: list[tuple[float, float, float] | None] = [self.planner_q(f) if a else None
                                                         for f, a in zip(self.fingers, act, strict=True)]
        blocked = [self.supervisor.views[f].blocked for f in self.fingers]
        sp = setpoints(self.grasp, self.plan, t_plan, self.distributor, active=act, f_max_n=self.f_max,
                       joint_angles_rad=qs, blocked=blocked)
        if not sp.result.ok:  # measured angles can make the torque rows too tight: without them
            self.s.torque_rows_dropped += 1
            sp = setpoints(self.grasp, self.plan, t_plan, self.distributor, active=act, f_max_n=self.f_max)
        self._last_targets = sp.tip_targets_m
        if sp.result.ok:
            self._last_forces = sp.forces_local_n
        else:  # keep the last feasible forces and ask the planner
            self.s.setpoints_infeasible += 1
            self._infeasible_pending = True
        return sp.tip_targets_m, self._last_forces

    # ---- decisions off the loop (real-time mode) ----------------------------------------------------

    def take_request(self) -> DecisionRequest | None:
        """The decision asked for on the last host tick, if any (real-time mode; once)."""
        req, self._request = self._request, None
        return req

    def deliver(self, req: DecisionRequest, decision: Decision, wall_s: float) -> None:
        """Hand in the result of a request; it is applied at the start of the next host tick."""
        self._delivered = (req, decision, wall_s)

    def note_send_failed(self) -> None:
        self.s.send_failed += 1

    def note_internal_error(self) -> None:
        self.s.internal_errors += 1

    # ---- summary ----------------------------------------------------------------------------------

    def summary(self) -> HostSummary:
        """The figures so far."""
        s = self.s
        s.frames_sent = dict(sorted(self._sent.items()))
        s.rejected = {r.value: n for r, n in sorted(self.rx.rejected.items(), key=lambda kv: kv[0].value)
                      if r is not RejectReason.NOT_ACCEPTED}
        s.ignored = self.rx.rejected.get(RejectReason.NOT_ACCEPTED, 0)
        s.mode = self.mode
        s.plant_events = dict(sorted(self._plant_events.items()))
        s.fingers = {}
        for f in self.fingers:
            a, v = self.arming[f], self.supervisor.views[f]
            s.fingers[f] = {
                "arm": a.arm.value, "presence": v.presence.value,
                "state": None if v.state is None else v.state.name.lower(), "faults": v.faults,
                "blocked_mask": v.blocked_mask, "boots": v.boots, "resets": v.resets, "timeouts": v.timeouts,
                "arm_cycles": a.cycles, "failure": a.failure,
            }
        return s


class HostNode:
    """The host coordinator on a bus (see the module doc).

    :param bus: its python-can bus (handed in, never created; wrapped in an ``AsyncBus`` that does not
        shut it down).
    :param scenario: the run.
    :param proto: the protocol (default ``dbc.load_protocol()``).
    :param clock_mode: "lockstep" (decisions inline: the plant waits for HostTick) or "realtime"
        (decisions in an executor, the last plan streamed meanwhile); default the scenario's mode.
    Other keywords go to ``HostCore``.
    """

    def __init__(self, bus: can.BusABC, scenario: Scenario, *, proto: dbc.Protocol | None = None,
                 clock_mode: ClockMode | None = None, base_dir: str | Path | None = None,
                 **core_options: float | int | None) -> None:
        self.bus = bus
        self.clock_mode: ClockMode = scenario.mode if clock_mode is None else clock_mode
        if self.clock_mode not in ("lockstep", "realtime"):
            raise ValueError(f"HostNode clock_mode: expected 'lockstep' or 'realtime', got {self.clock_mode!r}")
        self.core = HostCore(scenario, proto=proto, inline_decisions=self.clock_mode == "lockstep",
                             base_dir=base_dir, **core_options)  # type: ignore[arg-type]
        self._stopping = False
        self._future: asyncio.Future[tuple[Decision, float]] | None = None
        self._future_req: DecisionRequest | None = None
        self.ready = asyncio.Event()
        self.abus: AsyncBus | None = None

    @property
    def can_filters(self) -> list[can.typechecking.CanFilter]:
        """python-can ``can_filters`` for the host's bus: the frames it takes."""
        return self.core.can_filters

    def stop(self) -> None:
        """Ask ``run`` to return (within its 50 ms poll)."""
        self._stopping = True

    async def run(self) -> HostSummary:
        """Run until ``stop()``; returns the summary. Never raises on bad frames (they are counted)."""
        loop = asyncio.get_running_loop()
        abus = self.abus = AsyncBus(self.bus, shutdown_bus=False)
        self.ready.set()
        try:
            while not self._stopping:
                self._collect()
                msg = await abus.recv(timeout_s=0.05)
                if msg is None:
                    continue
                try:
                    out = self.core.on_frame(msg)
                except Exception:  # a bug must not kill the coordinator's loop: count, log, go on
                    self.core.note_internal_error()
                    LOG.exception("host: internal error on frame 0x%03X", msg.arbitration_id)
                    continue
                req = self.core.take_request()
                if req is not None and self._future is None:
                    self._future_req = req
                    self._future = loop.run_in_executor(None, req.run)
                for m in out:
                    if not await abus.send(m):
                        self.core.note_send_failed()
        finally:
            await abus.aclose()
        return self.core.summary()

    def _collect(self) -> None:
        fut = self._future
        if fut is not None and fut.done():
            self._future = None
            req, self._future_req = self._future_req, None
            if req is not None and not fut.cancelled() and fut.exception() is None:
                d, wall = fut.result()
                self.core.deliver(req, d, wall)
