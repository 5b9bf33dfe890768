"""Scenario -> the host's objects: object trajectory, force distributor and the MCU configuration
written over ConfigWrite (pure, SI units). The rig's geometry (grasp, stops, initial joint angles), which
the plant shares, is :mod:`cangrip.hil_sim.geometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cangrip.dbc import ParamId
from cangrip.firmware_py.gains import DATASHEET, DEFAULT_WATCHDOG_S, FingerDynamics, GainSet
from cangrip.hil_sim.geometry import (
    GRAVITY_MPS2,
    Grasp,
    ScenarioMapError,
    base_matrix,
    grasp_from_scenario,
    initial_configurations,
    stops_from_scenario,
)
from cangrip.hil_sim.scenario import Scenario
from cangrip.host.forces import F_MAX_N, F_MIN_N, TAU_MAX_NM, ForceDistributor
from cangrip.host.trajectory import Circle, Hold, Line, Trajectory, ViaPoints, load_trajectory

FloatArray = NDArray[np.float64]

__all__ = [
    "ConfigItem",
    "HostSetup",
    "Offset",
    "Shifted",
    "distributor_from_scenario",
    "gravity_in_base",
    "host_setup",
    "mcu_config_items",
    "trajectory_from_scenario",
]


# ---- trajectory -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Shifted(Trajectory):
    """``base`` started ``start_s`` s late: r(t) = base(t - start_s); at rest at base's start pose
    before ``start_s`` and at its end pose after it (trajectories are at rest outside their time range).
    ``duration_s`` is ``start_s + base.duration_s`` or ``until_s`` if that is later (the run's end)."""

    base: Trajectory
    start_s: float
    until_s: float = 0.0
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ScenarioMapError(f"Shifted.start_s: expected a time >= 0 s, got {self.start_s!r}")
        object.__setattr__(self, "duration_s", max(self.start_s + self.base.duration_s, self.until_s))

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        return self.base.evaluate(np.asarray(t_s, dtype=float) - self.start_s)


@dataclass(frozen=True)
class Offset(Trajectory):
    """``base`` moved by a constant ``delta`` = (dx_m, dy_m, dtheta_rad): r(t) = base(t) + delta (the
    plan re-anchored on a measured pose; velocities and accelerations unchanged)."""

    base: Trajectory
    delta: tuple[float, float, float]
    duration_s: float = field(init=False)

    def __post_init__(self) -> None:
        if len(self.delta) != 3 or not all(math.isfinite(v) for v in self.delta):
            raise ScenarioMapError(f"Offset.delta: expected 3 finite numbers, got {self.delta!r}")
        object.__setattr__(self, "duration_s", self.base.duration_s)

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        p, v, a = self.base.evaluate(t_s)
        return p + np.asarray(self.delta, dtype=float), v, a


def trajectory_from_scenario(scenario: Scenario, base_dir: str | Path | None = None) -> Trajectory:
    """The object plan over the whole run (t = 0 is the run's start, in simulated s): at rest at the
    initial pose (0, 0, 0) until ``trajectory.start_s``, then the motion, at rest after ``end_s`` (0 =
    the scenario's duration); its ``duration_s`` covers the whole run. Poses are relative to the initial
    pose.

    - line: minimum-jerk to ``delta`` between start_s and end_s;
    - circle: the centre starts at the origin and goes round a circle of ``radius_m`` (centre at
      (-radius_m, 0)) ``turns`` times counter-clockwise, minimum-jerk in the polar angle;
    - via: way-points (t, dx, dy, dθ) with t in s from start_s; the initial pose is added at t = 0 when
      the first way-point is later; minimum-jerk rest-to-rest between neighbours;
    - file: a CSV / JSON-lines file (``host.trajectory.load_trajectory``; ``path`` relative to
      ``base_dir``), its times from start_s, its poses relative to the initial pose;
    - hold: the initial pose for the whole run.
    """
    tr = scenario.trajectory
    end = tr.end_s if tr.end_s > 0.0 else scenario.duration_s
    start = tr.start_s
    origin = (0.0, 0.0, 0.0)
    if tr.kind == "hold":
        return Hold(origin, scenario.duration_s)
    if tr.kind in ("line", "circle") and not end > start:
        raise ScenarioMapError(f"trajectory.end_s: {end} s is not after start_s {start} s")
    base: Trajectory
    try:
        if tr.kind == "line":
            base = Line(origin, (float(tr.delta[0]), float(tr.delta[1]), float(tr.delta[2])), end - start)
        elif tr.kind == "circle":
            if not tr.radius_m > 0.0:
                return Hold(origin, scenario.duration_s)
            base = Circle((-tr.radius_m, 0.0), tr.radius_m, 0.0, 2.0 * math.pi * tr.turns, end - start)
        elif tr.kind == "via":
            if not tr.via:
                raise ScenarioMapError("trajectory.via: no way-points")
            pts = [(float(t), (float(x), float(y), float(th))) for t, x, y, th in tr.via]
            if pts[0][0] > 0.0:
                pts.insert(0, (0.0, origin))
            base = ViaPoints(tuple(t for t, _ in pts), tuple(p for _, p in pts))
        else:  # file
            if not tr.path:
                raise ScenarioMapError("trajectory.path: kind 'file' needs a path")
            path = Path(tr.path) if base_dir is None else Path(base_dir) / tr.path
            base = load_trajectory(path)
    except ValueError as exc:
        if isinstance(exc, ScenarioMapError):
            raise
        raise ScenarioMapError(f"trajectory ({tr.kind}): {exc}") from exc
    return Shifted(base, start, scenario.duration_s)


# ---- forces and MCU configuration -----------------------------------------------------------------


def distributor_from_scenario(scenario: Scenario, grasp: Grasp | None = None, *,
                              f_min_n: float = F_MIN_N, f_max_n: float = F_MAX_N,
                              tau_max_nm: float = TAU_MAX_NM) -> ForceDistributor:
    """The QP force distributor of the scenario's grasp (gravity along -y when ``scenario.gravity``)."""
    g = grasp_from_scenario(scenario) if grasp is None else grasp
    return ForceDistributor(g, f_min_n=f_min_n, f_max_n=f_max_n,
                            gravity_mps2=GRAVITY_MPS2 if scenario.gravity else None, tau_max_nm=tau_max_nm)


@dataclass(frozen=True)
class ConfigItem:
    """One ConfigWrite: parameter, index (joint 1..3, 0 = not indexed) and value (SI units)."""

    param: ParamId
    index: int
    value: float


def gravity_in_base(scenario: Scenario, finger: int, grasp: Grasp | None = None) -> tuple[float, float]:
    """The scenario's gravity (``GRAVITY_MPS2`` when ``scenario.gravity``, else zero) in the base frame of
    ``finger`` (1-based, as on the bus), m/s^2: g_b = B(h)ᵀ g_world for the base heading h."""
    g = grasp_from_scenario(scenario) if grasp is None else grasp
    if not 1 <= finger <= g.n_fingers:
        raise ScenarioMapError(f"finger {finger}: not a finger of this scenario (1..{g.n_fingers})")
    if not scenario.gravity:
        return (0.0, 0.0)
    gb = base_matrix(g.bases[finger - 1].heading_rad).T @ np.asarray(GRAVITY_MPS2, dtype=float)
    return (float(gb[0]), float(gb[1]))


def mcu_config_items(scenario: Scenario, *, heartbeat_period_s: float = 0.1,
                     gains: GainSet | None = None, command_timeout_s: float = DEFAULT_WATCHDOG_S,
                     finger: int | None = None,
                     grasp: Grasp | None = None,
                     default_period_s: float | None = None,
                     dynamics: FingerDynamics | None = None) -> tuple[ConfigItem, ...]:
    """What the host writes to every finger in PREOP, in this order: the control period 1 / control_rate_hz (s) first,
    only when it is not ``default_period_s`` (the DBC's ControlPeriodMs, which an MCU boots with: so the runs at
    the DBC's rate write nothing more; None: never written), then link length, stops (lo, hi per joint), motion
    gains (ω_j = sqrt(ω²_j), ξ phase 1, sliding slope p_j, α), force gains K_F1..K_F3 (and p_F when set), torque
    limit per joint, command timeout (s), heartbeat period (s), the finger's dynamics per joint (``dynamics``,
    default the ``DATASHEET``: link masses, centres of mass, link and rotor inertias, viscous and Coulomb
    friction, so that the MCU's model is its finger); then, for a ``finger`` (1-based) of a scenario
    with ``gravity``, the gravity in that finger's base frame (g_x as Index 1, g_y as Index 2, m/s^2:
    :func:`gravity_in_base`, from ``grasp``, default the scenario's; without gravity the MCU's model keeps its
    default, no gravity). The MCU's IK tolerance
    (relative, ``ik_tolerance``) and blocked policy keep the MCU's defaults. Gains are the project's defaults
    (``GainSet()``, the same the MCU boots with) unless ``gains`` is given; link length and stops come from the
    scenario."""
    gs = GainSet() if gains is None else gains
    items = []
    period_s = 1.0 / scenario.control_rate_hz
    if default_period_s is not None and not math.isclose(period_s, default_period_s, rel_tol=1e-9):
        items.append(ConfigItem(ParamId.CONTROL_PERIOD, 0, period_s))  # first: the other items' ticks follow it
    items.append(ConfigItem(ParamId.LINK_LENGTH, 0, scenario.fingers.link_length_m))
    for j, (lo, hi) in enumerate(stops_from_scenario(scenario), 1):
        items.append(ConfigItem(ParamId.JOINT_STOP_LO, j, lo))
        items.append(ConfigItem(ParamId.JOINT_STOP_HI, j, hi))
    m = gs.motion
    for j in range(3):
        items.append(ConfigItem(ParamId.OMEGA, j + 1, math.sqrt(m.omega2[j])))
        items.append(ConfigItem(ParamId.XI_PHASE1, j + 1, m.xi[j]))
        if m.p is not None:
            items.append(ConfigItem(ParamId.P_SWITCH, j + 1, m.p[j]))
        if m.xi2 is not None:
            items.append(ConfigItem(ParamId.XI_PHASE2, j + 1, m.xi2[j]))
    items.append(ConfigItem(ParamId.ALPHA, 0, m.alpha))
    f = gs.force
    items += [ConfigItem(ParamId.FORCE_GAIN_K1, 0, f.kf1), ConfigItem(ParamId.FORCE_GAIN_K2, 0, f.kf2),
              ConfigItem(ParamId.FORCE_GAIN_K3, 0, f.kf3)]
    if f.p_f is not None:
        items.append(ConfigItem(ParamId.P_FORCE, 0, f.p_f))
    for j in range(3):
        items.append(ConfigItem(ParamId.TORQUE_LIMIT, j + 1, gs.torque_limit_nm[j]))
    items.append(ConfigItem(ParamId.COMMAND_TIMEOUT, 0, command_timeout_s))
    items.append(ConfigItem(ParamId.HEARTBEAT_PERIOD, 0, heartbeat_period_s))
    dyn = DATASHEET if dynamics is None else dynamics
    for pid, vals in ((ParamId.LINK_MASS, dyn.mass_kg), (ParamId.LINK_COM, dyn.com_m),
                      (ParamId.LINK_INERTIA, dyn.inertia_kgm2), (ParamId.ROTOR_INERTIA, dyn.rotor_inertia_kgm2),
                      (ParamId.VISCOUS_FRICTION, dyn.viscous_nms), (ParamId.COULOMB_FRICTION, dyn.coulomb_nm)):
        items += [ConfigItem(pid, j + 1, vals[j]) for j in range(3)]
    if finger is not None and scenario.gravity:
        gx, gy = gravity_in_base(scenario, finger, grasp)
        items += [ConfigItem(ParamId.GRAVITY, 1, gx), ConfigItem(ParamId.GRAVITY, 2, gy)]
    return tuple(items)


@dataclass(frozen=True)
class HostSetup:
    """Everything the host node derives from a scenario."""

    grasp: Grasp
    trajectory: Trajectory
    distributor: ForceDistributor
    stops_rad: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    q0_rad: FloatArray
    config: tuple[ConfigItem, ...]  # the items every finger gets
    finger_config: dict[int, tuple[ConfigItem, ...]] = field(default_factory=dict)  # each finger's whole list


#: poses of the plan checked against the fingers' reach before a run
REACH_SAMPLES = 400


def check_plan_reach(grasp: Grasp, plan: Trajectory, samples: int = REACH_SAMPLES) -> None:
    """ScenarioMapError naming the first sampled time (s) at which a planned pose puts a fingertip target
    beyond its finger's reach: such a plan is refused before the run, not run into a RELEASE.

    Every sample's distances are first computed at once (the contact points' distances from the bases): a
    plan whose every one is inside the reach by a margin far above their rounding (1e-9 relative) passes;
    any other is checked sample by sample as the finger's own ``Grasp.check_reach`` does it."""
    if _reach_clear(grasp, plan, samples):
        return
    for k in range(samples + 1):
        t = plan.duration_s * k / samples
        pose = plan.sample(t).pose
        try:
            grasp.check_reach(pose, margin=1.0)
        except ValueError as exc:
            raise ScenarioMapError(f"trajectory: at t = {t:.3f} s the object pose ({pose[0]:.4g} m, "
                                   f"{pose[1]:.4g} m, {pose[2]:.4g} rad) is out of reach: {exc}") from None


def _reach_clear(grasp: Grasp, plan: Trajectory, samples: int) -> bool:
    """Every contact point of every sampled pose closer to its finger's base than ``1 - 1e-9`` reaches."""
    times = plan.duration_s * np.arange(samples + 1) / samples
    poses = np.asarray(plan.evaluate(times)[0], dtype=float)
    if poses.shape != (samples + 1, 3):
        return False
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    p = grasp.points_obj()
    base = np.array([b.position_m for b in grasp.bases], dtype=float)
    dx = poses[:, 0:1] + p[:, 0] * c - p[:, 1] * s - base[:, 0]
    dy = poses[:, 1:2] + p[:, 0] * s + p[:, 1] * c - base[:, 1]
    d = np.hypot(dx, dy)
    return bool(np.all(np.isfinite(d)) and np.max(d) <= grasp.reach_m * (1.0 - 1e-9))


def host_setup(scenario: Scenario, *, base_dir: str | Path | None = None,
               heartbeat_period_s: float = 0.1, default_period_s: float | None = None) -> HostSetup:
    """Grasp, trajectory, distributor, stops, initial angles and MCU configuration of a scenario (the
    control period written when it is not ``default_period_s``: :func:`mcu_config_items`); a plan
    whose poses leave the fingers' reach is refused (:func:`check_plan_reach`)."""
    g = grasp_from_scenario(scenario)
    per_finger = {f: mcu_config_items(scenario, heartbeat_period_s=heartbeat_period_s, finger=f, grasp=g,
                                      default_period_s=default_period_s)
                  for f in range(1, g.n_fingers + 1)}
    plan = trajectory_from_scenario(scenario, base_dir)
    check_plan_reach(g, plan)
    return HostSetup(g, plan, distributor_from_scenario(scenario, g),
                     stops_from_scenario(scenario), initial_configurations(scenario, g),
                     mcu_config_items(scenario, heartbeat_period_s=heartbeat_period_s,
                                      default_period_s=default_period_s), per_finger)
