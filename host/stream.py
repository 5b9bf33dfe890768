"""The host's set-point stream: each host tick's tip targets and forces, frozen meanwhile, ramped down on release."""

from __future__ import annotations

import numpy as np

from cangrip.hil_sim.geometry import Grasp
from cangrip.host.decisions import Course, FingerReadout
from cangrip.host.forces import ForceDistributor
from cangrip.host.planner import FingerState, setpoints

#: (tip targets, m, shape (n, 2); forces the tips exert, N, shape (n, 2)), in each finger's base frame
Setpoints = tuple[np.ndarray, np.ndarray]


class SetpointStream:
    """The set-points of every host tick (docs/host.md): the plan's pose ``lead_s`` ahead, the forces the
    distributor gives the active fingers; the last ones again while a decision is under way; on release the
    last forces ramped to zero over ``release_ramp_s``.

    :param grasp: the grasp geometry (tip targets from the object pose).
    :param distributor: the force distribution.
    :param n_fingers: the number of fingers.
    :param lead_s: how far ahead of the tick time the plan is sampled, s.
    :param release_ramp_s: time to ramp the forces to zero on release, s.
    :param initial_targets: the tip targets before the first computed set-points, m.
    """

    def __init__(self, grasp: Grasp, distributor: ForceDistributor, n_fingers: int, *, lead_s: float,
                 release_ramp_s: float, initial_targets: np.ndarray) -> None:
        self.grasp = grasp
        self.distributor = distributor
        self.lead_s = lead_s
        self.release_ramp_s = release_ramp_s
        self.last_targets = initial_targets
        self.last_forces = np.zeros((n_fingers, 2))
        self._release_t0 = 0.0
        self._release_forces = np.zeros((n_fingers, 2))
        #: host ticks whose set-points were infeasible (the last feasible forces were kept)
        self.infeasible = 0
        #: host ticks whose set-points had to be computed without the actuator-torque rows
        self.torque_rows_dropped = 0
        #: host ticks that repeated the last set-points while a decision was under way
        self.frozen_ticks = 0

    def compute(self, t_s: float, course: Course, readout: FingerReadout, *, operating: bool
                ) -> tuple[Setpoints, bool]:
        """The set-points at simulated time ``t_s`` (s) along ``course``, and whether they are feasible (False:
        the last feasible forces are kept, and a decision is due).

        Once the boot is over (``operating``) a finger lost since the last decision carries nothing; during
        the boot every active finger holds its share (the plant starts with the object squeezed)."""
        t_plan = max(t_s + self.lead_s - course.plan_t0, 0.0)
        fingers = readout.fingers
        if operating:
            act = [a and readout.state(f) is FingerState.OPERATIONAL
                   for f, a in zip(fingers, course.active, strict=True)]
        else:
            act = list(course.active)
        if not any(act):
            self.last_targets = self.grasp.tip_targets(course.plan.sample(t_plan).pose)
            self.infeasible += 1
            return (self.last_targets, self.last_forces), False
        qs: list[tuple[float, float, float] | None] = [readout.q(f) if a else None
                                                         for f, a in zip(fingers, act, strict=True)]
        blocked = [readout.blocked(f) for f in fingers]
        sp = setpoints(self.grasp, course.plan, t_plan, self.distributor, active=act, f_max_n=course.f_max,
                       joint_angles_rad=qs, blocked=blocked)
        if not sp.result.ok:  # measured angles can make the torque rows too tight: without them
            self.torque_rows_dropped += 1
            sp = setpoints(self.grasp, course.plan, t_plan, self.distributor, active=act, f_max_n=course.f_max)
        self.last_targets = sp.tip_targets_m
        if sp.result.ok:
            self.last_forces = sp.forces_local_n
            return (sp.tip_targets_m, self.last_forces), True
        self.infeasible += 1  # keep the last feasible forces and ask the planner
        return (sp.tip_targets_m, self.last_forces), False

    def frozen(self) -> Setpoints:
        """The last set-points again (a decision under way: the object kept still)."""
        self.frozen_ticks += 1
        return self.last_targets, self.last_forces

    def begin_release(self, t_s: float) -> None:
        """Start ramping the last forces to zero at simulated time ``t_s`` (s)."""
        self._release_t0 = t_s
        self._release_forces = self.last_forces.copy()

    def release(self, t_s: float) -> Setpoints | None:
        """The ramp's set-points at simulated time ``t_s`` (s): the last targets, the forces scaled down;
        None once the ramp is over (the fingers are to be stopped)."""
        frac = max(0.0, 1.0 - (t_s - self._release_t0) / self.release_ramp_s)
        if frac <= 0.0:
            return None
        return self.last_targets, self._release_forces * frac
