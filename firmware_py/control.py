"""Inverse-model (computed-torque) control law, its gain checks and the two-phase sliding-mode scheme.

Built from docs/explanation/algorithm.md, "The control law (inverse model, corrected)" (not from the paper's
printed (21)-(32), whose signs are wrong):

    T = M(q)(q̈_d - (1-α)Δq̈ + 2Ξ Δq̇ + Ω Δq) + C(q,q̇)q̇ + g(q) + J(q)ᵀ F̃,
    F̃ = F_d + K_F1 ΔF + K_F2 ΔḞ (+ K_F3 ΔF̈),     Δq = q_d - q,  ΔF = F_d - F,

so that on an exact model the error obeys α Δq̈_j + 2ξ_j Δq̇_j + ω_j² Δq_j = 0 (eq. 32'). With α = 1 (the
default: no acceleration measurement) the Δq̈ term vanishes. Angles rad, torques N·m, forces N, time s.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from enum import Enum, IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cangrip.dbc import load_protocol
from cangrip.firmware_py.gains import (
    ForceGains,
    GainSet,
    LawKind,
    MotionGains,
)
from cangrip.firmware_py.model import DynamicModel, RigidModel, jacobian, jacobian_rows

FloatArray = NDArray[np.float64]

#: Default control tick, s: the DBC's ControlPeriodMs (4 ms, 250 Hz), the one place the default tick is held.
DEFAULT_DT_S = load_protocol().control_period_s
#: Largest |eigenvalue|·dt accepted for the closed-loop error dynamics (the law is applied at discrete ticks).
MAX_POLE_DT = 0.5


class Phase(IntEnum):
    """Sliding-mode phase of one joint (or one force component)."""

    REACHING = 1  # phase 1: under-damped gains until the switching line is crossed
    SLIDING = 2  # phase 2: gains that make the switching line invariant


@dataclass(frozen=True)
class GainCheck:
    """Result of checking a gain set: ``ok`` and, when refused, a one-line reason."""

    ok: bool
    reason: str = ""


def error_matrix(alpha: float, omega2: FloatArray, xi: FloatArray) -> FloatArray:
    """E = [[0, I], [-Ω/α, -2Ξ/α]] of the joint error state (Δq, Δq̇)."""
    n = len(omega2)
    return np.block(
        [
            [np.zeros((n, n)), np.eye(n)],
            [-np.diag(omega2) / alpha, -2.0 * np.diag(xi) / alpha],
        ]
    )


def _hurwitz(e: FloatArray) -> tuple[bool, float]:
    eig = np.linalg.eigvals(e)
    return bool(np.all(eig.real < 0.0)), float(np.max(np.abs(eig)))


def _finite(*vals: object) -> bool:
    for v in vals:
        if v is None:
            continue
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            return False
    return True


def check_gains(gains: GainSet, dt_s: float = DEFAULT_DT_S) -> GainCheck:
    """Check a gain set before it is accepted: a refused set gets a one-line reason naming the gain.

    Checks: finite values; positive torque limits; E Hurwitz (numpy eigenvalues) for every phase and its
    fastest pole slow enough for the tick (|λ|·dt <= MAX_POLE_DT); phase 1 under-damped (34a:
    ξ^(1)² < α ω²) and phase 2 on the invariant line (35a: ξ^(2)² >= α ω², and α p² - 2ξ^(2) p + ω² = 0);
    force loop signs (k1 = 1 + K_F1, k2 = K_F2, k3 = K_F3 of one sign); force phases (34b, 35b); the
    robust variant's η, φ > 0 and p given.
    """
    seen = _GAINS_TEXT.get(id(gains))  # the same (frozen, plain) gain set object as last time: its text
    if seen is not None and seen[0] is gains:
        gt: str | None = seen[1]
    else:
        gt = exact_text(gains)
        if gt is not None:
            if len(_GAINS_TEXT) >= _CHECKED_MAX:
                _GAINS_TEXT.clear()
            _GAINS_TEXT[id(gains)] = (gains, gt)
    if gt is None or type(dt_s) is not float:  # not plain numbers: checked every time
        return _check_gains(gains, dt_s)
    text = f"{gt}, {dt_s!r}"
    res = _GAINS_CHECKED.get(text)
    if res is None:
        res = _check_gains(gains, dt_s)
        if len(_GAINS_CHECKED) >= _CHECKED_MAX:
            _GAINS_CHECKED.clear()
        _GAINS_CHECKED[text] = res
    return res


def exact_text(value: object) -> str | None:
    """``repr(value)`` when it names the value exactly and the value cannot change (None, bool, int, float,
    str, enum members, and tuples and frozen dataclasses of those: floats by their round-trip repr, so -0.0
    and 0.0 differ), else None (an array's repr rounds its numbers). The key of check_gains' cache: equal
    texts, equal checks."""
    return repr(value) if _plain(value) else None


def _plain(v: object) -> bool:
    if v is None or type(v) in (bool, int, float, str) or isinstance(v, Enum):
        return True
    if type(v) is tuple:
        return all(_plain(x) for x in v)
    if is_dataclass(v) and not isinstance(v, type) and type(v).__dataclass_params__.frozen:  # type: ignore[attr-defined]
        # every field in the generated repr (a field left out of it, or a hand-written __repr__: not exact)
        code = getattr(type(v).__repr__, "__code__", None)
        return getattr(code, "co_filename", "") == dataclasses.__file__ and all(
            f.repr and _plain(getattr(v, f.name)) for f in fields(v))
    return False


#: check_gains' answers by the exact text of its arguments (a pure function; each configuration and each
#: controller built from it checks the same gains): at most _CHECKED_MAX kept
_GAINS_CHECKED: dict[str, GainCheck] = {}
#: exact_text of the frozen gain sets checked lately, by identity (the object kept, so its id stays its own)
_GAINS_TEXT: dict[int, tuple[GainSet, str]] = {}
_CHECKED_MAX = 256


def _check_gains(gains: GainSet, dt_s: float) -> GainCheck:
    m, f = gains.motion, gains.force
    if not _finite(m.omega2, m.xi, m.alpha, m.p, m.xi2, f.kf1, f.kf2, f.kf3, f.p_f, f.kf2_phase2, f.tau_s):
        return GainCheck(False, "gains: a gain is NaN or infinite")
    if not _finite(gains.torque_limit_nm, gains.robust.eta, gains.robust.phi):
        return GainCheck(False, "gains: a torque limit or robust gain is NaN or infinite")
    if any(t <= 0.0 for t in gains.torque_limit_nm):
        return GainCheck(False, f"torque_limit_nm: must be > 0, got {gains.torque_limit_nm}")
    if dt_s <= 0.0:
        return GainCheck(False, f"dt_s: must be > 0, got {dt_s}")
    if m.alpha <= 0.0:
        return GainCheck(False, f"motion.alpha: must be > 0 for a stable error dynamics, got {m.alpha}")
    om2 = np.asarray(m.omega2, dtype=float)
    xi1 = np.asarray(m.xi, dtype=float)
    ok, pole = _hurwitz(error_matrix(m.alpha, om2, xi1))
    if not ok:
        return GainCheck(False, f"motion: E not Hurwitz with omega2={m.omega2}, xi={m.xi}, alpha={m.alpha}")
    if pole * dt_s > MAX_POLE_DT:
        return GainCheck(False, f"motion: fastest pole {pole:.1f} 1/s too fast for dt={dt_s} s")
    if m.p is not None:
        p = np.asarray(m.p, dtype=float)
        if np.any(p <= 0.0):
            return GainCheck(False, f"motion.p: switching-line slopes must be > 0, got {m.p}")
        bad = np.nonzero(xi1**2 >= m.alpha * om2)[0]
        if bad.size:
            j = int(bad[0])
            return GainCheck(
                False, f"motion.xi[{j}]: phase 1 not under-damped (34a: xi^2 < alpha*omega2), got {xi1[j]}"
            )
        xi2 = m.xi_phase2()
        bad = np.nonzero(xi2**2 < m.alpha * om2 * (1.0 - 1e-12))[0]
        if bad.size:
            j = int(bad[0])
            return GainCheck(False, f"motion.xi2[{j}]: phase 2 must be over-damped (35a), got {xi2[j]}")
        resid = m.alpha * p**2 - 2.0 * xi2 * p + om2
        bad = np.nonzero(np.abs(resid) > 1e-9 * (m.alpha * p**2 + om2))[0]
        if bad.size:
            j = int(bad[0])
            return GainCheck(
                False,
                f"motion.xi2[{j}]: line s=de+p*e not invariant, need xi2=(alpha p^2+omega2)/(2p)"
                f"={(m.alpha * p[j] ** 2 + om2[j]) / (2 * p[j]):.6g}, got {xi2[j]:.6g}",
            )
        ok, pole = _hurwitz(error_matrix(m.alpha, om2, xi2))
        if not ok:
            return GainCheck(False, "motion: phase-2 E not Hurwitz")
        if pole * dt_s > MAX_POLE_DT:
            return GainCheck(False, f"motion.p: phase-2 pole {pole:.1f} 1/s too fast for dt={dt_s} s")
    icheck = _check_integral(m, dt_s)
    if not icheck.ok:
        return icheck
    fcheck = _check_force(f)
    if not fcheck.ok:
        return fcheck
    if gains.law == LawKind.ROBUST_SLIDING:
        if m.p is None:
            return GainCheck(False, "motion.p: the robust sliding law needs switching-line slopes")
        if any(e <= 0.0 for e in gains.robust.eta) or any(w <= 0.0 for w in gains.robust.phi):
            return GainCheck(False, f"robust: eta and phi must be > 0, got {gains.robust}")
    return GainCheck(True)


#: configurations per joint over the stops at which the robust variant's condition is checked, and the
#: margin η must keep above the grid's bound (the bound between grid points is up to ~3 % higher)
ROBUST_GRID = 9
ROBUST_MARGIN = 0.10


def robust_margin(gains: GainSet, model: DynamicModel, q_min: tuple[float, float, float],
                  q_max: tuple[float, float, float], grid: int = ROBUST_GRID) -> tuple[FloatArray, FloatArray]:
    """(η, need): need_j = max over a grid of configurations within the stops (``grid`` per joint, ends
    included) of Σ_m |[M⁻¹ D(q)]_jm| ρ_m, rad/s², D = Jᵀ; the robust variant keeps s ṡ < 0 outside its
    boundary layer when η_j > need_j (docs/explanation/algorithm.md)."""
    rho = np.asarray(gains.robust.rho, dtype=float)
    axes = [np.linspace(max(lo, -math.pi), min(hi, math.pi), grid) for lo, hi in zip(q_min, q_max, strict=True)]
    need = np.zeros(3)
    for q0 in axes[0]:
        for q1 in axes[1]:
            for q2 in axes[2]:
                q = np.array((q0, q1, q2))
                md = np.linalg.solve(model.mass_matrix(q), jacobian(q, model.link_m).T)
                need = np.maximum(need, np.abs(md) @ rho)
    return np.asarray(gains.robust.eta, dtype=float), need


def check_robust(gains: GainSet, model: DynamicModel, q_min: tuple[float, float, float],
                 q_max: tuple[float, float, float]) -> GainCheck:
    """The robust variant's gain condition η_j > Σ_m |[M⁻¹D]_jm| ρ_m (over the stops); ok for the other laws."""
    if gains.law != LawKind.ROBUST_SLIDING:
        return GainCheck(True)
    if not _finite(gains.robust.rho) or any(r < 0.0 for r in gains.robust.rho):
        return GainCheck(False, f"robust.rho: force bounds must be finite and >= 0, got {gains.robust.rho}")
    eta, need = robust_margin(gains, model, q_min, q_max)
    need = need * (1.0 + ROBUST_MARGIN)
    bad = np.nonzero(eta <= need)[0]
    if bad.size:
        j = int(bad[0])
        return GainCheck(False, f"robust.eta[{j}]: {eta[j]:g} rad/s^2 must exceed (1 + {ROBUST_MARGIN:g}) sum_m "
                                f"|[M^-1 D]_jm| rho_m = {need[j]:.4g} rad/s^2 (rho = {gains.robust.rho} N) "
                                f"over the stops")
    return GainCheck(True)


def integral_poly(alpha: float, xi: float, omega2: float, ki: float, lam: float) -> list[float]:
    """Characteristic polynomial of α ë + 2ξ ė + ω² e + k_I ∫(ė + λ e) dt = 0 (highest power first)."""
    return [alpha, 2.0 * xi, omega2 + ki, ki * lam]


def _check_integral(m: MotionGains, dt_s: float) -> GainCheck:
    """The integral action and the friction compensation: k_I >= 0, i_limit > 0, ε > 0, and the error
    dynamics with the integrator running (phase 2, or the single phase without p) Hurwitz (numpy roots)
    with its fastest pole slow enough for the tick. With p and ξ2 on the invariant line the polynomial is
    (λ + p)(α λ² + (2ξ2 - αp) λ + k_I): -p stays a root, the line stays invariant."""
    if not _finite(m.ki, m.i_limit, m.friction_eps):
        return GainCheck(False, "motion: ki, i_limit or friction_eps is NaN or infinite")
    if any(k < 0.0 for k in m.ki):
        return GainCheck(False, f"motion.ki: integral gains must be >= 0, got {m.ki}")
    if m.i_limit <= 0.0:
        return GainCheck(False, f"motion.i_limit: must be > 0 rad/s^2, got {m.i_limit}")
    if m.friction_eps <= 0.0:
        return GainCheck(False, f"motion.friction_eps: must be > 0 rad/s, got {m.friction_eps}")
    om2 = np.asarray(m.omega2, dtype=float)
    xi = m.xi_phase2() if m.p is not None else np.asarray(m.xi, dtype=float)
    lam = np.asarray(m.p, dtype=float) if m.p is not None else om2 / (2.0 * np.asarray(m.xi, dtype=float))
    for j, kj in enumerate(m.ki):
        if kj == 0.0:
            continue
        roots = np.roots(integral_poly(m.alpha, float(xi[j]), float(om2[j]), float(kj), float(lam[j])))
        if not np.all(roots.real < 0.0):
            return GainCheck(False, f"motion.ki[{j}]: {kj} makes the error dynamics with the integrator unstable "
                                    f"(roots {np.round(roots, 3).tolist()})")
        if float(np.max(np.abs(roots))) * dt_s > MAX_POLE_DT:
            return GainCheck(False, f"motion.ki[{j}]: pole {np.max(np.abs(roots)):.1f} 1/s too fast for dt={dt_s} s")
    return GainCheck(True)


def _check_force(f: ForceGains) -> GainCheck:
    k1, k2, k3 = 1.0 + f.kf1, f.kf2, f.kf3
    if f.tau_s <= 0.0:
        return GainCheck(False, f"force.tau_s: filter time constant must be > 0, got {f.tau_s}")
    if k2 == 0.0 and k3 == 0.0:
        # algebraic loop (1 + K_F1) ΔF = 0: fine as long as it is not singular
        if k1 <= 0.0:
            return GainCheck(False, f"force.kf1: 1 + K_F1 must be > 0, got K_F1={f.kf1}")
        return _check_force_phases(f)
    coeffs = [k for k in (k1, k2, k3) if k != 0.0] if k3 == 0.0 else [k1, k2, k3]
    if k3 == 0.0 and len(coeffs) < 2:
        return GainCheck(False, f"force: loop {k2} dF' + {k1} dF = 0 is degenerate")
    if not (all(k > 0 for k in coeffs) or all(k < 0 for k in coeffs)):
        return GainCheck(
            False, f"force: k1=1+K_F1={k1:g}, k2=K_F2={k2:g}, k3=K_F3={k3:g} must have one sign (stability)"
        )
    return _check_force_phases(f)


def _check_force_phases(f: ForceGains) -> GainCheck:
    if f.p_f is None:
        return GainCheck(True)
    k1 = 1.0 + f.kf1
    if f.p_f <= 0.0:
        return GainCheck(False, f"force.p_f: must be > 0, got {f.p_f}")
    if f.kf3 <= 0.0 or k1 <= 0.0:
        return GainCheck(False, "force.p_f: the two-phase force scheme needs K_F3 > 0 and 1 + K_F1 > 0")
    crit = 2.0 * math.sqrt(f.kf3 * k1)
    if not 0.0 < f.kf2 < crit:
        return GainCheck(False, f"force.kf2: phase 1 needs 0 < K_F2 < 2 sqrt(K_F3(1+K_F1))={crit:.6g} (34b)")
    kf2b = f.kf2_sliding()
    want = (f.kf3 * f.p_f**2 + k1) / f.p_f
    if abs(kf2b - want) > 1e-9 * want:
        return GainCheck(False, f"force.kf2_phase2: must be (K_F3 p_F^2 + 1 + K_F1)/p_F = {want:.6g} (35b)")
    return GainCheck(True)


@dataclass(frozen=True)
class ControlOutput:
    """One tick's result of the control law.

    :param torque_nm: the torques to send, saturated and finite (zero if the law produced NaN/Inf).
    :param raw_torque_nm: the unsaturated law output (may be non-finite; for logging only).
    :param saturated: per joint, True when the torque was clipped.
    :param nonfinite: True when the law produced NaN/Inf and the output was forced to zero.
    :param phase: per-joint sliding-mode phase.
    :param s: per-joint switching variable s = Δq̇ + pΔq, rad/s (zeros without a sliding scheme).
    :param force_cmd_n: F̃, the force fed forward through Jᵀ, N.
    :param model_accel_rad_s2: q̈ that ``torque_nm`` gives in the MCU's model with the measured force
        (the estimator's known input for the next tick), rad/s².
    """

    torque_nm: FloatArray
    raw_torque_nm: FloatArray
    saturated: NDArray[np.bool_]
    nonfinite: bool
    phase: tuple[Phase, Phase, Phase]
    s: FloatArray
    force_cmd_n: FloatArray
    model_accel_rad_s2: FloatArray = field(default_factory=lambda: np.zeros(3))


#: :meth:`Controller.step_floats`' result: (torque, raw torque, saturated, s, F̃, model q̈ or None)
StepFloats = tuple[tuple[float, float, float], tuple[float, float, float], tuple[bool, bool, bool],
                   tuple[float, float, float], tuple[float, float], tuple[float, ...] | None]


def guard_torque(raw_nm: FloatArray, limit_nm: FloatArray) -> tuple[FloatArray, NDArray[np.bool_], bool]:
    """Final output guard: NaN/Inf anywhere -> all zeros, else clip to ±limit; returns (T, sat, nonfinite)."""
    raw = np.asarray(raw_nm, dtype=float)
    if raw.shape != limit_nm.shape or not np.isfinite(raw).all():
        return np.zeros_like(limit_nm), np.zeros(limit_nm.shape, dtype=bool), True
    out = np.minimum(np.maximum(raw, -limit_nm), limit_nm)  # np.clip's rule (finite here), without its wrapper
    return out, np.abs(raw) > limit_nm, False


def _cholesky_solve3(m: list[list[float]], b0: float, b1: float, b2: float) -> tuple[float, float, float] | None:
    """x of M x = b for a symmetric 3x3 M given as rows of floats, by Cholesky; None if M is not SPD."""
    (m00, m01, m02), (_, m11, m12), (_, _, m22) = m
    if m00 > 0.0:
        l00 = math.sqrt(m00)
        l10, l20 = m01 / l00, m02 / l00
        d1 = m11 - l10 * l10
        if d1 > 0.0:
            l11 = math.sqrt(d1)
            l21 = (m12 - l20 * l10) / l11
            d2 = m22 - l20 * l20 - l21 * l21
            if d2 > 0.0:
                l22 = math.sqrt(d2)
                y0 = b0 / l00
                y1 = (b1 - l10 * y0) / l11
                y2 = (b2 - l20 * y0 - l21 * y1) / l22
                x2 = y2 / l22
                x1 = (y1 - l21 * x2) / l11
                x0 = (y0 - l10 * x1 - l20 * x2) / l00
                return x0, x1, x2
    return None


class Controller:
    """The finger's control law, one call per control tick (pure: no I/O, time given by the tick index).

    Memory: the sliding-mode phase and the previous s, the integrators of s (phase 2 only, clamped, held
    while the torque saturates in their direction: the anti-windup) and the filtered force differences.
    """

    def __init__(self, model: DynamicModel, gains: GainSet, dt_s: float = DEFAULT_DT_S) -> None:
        check = check_gains(gains, dt_s)
        if not check.ok:
            raise ValueError(f"Controller: refused gain set: {check.reason}")
        self.model = model
        self.gains = gains
        self.dt_s = dt_s
        self._limit = np.asarray(gains.torque_limit_nm, dtype=float)
        self._limit_f = tuple(self._limit.tolist())
        mg = gains.motion
        self._om2 = np.asarray(mg.omega2, dtype=float)
        self._xi1 = np.asarray(mg.xi, dtype=float)
        self._xi2 = mg.xi_phase2()
        self._p = None if mg.p is None else np.asarray(mg.p, dtype=float)
        self._eta = np.asarray(gains.robust.eta, dtype=float)
        self._phi = np.asarray(gains.robust.phi, dtype=float)
        self._robust = gains.law == LawKind.ROBUST_SLIDING
        self._alpha = float(mg.alpha)
        self._om2_f = tuple(self._om2.tolist())
        self._xi1_f = tuple(self._xi1.tolist())
        self._xi2_f = tuple(np.asarray(self._xi2, dtype=float).tolist())
        self._p_f = None if self._p is None else tuple(self._p.tolist())
        self._eta_f = tuple(self._eta.tolist())
        self._phi_f = tuple(self._phi.tolist())
        fg = gains.force
        self._kf2_sliding = fg.kf2_sliding()
        # no dead band: integral of s (phase 2 only, clamped) and Coulomb compensation tanh(v_r/ε)
        self._ki_f = tuple(float(k) for k in mg.ki)
        self._zmax_f = tuple(mg.i_limit / k if k > 0.0 else 0.0 for k in self._ki_f)
        self._eps = float(mg.friction_eps)
        self._iband = float(mg.i_band)
        tc = getattr(model, "coulomb_nm", (0.0, 0.0, 0.0))
        self._tc_f = (float(tc[0]), float(tc[1]), float(tc[2]))
        # the slope of v_r = q̇_d + λΔq: p, or without a sliding scheme ω²/(2ξ) (the slow root's rate)
        self._lam_f = self._p_f if self._p_f is not None else tuple(
            o / (2.0 * x) for o, x in zip(self._om2_f, self._xi1_f, strict=True))
        self.reset()

    def reset(self) -> None:
        """Back to phase 1 on every joint and force component; forget the integrators and the
        force-difference filters."""
        self.new_segment()
        self._z = [0.0, 0.0, 0.0]  # ∫ s dt per joint, rad (clamped: |k_I z| <= i_limit)
        self._fphase = [Phase.REACHING] * 2
        self._sf_prev: tuple[float, float] | None = None
        self._df_prev: tuple[float, float] | None = None
        self._dfd = (0.0, 0.0)  # filtered ΔḞ, N/s
        self._dfd_prev = (0.0, 0.0)
        self._dfdd = (0.0, 0.0)  # filtered ΔF̈, N/s²

    def new_segment(self) -> None:
        """A new target segment starts: every joint back to phase 1 (reaching), the switching line's sign
        forgotten. The error of a new step is off the line again, so the scheme starts over: on phase-2
        gains a second step would settle on the slow phase-2 pole instead of reaching the line and sliding
        on it (exp(-p t)). The force loop, its filters and the integrators (the estimate of a persistent
        model error) are not touched."""
        self._phase = [Phase.REACHING] * 3
        self._s_prev: tuple[float, float, float] | None = None

    @property
    def phase(self) -> tuple[Phase, Phase, Phase]:
        """Current sliding-mode phase per joint."""
        return (self._phase[0], self._phase[1], self._phase[2])

    @property
    def integral(self) -> tuple[float, float, float]:
        """k_I ∫ s dt per joint, rad/s² (the integral action's acceleration)."""
        return (self._ki_f[0] * self._z[0], self._ki_f[1] * self._z[1], self._ki_f[2] * self._z[2])

    @property
    def force_phase(self) -> tuple[Phase, Phase]:
        """Current sliding-mode phase of the x and y force loops."""
        return (self._fphase[0], self._fphase[1])

    def _force_command_f(self, fd0: float, fd1: float, fm0: float, fm1: float) -> tuple[float, float]:
        """F̃ = F_d + K_F1 ΔF + K_F2 ΔḞ + K_F3 ΔF̈ (K_F2 per component by its sliding phase), N.

        ΔḞ and ΔF̈ are the difference quotients of ΔF = F_d - F through a first-order low-pass (τ_s).
        """
        fg = self.gains.force
        dt = self.dt_s
        df0, df1 = fd0 - fm0, fd1 - fm1
        a = dt / (fg.tau_s + dt)
        prev = self._df_prev
        if prev is not None:
            p0, p1 = prev
            r0, r1 = (df0 - p0) / dt, (df1 - p1) / dt
            o0, o1 = self._dfd
            n0, n1 = o0 + a * (r0 - o0), o1 + a * (r1 - o1)
            dd0, dd1 = self._dfdd
            self._dfd_prev = (o0, o1)
            self._dfd = (n0, n1)
            self._dfdd = (dd0 + a * ((n0 - o0) / dt - dd0), dd1 + a * ((n1 - o1) / dt - dd1))
        self._df_prev = (df0, df1)
        v0, v1 = self._dfd
        k0 = k1 = fg.kf2
        if fg.p_f is not None:
            sf0, sf1 = v0 + fg.p_f * df0, v1 + fg.p_f * df1
            sp = self._sf_prev
            ph = self._fphase
            if sp is not None:
                if ph[0] == Phase.REACHING and sp[0] * sf0 <= 0.0:
                    ph[0] = Phase.SLIDING
                if ph[1] == Phase.REACHING and sp[1] * sf1 <= 0.0:
                    ph[1] = Phase.SLIDING
            self._sf_prev = (sf0, sf1)
            if ph[0] == Phase.SLIDING:
                k0 = self._kf2_sliding
            if ph[1] == Phase.SLIDING:
                k1 = self._kf2_sliding
        w0, w1 = self._dfdd
        return (fd0 + fg.kf1 * df0 + k0 * v0 + fg.kf3 * w0, fd1 + fg.kf1 * df1 + k1 * v1 + fg.kf3 * w1)

    def _integrate(self, s: tuple[float, float, float], e: tuple[float, float, float],
                   raw: tuple[float, float, float], sat: tuple[bool, bool, bool]) -> None:
        """z_j += s_j dt on the joints in phase 2 (every joint without a sliding scheme), clamped to
        |k_I z| <= i_limit, and not while the torque is saturated in the direction s_j pushes it
        (conditional integration: the anti-windup at saturation)."""
        dt = self.dt_s
        z = self._z
        sliding = self._p_f is None
        band = self._iband
        for j in range(3):
            kj = self._ki_f[j]
            if kj <= 0.0 or not (sliding or self._phase[j] == Phase.SLIDING) or abs(e[j]) > band:
                continue
            if sat[j] and raw[j] * s[j] > 0.0:
                continue
            z[j] = _clamp(z[j] + s[j] * dt, self._zmax_f[j])

    def step(
        self,
        q: FloatArray,
        qd: FloatArray,
        q_des: FloatArray,
        qd_des: FloatArray,
        qdd_des: FloatArray,
        force_des_n: FloatArray | None = None,
        force_meas_n: FloatArray | None = None,
        qdd_meas: FloatArray | None = None,
    ) -> ControlOutput:
        """One control tick: estimated state (q rad, q̇ rad/s), reference (q_d, q̇_d, q̈_d), tip forces (N).

        ``qdd_meas`` (rad/s²) is needed only when α != 1 (acceleration feedback of the inverse-model law).
        Every law runs on floats, the matrix-vector products summed left to right (the array form of the
        same law is the oracle in tests/oracles/control_array.py, see tests/test_mcu_control_floats.py).
        """
        fd = (0.0, 0.0) if force_des_n is None else np.asarray(force_des_n, dtype=float).tolist()
        fm = None if force_meas_n is None else np.asarray(force_meas_n, dtype=float).tolist()
        qm = None if qdd_meas is None else np.asarray(qdd_meas, dtype=float).tolist()
        r = self.step_floats(np.asarray(q, dtype=float).tolist(), np.asarray(qd, dtype=float).tolist(),
                             np.asarray(q_des, dtype=float).tolist(), np.asarray(qd_des, dtype=float).tolist(),
                             np.asarray(qdd_des, dtype=float).tolist(), fd, fm, qm)
        if r is None:  # a NaN/Inf input
            z = np.zeros(3)
            return ControlOutput(
                z, np.full(3, np.nan), np.zeros(3, dtype=bool), True, self.phase, z, np.zeros(2)
            )
        torque, raw, sat, s, f, accel = r
        if accel is None:  # a non-finite law output
            return ControlOutput(np.zeros(3), np.array(raw), np.zeros(3, dtype=bool), True, self.phase,
                                 np.array(s), np.array(f), np.zeros(3))
        return ControlOutput(
            torque_nm=np.array(torque),
            raw_torque_nm=np.array(raw),
            saturated=np.array(sat),
            nonfinite=False,
            phase=self.phase,
            s=np.array(s),
            force_cmd_n=np.array(f),
            model_accel_rad_s2=np.array(accel),
        )

    def step_floats(
        self,
        q: Sequence[float],
        qd: Sequence[float],
        q_des: Sequence[float],
        qd_des: Sequence[float],
        qdd_des: Sequence[float],
        force_des_n: Sequence[float] = (0.0, 0.0),
        force_meas_n: Sequence[float] | None = None,
        qdd_meas: Sequence[float] | None = None,
    ) -> StepFloats | None:
        """:meth:`step` on Python floats (3-sequences; the node's tick calls this, without the arrays).

        Returns None for a non-finite input (nothing is remembered), else (torque, raw torque, saturated,
        s, F̃, model q̈) as tuples; the model q̈ is None (and the torque zeros) when the law's output is
        non-finite.
        """
        q0, q1, q2 = q
        w0, w1, w2 = qd
        r0, r1, r2 = q_des
        v0, v1, v2 = qd_des
        a0, a1, a2 = qdd_des
        fd0, fd1 = force_des_n
        fm0, fm1 = (fd0, fd1) if force_meas_n is None else force_meas_n
        isf = math.isfinite
        # a NaN/Inf input never reaches the actuator (and never enters the phase/filter memory); a finite sum
        # has finite terms (a NaN/Inf term makes it NaN/Inf): only a non-finite sum (or an overflow of finite
        # terms) needs the term-by-term check
        if not isf(q0 + q1 + q2 + w0 + w1 + w2 + r0 + r1 + r2 + v0 + v1 + v2 + a0 + a1 + a2 + fd0 + fd1 + fm0 + fm1) \
                and not (isf(q0) and isf(q1) and isf(q2) and isf(w0) and isf(w1) and isf(w2) and isf(r0)
                         and isf(r1) and isf(r2) and isf(v0) and isf(v1) and isf(v2) and isf(a0) and isf(a1)
                         and isf(a2) and isf(fd0) and isf(fd1) and isf(fm0) and isf(fm1)):
            return None
        if qdd_meas is not None and not all(map(isf, qdd_meas)):
            return None
        alpha = self._alpha
        feedback = alpha != 1.0 and not self._robust
        if feedback:
            if qdd_meas is None:
                raise ValueError("Controller.step: alpha != 1 needs qdd_meas (rad/s^2)")
            qm0, qm1, qm2 = qdd_meas
        e0, e1, e2 = r0 - q0, r1 - q1, r2 - q2
        d0, d1, d2 = v0 - w0, v1 - w1, v2 - w2
        x0, x1, x2 = self._xi1_f
        pp = self._p_f
        s = (0.0, 0.0, 0.0)
        if pp is not None:
            s = (d0 + pp[0] * e0, d1 + pp[1] * e1, d2 + pp[2] * e2)
            ph = self._phase
            sp = self._s_prev
            if sp is not None:
                for j in range(3):
                    if ph[j] == Phase.REACHING and sp[j] * s[j] <= 0.0:
                        ph[j] = Phase.SLIDING
            self._s_prev = s
            if Phase.SLIDING in ph:
                y0, y1, y2 = self._xi2_f
                if ph[0] == Phase.SLIDING:
                    x0 = y0
                if ph[1] == Phase.SLIDING:
                    x1 = y1
                if ph[2] == Phase.SLIDING:
                    x2 = y2
        model = self.model
        if isinstance(model, RigidModel):  # its float forms: the same values, without the arrays
            m: Any = model.mass_rows(q)
            b0, b1, b2 = model.bias_floats(q, qd)
            g0, g1, g2 = (0.0, 0.0, 0.0) if model.gravity_mps2 == (0.0, 0.0) else model.gravity(np.array(q)).tolist()
        else:
            qa = np.array(q)
            m = model.mass_matrix(qa).tolist()
            b0, b1, b2 = model.bias(qa, np.array(qd)).tolist()
            g0, g1, g2 = model.gravity(qa).tolist()
        n0, n1, n2 = b0 + g0, b1 + g1, b2 + g2
        (j00, j01, j02), (j10, j11, j12) = jacobian_rows(q, model.link_m)
        if self._robust:
            # q̈_d + pΔq̇ + η sat(s/φ), the measured force fed forward (p is given: check_gains)
            assert pp is not None
            h0, h1, h2 = self._eta_f
            z0, z1, z2 = self._phi_f
            c0 = a0 + pp[0] * d0 + h0 * min(max(s[0] / z0, -1.0), 1.0)
            c1 = a1 + pp[1] * d1 + h1 * min(max(s[1] / z1, -1.0), 1.0)
            c2 = a2 + pp[2] * d2 + h2 * min(max(s[2] / z2, -1.0), 1.0)
            f0, f1 = fm0, fm1
        else:
            o0, o1, o2 = self._om2_f
            zi = self._z
            k0i, k1i, k2i = self._ki_f
            c0 = a0 + 2.0 * x0 * d0 + o0 * e0 + k0i * zi[0]
            c1 = a1 + 2.0 * x1 * d1 + o1 * e1 + k1i * zi[1]
            c2 = a2 + 2.0 * x2 * d2 + o2 * e2 + k2i * zi[2]
            if feedback:  # - (1 - α) Δq̈
                c0 = c0 - (1.0 - alpha) * (a0 - qm0)
                c1 = c1 - (1.0 - alpha) * (a1 - qm1)
                c2 = c2 - (1.0 - alpha) * (a2 - qm2)
            f0, f1 = self._force_command_f(fd0, fd1, fm0, fm1)
        m0, m1, m2 = m
        tc0, tc1, tc2 = self._tc_f
        fr0 = fr1 = fr2 = 0.0
        if tc0 or tc1 or tc2:  # Coulomb friction at v_r = q̇_d + λΔq, the velocity on the switching line
            lam, eps, th = self._lam_f, self._eps, math.tanh
            fr0 = tc0 * th((v0 + lam[0] * e0) / eps)
            fr1 = tc1 * th((v1 + lam[1] * e1) / eps)
            fr2 = tc2 * th((v2 + lam[2] * e2) / eps)
            n0, n1, n2 = n0 + fr0, n1 + fr1, n2 + fr2
        t0 = (m0[0] * c0 + m0[1] * c1 + m0[2] * c2) + n0 + (j00 * f0 + j10 * f1)
        t1 = (m1[0] * c0 + m1[1] * c1 + m1[2] * c2) + n1 + (j01 * f0 + j11 * f1)
        t2 = (m2[0] * c0 + m2[1] * c1 + m2[2] * c2) + n2 + (j02 * f0 + j12 * f1)
        raw = (t0, t1, t2)
        if not (isf(t0) and isf(t1) and isf(t2)):
            return (0.0, 0.0, 0.0), raw, (False, False, False), s, (f0, f1), None
        l0, l1, l2 = self._limit_f
        # np.clip's rule (finite here): min(max(raw, -limit), limit)
        u0, u1, u2 = min(max(t0, -l0), l0), min(max(t1, -l1), l1), min(max(t2, -l2), l2)
        sat = (abs(t0) > l0, abs(t1) > l1, abs(t2) > l2)
        if pp is not None and not self._robust:
            self._integrate(s, (e0, e1, e2), raw, sat)
        elif pp is None and not self._robust:
            lam = self._lam_f
            self._integrate((d0 + lam[0] * e0, d1 + lam[1] * e1, d2 + lam[2] * e2), (e0, e1, e2), raw, sat)
        k0 = u0 - n0 - (j00 * fm0 + j10 * fm1)
        k1 = u1 - n1 - (j01 * fm0 + j11 * fm1)
        k2 = u2 - n2 - (j02 * fm0 + j12 * fm1)
        acc = _cholesky_solve3(m, k0, k1, k2)
        if acc is None:
            acc = tuple(np.linalg.solve(np.array(m), np.array((k0, k1, k2))).tolist())
        return (u0, u1, u2), raw, sat, s, (f0, f1), acc


def _clamp(v: float, lim: float) -> float:
    return min(max(v, -lim), lim)


def hold_torque(
    q: FloatArray,
    qd: FloatArray,
    q_hold: FloatArray,
    stiffness: FloatArray,
    damping: FloatArray,
    cap_nm: float,
) -> FloatArray:
    """Safe hold: PD torque K(q_hold - q) - D q̇ (N·m/rad, N·m·s/rad) clipped to ±cap_nm, NaN-guarded."""
    raw = stiffness * (q_hold - q) - damping * qd
    out, _, _ = guard_torque(raw, np.full(3, cap_nm))
    return out
