"""Joint steps: the sliding-mode phase starts over on each new target segment (issue #18, point 3).

Truths: the closed-form error of the two-phase scheme (phase-1 spiral until s = ė + p e = 0, then
e(t_s) exp(-p (t - t_s))) and of the phase-2 ODE e'' + 2ξ2 e' + ω² e = 0 from rest (roots -p, -ω²/p).
"""

from __future__ import annotations

import math

import numpy as np
from oracles.rk4 import rk4
from scipy.optimize import brentq

from cangrip.firmware_py.control import Controller, Phase
from cangrip.firmware_py.gains import GainSet
from cangrip.firmware_py.model import RigidModel, forward_dynamics
from cangrip.firmware_py.statemachine import CommandKind

DT = 0.001
PLANT = RigidModel()
STEP = 0.1
XI1, OM2, P = 9.0, 900.0, 40.0


def _tick(q, qd, torque, dt=DT, sub=4):
    y = np.concatenate([q, qd])

    def f(v):
        return np.concatenate([v[3:], forward_dynamics(PLANT, v[:3], v[3:], torque, np.zeros(2))])

    y = rk4(f, y, dt / sub, sub)
    return y[:3], y[3:]


def _settle(errs: np.ndarray, dt: float) -> np.ndarray:
    """Per joint: the last time |e| > 2 % of the step, s."""
    out = []
    for j in range(3):
        idx = np.nonzero(np.abs(errs[:, j]) > 0.02 * STEP)[0]
        out.append((idx[-1] + 1) * dt if idx.size else 0.0)
    return np.array(out)


def two_phase_settle() -> float:
    """Closed form: s reaches 0 at t* (brentq on the spiral), then e decays as exp(-p t) to 2 %."""
    wd = math.sqrt(OM2 - XI1**2)

    def e(t: float) -> float:
        return math.exp(-XI1 * t) * (math.cos(wd * t) + XI1 / wd * math.sin(wd * t))

    def s(t: float) -> float:
        return -math.exp(-XI1 * t) * (OM2 / wd) * math.sin(wd * t) + P * e(t)

    t_star = brentq(s, 1e-9, math.pi / wd)
    return t_star + math.log(e(t_star) / 0.02) / P


def phase2_settle() -> float:
    """Closed form of the over-damped phase-2 ODE from rest (roots -p and -ω²/p): time to 2 %."""
    l1, l2 = -P, -OM2 / P

    def e(t: float) -> float:
        return (l1 * math.exp(l2 * t) - l2 * math.exp(l1 * t)) / (l1 - l2) - 0.02

    return brentq(e, 1e-6, 2.0)


def double_step(restart: bool) -> tuple[np.ndarray, np.ndarray, list]:
    ctl = Controller(PLANT, GainSet(), dt_s=DT)
    q = np.array([0.3, 0.5, 0.4])
    qd = np.zeros(3)
    z = np.zeros(3)
    settles, phases = [], []
    q_des = q.copy()
    for k in range(2):
        q_des = q_des + STEP
        if k == 1 and restart:
            ctl.new_segment()
        phases.append(ctl.phase)
        errs = []
        for _ in range(int(0.4 / DT)):
            out = ctl.step(q, qd, q_des, z, z)
            q, qd = _tick(q, qd, out.torque_nm)
            errs.append(q_des - q)
        settles.append(_settle(np.array(errs), DT))
    return settles[0], settles[1], phases


def test_second_step_settles_like_the_first_when_the_segment_restarts_the_scheme() -> None:
    first, second, phases = double_step(restart=True)
    want = two_phase_settle()  # 0.120 s
    print(f"settle: first {first}, second {second}, closed form {want:.4f} s")
    assert phases[1] == (Phase.REACHING,) * 3
    assert np.all(np.abs(first - want) <= 5 * DT)  # measured 4.1 ms: the discrete switch lands past the line
    assert np.all(np.abs(second - want) <= 5 * DT)


def test_without_the_restart_the_second_step_runs_on_the_slow_phase2_pole() -> None:
    first, second, phases = double_step(restart=False)
    want = phase2_settle()  # 0.212 s
    print(f"settle: first {first}, second {second}, phase-2 closed form {want:.4f} s")
    assert phases[1] == (Phase.SLIDING,) * 3
    assert np.all(np.abs(second - want) <= 5 * DT)
    assert np.all(second > first + 0.05)


def test_the_core_restarts_the_scheme_on_each_new_target() -> None:
    from cangrip.hil_sim.finger_loop import FingerLoop

    loop = FingerLoop()
    loop.target(np.array([0.4, 0.6, 0.5]))
    loop.run(150)
    ctl = loop.core.controller
    assert ctl is not None and ctl.phase == (Phase.SLIDING,) * 3
    loop.core.on_command(CommandKind.TARGET, np.array([0.5, 0.7, 0.6]), loop.now_s)
    assert ctl.phase == (Phase.REACHING,) * 3


# ---- no dead band: integral of s and Coulomb compensation (issue #18, point 2) ----------------------


def _datasheet_model(**kw: object) -> RigidModel:
    from cangrip.firmware_py.gains import DATASHEET

    args: dict[str, object] = dict(mass_kg=DATASHEET.mass_kg, com_m=DATASHEET.com_m,
                                   inertia_kgm2=DATASHEET.inertia_kgm2, armature_kgm2=DATASHEET.rotor_inertia_kgm2,
                                   damping_nms=DATASHEET.viscous_nms, coulomb_nm=DATASHEET.coulomb_nm)
    return RigidModel(**(args | kw))  # type: ignore[arg-type]


def test_datasheet_is_the_plants_finger() -> None:
    """The values the host writes at boot are the plant's true parameters (hil_sim.plant.config)."""
    from cangrip.firmware_py.gains import DATASHEET
    from cangrip.hil_sim.plant.config import LinkParams

    p = LinkParams()
    el = p.link_length_m
    assert DATASHEET.mass_kg == (p.link_mass_kg,) * 3
    assert np.allclose(DATASHEET.com_m, el / 2) and np.allclose(DATASHEET.inertia_kgm2, p.link_mass_kg * el**2 / 12)
    assert DATASHEET.rotor_inertia_kgm2 == (p.rotor_inertia_kgm2,) * 3
    assert DATASHEET.viscous_nms == (p.viscous_Nms,) * 3 and DATASHEET.coulomb_nm == (p.coulomb_Nm,) * 3


def test_a_step_ends_within_half_a_milliradian_on_the_plant_with_coulomb_friction() -> None:
    """On the plant (exact stick-slip Coulomb friction 5 mN·m, encoder noise on): the MCU with its finger's
    model ends two 0.1 rad steps within 0.5 mrad of the target (true angles); without the compensation and
    the integral it stops short by up to τc / (M_jj ω²), the dead band (the contrast)."""
    from cangrip.firmware_py.gains import MotionGains
    from cangrip.firmware_py.statemachine import McuConfig
    from cangrip.hil_sim.finger_loop import double_step

    cfg = McuConfig(model=_datasheet_model())
    first, second = double_step(cfg, window_s=0.4)
    print("final errors, mrad:", np.round(np.array(first.final_err_rad) * 1e3, 3),
          np.round(np.array(second.final_err_rad) * 1e3, 3), "settle", first.settle_s, second.settle_s)
    assert max(first.final_err_rad) <= 0.5e-3 and max(second.final_err_rad) <= 0.5e-3
    plain = McuConfig(model=_datasheet_model(coulomb_nm=(0.0, 0.0, 0.0)),
                      gains=GainSet(motion=MotionGains(ki=(0.0, 0.0, 0.0))))
    a, b = double_step(plain, window_s=0.4)
    print("without: mrad", np.round(np.array(a.final_err_rad) * 1e3, 3), np.round(np.array(b.final_err_rad) * 1e3, 3))
    assert max(max(a.final_err_rad), max(b.final_err_rad)) > 1e-3


def test_phase2_with_the_integral_keeps_minus_p_a_root() -> None:
    """(λ + p)(λ² + (2ξ2 - p)λ + k_I) = λ³ + 2ξ2 λ² + (ω² + k_I)λ + k_I p when ξ2 is on the invariant line."""
    from cangrip.firmware_py.control import integral_poly

    rng = np.random.default_rng(3)
    for _ in range(50):
        om2, p, ki = rng.uniform(100, 3000), rng.uniform(5, 80), rng.uniform(1, 500)
        xi2 = (p**2 + om2) / (2 * p)
        roots = np.roots(integral_poly(1.0, xi2, om2, ki, p))
        assert np.min(np.abs(roots + p)) < 1e-6 * p
        other = np.roots([1.0, 2 * xi2 - p, ki])
        assert np.allclose(np.sort_complex(roots), np.sort_complex(np.append(other, -p)), rtol=1e-6)


def test_integral_gain_acceptance_equals_root_stability() -> None:
    """check_gains refuses k_I iff a root of the single-phase cubic has Re >= 0 (np.roots, brute force)."""
    from cangrip.firmware_py.control import check_gains
    from cangrip.firmware_py.gains import MotionGains

    for xi in (0.5, 3.0, 9.0):
        for ki in (0.0, 10.0, 100.0, 1000.0, 5000.0):
            g = GainSet(motion=MotionGains(omega2=(400.0,) * 3, xi=(xi,) * 3, p=None, ki=(ki,) * 3))
            lam = 400.0 / (2 * xi)
            stable = ki == 0.0 or bool(np.all(np.roots([1.0, 2 * xi, 400.0 + ki, ki * lam]).real < 0))
            assert check_gains(g).ok == stable, (xi, ki, check_gains(g).reason)
    assert "ki" in check_gains(GainSet(motion=MotionGains(ki=(-1.0, 0.0, 0.0)))).reason


def test_integral_is_clamped_and_held_at_saturation() -> None:
    """A joint held off its target (the torque saturated towards it): the integrator does not wind up."""
    from cangrip.firmware_py.gains import MotionGains

    g = GainSet(motion=MotionGains(i_band=1.0), torque_limit_nm=(0.01, 0.01, 0.01))
    ctl = Controller(PLANT, g, dt_s=DT)
    q = np.array([0.3, 0.5, 0.4])
    z = np.zeros(3)
    for _k in range(2000):
        out = ctl.step(q, z, q + 0.05, z, z)  # the plant never moves: the error stays
        assert out.saturated.all()
    assert ctl.integral == (0.0, 0.0, 0.0)  # the torque was saturated in the direction s pushes
    g2 = GainSet(motion=MotionGains(i_band=1.0, i_limit=2.0))
    ctl2 = Controller(PLANT, g2, dt_s=DT)
    ctl2.step(q, z, q - 1e-3, z, z)  # s changes sign at the next tick: phase 2, where the integrator runs
    for _k in range(2000):
        ctl2.step(q, z, q + 1e-3, z, z)
    assert np.allclose(ctl2.integral, 2.0)  # clamped at i_limit
