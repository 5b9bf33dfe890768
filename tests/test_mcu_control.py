"""Control law and gain checks against closed-form error dynamics, brute-force root checks, equilibria."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from oracles.rk4 import rk4
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from cangrip.firmware_py.control import Controller, Phase, check_gains, guard_torque, hold_torque
from cangrip.firmware_py.gains import ForceGains, GainSet, LawKind, MotionGains, RobustGains
from cangrip.firmware_py.model import DiagonalModel, RigidModel, diagonal_from_rigid, forward_dynamics, jacobian

DT = 0.004
PLANT = RigidModel(gravity_mps2=(0.0, -9.81))
ZERO3 = np.zeros(3)


def rk4_tick(model, q, qd, torque, dt=DT, sub=8, force=None):
    """Advance the plant one control tick with the torque held (ZOH), fine RK4 sub-steps."""
    f_tip = np.zeros(2) if force is None else force
    y = np.concatenate([q, qd])
    h = dt / sub

    def f(v):
        return np.concatenate([v[3:], forward_dynamics(model, v[:3], v[3:], torque, f_tip)])

    y = rk4(f, y, h, sub)
    return y[:3], y[3:]


def second_order_closed_form(e0, ed0, xi, om2, alpha, t):
    """Solution of α ë + 2ξ ė + ω² e = 0 (under-damped case), per joint."""
    sig = xi / alpha
    wd = np.sqrt(om2 / alpha - sig**2)
    return np.exp(-sig * t) * (e0 * np.cos(wd * t) + (ed0 + sig * e0) / wd * np.sin(wd * t))


def ref(t):
    a = np.array([0.2, 0.3, -0.2])
    w = 3.0
    return 0.1 + a * np.sin(w * t), a * w * np.cos(w * t), -a * w * w * np.sin(w * t)


# ---- gain checks ------------------------------------------------------------------------------


def test_default_gain_set_is_accepted() -> None:
    res = check_gains(GainSet())
    assert res.ok and res.reason == ""


@pytest.mark.parametrize("xi", [-5.0, -0.1, 0.0, 0.1, 3.0, 29.9, 30.1, 60.0])
@pytest.mark.parametrize("om2", [-100.0, 0.0, 100.0, 900.0])
def test_single_phase_acceptance_equals_closed_form_root_stability(xi: float, om2: float) -> None:
    """Refused iff a root of λ² + 2ξλ + ω² = 0 has Re >= 0 (np.roots of the characteristic polynomial)."""
    g = GainSet(motion=MotionGains(omega2=(om2, 900.0, 900.0), xi=(xi, 9.0, 9.0), p=None, ki=(0.0,) * 3))
    stable = bool(np.all(np.roots([1.0, 2 * xi, om2]).real < 0))
    res = check_gains(g)
    assert res.ok == stable
    if not stable:
        assert "Hurwitz" in res.reason and "\n" not in res.reason


@pytest.mark.parametrize(
    ("gains", "needle"),
    [
        (GainSet(motion=MotionGains(alpha=0.0)), "motion.alpha"),
        (GainSet(motion=MotionGains(alpha=-1.0)), "motion.alpha"),
        (GainSet(motion=MotionGains(xi=(31.0, 9.0, 9.0))), "motion.xi[0]: phase 1"),  # 34a violated
        (GainSet(motion=MotionGains(xi2=(30.0, 31.25, 31.25))), "motion.xi2[0]"),  # not on invariant line
        (GainSet(motion=MotionGains(p=(40.0, -1.0, 40.0))), "motion.p"),
        (GainSet(motion=MotionGains(omega2=(9e4, 9e4, 9e4), xi=(60.0, 60.0, 60.0), p=None)), "too fast"),
        (GainSet(motion=MotionGains(xi=(math.nan, 9.0, 9.0))), "NaN"),
        (GainSet(force=ForceGains(kf1=-2.0, kf2=0.1)), "force"),  # k1 = -1 < 0 < k2
        (GainSet(force=ForceGains(kf1=0.0, kf2=-0.1, kf3=0.01)), "one sign"),
        (GainSet(force=ForceGains(kf1=0.0, kf2=0.5, kf3=0.01, p_f=20.0)), "34b"),  # over-damped phase 1
        (GainSet(force=ForceGains(kf1=0.0, kf2=0.1, kf3=0.01, p_f=20.0, kf2_phase2=0.2)), "35b"),
        (GainSet(torque_limit_nm=(0.5, 0.0, 0.5)), "torque_limit_nm"),
        (GainSet(law=LawKind.ROBUST_SLIDING, motion=MotionGains(p=None)), "robust"),
        (GainSet(law=LawKind.ROBUST_SLIDING, robust=RobustGains(eta=(1.0, 0.0, 1.0))), "robust"),
    ],
)
def test_refused_gain_sets_give_a_one_line_reason(gains: GainSet, needle: str) -> None:
    res = check_gains(gains)
    assert not res.ok
    assert needle in res.reason
    assert "\n" not in res.reason
    with pytest.raises(ValueError, match="refused gain set"):
        Controller(PLANT, gains)


def test_consistent_force_two_phase_set_is_accepted() -> None:
    # k1 = 1, k3 = 0.01: critical K_F2 = 0.2; phase 2 from 35b with p_F = 20: (0.01*400 + 1)/20 = 0.25
    f = ForceGains(kf1=0.0, kf2=0.1, kf3=0.01, p_f=20.0)
    assert check_gains(GainSet(force=f)).ok
    assert f.kf2_sliding() == pytest.approx(0.25)
    assert check_gains(GainSet(force=replace(f, kf2_phase2=0.25))).ok


def test_phase2_xi_makes_minus_p_a_root() -> None:
    m = MotionGains(omega2=(900.0, 400.0, 2500.0), xi=(9.0, 5.0, 20.0), p=(40.0, 25.0, 60.0), alpha=1.0)
    for j in range(3):
        roots = np.roots([m.alpha, 2 * m.xi_phase2()[j], m.omega2[j]])
        assert np.min(np.abs(roots + m.p[j])) < 1e-9 * m.p[j]  # type: ignore[index]


# ---- closed loop on a matching model ----------------------------------------------------------


def test_continuous_law_on_exact_model_follows_second_order_error_ode() -> None:
    """Law evaluated inside solve_ivp: the error equals the closed-form ODE solution (tracking a sinusoid)."""
    # the PD law (no integrator: its closed form is the second-order ODE)
    g = GainSet(motion=MotionGains(p=None, ki=(0.0,) * 3), torque_limit_nm=(50.0, 50.0, 50.0))
    ctl = Controller(PLANT, g)
    q0 = np.array([0.3, 0.5, 0.4])
    qd0 = np.array([0.5, -1.0, 0.0])

    def rhs(t, y):
        qdes, qddes, qdddes = ref(t)
        out = ctl.step(y[:3], y[3:], qdes, qddes, qdddes)
        return np.concatenate([y[3:], forward_dynamics(PLANT, y[:3], y[3:], out.torque_nm, np.zeros(2))])

    ts = np.linspace(0.0, 0.6, 61)
    sol = solve_ivp(rhs, (0, 0.6), np.concatenate([q0, qd0]), t_eval=ts, rtol=1e-10, atol=1e-12)
    r0 = ref(0.0)
    e0, ed0 = r0[0] - q0, r0[1] - qd0
    for k, t in enumerate(ts):
        err = ref(t)[0] - sol.y[:3, k]
        assert np.allclose(err, second_order_closed_form(e0, ed0, 9.0, 900.0, 1.0, t), atol=1e-7)


@pytest.mark.parametrize("plant", [PLANT, diagonal_from_rigid(RigidModel())], ids=["rigid", "diagonal"])
def test_sampled_law_at_4ms_follows_error_ode_within_7_percent(plant) -> None:
    """The real case: torque held over each 4 ms tick. Bound: |e - e_ode| <= 7 % of max|e0| for 1 s.

    Measured: 4.9 % (rigid plant with gravity), 4.8 % (diagonal); the ODE is the continuous-time ideal.
    """
    g = GainSet(motion=MotionGains(p=None, ki=(0.0,) * 3))  # the PD law, whose closed form is the ODE
    ctl = Controller(plant, g)
    q, qd = np.array([0.3, 0.5, 0.4]), np.zeros(3)
    r0 = ref(0.0)
    e0, ed0 = r0[0] - q, r0[1] - qd
    worst = 0.0
    for k in range(250):
        t = k * DT
        qdes, qddes, qdddes = ref(t)
        out = ctl.step(q, qd, qdes, qddes, qdddes)
        assert not out.saturated.any()
        worst = max(
            worst, float(np.abs(qdes - q - second_order_closed_form(e0, ed0, 9.0, 900.0, 1.0, t)).max())
        )
        q, qd = rk4_tick(plant, q, qd, out.torque_nm)
    print(f"worst |e - e_ode| / max|e0| = {worst / np.abs(e0).max():.4f}")
    assert worst <= 0.07 * np.abs(e0).max()
    assert np.abs(ref(250 * DT)[0] - q).max() < 2e-3  # and it converged


def test_model_mismatch_still_converges_but_not_exactly() -> None:
    """A diagonal MCU model on a rigid plant: bounded error, different from the exact-model ODE."""
    ctl = Controller(diagonal_from_rigid(RigidModel()), GainSet(motion=MotionGains(p=None)))
    plant = RigidModel()
    q, qd = np.array([0.3, 0.5, 0.4]), np.zeros(3)
    errs = []
    for k in range(300):
        qdes, qddes, qdddes = ref(k * DT)
        out = ctl.step(q, qd, qdes, qddes, qdddes)
        errs.append(qdes - q)
        q, qd = rk4_tick(plant, q, qd, out.torque_nm)
    assert np.abs(errs[-1]).max() < 0.02


# ---- the sliding-mode switch ------------------------------------------------------------------


def run_from_rest(gains: GainSet, e0: np.ndarray, n: int, dt: float = DT):
    ctl = Controller(PLANT, gains, dt_s=dt)
    q_des = np.array([0.3, 0.5, 0.4])
    q, qd = q_des - e0, np.zeros(3)
    errs, phases, svals = [], [], []
    for _ in range(n):
        out = ctl.step(q, qd, q_des, ZERO3, ZERO3)
        errs.append(q_des - q)
        phases.append(out.phase)
        svals.append(out.s)
        q, qd = rk4_tick(PLANT, q, qd, out.torque_nm, dt=dt)
    return np.array(errs), np.array(phases), np.array(svals)


def first_zero_of_s(xi: float, om2: float, p: float) -> float:
    """t* > 0 where s = ė + p e first vanishes for the phase-1 spiral from (e0, 0): closed form + brentq."""
    wd = math.sqrt(om2 - xi**2)

    def s(t: float) -> float:
        e = math.exp(-xi * t) * (math.cos(wd * t) + xi / wd * math.sin(wd * t))
        ed = -math.exp(-xi * t) * (om2 / wd) * math.sin(wd * t)
        return ed + p * e

    return brentq(s, 1e-9, math.pi / wd)


@pytest.mark.parametrize("dt", [DT, 0.001])
def test_sliding_switch_at_sign_change_then_exponential_on_the_line(dt: float) -> None:
    g = GainSet()  # ω² = 900, ξ1 = 9, p = 40, ξ2 = 31.25
    e0 = np.array([0.2, -0.1, 0.05])
    n = int(0.3 / dt)
    errs, phases, svals = run_from_rest(g, e0, n, dt)
    t_star = first_zero_of_s(9.0, 900.0, 40.0)
    # measured (worst joint, default model): 4 ms: fit 3.8 %, 1 ms: fit 0.73 %; no zero crossing at all
    bound, over = (0.06, 0.005) if dt == DT else (0.015, 0.002)
    for j in range(3):
        ks = int(np.argmax(phases[:, j] == Phase.SLIDING))
        # the switch happens at the first tick where s changed sign
        assert np.all(np.sign(svals[1:ks, j]) == np.sign(svals[0, j]))
        assert svals[ks - 1, j] * svals[ks, j] <= 0.0
        assert abs(ks - math.ceil(t_star / dt)) <= 1  # the closed-form phase-1 crossing time
        assert np.all(phases[ks:, j] == Phase.SLIDING)
        # phase 2: e(t) ≈ e(t_s) exp(-p (t - t_s)), monotone, no overshoot
        tail = errs[ks:, j]
        tau = np.arange(len(tail)) * dt
        fit = np.abs(tail - tail[0] * np.exp(-40.0 * tau)).max() / abs(tail[0])
        print(f"dt={dt} joint {j}: switch tick {ks} (closed form {t_star / dt:.2f}), exp fit {fit:.4f}")
        assert fit <= bound
        # the discrete switch lands up to one tick past the line, so a residue of the slow mode may cross
        # zero late, at a small fraction of e(t_s): overshoot <= `over`·|e(t_s)|, monotone above that
        big = np.abs(tail) > over * abs(tail[0])
        assert np.all(np.sign(tail[big]) == np.sign(tail[0]))
        assert np.max(-np.sign(tail[0]) * tail) <= over * abs(tail[0])
        last_big = int(np.nonzero(big)[0][-1])
        assert np.all(np.diff(np.abs(tail[: last_big + 1])) <= 0.0)


def test_without_switch_phase1_gains_overshoot() -> None:
    """Contrast: the same under-damped gains without the switch cross zero (what phase 2 prevents)."""
    g = GainSet(motion=MotionGains(p=None, ki=(0.0,) * 3))
    errs, _, _ = run_from_rest(g, np.array([0.2, -0.1, 0.05]), 75)
    assert np.any(np.sign(errs[:, 0]) != np.sign(errs[0, 0]))


# ---- saturation, guard, force feed-forward -----------------------------------------------------


def test_torque_saturates_and_loop_recovers_without_windup() -> None:
    g = GainSet(motion=MotionGains(omega2=(2500.0,) * 3, xi=(40.0,) * 3, p=None))
    ctl = Controller(PLANT, g)
    q_des = np.array([0.0, 0.3, 0.3])
    q, qd = q_des - np.array([1.5, 1.5, 1.0]), np.zeros(3)
    peak, sat_ticks = 0.0, 0
    for _ in range(500):
        out = ctl.step(q, qd, q_des, ZERO3, ZERO3)
        peak = max(peak, float(np.abs(out.torque_nm).max()))
        sat_ticks += int(out.saturated.any())
        assert np.all(np.abs(out.torque_nm) <= 0.5)
        assert np.array_equal(out.saturated, np.abs(out.raw_torque_nm) > 0.5)
        q, qd = rk4_tick(PLANT, q, qd, out.torque_nm)
    assert peak == pytest.approx(0.5)
    assert sat_ticks > 0
    assert np.abs(q_des - q).max() < 1e-3


def test_nan_never_reaches_the_actuator() -> None:
    ctl = Controller(PLANT, GainSet())
    q = np.array([0.1, math.nan, 0.2])
    out = ctl.step(q, ZERO3, ZERO3, ZERO3, ZERO3)
    assert out.nonfinite and np.array_equal(out.torque_nm, ZERO3)
    out = ctl.step(ZERO3, np.array([0.0, math.inf, 0.0]), ZERO3, ZERO3, ZERO3)
    assert out.nonfinite and np.all(np.isfinite(out.torque_nm)) and not out.torque_nm.any()
    # a model that produces Inf inside the law: the final guard still outputs zeros
    inf_ctl = Controller(
        DiagonalModel((math.inf, 1e-4, 1e-4), (0.0, 0.0, 0.0)), GainSet(motion=MotionGains(p=None))
    )
    out = inf_ctl.step(ZERO3, ZERO3, np.full(3, 0.1), ZERO3, ZERO3)
    assert out.nonfinite and not out.torque_nm.any()
    t, sat, bad = guard_torque(np.array([0.7, -0.9, 0.1]), np.full(3, 0.5))
    assert np.array_equal(t, [0.5, -0.5, 0.1]) and sat.tolist() == [True, True, False] and not bad
    assert not hold_torque(np.full(3, math.nan), ZERO3, ZERO3, np.ones(3), np.ones(3), 0.15).any()
    ht = hold_torque(np.array([0.0, 1.0, -1.0]), ZERO3, ZERO3, np.ones(3), np.ones(3), 0.15)
    assert np.array_equal(ht, [0.0, -0.15, 0.15])


def test_force_feed_forward_holds_static_equilibrium_against_contact_force() -> None:
    """At rest on target with the contact force equal to F_d, the torque balances gravity and Jᵀ F."""
    ctl = Controller(PLANT, GainSet(force=ForceGains(kf1=0.5, kf2=0.0)))
    q = np.array([0.2, 0.7, 0.5])
    f_d = np.array([2.0, -1.0])
    for _ in range(3):
        out = ctl.step(q, ZERO3, q, ZERO3, ZERO3, force_des_n=f_d, force_meas_n=f_d)
    assert np.allclose(forward_dynamics(PLANT, q, ZERO3, out.torque_nm, f_d), 0.0, atol=1e-8)
    # ΔF = F_d - F enters as F̃ = F_d + K_F1 ΔF
    f_m = np.array([1.0, -1.0])
    out = ctl.step(q, ZERO3, q, ZERO3, ZERO3, force_des_n=f_d, force_meas_n=f_m)
    assert np.allclose(out.force_cmd_n, f_d + 0.5 * (f_d - f_m))
    assert np.allclose(out.torque_nm, PLANT.gravity(q) + jacobian(q, PLANT.link_m).T @ out.force_cmd_n)


def test_force_difference_is_low_pass_filtered_rate() -> None:
    """A force error ramp of 10 N/s: the filtered ΔḞ converges to 10 N/s (first-order filter, τ = 20 ms)."""
    ctl = Controller(PLANT, GainSet(force=ForceGains(kf1=0.0, kf2=0.01)))
    q = np.array([0.2, 0.7, 0.5])
    for k in range(100):
        f_m = np.array([10.0 * k * DT, 0.0])
        out = ctl.step(q, ZERO3, q, ZERO3, ZERO3, force_des_n=np.zeros(2), force_meas_n=f_m)
    dfdot = (out.force_cmd_n[0] - 0.0 - 0.0) / 0.01  # F̃ = F_d + K_F2 ΔḞ with ΔF = -F_m ramp
    assert dfdot == pytest.approx(-10.0, rel=1e-3)


def test_robust_variant_reaches_boundary_layer_despite_force_error() -> None:
    """Robust law, measured force off by ρ = 0.1 N: |s| ends inside φ, so |Δq| <= φ/p.

    η = 150 rad/s² exceeds Σ_m |[M⁻¹Jᵀ]_jm| ρ (at most 101 rad/s² near this configuration).
    """
    g = GainSet(law=LawKind.ROBUST_SLIDING, robust=RobustGains(eta=(150.0,) * 3, phi=(1.0,) * 3))
    ctl = Controller(PLANT, g)
    q_des = np.array([0.3, 0.5, 0.4])
    q, qd = q_des - np.array([0.1, -0.1, 0.05]), ZERO3
    f_true = np.array([1.0, 0.5])
    for _ in range(250):
        out = ctl.step(q, qd, q_des, ZERO3, ZERO3, force_meas_n=f_true + 0.1)
        q, qd = rk4_tick(PLANT, q, qd, out.torque_nm, force=f_true)
    a = np.linalg.inv(PLANT.mass_matrix(q)) @ jacobian(q, PLANT.link_m).T
    assert np.all(np.abs(a).sum(axis=1) * 0.1 < 150.0)  # the η condition holds here
    assert np.all(np.abs(out.s) <= 1.0)
    assert np.abs(q_des - q).max() <= 1.0 / 40.0


def test_diagonal_model_controller_uses_its_own_constant_inertia() -> None:
    m = DiagonalModel((1e-4, 2e-4, 3e-4), (0.0, 0.0, 0.0))
    ctl = Controller(m, GainSet(motion=MotionGains(p=None)))
    out = ctl.step(ZERO3, ZERO3, np.array([0.01, 0.01, 0.01]), ZERO3, ZERO3)
    assert np.allclose(out.torque_nm, np.array([1e-4, 2e-4, 3e-4]) * 900.0 * 0.01)
