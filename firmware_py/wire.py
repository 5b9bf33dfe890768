"""Pure mapping between decoded DBC frames and a finger MCU's core: parameters, IK bookkeeping, frame values.

Nothing here does I/O. Units are SI (m, rad, s, N, N·m). The node (``firmware_py.node``) calls these
functions with the ``values`` of ``dbc.Accepted`` frames and encodes what they return with the codec.

- :func:`apply_param` maps one ``ConfigWrite`` (ParamId, Index, Value) onto the node's settings and
  :func:`param_value` reads the value now in effect (what ``ConfigAck.Value`` carries);
- :class:`IkBook` is the node's IK bookkeeping: θ_{k-1}, the current target, the last outcome, the
  policy for unreachable targets and the re-solve when the blocked mask changes;
- ``*_values`` build the signal dicts of the status frames.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from cangrip.dbc import ConfigResult, IkStatus, ParamId
from cangrip.dbc.enums import NodeState
from cangrip.firmware_py.gains import LawKind, MotionGains
from cangrip.firmware_py.kinematics import Disc, IKResult, Obstacles, fk, solve
from cangrip.firmware_py.model import RigidModel
from cangrip.firmware_py.statemachine import MAX_GRAVITY_MPS2, McuConfig

Point = tuple[float, float]
Q3 = tuple[float, float, float]

#: IKResult.status -> Status.IkStatus
IK_STATUS: dict[str, IkStatus] = {
    "ok": IkStatus.OK,
    "unreachable_workspace": IkStatus.UNREACHABLE_WORKSPACE,
    "impossible_blocking": IkStatus.IMPOSSIBLE_BLOCKING,
    "joint_limits": IkStatus.JOINT_LIMITS,
}

#: largest link length a ConfigWrite may set, m
MAX_LINK_M = 0.5
#: largest |stop| a ConfigWrite may set, rad
MAX_STOP_RAD = 2.0 * math.pi
#: largest command timeout / heartbeat period a ConfigWrite may set, s
MAX_PERIOD_S = 10.0
#: largest relative IK tolerance a ConfigWrite may set (tol * l = length tolerance)
MAX_IK_TOL = 1e-2
#: relative agreement under which a written xi_phase2 counts as the invariant-line value (float32 rounding)
XI2_REL_TOL = 1e-6
#: control periods a ConfigWrite control_period may set, s (5000 Hz .. 10 Hz: the scenario's rate range is
#: narrower, hil_sim/scenario.py)
MIN_CONTROL_PERIOD_S = 2e-4
MAX_CONTROL_PERIOD_S = 0.1
#: relative agreement under which a written control period counts as the one in force (float32 carries it)
PERIOD_REL_TOL = 1e-6
#: the node's IK leaves a two-joint pattern for the next one of the paper's order once its two joints come
#: within this of their singularity (σ_min of their Jacobian < IK_MIN_CONDITIONING·l, ``solve``'s
#: ``min_conditioning``): there the joint rates that follow a moving target grow as 1/σ_min, and when the
#: pattern runs out of reach the switch to the next one is a step in joint velocity the estimator's
#: encoder-jump gate sees (a finger at its stretched 011 pair swung 0.5 rad in 0.1 s; docs/ik.md)
IK_MIN_CONDITIONING = 0.25


def control_period_of(value_s: float) -> float:
    """The control period a ConfigWrite value (float32, s) stands for: 1 / the rate rounded to 1 mHz, so
    that the MCU's period is the plant's 1/rate to the last bit for any rate of up to 7 digits."""
    return 1.0 / (round(1.0 / value_s * 1000.0) / 1000.0)


class BlockedPolicy(IntEnum):
    """What the finger does with a target it cannot reach exactly (ParamId.blocked_policy)."""

    NEAREST = 0  # move to the nearest reachable configuration (default)
    STAY = 1  # keep the previous configuration


@dataclass(frozen=True)
class Settings:
    """Everything a ConfigWrite can change: the core's configuration and the node's own items."""

    mcu: McuConfig = field(default_factory=McuConfig)
    blocked_policy: BlockedPolicy = BlockedPolicy.NEAREST
    ik_tol: float = 1e-9  # IK length tolerance relative to the link length (and stop clamp, rad)
    heartbeat_period_s: float = 0.1


@dataclass(frozen=True)
class ParamOutcome:
    """Result of mapping one ConfigWrite: the candidate settings (if the range checks passed)."""

    result: ConfigResult  # OK = in range (the core may still refuse gains), else OUT_OF_RANGE / UNKNOWN
    settings: Settings  # the candidate (the old settings when refused)
    reason: str = ""  # one line naming the parameter when refused


def _joints(index: int) -> list[int] | None:
    """0 -> every joint, 1..3 -> that joint (0-based list); None when out of range."""
    if index == 0:
        return [0, 1, 2]
    if 1 <= index <= 3:
        return [index - 1]
    return None


def _set3(old: Sequence[float], joints: list[int], value: float) -> tuple[float, float, float]:
    out = [float(v) for v in old]
    for j in joints:
        out[j] = value
    return (out[0], out[1], out[2])


def apply_param(
    s: Settings, pid: int, index: int, value: float, *, dt_s: float, torque_max_nm: float
) -> ParamOutcome:
    """Map ``ConfigWrite(ParamId=pid, Index=index, Value=value)`` onto ``s`` (pure, never raises).

    Range checks only (OUT_OF_RANGE / UNKNOWN with a one-line reason); the gain checks are the core's
    (``check_config``), done by the node on the candidate's ``mcu``. Units: ``omega`` is ω (1/s, stored
    as ω²), ``xi_*`` 1/s, ``p_*`` 1/s (0 = no sliding-mode scheme), stops rad, ``torque_limit`` N·m (at most
    ``torque_max_nm``, the actuator frame's range), ``command_timeout`` and ``heartbeat_period`` s
    (the latter rounded to whole ticks of ``dt_s``), ``blocked_policy`` 0 = nearest / 1 = stay,
    ``ik_tolerance`` relative to the link length, ``gravity`` m/s^2 (Index 1 = g_x, 2 = g_y in the finger's
    base frame, |g| <= ``MAX_GRAVITY_MPS2``), ``control_period`` s (the tick the plant's SYNC runs at, like
    CANopen's communication cycle period 0x1006: the candidate's ``mcu.estimator.dt_s``, with the host
    period kept in s as whole ticks; the node rebuilds its core for it, ``firmware_py.node``).
    """

    def bad(why: str) -> ParamOutcome:
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, why)

    try:
        p = ParamId(int(pid))
    except ValueError:
        return ParamOutcome(ConfigResult.UNKNOWN, s, f"ConfigWrite: unknown ParamId {pid}")
    name = p.name.lower()
    v = float(value)
    if not math.isfinite(v):
        return bad(f"{name}: value {v} is not finite")
    if p == ParamId.GRAVITY:
        return _gravity(s, int(index), v)
    if p == ParamId.FORCE_BOUND:
        return _force_bound(s, int(index), v)
    joints = _joints(int(index))
    if joints is None:
        return bad(f"{name}: Index {index} is not 0 (every joint) or a joint 1..3")
    per_joint = p in (
        ParamId.JOINT_STOP_LO,
        ParamId.JOINT_STOP_HI,
        ParamId.OMEGA,
        ParamId.XI_PHASE1,
        ParamId.XI_PHASE2,
        ParamId.P_SWITCH,
        ParamId.TORQUE_LIMIT,
        *DYNAMICS_PARAMS,
        ParamId.ROBUST_ETA,
        ParamId.ROBUST_PHI,
        ParamId.INTEGRAL_GAIN,
    )
    cfg = s.mcu
    if not per_joint and index != 0:
        return bad(f"{name}: not a per-joint parameter, Index must be 0, got {index}")
    m = cfg.gains.motion
    f = cfg.gains.force

    def motion(**kw: object) -> ParamOutcome:
        gains = replace(cfg.gains, motion=replace(m, **kw))  # type: ignore[arg-type]
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=gains)))

    def force(**kw: object) -> ParamOutcome:
        gains = replace(cfg.gains, force=replace(f, **kw))  # type: ignore[arg-type]
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=gains)))

    if p == ParamId.LINK_LENGTH:
        if not 0.0 < v <= MAX_LINK_M:
            return bad(f"link_length: {v} m outside (0, {MAX_LINK_M}] m")
        return ParamOutcome(
            ConfigResult.OK, replace(s, mcu=replace(cfg, link_m=v, model=replace(cfg.model, link_m=v)))
        )
    if p in (ParamId.JOINT_STOP_LO, ParamId.JOINT_STOP_HI):
        if abs(v) > MAX_STOP_RAD:
            return bad(f"{name}: {v} rad outside [-{MAX_STOP_RAD:.4f}, {MAX_STOP_RAD:.4f}] rad")
        lo = cfg.q_min_rad if p == ParamId.JOINT_STOP_HI else _set3(cfg.q_min_rad, joints, v)
        hi = cfg.q_max_rad if p == ParamId.JOINT_STOP_LO else _set3(cfg.q_max_rad, joints, v)
        for j in range(3):
            if not lo[j] < hi[j]:
                return bad(f"{name}: joint {j + 1} stops must satisfy lo < hi, got [{lo[j]}, {hi[j]}] rad")
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, q_min_rad=lo, q_max_rad=hi)))
    if p == ParamId.OMEGA:
        if v <= 0.0:
            return bad(f"omega: {v} 1/s must be > 0")
        return motion(omega2=_set3(m.omega2, joints, v * v))
    if p == ParamId.XI_PHASE1:
        return motion(xi=_set3(m.xi, joints, v))
    if p == ParamId.XI_PHASE2:
        if m.p is None:
            return bad("xi_phase2: no sliding-mode scheme (p_switch is 0)")
        auto = MotionGains(omega2=m.omega2, xi=m.xi, alpha=m.alpha, p=m.p).xi_phase2()
        new = _set3([float(a) for a in m.xi_phase2()], joints, v)
        if np.allclose(new, auto, rtol=XI2_REL_TOL, atol=0.0):
            return motion(xi2=None)  # the invariant-line value (up to float32 rounding): keep it computed
        return motion(xi2=new)
    if p == ParamId.P_SWITCH:
        if v == 0.0:
            if index != 0:
                return bad("p_switch: 0 (no sliding-mode scheme) applies to every joint: Index must be 0")
            return motion(p=None, xi2=None)
        base = m.p if m.p is not None else (v, v, v)
        return motion(p=_set3(base, joints, v), xi2=None)
    if p == ParamId.ALPHA:
        return motion(alpha=v)
    if p == ParamId.FORCE_GAIN_K1:
        return force(kf1=v)
    if p == ParamId.FORCE_GAIN_K2:
        return force(kf2=v, kf2_phase2=None)
    if p == ParamId.FORCE_GAIN_K3:
        return force(kf3=v)
    if p == ParamId.P_FORCE:
        return force(p_f=None if v == 0.0 else v, kf2_phase2=None)
    if p == ParamId.TORQUE_LIMIT:
        if not 0.0 < v <= torque_max_nm:
            return bad(f"torque_limit: {v} N*m outside (0, {torque_max_nm}] N*m")
        gains = replace(cfg.gains, torque_limit_nm=_set3(cfg.gains.torque_limit_nm, joints, v))
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=gains)))
    if p == ParamId.COMMAND_TIMEOUT:
        if not dt_s <= v <= MAX_PERIOD_S:
            return bad(f"command_timeout: {v} s outside [{dt_s}, {MAX_PERIOD_S}] s")
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, watchdog_timeout_s=v)))
    if p == ParamId.BLOCKED_POLICY:
        if v not in (0.0, 1.0):
            return bad(f"blocked_policy: {v} is not 0 (nearest) or 1 (stay)")
        return ParamOutcome(ConfigResult.OK, replace(s, blocked_policy=BlockedPolicy(int(v))))
    if p == ParamId.HEARTBEAT_PERIOD:
        ticks = round(v / dt_s)
        if ticks < 1 or v > MAX_PERIOD_S:
            return bad(f"heartbeat_period: {v} s outside [{dt_s}, {MAX_PERIOD_S}] s")
        return ParamOutcome(ConfigResult.OK, replace(s, heartbeat_period_s=ticks * dt_s))
    if p == ParamId.CONTROL_PERIOD:
        p_lo, p_hi = MIN_CONTROL_PERIOD_S * (1 - PERIOD_REL_TOL), MAX_CONTROL_PERIOD_S * (1 + PERIOD_REL_TOL)
        if not p_lo <= v <= p_hi:  # the bounds as float32 carries them
            return bad(f"control_period: {v} s outside [{MIN_CONTROL_PERIOD_S}, {MAX_CONTROL_PERIOD_S}] s")
        if math.isclose(v, dt_s, rel_tol=PERIOD_REL_TOL):
            return ParamOutcome(ConfigResult.OK, s)  # the period in force (up to float32 rounding)
        new_dt = control_period_of(v)
        host_s = max(1, round(cfg.host_period_s / dt_s)) * dt_s
        mcu = replace(cfg, estimator=replace(cfg.estimator, dt_s=new_dt),
                      host_period_s=max(1, round(host_s / new_dt)) * new_dt)
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=mcu))
    if p in DYNAMICS_PARAMS:
        return _dynamics(s, p, joints, v, torque_max_nm)
    if p == ParamId.CONTROL_LAW:
        if v not in (0.0, 1.0):
            return bad(f"control_law: {v} is not 0 (computed torque) or 1 (robust sliding)")
        gains = replace(cfg.gains, law=LawKind(int(v)))
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=gains)))
    if p in (ParamId.ROBUST_ETA, ParamId.ROBUST_PHI):
        if not 0.0 < v <= MAX_ROBUST:
            return bad(f"{name}: {v} outside (0, {MAX_ROBUST:g}]")
        rg = cfg.gains.robust
        rg = replace(rg, eta=_set3(rg.eta, joints, v)) if p == ParamId.ROBUST_ETA else replace(
            rg, phi=_set3(rg.phi, joints, v))
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=replace(cfg.gains, robust=rg))))
    if p == ParamId.INTEGRAL_GAIN:
        if not 0.0 <= v <= MAX_ROBUST:
            return bad(f"integral_gain: {v} 1/s^2 outside [0, {MAX_ROBUST:g}]")
        return motion(ki=_set3(m.ki, joints, v))
    if p == ParamId.ENCODER_NOISE:
        if not 0.0 <= v <= MAX_ENCODER_NOISE_RAD:
            return bad(f"encoder_noise: {v} rad outside [0, {MAX_ENCODER_NOISE_RAD:g}] rad")
        est = replace(cfg.estimator, noise_rad=v)
        return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, estimator=est)))
    if p == ParamId.IK_TOLERANCE:
        if not 0.0 <= v <= MAX_IK_TOL:
            return bad(f"ik_tolerance: {v} outside [0, {MAX_IK_TOL}] (relative to the link length)")
        return ParamOutcome(ConfigResult.OK, replace(s, ik_tol=v))
    return ParamOutcome(ConfigResult.UNKNOWN, s, f"ConfigWrite: ParamId {p.name} not handled")  # pragma: no cover


def _gravity(s: Settings, index: int, v: float) -> ParamOutcome:
    """ParamId.gravity: component ``index`` (1 = g_x, 2 = g_y) of the gravity vector in the finger's base
    frame, m/s^2, applied to the MCU's rigid model (the control law's and the residual's g(q)). The vector
    with the other component in effect must stay within ``MAX_GRAVITY_MPS2``."""
    cfg = s.mcu
    if index not in (1, 2):
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, f"gravity: Index {index} is not 1 (g_x) or 2 (g_y)")
    model = cfg.model
    if not isinstance(model, RigidModel):
        if v == 0.0:
            return ParamOutcome(ConfigResult.OK, s)  # the diagonal model has no gravity term: nothing to set
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, "gravity: the MCU's diagonal model has no gravity term")
    gx, gy = model.gravity_mps2
    g = (v, gy) if index == 1 else (gx, v)
    if math.hypot(*g) > MAX_GRAVITY_MPS2:
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, f"gravity: |({g[0]}, {g[1]})| = {math.hypot(*g):.3g} "
                                                          f"m/s^2 is above {MAX_GRAVITY_MPS2:g} m/s^2")
    return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, model=replace(model, gravity_mps2=g))))


#: the model parameters a ConfigWrite sets per joint (the calibration's outputs), each with its range
DYNAMICS_PARAMS = (ParamId.LINK_MASS, ParamId.LINK_COM, ParamId.LINK_INERTIA, ParamId.ROTOR_INERTIA,
                   ParamId.VISCOUS_FRICTION, ParamId.COULOMB_FRICTION)
#: largest link mass, kg; link inertia / rotor inertia, kg·m²; viscous friction, N·m·s/rad
MAX_LINK_KG = 10.0
MAX_INERTIA_KGM2 = 1.0
MAX_VISCOUS_NMS = 10.0
#: largest robust gain η (rad/s²), boundary layer φ (rad/s), integral gain (1/s²), force bound ρ (N)
MAX_ROBUST = 1e5
#: largest encoder noise a ConfigWrite may set, rad
MAX_ENCODER_NOISE_RAD = 0.1

_MODEL_FIELD = {ParamId.LINK_MASS: "mass_kg", ParamId.LINK_COM: "com_m", ParamId.LINK_INERTIA: "inertia_kgm2",
                ParamId.ROTOR_INERTIA: "armature_kgm2", ParamId.VISCOUS_FRICTION: "damping_nms",
                ParamId.COULOMB_FRICTION: "coulomb_nm"}


def _dynamics(s: Settings, p: ParamId, joints: list[int], v: float, torque_max_nm: float) -> ParamOutcome:
    """A model parameter of the MCU's rigid model (link mass kg, centre of mass m from the proximal joint,
    link inertia about its centre kg·m², rotor inertia kg·m², viscous N·m·s/rad, Coulomb N·m)."""
    cfg = s.mcu
    name = p.name.lower()
    hi = {ParamId.LINK_MASS: MAX_LINK_KG, ParamId.LINK_COM: cfg.link_m, ParamId.LINK_INERTIA: MAX_INERTIA_KGM2,
          ParamId.ROTOR_INERTIA: MAX_INERTIA_KGM2, ParamId.VISCOUS_FRICTION: MAX_VISCOUS_NMS,
          ParamId.COULOMB_FRICTION: torque_max_nm}[p]
    lo_open = p == ParamId.LINK_MASS
    if not ((v > 0.0 if lo_open else v >= 0.0) and v <= hi):
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s,
                            f"{name}: {v} outside {'(' if lo_open else '['}0, {hi:g}]")
    model = cfg.model
    fld = _MODEL_FIELD[p]
    if not isinstance(model, RigidModel) and p not in (ParamId.VISCOUS_FRICTION, ParamId.COULOMB_FRICTION):
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, f"{name}: the MCU's diagonal model has no {fld}")
    new = replace(model, **{fld: _set3(getattr(model, fld), joints, v)})  # type: ignore[arg-type]
    return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, model=new)))


def _force_bound(s: Settings, index: int, v: float) -> ParamOutcome:
    """ParamId.force_bound: ρ_x (Index 1) or ρ_y (Index 2), N, the bound |F^M - F| of the robust variant."""
    cfg = s.mcu
    if index not in (1, 2):
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, f"force_bound: Index {index} is not 1 (F_x) or 2 (F_y)")
    if not 0.0 <= v <= MAX_ROBUST:
        return ParamOutcome(ConfigResult.OUT_OF_RANGE, s, f"force_bound: {v} N outside [0, {MAX_ROBUST:g}] N")
    rg = cfg.gains.robust
    rho = (v, rg.rho[1]) if index == 1 else (rg.rho[0], v)
    gains = replace(cfg.gains, robust=replace(rg, rho=rho))
    return ParamOutcome(ConfigResult.OK, replace(s, mcu=replace(cfg, gains=gains)))


def param_value(s: Settings, pid: int, index: int) -> float:
    """The value of a parameter now in effect (ConfigAck.Value), in the units of :func:`apply_param`.

    For Index 0 of a per-joint parameter, joint 1's value. NaN for an unknown parameter or index.
    """
    try:
        p = ParamId(int(pid))
    except ValueError:
        return math.nan
    j = 0 if index == 0 else int(index) - 1
    if not 0 <= j <= 2:
        return math.nan
    cfg = s.mcu
    m, f = cfg.gains.motion, cfg.gains.force
    if p == ParamId.GRAVITY:
        g = cfg.model.gravity_mps2 if isinstance(cfg.model, RigidModel) else (0.0, 0.0)
        return float(g[index - 1]) if index in (1, 2) else math.nan
    if p == ParamId.FORCE_BOUND:
        return float(cfg.gains.robust.rho[index - 1]) if index in (1, 2) else math.nan
    if p in DYNAMICS_PARAMS:
        vals = getattr(cfg.model, _MODEL_FIELD[p], None)
        return math.nan if vals is None else float(vals[j])
    table: dict[ParamId, float] = {
        ParamId.LINK_LENGTH: cfg.link_m,
        ParamId.JOINT_STOP_LO: cfg.q_min_rad[j],
        ParamId.JOINT_STOP_HI: cfg.q_max_rad[j],
        ParamId.OMEGA: math.sqrt(m.omega2[j]) if m.omega2[j] >= 0 else math.nan,
        ParamId.XI_PHASE1: m.xi[j],
        ParamId.XI_PHASE2: float(m.xi_phase2()[j]),
        ParamId.P_SWITCH: 0.0 if m.p is None else m.p[j],
        ParamId.ALPHA: m.alpha,
        ParamId.FORCE_GAIN_K1: f.kf1,
        ParamId.FORCE_GAIN_K2: f.kf2,
        ParamId.FORCE_GAIN_K3: f.kf3,
        ParamId.P_FORCE: 0.0 if f.p_f is None else f.p_f,
        ParamId.TORQUE_LIMIT: cfg.gains.torque_limit_nm[j],
        ParamId.COMMAND_TIMEOUT: cfg.watchdog_timeout_s,
        ParamId.BLOCKED_POLICY: float(s.blocked_policy),
        ParamId.HEARTBEAT_PERIOD: s.heartbeat_period_s,
        ParamId.IK_TOLERANCE: s.ik_tol,
        ParamId.CONTROL_PERIOD: cfg.estimator.dt_s,
        ParamId.CONTROL_LAW: float(cfg.gains.law),
        ParamId.ROBUST_ETA: cfg.gains.robust.eta[j],
        ParamId.ROBUST_PHI: cfg.gains.robust.phi[j],
        ParamId.INTEGRAL_GAIN: m.ki[j],
        ParamId.ENCODER_NOISE: cfg.estimator.noise_rad,
    }
    return float(table.get(p, math.nan))


def default_settings(dt_s: float, host_period_s: float, heartbeat_period_s: float) -> Settings:
    """The node's default settings for a control tick ``dt_s`` and the DBC's host / heartbeat periods (s)."""
    base = McuConfig()
    mcu = replace(base, host_period_s=host_period_s, estimator=replace(base.estimator, dt_s=dt_s))
    return Settings(mcu=mcu, heartbeat_period_s=heartbeat_period_s)


# ---- IK bookkeeping -------------------------------------------------------------------------------


@dataclass(frozen=True)
class IkReport:
    """The outcome of the node's IK for the target being executed (what the status frames report)."""

    status: IkStatus
    theta: Q3  # θ_k commanded (rad): the solution, the nearest configuration, or θ_{k-1} (policy stay)
    moved_mask: int  # bit j-1 = joint j moved from θ_{k-1} to θ_k
    tip: Point  # FK(θ_k), m
    m1: Point  # elbows of θ_k, m
    m2: Point
    distance: float  # |FK(θ_k) - target|, m
    seq: int  # E2E counter of the TipTarget frame
    result: IKResult  # the solver's answer (for an unreachable target its q is the nearest configuration)


def _clip3(q: Sequence[float], lo: Sequence[float], hi: Sequence[float]) -> Q3:
    a = [min(max(float(q[j]), float(lo[j])), float(hi[j])) for j in range(3)]
    return (a[0], a[1], a[2])


def mask_of(flags: Sequence[bool]) -> int:
    """Bits of a joint mask (bit j-1 = joint j) from 3 flags."""
    return sum(1 << j for j in range(3) if flags[j])


class IkBook:
    """θ_{k-1}, the target and the last outcome of one finger (the paper's bookkeeping, node side).

    ``arm(q)`` starts from the measured configuration (on start / after a clear); ``new_target`` solves
    a TipTarget from θ_{k-1}; θ_{k-1} advances to the configuration actually commanded: the solution,
    the nearest reachable configuration (policy NEAREST), or not at all (policy STAY). ``resolve`` solves
    the current target again with a new blocked mask, the blocked joints at their measured angles.
    ``obstacle`` (an Obstacle frame: the object's disc relative to the target, DX, DY, R in m) makes the IK
    prefer solutions whose links keep clear of that disc (``kinematics.solve(obstacles=...)``).
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        #: the object's disc relative to the tip target (dx, dy, r), m; None: no obstacle known
        self.obstacle: tuple[float, float, float] | None = None
        self.theta_prev: Q3 | None = None
        self.target: Point | None = None
        self.phi: float | None = None
        self.report: IkReport | None = None
        self.solves = 0
        self.errors = 0
        self.last_error = ""

    @property
    def armed(self) -> bool:
        """True while the finger is operational and θ_{k-1} is known."""
        return self.theta_prev is not None

    def _limits(self) -> list[tuple[float, float]]:
        c = self.settings.mcu
        return [(c.q_min_rad[j], c.q_max_rad[j]) for j in range(3)]

    def _clip(self, q: Sequence[float]) -> Q3:
        c = self.settings.mcu
        return _clip3(q, c.q_min_rad, c.q_max_rad)

    def arm(self, q_now: Sequence[float]) -> None:
        """Operational from ``q_now`` (rad, clipped into the stops): no target, nothing to resume."""
        self.theta_prev = self._clip(q_now)
        self.target = None
        self.phi = None
        self.report = None

    def disarm(self) -> None:
        """Not operational: forget θ_{k-1}, the target and the outcome."""
        self.theta_prev = None
        self.target = None
        self.phi = None
        self.report = None

    def set_obstacle(self, dx_m: float, dy_m: float, r_m: float) -> None:
        """The object's disc as an Obstacle frame gives it: centre = tip target + (dx, dy), radius r (m,
        base frame); r <= 0 (or a non-finite value) forgets it."""
        ok = all(math.isfinite(v) for v in (dx_m, dy_m, r_m)) and r_m > 0.0
        self.obstacle = (float(dx_m), float(dy_m), float(r_m)) if ok else None

    def _obstacles(self, target: Point) -> Obstacles | None:
        if self.obstacle is None:
            return None
        dx, dy, r = self.obstacle
        # Obstacles.of(discs=[(x, y, r)]) without its conversions (floats already)
        return Obstacles((Disc(float(target[0] + dx), float(target[1] + dy), r),))

    def _solve(self, q_prev: Q3, target: Point, blocked: Sequence[bool], phi: float | None, seq: int) -> IkReport:
        s = self.settings
        self.solves += 1
        try:
            res = solve(
                q_prev,
                s.mcu.link_m,
                target,
                limits=self._limits(),
                blocked=tuple(bool(b) for b in blocked),
                phi=phi,
                tol=s.ik_tol,
                obstacles=self._obstacles(target),
                min_conditioning=IK_MIN_CONDITIONING,
            )
        except ValueError as exc:  # malformed input: never reached with clipped angles, but never crash
            self.errors += 1
            self.last_error = str(exc)
            res = None
        if res is None:
            m1, m2, tip = fk(q_prev, s.mcu.link_m)
            dist = math.hypot(tip[0] - target[0], tip[1] - target[1])
            dummy = IKResult("joint_limits", "000", q_prev, (0.0, 0.0, 0.0), tip, m1, m2, dist,
                             (False, False, False), 0)
            return IkReport(IkStatus.JOINT_LIMITS, q_prev, 0, tip, m1, m2, dist, seq, dummy)
        status = IK_STATUS[res.status]
        theta = self._clip(res.q) if res.ok or s.blocked_policy == BlockedPolicy.NEAREST else q_prev
        m1, m2, tip = fk(theta, s.mcu.link_m)
        dist = math.hypot(tip[0] - target[0], tip[1] - target[1])
        moved = mask_of([abs(theta[j] - q_prev[j]) > 1e-12 for j in range(3)])
        return IkReport(status, theta, moved, tip, m1, m2, dist, seq, res)

    def new_target(
        self, x_m: float, y_m: float, phi: float | None, seq: int, blocked: Sequence[bool]
    ) -> IkReport | None:
        """Solve a new TipTarget from θ_{k-1}; None when not armed. θ_{k-1} advances to θ_k."""
        if self.theta_prev is None:
            return None
        rep = self._solve(self.theta_prev, (x_m, y_m), blocked, phi, seq)
        self.target = (x_m, y_m)
        self.phi = phi
        self.report = rep
        self.theta_prev = rep.theta
        return rep

    def resolve(self, blocked: Sequence[bool], q_meas: Sequence[float]) -> IkReport | None:
        """Solve the current target again with a new blocked mask; blocked joints at ``q_meas`` (rad).

        None when there is no current target.
        """
        if self.theta_prev is None or self.target is None or self.report is None:
            return None
        q_prev = self._clip([q_meas[j] if blocked[j] else self.theta_prev[j] for j in range(3)])
        rep = self._solve(q_prev, self.target, blocked, self.phi, self.report.seq)
        self.report = rep
        self.theta_prev = rep.theta
        return rep


# ---- frame values -------------------------------------------------------------------------------


def encoder_inputs(values: Mapping[str, float | None]) -> tuple[list[float], tuple[bool, bool, bool]]:
    """Encoders frame values -> (3 angles, rad, NaN for NoValue; 3 transducer flags)."""
    q = [math.nan if v is None else float(v) for v in (values["Q1"], values["Q2"], values["Q3"])]
    tr = (bool(values["Transducer1"]), bool(values["Transducer2"]), bool(values["Transducer3"]))
    return q, tr


def _f(v: float) -> float:
    return float(v) if math.isfinite(v) else 0.0


def status_values(
    state: NodeState, report: IkReport | None, faults: int, limits: int, blocked: Sequence[bool]
) -> dict[str, float | None]:
    """Status frame values."""
    return {
        "State": int(state),
        "IkStatus": int(IkStatus.NO_TARGET if report is None else report.status),
        "Faults": int(faults),
        "Limits": int(limits),
        "MovedPattern": 0 if report is None else report.moved_mask,
        "BlockedMask": mask_of(blocked),
        "TargetSeq": 0 if report is None else report.seq & 0xFF,
        "Distance": 0.0 if report is None else _f(report.distance),
    }


def angles_values(prefix: str, q: Sequence[float | None]) -> dict[str, float | None]:
    """{prefix1..3: angle} (None / NaN go out as NoValue where the signal has one)."""
    keys = _ANGLE_KEYS.get(prefix) or (f"{prefix}1", f"{prefix}2", f"{prefix}3")
    out: dict[str, float | None] = {}
    for j in range(3):
        v = q[j]
        out[keys[j]] = None if v is None else float(v)
    return out


#: the signal names of angles_values' prefixes the node sends (JointAngles, JointMeasured)
_ANGLE_KEYS = {p: (f"{p}1", f"{p}2", f"{p}3") for p in ("Theta", "Q")}


def elbows_values(m1: Point, m2: Point) -> dict[str, float | None]:
    """Elbows frame values (M1, M2, m)."""
    return {"M1X": _f(m1[0]), "M1Y": _f(m1[1]), "M2X": _f(m2[0]), "M2Y": _f(m2[1])}


def tip_values(tip: Point) -> dict[str, float | None]:
    """TipReport frame values (m)."""
    return {"X": _f(tip[0]), "Y": _f(tip[1])}


def heartbeat_values(state: NodeState, faults: int) -> dict[str, float | None]:
    """Heartbeat frame values."""
    return {"State": int(state), "Faults": int(faults)}


def torque_values(torque_nm: Sequence[float]) -> dict[str, float | None]:
    """ActuatorTorque frame values (N·m; a non-finite entry becomes 0: the codec would refuse it)."""
    return {"T1": _f(float(torque_nm[0])), "T2": _f(float(torque_nm[1])), "T3": _f(float(torque_nm[2]))}


def ack_values(pid: int, index: int, result: ConfigResult, value: float) -> dict[str, float | None]:
    """ConfigAck frame values (a NaN value in effect goes out as 0)."""
    return {"ParamId": int(pid), "Index": int(index), "Result": int(result), "Value": _f(value)}
