"""Scenario -> the host's objects: grasp geometry, initial joint angles, object trajectory, force
distributor and the MCU configuration written over ConfigWrite (pure, SI units).

The plant node uses the SAME geometry (``grasp_from_scenario``, ``initial_configurations``,
``base_poses_ccw``) to place its finger bases and start the fingers on their contacts, so host and plant
agree on where everything is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cangrip.dbc import ParamId
from cangrip.firmware_py.kinematics.geometry import tip
from cangrip.firmware_py.statemachine import McuConfig
from cangrip.hil_sim.scenario import Scenario
from cangrip.host.forces import F_MAX_N, F_MIN_N, GRAVITY_MPS2, TAU_MAX_NM, ForceDistributor
from cangrip.host.grasp import Box, Disc, Grasp, base_matrix, make_grasp
from cangrip.host.trajectory import Circle, Hold, Line, Trajectory, ViaPoints, load_trajectory

FloatArray = NDArray[np.float64]

NO_STOP_RAD = 2.0 * math.pi
"""What a stop given as None (no stop) becomes, rad: a full turn (ConfigWrite needs a finite value and the
MCU takes stops up to 2 pi)."""

__all__ = [
    "NO_STOP_RAD",
    "ConfigItem",
    "HostSetup",
    "Offset",
    "ScenarioMapError",
    "Shifted",
    "base_poses_ccw",
    "distributor_from_scenario",
    "grasp_from_scenario",
    "gravity_in_base",
    "host_setup",
    "initial_configuration",
    "initial_configurations",
    "mcu_config_items",
    "stops_from_scenario",
    "trajectory_from_scenario",
]


class ScenarioMapError(ValueError):
    """A scenario cannot be turned into a grasp / trajectory (the message names the field)."""


# ---- geometry -------------------------------------------------------------------------------------


def _shape(scenario: Scenario) -> Disc | Box:
    obj = scenario.object
    if obj.shape == "disc":
        return Disc(obj.radius_m)
    return Box(0.5 * float(obj.size_m[0]), 0.5 * float(obj.size_m[1]))


def _inscribed_m(scenario: Scenario) -> float:
    obj = scenario.object
    return obj.radius_m if obj.shape == "disc" else 0.5 * min(obj.size_m)


def grasp_from_scenario(scenario: Scenario) -> Grasp:
    """The grasp of the scenario: ``fingers.count`` fingers evenly around the object at the origin
    (pose (0, 0, 0)), finger 0 (the bus's finger 1) on the left, as ``host.grasp.make_grasp`` places them.

    Each base stands ``fingers.base_radius_m - r`` out from its contact along the outward normal, with
    ``r`` the disc's radius (for a box: half its shorter side, so a base on a face's middle is at
    ``base_radius_m`` from the centre). Raises ScenarioMapError when that stand-off is not positive or a
    tip target is out of reach."""
    standoff = scenario.fingers.base_radius_m - _inscribed_m(scenario)
    if not standoff > 0.0:
        raise ScenarioMapError(
            f"fingers.base_radius_m: {scenario.fingers.base_radius_m} m leaves no stand-off outside the "
            f"object (inscribed radius {_inscribed_m(scenario)} m)"
        )
    try:
        return make_grasp(
            scenario.fingers.count,
            _shape(scenario),
            pose0=(0.0, 0.0, 0.0),
            standoff_m=standoff,
            mass_kg=scenario.object.mass_kg,
            mu=scenario.object.friction,
            link_m=scenario.fingers.link_length_m,
        )
    except ValueError as exc:
        raise ScenarioMapError(f"scenario {scenario.name!r} grasp: {exc}") from exc


def base_poses_ccw(grasp: Grasp) -> list[tuple[float, float, float]]:
    """Each finger base as (x_m, y_m, angle_rad) with the angle the COUNTER-CLOCKWISE rotation of the
    finger frame (the plant's ``FingerBase`` convention): ``angle = -heading_rad`` of the host's bases
    (whose heading is measured from +y towards +x, i.e. clockwise)."""
    return [(b.position_m[0], b.position_m[1], math.remainder(-b.heading_rad, 2 * math.pi))
            for b in grasp.bases]


def stops_from_scenario(scenario: Scenario) -> tuple[tuple[float, float], tuple[float, float],
                                                     tuple[float, float]]:
    """The joint stops (lo, hi) per joint, rad; a None bound becomes -/+ NO_STOP_RAD."""
    out = []
    for lo, hi in scenario.fingers.limits_rad:
        out.append((-NO_STOP_RAD if lo is None else float(lo), NO_STOP_RAD if hi is None else float(hi)))
    return (out[0], out[1], out[2])


def _two_link(w: FloatArray, link_m: float, elbow: float) -> tuple[float, float] | None:
    return _two_link_r2(float(w[0]), float(w[1]), float(w @ w), link_m, elbow)


def _two_link_r2(wx: float, wy: float, r2: float, link_m: float, elbow: float) -> tuple[float, float] | None:
    """``_two_link`` on the point's coordinates and its squared norm (``w @ w``), in floats."""
    c2 = (r2 - 2.0 * link_m**2) / (2.0 * link_m**2)
    if not -1.0 <= c2 <= 1.0:
        return None
    t2 = elbow * math.acos(c2)
    # tip of links 1+2 at angle t1 (+y towards +x): l(sin t1 + sin(t1+t2), cos t1 + cos(t1+t2))
    t1 = math.atan2(wx, wy) - t2 / 2.0
    return t1, t2


def initial_configuration(target_m: Sequence[float], link_m: float,
                          stops: Sequence[tuple[float, float]], n_headings: int = 721) -> tuple[
        float, float, float]:
    """Joint angles (rad) putting the tip of a three-equal-link finger on ``target_m`` (base frame, m)
    that stay furthest inside the stops: a scan over the last link's heading (``n_headings`` values over
    the circle) and both elbows, with the closed-form two-link solution for the first two links.
    Raises ScenarioMapError when no configuration reaches the target inside the stops.

    In floats (the same operations, in the same order, as the numpy form it replaced; ``w @ w`` is still
    numpy's, once per heading): a sixth of the time."""
    p = np.asarray(target_m, dtype=float)
    px, py = (float(v) for v in p)
    (lo0, hi0), (lo1, hi1), (lo2, hi2) = ((float(s[0]), float(s[1])) for s in stops)
    best: tuple[float, tuple[float, float, float]] | None = None
    tau = 2 * math.pi
    for psi in np.linspace(-math.pi, math.pi, n_headings).tolist():
        wx, wy = px - link_m * math.sin(psi), py - link_m * math.cos(psi)
        r2 = float(np.array([wx, wy]) @ np.array([wx, wy]))
        for elbow in (1.0, -1.0):
            sol = _two_link_r2(wx, wy, r2, link_m, elbow)
            if sol is None:
                continue
            t1, t2 = sol
            t3 = math.remainder(psi - t1 - t2, tau)
            t1 = math.remainder(t1, tau)
            margin = min(t1 - lo0, t2 - lo1, t3 - lo2, hi0 - t1, hi1 - t2, hi2 - t3)
            if best is None or margin > best[0] + 1e-12:
                best = (margin, (t1, t2, t3))
    if best is None or best[0] < 0.0:
        raise ScenarioMapError(
            f"initial configuration: no joint angles reach the tip target {p.tolist()} m inside the stops "
            f"{[tuple(s) for s in stops]}"
        )
    return best[1]


def initial_configurations(scenario: Scenario, grasp: Grasp | None = None) -> FloatArray:
    """(n, 3) joint angles, rad, that put every fingertip on its contact at the initial pose, as far
    inside the scenario's stops as possible (see ``initial_configuration``)."""
    g = grasp_from_scenario(scenario) if grasp is None else grasp
    stops = stops_from_scenario(scenario)
    targets = g.tip_targets((0.0, 0.0, 0.0))
    out = []
    for i, t in enumerate(targets):
        try:
            out.append(initial_configuration(t, g.link_m, stops))
        except ScenarioMapError as exc:
            raise ScenarioMapError(f"finger {i + 1}: {exc}") from exc
    q = np.array(out, dtype=float)
    for i, (qi, t) in enumerate(zip(q, targets, strict=True)):
        if math.dist(tip(tuple(qi), g.link_m), tuple(t)) > 1e-9:  # the closed form must land on it
            raise ScenarioMapError(f"finger {i + 1}: initial configuration misses its contact")
    return q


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
                     config: McuConfig | None = None, finger: int | None = None,
                     grasp: Grasp | None = None) -> tuple[ConfigItem, ...]:
    """What the host writes to every finger in PREOP, in this order: link length, stops (lo, hi per joint),
    motion gains (ω_j = sqrt(ω²_j), ξ phase 1, sliding slope p_j, α), force gains K_F1..K_F3 (and p_F
    when set), torque limit per joint, command timeout (s), heartbeat period (s); then, for a ``finger``
    (1-based) of a scenario with ``gravity``, the gravity in that finger's base frame (g_x as Index 1, g_y
    as Index 2, m/s^2: :func:`gravity_in_base`, from ``grasp``, default the scenario's). Without gravity
    nothing more is written (the MCU's model keeps its default, no gravity), so those runs' frames do not
    change. The MCU's IK tolerance (relative, ``ik_tolerance``) and blocked policy keep the MCU's defaults.
    Gains and timeouts are the MCU's defaults (``McuConfig()``) unless ``config`` is given; link length
    and stops come from the scenario."""
    cfg = McuConfig() if config is None else config
    items = [ConfigItem(ParamId.LINK_LENGTH, 0, scenario.fingers.link_length_m)]
    for j, (lo, hi) in enumerate(stops_from_scenario(scenario), 1):
        items.append(ConfigItem(ParamId.JOINT_STOP_LO, j, lo))
        items.append(ConfigItem(ParamId.JOINT_STOP_HI, j, hi))
    m = cfg.gains.motion
    for j in range(3):
        items.append(ConfigItem(ParamId.OMEGA, j + 1, math.sqrt(m.omega2[j])))
        items.append(ConfigItem(ParamId.XI_PHASE1, j + 1, m.xi[j]))
        if m.p is not None:
            items.append(ConfigItem(ParamId.P_SWITCH, j + 1, m.p[j]))
        if m.xi2 is not None:
            items.append(ConfigItem(ParamId.XI_PHASE2, j + 1, m.xi2[j]))
    items.append(ConfigItem(ParamId.ALPHA, 0, m.alpha))
    f = cfg.gains.force
    items += [ConfigItem(ParamId.FORCE_GAIN_K1, 0, f.kf1), ConfigItem(ParamId.FORCE_GAIN_K2, 0, f.kf2),
              ConfigItem(ParamId.FORCE_GAIN_K3, 0, f.kf3)]
    if f.p_f is not None:
        items.append(ConfigItem(ParamId.P_FORCE, 0, f.p_f))
    for j in range(3):
        items.append(ConfigItem(ParamId.TORQUE_LIMIT, j + 1, cfg.gains.torque_limit_nm[j]))
    items.append(ConfigItem(ParamId.COMMAND_TIMEOUT, 0, cfg.watchdog_timeout_s))
    items.append(ConfigItem(ParamId.HEARTBEAT_PERIOD, 0, heartbeat_period_s))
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


def host_setup(scenario: Scenario, *, base_dir: str | Path | None = None,
               heartbeat_period_s: float = 0.1) -> HostSetup:
    """Grasp, trajectory, distributor, stops, initial angles and MCU configuration of a scenario."""
    g = grasp_from_scenario(scenario)
    per_finger = {f: mcu_config_items(scenario, heartbeat_period_s=heartbeat_period_s, finger=f, grasp=g)
                  for f in range(1, g.n_fingers + 1)}
    return HostSetup(g, trajectory_from_scenario(scenario, base_dir), distributor_from_scenario(scenario, g),
                     stops_from_scenario(scenario), initial_configurations(scenario, g),
                     mcu_config_items(scenario, heartbeat_period_s=heartbeat_period_s), per_finger)
