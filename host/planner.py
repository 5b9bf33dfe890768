"""Fault-handling decisions of the host coordinator as pure functions: CONTINUE, REPLAN, HOLD or RELEASE.

Given each finger's state (operational / lost / faulted), its joint angles, blocked joints and stops, and
the rest of the object trajectory, ``decide`` returns the first of these that works, in this order of
preference, as a ``Decision`` (an event with a reason string):

1. CONTINUE: every operational finger can follow every remaining tip target (sampled at the host
   period), chained through the MCU's own IK (``firmware_py.kinematics.solve``, with the blocked joints
   and the stops) so that each target is reached within ``tol_m``; and the operational fingers give a
   feasible force distribution at every sample (lost and faulted fingers carry nothing).
2. REPLAN: the rest of the trajectory scaled about the current pose, ``r'(t) = r_now + s (r(t) - r_now)``,
   with the largest scale ``s`` in [min_scale, 1) (bisection) for which the same checks pass. A finger
   with a blocked joint gets a lower force limit (``blocked_f_max_n``) so that it carries less.
3. HOLD: keep the object still at the current pose, if the operational fingers can hold it there (a
   finger that cannot stay on its contact, e.g. one whose seized joints leave it short of it, is left out
   of the hold when the others can hold the object without it).
4. RELEASE: set the object down / release safely: no feasible distribution exists.

Fingers that are lost (heartbeat) or faulted are left out of the grasp: the decision is made with the
remaining fingers if they still give force closure (a feasible distribution).

A finger that HOLDS (timed out, COMMAND_TIMEOUT, or faulted with a capped position hold: its MCU keeps
its joints where they are, on the object, and follows no command) is left out of the grasp too, but
its tip stays where it is: any motion of the object, the nominal one or a re-planned one, would drag
the object against it. So CONTINUE and REPLAN are not offered while a finger holds; the decision is HOLD
with the other fingers (or RELEASE if they cannot hold the object).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cangrip.firmware_py.kinematics import Obstacles, solve
from cangrip.hil_sim.geometry import Disc, Grasp, base_matrix, pose_array, rot_ccw
from cangrip.host.forces import ForceDistributor, ForceResult
from cangrip.host.trajectory import HOST_PERIOD_S, Hold, Rescaled, Trajectory

FloatArray = NDArray[np.float64]

TOL_M = 1e-4
"""How close (m) a finger's tip must come to each target for it to 'follow'."""
BLOCKED_F_MAX_N = 5.0
"""Normal-force limit of a finger with a blocked joint after a fault, N (half the nominal 10 N)."""
MIN_SCALE = 0.05
"""Below this motion scale a re-plan is not worth it: HOLD instead."""
CONTACT_STIFFNESS_NPM = 2.0e4
"""Nominal normal stiffness of a fingertip contact, N/m (the pad's rating; the plant's ContactParams
default). Each tip target is set ``F_n / k`` inside the surface along the inward normal: the depth at which
the tip exerts its set-point normal force F_n, so that the MCU's position loop does not pull the tip back
out against its own force feed-forward (the virtual target of impedance control)."""


class PlannerError(ValueError):
    """The planner was given inconsistent input."""


class FingerState(enum.Enum):
    """What the host knows about a finger."""

    OPERATIONAL = "operational"
    LOST = "lost"  # no heartbeat
    FAULTED = "faulted"  # the MCU reported a latched fault (and drives no torque)
    HOLDING = "holding"  # timed out or faulted holding its joints: out of the grasp, its tip stays put


class Action(enum.Enum):
    """The decisions, in order of preference."""

    CONTINUE = "continue"
    REPLAN = "replan"
    HOLD = "hold"
    RELEASE = "release"


@dataclass(frozen=True)
class FingerStatus:
    """One finger: its state, joint angles ``q_rad`` (paper convention), its blocked joints and its
    stops ``limits_rad`` (3 pairs (lo, hi) in rad, or None for none)."""

    state: FingerState = FingerState.OPERATIONAL
    q_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    blocked: tuple[bool, bool, bool] = (False, False, False)
    limits_rad: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None

    @property
    def any_blocked(self) -> bool:
        return any(self.blocked)


@dataclass(frozen=True)
class Decision:
    """A fault-handling event.

    ``trajectory``: the plan to follow from now on (its t = 0 is now); None for RELEASE. ``active``:
    the fingers that carry load. ``f_max_n``: the normal-force limit per finger to use from now, N.
    ``scale``: the motion scale of the plan (1 for CONTINUE, 0 for HOLD). ``cannot_follow``: the
    fingers that could not follow the original plan. ``forces``: the distribution at the plan's first
    sample (None for RELEASE)."""

    action: Action
    reason: str
    trajectory: Trajectory | None
    active: tuple[bool, ...]
    f_max_n: tuple[float, ...]
    scale: float
    cannot_follow: tuple[int, ...]
    forces: ForceResult | None = None


@dataclass(frozen=True)
class FollowCheck:
    """Whether one finger follows a list of tip targets: the index of the first target it misses (or
    -1), its distance to it (m), and the joint angles it takes at each target up to there (rad)."""

    ok: bool
    first_miss: int
    miss_distance_m: float
    q_path: tuple[tuple[float, float, float], ...]


def follow_targets(
    status: FingerStatus, link_m: float, targets: FloatArray, tol_m: float = TOL_M,
    discs: FloatArray | None = None,
) -> FollowCheck:
    """Chain the finger's IK through ``targets`` ((k, 2), base frame, m) from its current angles, as its
    MCU would, and report the first target it cannot reach within ``tol_m``. ``discs`` ((k, 3): the
    object's disc x, y, r at each target, base frame, m) are the obstacles the MCU's IK is given (its
    Obstacle frame)."""
    q = status.q_rad
    path = []
    for k, p in enumerate(targets):
        obs = None if discs is None else Obstacles.of(discs=[(float(discs[k, 0]), float(discs[k, 1]),
                                                              float(discs[k, 2]))])
        res = solve(q, link_m, (float(p[0]), float(p[1])), limits=status.limits_rad, blocked=status.blocked,
                    obstacles=obs)
        q = res.q
        path.append(q)
        if res.distance > tol_m:
            return FollowCheck(False, k, res.distance, tuple(path))
    return FollowCheck(True, -1, 0.0, tuple(path))


def _validate(grasp: Grasp, fingers: Sequence[FingerStatus], t_now_s: float, trajectory: Trajectory) -> None:
    if len(fingers) != grasp.n_fingers:
        raise PlannerError(f"decide fingers: expected {grasp.n_fingers} finger statuses, got {len(fingers)}")
    for i, f in enumerate(fingers):
        if len(f.q_rad) != 3 or not all(math.isfinite(v) for v in f.q_rad):
            raise PlannerError(f"decide fingers[{i}].q_rad: expected 3 finite angles, got {f.q_rad!r}")
        if len(f.blocked) != 3:
            raise PlannerError(f"decide fingers[{i}].blocked: expected 3 flags, got {f.blocked!r}")
    if not (math.isfinite(t_now_s) and t_now_s >= 0.0):
        raise PlannerError(f"decide t_now_s: expected a time >= 0 s, got {t_now_s!r}")
    if t_now_s > trajectory.duration_s:
        raise PlannerError(
            f"decide t_now_s: {t_now_s} s is past the trajectory's end {trajectory.duration_s} s"
        )


class _Checker:
    """Evaluates one candidate plan: reach of every operational finger, then the forces at every sample
    (with the actuator torque limits at the joint angles the fingers take there, if ``torques``)."""

    def __init__(self, grasp: Grasp, fingers: Sequence[FingerStatus], dist: ForceDistributor,
                 active: tuple[bool, ...], f_max: FloatArray, period_s: float, tol_m: float,
                 torques: bool) -> None:
        self.grasp, self.fingers, self.dist = grasp, fingers, dist
        self.active, self.f_max, self.period_s, self.tol_m = active, f_max, period_s, tol_m
        self.torques = torques

    def check(self, plan: Trajectory) -> tuple[list[tuple[int, FollowCheck, float]], ForceResult | None,
                                               ForceResult | None, float]:
        """(the operational fingers that miss a target, with the time of the miss in s; the distribution
        at the first sample; the first infeasible one or None; its time in s). Forces are checked only
        when every finger follows."""
        times = plan.times(self.period_s)
        poses, _, accs = plan.evaluate(times)
        fr = grasp_frames(self.grasp)
        targets = np.stack([fr.tip_targets(p) for p in poses], axis=1)  # (n, k, 2)
        shape = self.grasp.shape
        misses = []
        paths: list[tuple[tuple[float, float, float], ...] | None] = []
        for i, f in enumerate(self.fingers):
            if not self.active[i]:
                paths.append(None)
                continue
            discs = None
            if isinstance(shape, Disc):  # the disc each MCU is sent (host.node: Obstacle frames)
                c = self.grasp.bases[i].to_local(np.asarray(poses)[:, :2])
                discs = np.column_stack([c, np.full(len(c), shape.radius_m)])
            try:
                chk = follow_targets(f, self.grasp.link_m, targets[i], self.tol_m, discs)
            except ValueError as exc:  # the IK's own precondition checks (stops, shapes)
                raise PlannerError(f"decide fingers[{i}]: {exc}") from exc
            paths.append(chk.q_path)
            if not chk.ok:
                misses.append((i, chk, float(times[chk.first_miss])))
        if misses:
            return misses, None, None, math.nan
        blocked = [f.blocked for f in self.fingers]
        first: ForceResult | None = None
        for k, (t, p, a) in enumerate(zip(times, poses, accs, strict=True)):
            qs = [None if path is None else path[k] for path in paths] if self.torques else None
            res = self.dist.solve(a, theta_rad=float(p[2]), f_max_n=self.f_max, active=self.active,
                                  joint_angles_rad=qs, blocked=blocked)
            if first is None:
                first = res
            if not res.ok:
                return misses, first, res, float(t)
        return misses, first, None, math.nan

    def ok(self, plan: Trajectory) -> bool:
        """Whether ``plan`` passes :meth:`check`. First the forces at its first sample without the torque
        limits: adding the limits' rows can only shrink the feasible set, so a distribution infeasible
        without them is infeasible with them, and the answer is False without following the whole plan
        with the IK (what a grasp that cannot hold the object at all, e.g. one finger on a disc, would
        otherwise pay at every bisection step)."""
        if self.torques:
            poses, _, accs = plan.evaluate(plan.times(self.period_s)[:1])  # check's first sample, its bits
            if not self.dist.solve(accs[0], theta_rad=float(poses[0][2]), f_max_n=self.f_max,
                                   active=self.active).ok:
                return False
        misses, _, bad, _ = self.check(plan)
        return not misses and bad is None


class GraspFrames:
    """A grasp's per-finger constants for the host tick's frame changes, built once: ``Grasp.tip_targets``,
    ``Grasp.vectors_to_local`` and ``Grasp.normals_world`` with their base matrices, base positions and
    contact geometry kept (the same arrays those build per call, so the results are bit for bit theirs)."""

    def __init__(self, grasp: Grasp) -> None:
        self.grasp = grasp
        self.n = grasp.n_fingers
        self._p_obj = grasp.points_obj()
        self._n_obj = grasp.normals_obj()
        self._pos = [np.asarray(b.position_m) for b in grasp.bases]
        self._b = [base_matrix(b.heading_rad) for b in grasp.bases]

    def contact_points_world(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """``Grasp.contact_points_world``."""
        r = pose_array(pose)
        return r[:2] + self._p_obj @ rot_ccw(r[2]).T

    def tip_targets(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """``Grasp.tip_targets``."""
        pw = self.contact_points_world(pose)
        return np.array([(pw[i] - self._pos[i]) @ self._b[i] for i in range(self.n)])

    def normals_world(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """``Grasp.normals_world``."""
        r = pose_array(pose)
        return self._n_obj @ rot_ccw(r[2]).T

    def vectors_to_local(self, v_world: FloatArray) -> FloatArray:
        """``Grasp.vectors_to_local`` of an (n, 2) float array."""
        if v_world.shape != (self.n, 2) or v_world.dtype != np.float64:
            return self.grasp.vectors_to_local(v_world)
        return np.array([v_world[i] @ self._b[i] for i in range(self.n)])


_FRAMES: dict[int, GraspFrames] = {}


def grasp_frames(grasp: Grasp) -> GraspFrames:
    """The :class:`GraspFrames` of ``grasp`` (made on first use; the last few grasps are kept)."""
    fr = _FRAMES.get(id(grasp))
    if fr is None or fr.grasp is not grasp:
        if len(_FRAMES) >= 16:
            _FRAMES.pop(next(iter(_FRAMES)))
        fr = _FRAMES[id(grasp)] = GraspFrames(grasp)
    return fr


@dataclass(frozen=True)
class Setpoints:
    """One host tick's commands: each finger's tip target (n, 2) and force set-point (n, 2, the force its
    tip exerts on the object) in its own base frame (m, N; zero forces for inactive fingers or when the
    distribution is infeasible), and the full force result."""

    t_s: float
    tip_targets_m: FloatArray
    forces_local_n: FloatArray
    result: ForceResult


def setpoints(grasp: Grasp, plan: Trajectory, t_s: float, distributor: ForceDistributor,
              active: Sequence[bool] | None = None, f_max_n: Sequence[float] | None = None,
              joint_angles_rad: Sequence[Sequence[float] | None] | None = None,
              blocked: Sequence[Sequence[bool]] | None = None,
              contact_stiffness_npm: float | None = CONTACT_STIFFNESS_NPM) -> Setpoints:
    """The commands of one host tick at time ``t_s`` of ``plan``: tip targets from the pose, forces from
    the acceleration (see ``ForceDistributor.solve``), both in the fingers' base frames.

    Each tip target is the contact point moved ``F_n / contact_stiffness_npm`` along the inward normal
    (F_n: the set-point's normal component, N): where a tip exerting F_n sits in a compliant contact, so
    that the MCU's position loop and its force feed-forward agree (None: the contact points themselves).
    The tangential component gets no offset: the stick spring's deflection depends on where each contact
    was anchored, not on the set-point."""
    s = plan.sample(t_s)
    res = distributor.solve(s.acc, theta_rad=float(s.pose[2]), f_max_n=f_max_n, active=active,
                            joint_angles_rad=joint_angles_rad, blocked=blocked)
    fr = grasp_frames(grasp)
    forces = np.zeros((grasp.n_fingers, 2)) if res.forces_n is None else fr.vectors_to_local(res.forces_n)
    targets = fr.tip_targets(s.pose)
    if contact_stiffness_npm is not None:
        if not (math.isfinite(contact_stiffness_npm) and contact_stiffness_npm > 0.0):
            raise PlannerError(
                f"setpoints contact_stiffness_npm: expected a finite number > 0, got {contact_stiffness_npm!r}"
            )
        nrm = fr.vectors_to_local(fr.normals_world(s.pose))  # inward normals, base frames
        targets = targets + nrm * (np.sum(forces * nrm, axis=1, keepdims=True) / contact_stiffness_npm)
    return Setpoints(float(t_s), targets, forces, res)


def _names(idx: Sequence[int]) -> str:
    return ", ".join(str(i) for i in idx) if idx else "none"


def decide(
    grasp: Grasp,
    fingers: Sequence[FingerStatus],
    trajectory: Trajectory,
    t_now_s: float,
    distributor: ForceDistributor,
    *,
    period_s: float = HOST_PERIOD_S,
    tol_m: float = TOL_M,
    blocked_f_max_n: float = BLOCKED_F_MAX_N,
    min_scale: float = MIN_SCALE,
    bisection_steps: int = 12,
    torque_limits: bool = True,
    first_finger: int = 0,
) -> Decision:
    """Decide how to go on after a fault (or check that nothing needs to change): see the module doc.

    ``trajectory`` is the current object plan and ``t_now_s`` the time reached on it (the object is
    assumed to be at ``trajectory(t_now_s)``); ``distributor`` solves the force distribution of
    ``grasp`` (its gravity, squeeze, cost and actuator torque limit apply; ``torque_limits`` checks
    ``|J^T F| <= tau_max`` at the joint angles the fingers take along the plan). ``first_finger`` is the
    number the reason strings give ``fingers[0]`` (0 by default; the bus node numbers fingers from 1)."""
    _validate(grasp, fingers, t_now_s, trajectory)
    active = tuple(f.state is FingerState.OPERATIONAL for f in fingers)
    out = [i for i, a in enumerate(active) if not a]
    blocked = [i for i, f in enumerate(fingers) if active[i] and f.any_blocked]
    f_max = distributor.f_max_n.copy()
    for i in blocked:
        f_max[i] = min(f_max[i], blocked_f_max_n)
    f_max_t = tuple(float(v) for v in f_max)
    pose_now = trajectory.sample(t_now_s).pose
    holding = [i for i, f in enumerate(fingers) if f.state is FingerState.HOLDING]
    ff = first_finger
    context = f"fingers out: {_names([i + ff for i in out])}; blocked: {_names([i + ff for i in blocked])}"
    if holding:
        context += f"; holding in place: {_names([i + ff for i in holding])}"
    if not any(active):
        return Decision(Action.RELEASE, f"no operational finger ({context})", None, active, f_max_t, 0.0, ())

    chk = _Checker(grasp, fingers, distributor, active, f_max, period_s, tol_m, torque_limits)
    plan = Rescaled(trajectory, t_now_s, 1.0)
    lo = 0.0
    if holding:  # any motion drags the object against the held tips: no CONTINUE, no REPLAN
        cannot = tuple(holding)
        why = (f"finger(s) {_names([i + ff for i in holding])} timed out or faulted holding their joints on "
               f"the object: moving it would drag it against them")
    else:
        misses, first, bad, t_bad = chk.check(plan)
        if not misses and bad is None:
            reason = f"every operational finger follows the rest of the trajectory, forces feasible ({context})"
            return Decision(Action.CONTINUE, reason, plan, active, f_max_t, 1.0, (), first)
        cannot = tuple(i for i, _, _ in misses)
        if misses:
            i, fc, t_miss = misses[0]
            why = (f"finger {i + ff} misses its tip target at t = {t_now_s + t_miss:.3f} s by "
                   f"{fc.miss_distance_m * 1e3:.2f} mm")
        else:
            assert bad is not None
            why = f"no feasible force distribution at t = {t_now_s + t_bad:.3f} s ({bad.message})"

        # REPLAN: the largest motion scale in [min_scale, 1) that passes every check
        hi = 1.0
        for _ in range(bisection_steps):
            mid = 0.5 * (lo + hi)
            if chk.ok(Rescaled(trajectory, t_now_s, mid)):
                lo = mid
            else:
                hi = mid
    if not holding and lo >= min_scale:
        plan = Rescaled(trajectory, t_now_s, lo)
        _, first, _, _ = chk.check(plan)
        reason = (f"{why}: the rest of the motion is scaled to {lo:.3f} about the current pose, blocked "
                  f"fingers limited to {blocked_f_max_n:g} N ({context})")
        return Decision(Action.REPLAN, reason, plan, active, f_max_t, lo, cannot, first)

    # HOLD: the object kept still where it is
    hold = Hold((float(pose_now[0]), float(pose_now[1]), float(pose_now[2])), max(plan.duration_s, period_s))
    hold_misses, res_hold, _, _ = chk.check(Hold(hold.pose, period_s))
    if res_hold is None:  # a finger cannot stay: the forces were not checked, check them without torques
        res = distributor.solve((0.0, 0.0, 0.0), theta_rad=float(pose_now[2]), f_max_n=f_max, active=active)
    else:
        res = res_hold
    if not hold_misses and res.ok:
        how = "" if holding else f"; no useful re-plan (scale {lo:.3f} < {min_scale:g})"
        reason = f"{why}{how}: holding the object at its current pose ({context})"
        return Decision(Action.HOLD, reason, hold, active, f_max_t, 0.0, cannot, res)
    if hold_misses:
        # the fingers that cannot stay on their contacts are left out of the hold if the others hold it
        away = [i for i, _, _ in hold_misses]
        rest = tuple(a and i not in away for i, a in enumerate(active))
        if any(rest):
            chk_rest = _Checker(grasp, fingers, distributor, rest, f_max, period_s, tol_m, torque_limits)
            rest_misses, res_rest, _, _ = chk_rest.check(Hold(hold.pose, period_s))
            if not rest_misses and res_rest is not None and res_rest.ok:
                reason = (f"{why}; finger(s) {_names([i + ff for i in away])} cannot stay on their contact: "
                          f"holding the object at its current pose with the others ({context})")
                return Decision(Action.HOLD, reason, hold, rest, f_max_t, 0.0, cannot, res_rest)
        detail = f"finger {hold_misses[0][0] + ff} cannot stay on its contact"
    else:
        detail = f"no feasible distribution to hold the object ({res.message})"
    return Decision(Action.RELEASE, f"{why}; {detail}: release safely ({context})", None, active, f_max_t,
                    0.0, cannot, res)
