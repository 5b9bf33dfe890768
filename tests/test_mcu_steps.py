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
