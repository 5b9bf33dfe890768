"""The host's fault decisions: what the planner is told of each finger, when to decide, the request, its result."""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cangrip import dbc
from cangrip.dbc import NodeState
from cangrip.hil_sim.geometry import Grasp
from cangrip.host.arming import ArmingSequence
from cangrip.host.forces import ForceDistributor
from cangrip.host.planner import TOL_M, Action, Decision, FingerState, FingerStatus, decide
from cangrip.host.scenario_map import Offset
from cangrip.host.supervisor import Presence, Supervisor
from cangrip.host.trajectory import Hold, Trajectory

LOG = logging.getLogger("cangrip.host")

#: latched faults after which a finger's MCU drives no torque (docs/mcu.md); with any other fault in FAULT,
#: and in TIMEOUT, it holds its joints where they are under a torque cap
ZERO_TORQUE_FAULTS = int(dbc.Fault.SENSOR_FAULT | dbc.Fault.INTERNAL)

#: the joint stops (lo, hi) of joints 1..3, rad
Stops = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
#: per finger: its state for the planner and its blocked joints; a decision is due when this changes
Key = tuple[tuple[FingerState, tuple[bool, bool, bool]], ...]


def nominal_key(n_fingers: int) -> Key:
    """Every finger operational, nothing blocked (what the initial plan assumes)."""
    return tuple((FingerState.OPERATIONAL, (False, False, False)) for _ in range(n_fingers))


class FingerReadout:
    """What the planner is told about each finger, from its arming and what the supervisor heard.

    :param q0_rad: each finger's initial joint angles (before any report), rad.
    :param stops_rad: the joint stops (lo, hi) per joint, rad.
    """

    def __init__(self, fingers: Sequence[int], arming: ArmingSequence, supervisor: Supervisor,
                 q0_rad: np.ndarray, stops_rad: Stops) -> None:
        self.fingers = tuple(fingers)
        self.arming = arming
        self.supervisor = supervisor
        self.q0_rad = q0_rad
        self.stops_rad = stops_rad

    def state(self, finger: int) -> FingerState:
        """OPERATIONAL only when running, heard from and in state operational; LOST when not armed or not
        heard from; HOLDING when it reports TIMEOUT, or FAULT without a zero-torque fault (its MCU then holds
        its joints where they are, on the object: docs/mcu.md); FAULTED otherwise."""
        v = self.supervisor.views[finger]
        if not self.arming.running(finger) or v.presence is not Presence.ALIVE:
            return FingerState.LOST
        if v.state is NodeState.OPERATIONAL:
            return FingerState.OPERATIONAL
        if v.state is NodeState.TIMEOUT or (v.state is NodeState.FAULT and not v.faults & ZERO_TORQUE_FAULTS):
            return FingerState.HOLDING
        return FingerState.FAULTED

    def q(self, finger: int) -> tuple[float, float, float]:
        """The finger's joint angles, rad: the IK's planned angles (they belong to the target the finger is
        reaching now), with blocked joints at their measured angle; the initial configuration before any
        report; clamped into the stops."""
        v = self.supervisor.views[finger]
        q = list(self.q0_rad[finger - 1])
        if v.planned_rad is not None and all(math.isfinite(x) for x in v.planned_rad):
            q = list(v.planned_rad)
        elif v.measured_complete is not None:
            q = list(v.measured_complete)
        if v.measured_rad is not None:
            for j, b in enumerate(v.blocked):
                m = v.measured_rad[j]
                if b and m is not None and math.isfinite(m):
                    q[j] = float(m)
        for j, (lo, hi) in enumerate(self.stops_rad):
            q[j] = min(max(q[j], lo), hi)
        return (q[0], q[1], q[2])

    def blocked(self, finger: int) -> tuple[bool, bool, bool]:
        """The joints the finger reports blocked."""
        return self.supervisor.views[finger].blocked

    def key(self) -> Key:
        """Every finger's state and (when operational) blocked joints."""
        out = []
        for f in self.fingers:
            st = self.state(f)
            out.append((st, self.blocked(f) if st is FingerState.OPERATIONAL else (False, False, False)))
        return tuple(out)


@dataclass
class Course:
    """What the coordinator follows now: the plan (plan time = simulated time - ``plan_t0``, s), the fingers
    that carry the object and their normal-force limits (N), and the mode: "follow", "hold", "release" (the
    forces ramping to zero) or "released"."""

    plan: Trajectory
    plan_t0: float
    active: tuple[bool, ...]
    f_max: tuple[float, ...]
    mode: str = "follow"

    @property
    def steering(self) -> bool:
        """Following or holding the object (not releasing it)."""
        return self.mode in ("follow", "hold")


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
class DecisionRequest:
    """Everything ``planner.decide`` needs, frozen at the host tick that asked (runs anywhere)."""

    tick: int
    t_s: float
    trigger: str
    key: Key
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


def describe_change(old: Key, new: Key) -> str:
    """What changed between two keys, per finger (``finger 2: operational -> holding``)."""
    parts = []
    for i, (o, n) in enumerate(zip(old, new, strict=True), 1):
        if o != n:
            def fmt(k: tuple[FingerState, tuple[bool, bool, bool]]) -> str:
                mask = "".join(str(j + 1) for j, b in enumerate(k[1]) if b)
                return k[0].value + (f" blocked {mask}" if mask else "")
            parts.append(f"finger {i}: {fmt(o)} -> {fmt(n)}")
    return "; ".join(parts)


class Decider:
    """When the fingers' key changes (or the set-points were infeasible), asks ``planner.decide`` and
    applies its decision to the course; inline (lockstep) or as a request run elsewhere (real time).

    :param course: the course it steers (changed in place).
    :param readout: the fingers as the planner sees them.
    :param grasp: the grasp geometry.
    :param distributor: the force distribution (copied when decisions run in another thread).
    :param host_period_s: the host period, s.
    :param inline: decide inside :meth:`step`; else queue a request (:meth:`take_request`, :meth:`deliver`).
    :param anchor: "measured": decisions start the plan from the last measured object pose; "plan": from
        the plan.
    :param tol_m: the planner's follow tolerance, m.
    """

    def __init__(self, course: Course, readout: FingerReadout, grasp: Grasp, distributor: ForceDistributor, *,
                 host_period_s: float, inline: bool, anchor: str, tol_m: float) -> None:
        if anchor not in ("measured", "plan"):
            raise ValueError(f"HostCore anchor: expected 'measured' or 'plan', got {anchor!r}")
        self.course = course
        self.readout = readout
        self.grasp = grasp
        self.host_period_s = host_period_s
        self.inline = inline
        # decide() runs in another thread in real-time mode: give it its own distributor (solver caches)
        self._plan_dist = distributor if inline else copy.deepcopy(distributor)
        self.anchor = anchor
        self.tol_m = tol_m
        self._decided_key = nominal_key(len(readout.fingers))
        self._infeasible_pending = False
        self._request: DecisionRequest | None = None
        #: a request is under way (real time): the set-points stay frozen meanwhile
        self.outstanding = False
        self._delivered: tuple[DecisionRequest, Decision, float] | None = None
        self._pose_meas: tuple[float, np.ndarray] | None = None  # (t_s, measured object pose)
        #: every decision applied, in order
        self.events: list[DecisionEvent] = []
        #: the longest wall time one decision took, s
        self.wall_max_s = 0.0

    def measured(self, t_s: float, pose: np.ndarray) -> None:
        """The object's measured pose (x m, y m, theta rad) at simulated time ``t_s`` (s)."""
        self._pose_meas = (t_s, pose)

    def ask(self) -> None:
        """The set-points could not be made feasible: decide on the next host tick."""
        self._infeasible_pending = True

    def step(self, tick: int, t_s: float, *, operating: bool) -> Decision | None:
        """One host tick: apply a delivered result, then decide (or queue a request) if the key changed or
        a decision was asked for, once the boot is over (``operating``) and while steering. Returns the
        decision applied in this tick (None: none)."""
        applied = None
        if self._delivered is not None:
            req, d, wall = self._delivered
            self._delivered = None
            self.outstanding = False
            self._apply(req, d, wall, tick, t_s)
            applied = d
        course = self.course
        if not operating or not course.steering or self.outstanding:
            return applied
        key = self.readout.key()
        if key == self._decided_key and not self._infeasible_pending:
            return applied
        trigger = describe_change(self._decided_key, key)
        if self._infeasible_pending:
            trigger = f"{trigger}; " if trigger else ""
            trigger += "force distribution infeasible"
        t_rel = t_s - course.plan_t0
        plan = course.plan
        if t_rel > plan.duration_s:
            pose = plan.sample(plan.duration_s).pose
            plan, t_rel = Hold((float(pose[0]), float(pose[1]), float(pose[2])), 1e6), 0.0
            course.plan, course.plan_t0 = plan, t_s
        anchored = self._anchored(plan, t_rel, t_s)
        readout = self.readout
        statuses = tuple(FingerStatus(st, readout.q(f), bl, readout.stops_rad)
                         for f, (st, bl) in zip(readout.fingers, key, strict=True))
        req = DecisionRequest(tick, t_s, trigger, key, self.grasp, statuses, plan, max(t_rel, 0.0),
                              self._plan_dist, self.host_period_s, self.tol_m,
                              None if anchored is plan else anchored)
        if self.inline:
            d, wall = req.run()
            self._apply(req, d, wall, tick, t_s)
            return d
        self._request = req
        self.outstanding = True
        return applied

    def _anchored(self, plan: Trajectory, t_rel: float, t_s: float) -> Trajectory:
        """The plan moved so that it passes through the last measured object pose (ObjectPose, no older
        than two host periods) at the decision time (``anchor`` "measured"); else the plan itself. After a
        seizure the object is held where the seized finger stopped it, not where the plan would be."""
        if self.anchor != "measured" or self._pose_meas is None:
            return plan
        t_m, pose = self._pose_meas
        if t_s - t_m > 2 * self.host_period_s + 1e-9:
            return plan
        d = pose - plan.sample(t_rel).pose
        d[2] = math.remainder(float(d[2]), 2 * math.pi)
        return Offset(plan, (float(d[0]), float(d[1]), float(d[2])))

    def _apply(self, req: DecisionRequest, d: Decision, wall_s: float, tick: int, t_s: float) -> None:
        self.wall_max_s = max(self.wall_max_s, wall_s)
        self.events.append(DecisionEvent(req.tick, req.t_s, d.action.value, d.reason, req.trigger, d.scale,
                                         d.active, d.f_max_n, wall_s, tick))
        level = logging.INFO if d.action is Action.CONTINUE else logging.WARNING
        LOG.log(level, "tick %d t=%.3f s decision %s (%s): %s", req.tick, req.t_s, d.action.value.upper(),
                req.trigger, d.reason)
        self._decided_key = req.key
        self._infeasible_pending = False
        course = self.course
        course.active, course.f_max = d.active, d.f_max_n
        if d.action is Action.RELEASE or d.trajectory is None:  # releases(d)
            course.mode = "release"
            return
        # the plan's t = 0 is the pose at the request; in real time the object was kept there meanwhile,
        # so the plan starts now (in lockstep now is the request's tick)
        course.plan, course.plan_t0 = d.trajectory, t_s
        course.mode = "hold" if d.action is Action.HOLD else "follow"

    # ---- decisions off the loop (real-time mode) ----------------------------------------------------

    def take_request(self) -> DecisionRequest | None:
        """The decision asked for on the last host tick, if any (real-time mode; once)."""
        req, self._request = self._request, None
        return req

    def deliver(self, req: DecisionRequest, decision: Decision, wall_s: float) -> None:
        """Hand in the result of a request; it is applied at the start of the next host tick."""
        self._delivered = (req, decision, wall_s)


def releases(d: Decision) -> bool:
    """The decision lets go of the object (RELEASE, or no plan to follow)."""
    return d.action is Action.RELEASE or d.trajectory is None
