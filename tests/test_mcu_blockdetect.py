"""Blocked-joint detection in closed loop with a seized joint (transducer, residual alone), disagreement."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from oracles.rk4 import rk4

from cangrip.firmware_py.blockdetect import BlockDetector
from cangrip.firmware_py.control import Controller
from cangrip.firmware_py.estimator import DEFAULT_ENCODER_LSB_RAD, JointEstimator
from cangrip.firmware_py.gains import GainSet
from cangrip.firmware_py.interp import TargetInterpolator
from cangrip.firmware_py.model import RigidModel

DT = 0.004
PLANT = RigidModel()
Q0 = np.array([0.2, 0.6, 0.5])


def plant_tick(q, qd, torque, locked, sub=8):
    """Rigid plant over one tick; a locked joint has q̇ = q̈ = 0 (its reaction absorbs the rest)."""
    h = DT / sub
    free = [j for j in range(3) if not locked[j]]

    def f(y):
        qq, vv = y[:3], y[3:].copy()
        rhs = torque - PLANT.bias(qq, vv)
        m = PLANT.mass_matrix(qq)
        acc = np.zeros(3)
        acc[free] = np.linalg.solve(m[np.ix_(free, free)], rhs[free])
        vv[locked] = 0.0
        return np.concatenate([vv, acc])

    y = np.concatenate([q, qd])
    y = rk4(f, y, h, sub)
    return y[:3], y[3:]


def run(lock_joint: int | None, transducer_works: bool, n: int = 300, k_lock: int = 100, seed: int = 0):
    """Track a 2 rad/s sinusoid; from tick k_lock the joint seizes. Returns the reports per tick."""
    rng = np.random.default_rng(seed)
    ctl, est, det = Controller(PLANT, GainSet()), JointEstimator(), BlockDetector()
    q, qd = Q0.copy(), np.zeros(3)
    it = TargetInterpolator(q)
    locked = np.zeros(3, dtype=bool)
    reports = []
    for k in range(n):
        t = k * DT
        if k % 5 == 0:  # a host target every 20 ms
            it.set_target(Q0 + 0.3 * np.sin(2.0 * (t + 0.02)) * np.array([1.0, 1.0, -1.0]), t)
        if lock_joint is not None and k == k_lock:
            locked[lock_joint] = True
            qd[lock_joint] = 0.0
        z = np.round((q + rng.normal(0.0, 2e-4, 3)) / DEFAULT_ENCODER_LSB_RAD) * DEFAULT_ENCODER_LSB_RAD
        e = est.step(z)
        r = it.sample(t)
        out = ctl.step(e.q_rad, e.qd_rad_s, r.q, r.qd, r.qdd)
        transducer = locked.copy() if transducer_works else np.zeros(3, dtype=bool)
        reports.append(det.update(transducer, r.q - e.q_rad, out.torque_nm, e.qd_rad_s))
        assert not e.sensor_fault
        q, qd = plant_tick(q, qd, out.torque_nm, locked)
    return reports, det


def first(reports, attr: str, j: int) -> int | None:
    for k, rep in enumerate(reports):
        if getattr(rep, attr)[j]:
            return k
    return None


def test_nominal_tracking_gives_no_false_alarm() -> None:
    for seed in range(3):
        reports, _ = run(None, True, seed=seed)
        assert not any(any(r.blocked) or any(r.transducer_fault) for r in reports)


def test_seized_joint_detected_by_transducer_in_one_tick() -> None:
    reports, _ = run(1, True)
    assert first(reports, "blocked", 1) == 100  # the tick the transducer reports it
    assert first(reports, "transducer_fault", 1) is None  # transducer and motion agree
    assert not reports[-1].blocked[0] and not reports[-1].blocked[2]


def test_seized_joint_detected_by_residual_alone_when_transducer_stuck_free() -> None:
    """Transducer stuck at "free": the residual marks the joint within 60 ticks (240 ms) of the seizure.

    The residual needs |Δq| >= 0.02 rad first (about 12 ticks here), then 25 ticks: measured 37 ticks.
    The transducer disagreement (residual blocked for 75 ticks while the transducer says free) follows.
    """
    reports, _ = run(1, False)
    k_res = first(reports, "blocked", 1)
    k_tf0 = first(reports, "transducer_fault", 1)
    print(f"seized at tick 100: residual marks it at {k_res}, transducer fault at {k_tf0}")
    assert k_res is not None and 100 + BlockDetector().cfg.detect_ticks <= k_res <= 160
    k_tf = first(reports, "transducer_fault", 1)
    assert k_tf is not None and k_tf - k_res == BlockDetector().cfg.disagree_ticks - BlockDetector().cfg.detect_ticks
    assert not any(r.blocked[0] or r.blocked[2] for r in reports)


def test_transducer_says_blocked_while_joint_moves_is_a_transducer_fault() -> None:
    det = BlockDetector()
    c = det.cfg
    for k in range(c.moving_ticks):
        rep = det.update([True, False, False], [0, 0, 0], [0, 0, 0], [1.0, 0.0, 0.0])
        assert rep.blocked[0]  # the transducer alone marks it
        assert rep.transducer_fault[0] == (k == c.moving_ticks - 1)


def test_residual_needs_every_condition_for_the_stated_ticks() -> None:
    """Demanded motion that grows (the reference goes on at 0.125 rad/s), a torque that grows with it, no
    motion: marked on the 25th tick; without the demand, the torque, or with one tick of motion: not."""
    c = BlockDetector().cfg  # the default configuration in ticks of the DBC's period
    det = BlockDetector()

    def still(k: int) -> dict[str, Any]:
        e = 0.05 + 0.0005 * k  # 0.5 mrad per tick: 12 mrad over the window, above grow_rad
        t = 0.01 + 1.0 * (e - 0.05)  # the servo pushes harder as the error grows (1 N·m/rad)
        return dict(transducer=[False] * 3, err_rad=[e, 0.0, e], torque_nm=[t, 0.01, 0.0],
                    qd_est_rad_s=[0.0] * 3)

    for k in range(c.detect_ticks):
        rep = det.update(**still(k))
        assert rep.blocked[0] == (k == c.detect_ticks - 1)
        assert not rep.blocked[1]  # no demanded motion
        assert not rep.blocked[2]  # no torque
    # one tick of motion resets the count on a fresh detector
    det = BlockDetector()
    for k in range(c.detect_ticks - 1):
        det.update(**still(k))
    det.update([False] * 3, [0.05] * 3, [0.01] * 3, [0.5] * 3)
    assert not det.update(**still(0)).blocked[0]


def test_a_steady_error_under_a_steady_load_is_not_a_seizure() -> None:
    """A joint held still at a constant error by a load (the servo's equilibrium: pushing on the object, or
    the finger's weight that the MCU's model leaves out) is not marked, however long it lasts, nor taken
    for a transducer disagreement; once the reference moves on and the joint stays, it is marked 25 ticks
    after the growth starts."""
    c = BlockDetector().cfg  # the default configuration in ticks of the DBC's period
    det = BlockDetector()
    steady = dict(transducer=[False] * 3, err_rad=[0.0245, -0.03, 0.0], torque_nm=[0.032, -0.02, 0.0],
                  qd_est_rad_s=[0.0] * 3)
    for _ in range(4 * c.disagree_ticks):
        rep = det.update(**steady)
        assert not any(rep.blocked) and not any(rep.transducer_fault)
    # the reference now moves away at 0.1 rad/s (0.4 mrad per tick) and the joint does not follow
    for k in range(c.detect_ticks):
        e = 0.0004 * (k + 1)
        rep = det.update([False] * 3, [0.0245 + e, -0.03, 0.0], [0.032 + 1.3 * e, -0.02, 0.0], [0.0] * 3)
        assert rep.blocked[0] == (k >= 12), k
        assert not rep.blocked[1]


def test_a_growing_error_whose_torque_the_contact_takes_is_not_a_seizure() -> None:
    """A finger pushing on an object that lags its plan: the error grows, the servo's torque grows, and the
    measured tip force takes all of it (load = Jᵀ F rises with T): not marked. The same torques with no
    load known (or a load that stays put while T rises: the torque goes nowhere, a seizure) are marked."""
    c = BlockDetector().cfg  # the default configuration in ticks of the DBC's period
    for load_follows, marked in ((True, False), (False, True), (None, True)):
        det = BlockDetector()
        hit = False
        for k in range(3 * c.detect_ticks):
            e = 0.0004 * k
            tau = [0.06 + 1.3 * e, 0.0, 0.0]
            load = None if load_follows is None else [0.042 + (1.3 * e if load_follows else 0.0), 0.0, 0.0]
            rep = det.update([False] * 3, [0.025 + e, 0.0, 0.0], tau, [0.0] * 3, None, load)
            hit = hit or rep.blocked[0]
        assert hit == marked, load_follows


def test_a_transducer_false_alarm_is_disproved_by_the_probe() -> None:
    """The transducer says blocked on a free joint: marked at once, probed, and at the probe's last tick the
    encoder's motion makes it a TRANSDUCER_FAULT and withdraws the mark. On a seized joint (the encoder
    does not move) the mark stays and no fault is raised. Truth: the joint follows (free) or not
    (seized) the probe offset, written here as the plant would."""
    c = BlockDetector().cfg  # the default configuration in ticks of the DBC's period
    for free in (True, False):
        det = BlockDetector()
        q = [0.3, 0.2, 0.1]
        rep = det.update([True, False, False], [0.0] * 3, [0.0] * 3, [0.0] * 3, q)
        assert rep.newly_blocked[0] and det.probing[0]
        offs = []
        for k in range(c.probe_ticks):
            off = det.probe_offset()[0][0]
            offs.append(off)
            q_now = [0.3 + (off if free else 0.0), 0.2, 0.1]
            rep = det.update([True, False, False], [off if not free else 0.0, 0, 0], [0.01, 0, 0], [0.0] * 3,
                             q_now)
            last = k == c.probe_ticks - 1
            assert rep.newly_transducer_fault[0] == (free and last), (free, k)
        assert max(offs) == pytest.approx(c.probe_rad, rel=0.02) and not det.probing[0]  # the bump peaks at probe_rad
        assert rep.transducer_fault[0] == free and rep.blocked[0] == (not free)


def test_marks_are_latched_until_host_clear_and_clear_needs_transducer_free() -> None:
    det = BlockDetector()
    det.update([False, True, False], [0] * 3, [0] * 3, [0] * 3)
    rep = det.update([False, False, False], [0] * 3, [0] * 3, [0] * 3)
    assert rep.blocked[1]  # latched although the transducer is clear again
    det.update([False, True, False], [0] * 3, [0] * 3, [0] * 3)
    assert det.clear()[1]  # transducer still says blocked: stays marked
    det.update([False, False, False], [0] * 3, [0] * 3, [0] * 3)
    assert det.clear() == (False, False, False)
