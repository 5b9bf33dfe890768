"""Kalman estimator: accuracy against known motion, spike gating, NaN handling, hand-written cross-check."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from cangrip.firmware_py.control import Controller
from cangrip.firmware_py.estimator import EstimatorConfig, JointEstimator, JointKalman, KalmanBackend
from cangrip.firmware_py.gains import GainSet
from cangrip.firmware_py.model import RigidModel

CFG = EstimatorConfig()
DT = CFG.dt_s


def encoder(angle: float, rng: np.random.Generator) -> float:
    """A quantised, noisy encoder reading (rad) of the true angle."""
    noisy = angle + rng.normal(0.0, CFG.noise_rad)
    return round(noisy / CFG.lsb_rad) * CFG.lsb_rad


def test_velocity_of_a_ramp_is_estimated_better_than_finite_differences() -> None:
    rng = np.random.default_rng(1)
    v_true = 1.5  # rad/s
    kf = JointKalman(CFG)
    z_prev = 0.0
    kf_err, fd_err = [], []
    for k in range(500):
        z = encoder(0.2 + v_true * k * DT, rng)
        up = kf.step(z)
        assert up.accepted
        if k > 100:
            kf_err.append(up.velocity_rad_s - v_true)
            fd_err.append((z - z_prev) / DT - v_true)
        z_prev = z
    kf_rms = math.sqrt(np.mean(np.square(kf_err)))
    fd_rms = math.sqrt(np.mean(np.square(fd_err)))
    print(f"velocity rms: kalman {kf_rms:.4f} rad/s, finite difference {fd_rms:.4f} rad/s")
    assert kf_rms < 0.035  # rad/s (measured 0.032 with R from the encoder, 1e-4 rad, and Q for 1 (rad/s²)²·s)
    # measured 0.57: Q stands for an uncalibrated model's acceleration error (1 (rad/s²)²·s), a wider band
    assert kf_rms < 0.6 * fd_rms
    assert abs(kf.angle_rad - (0.2 + v_true * 499 * DT)) < 3 * math.sqrt(CFG.r_var())


def test_a_spike_is_rejected_and_does_not_move_the_estimate() -> None:
    rng = np.random.default_rng(2)
    kf = JointKalman(CFG)
    for k in range(200):
        kf.step(encoder(0.5 + 0.3 * k * DT, rng))
    before = kf.angle_rad + kf.velocity_rad_s * DT  # the prediction for the next tick
    up = kf.step(0.5 + 0.3 * 200 * DT + 0.2)  # a 0.2 rad spike
    assert not up.accepted and up.mahalanobis > CFG.gate_sigma
    assert abs(up.angle_rad - before) < 1e-12
    assert not up.sensor_fault and kf.rejected_total == 1
    up = kf.step(encoder(0.5 + 0.3 * 201 * DT, rng))  # the next good reading is accepted again
    assert up.accepted and kf.consecutive_rejects == 0


def test_nan_or_inf_reading_is_a_sensor_fault_and_estimate_stays_finite() -> None:
    est = JointEstimator()
    for k in range(20):
        out = est.step([0.1, 0.2 + 0.01 * k, -0.3])
    assert not out.sensor_fault
    out = est.step([0.1, math.nan, -0.3])
    assert out.sensor_fault and not out.accepted[1] and out.accepted[0]
    assert np.all(np.isfinite(out.q_rad)) and np.all(np.isfinite(out.qd_rad_s))
    out = est.step([0.1, 0.4, math.inf])
    assert out.sensor_fault and est.sensor_fault  # latched
    # and a NaN estimate can never reach the actuator: the control law's guard
    ctl = Controller(RigidModel(), GainSet())
    z = np.zeros(3)
    tq = ctl.step(np.array([0.1, math.nan, 0.0]), z, z, z, z)
    assert tq.nonfinite and np.array_equal(tq.torque_nm, z)


def test_filterpy_matches_hand_written_kalman_update() -> None:
    """The float backend against filterpy: the same decisions and estimates over a run with spikes,
    an abrupt stop (re-acquisition) and a NaN."""
    rng = np.random.default_rng(4)
    z0 = encoder(0.0, rng)
    kf = JointKalman(CFG, angle0_rad=z0)
    ref = JointKalman(CFG, angle0_rad=z0, backend=KalmanBackend.SCALAR)
    for k in range(1, 400):
        t = min(k, 300) * DT
        z = encoder(0.3 * math.sin(4.0 * t) + 0.5 * t, rng)
        if k % 97 == 50:
            z += 0.3
        if k == 350:
            z = math.nan
        up, up_ref = kf.step(z), ref.step(z)
        assert up.accepted == up_ref.accepted
        assert up.angle_rad == pytest.approx(up_ref.angle_rad, abs=1e-9)
        assert up.velocity_rad_s == pytest.approx(up_ref.velocity_rad_s, abs=1e-6)
    assert kf.rejected_total == ref.rejected_total >= 4 + CFG.reacquire_n
    assert kf.reacquired_total == ref.reacquired_total == 1
    assert kf.sensor_fault and ref.sensor_fault


def test_abrupt_stop_is_reacquired_not_a_sensor_fault() -> None:
    """A joint moving at 2 rad/s that seizes: the gate rejects the first readings, then re-acquires."""
    rng = np.random.default_rng(6)
    kf = JointKalman(CFG)
    k_stop = 200
    accepted_after = []
    for k in range(300):
        angle = 2.0 * min(k, k_stop) * DT
        up = kf.step(encoder(angle, rng))
        assert not up.sensor_fault
        if k > k_stop:
            accepted_after.append(up.accepted)
    assert kf.reacquired_total == 1
    assert abs(kf.velocity_rad_s) < 0.1  # about 4 sigma of the velocity estimate noise (0.024 rad/s)
    assert abs(kf.angle_rad - 2.0 * k_stop * DT) < 5 * math.sqrt(CFG.r_var())
    assert sum(not a for a in accepted_after) <= CFG.reacquire_n


def test_inconsistent_garbage_is_a_sensor_fault() -> None:
    rng = np.random.default_rng(7)
    kf = JointKalman(CFG)
    for k in range(100):
        kf.step(encoder(0.1 * k * DT, rng))
    faults = [kf.step(float(v)).sensor_fault for v in (3.0, -2.0, 1.0, -3.0, 2.5)]
    assert faults == [False, False, False, False, True]
    assert kf.reacquired_total == 0


def test_known_acceleration_input_keeps_a_fast_manoeuvre_inside_the_gate() -> None:
    """300 rad/s² bang-bang motion (what 0.5 N·m gives the default finger): with the model's acceleration
    as input every reading is accepted and the velocity is right; without it the gate trips."""
    rng = np.random.default_rng(8)
    with_u, without = JointKalman(CFG, angle0_rad=0.0), JointKalman(CFG, angle0_rad=0.0)
    q = v = 0.0
    for k in range(100):
        a = 300.0 if (k // 25) % 2 == 0 else -300.0
        q, v = q + v * DT + 0.5 * a * DT * DT, v + a * DT  # exact under constant acceleration
        up = with_u.step(encoder(q, rng), a)
        without.step(encoder(q, rng))
        assert up.accepted
        if k >= 10:  # after the initial velocity uncertainty (1 rad/s) has settled
            assert abs(up.velocity_rad_s - v) < 0.1
    assert without.rejected_total > 0


def test_wrong_number_of_readings_is_a_one_line_error() -> None:
    with pytest.raises(ValueError, match="expected 3 encoder angles"):
        JointEstimator().step([0.1, 0.2])


#: avoid.yaml, finger 2 joint 2 at 2.332-2.368 s: the plant's true acceleration over each tick (its velocity
#: difference) and the MCU model's known input for that tick (rad/s²): the torque saturating and reversing
#: every tick while the tip hits the disc and leaves it; the model misses by up to 135 rad/s²
AVOID_TRUE = (282.0, 282.0, 49.0, -209.0, 45.0, -336.0, -451.0, -43.0, 369.0, 137.0)
AVOID_MODEL = (420.0, 322.0, -68.0, -344.0, 127.0, -463.0, -464.0, 59.0, 444.0, 68.0)


@pytest.mark.parametrize("backend", [KalmanBackend.SCALAR, KalmanBackend.FILTERPY])
def test_abrupt_genuine_motion_the_model_misses_is_reacquired_not_a_jump(backend: KalmanBackend) -> None:
    """A still joint driven through the accelerations measured on avoid.yaml, the model's input off by up
    to 135 rad/s²: the gate rejects some readings, they agree with each other, the filter re-acquires and
    ends on the true angle and velocity (exact kinematics under each tick's constant acceleration)."""
    rng = np.random.default_rng(9)
    kf = JointKalman(CFG, angle0_rad=0.2, backend=backend)
    q, v = 0.2, 0.0
    for _ in range(100):
        assert kf.step(encoder(q, rng)).accepted
    accels = list(zip(AVOID_TRUE, AVOID_MODEL, strict=True)) + [(0.0, 0.0)] * 40
    for a_true, a_model in accels:
        q, v = q + v * DT + 0.5 * a_true * DT * DT, v + a_true * DT
        assert not kf.step(encoder(q, rng), a_model).sensor_fault
    assert kf.rejected_total > 0 and kf.reacquired_total >= 1
    assert abs(kf.angle_rad - q) < 5 * math.sqrt(CFG.r_var())
    assert abs(kf.velocity_rad_s - v) < 0.1  # about 4 sigma of the velocity estimate noise
    # a straight-line test (second differences within the noise's 5 sigma, no known input) could never
    # re-acquire here: the true second differences are up to 7 mrad
    assert max(abs(a) for a in AVOID_TRUE) * DT * DT > CFG.gate_sigma * math.sqrt(6.0 * CFG.r_var())


@pytest.mark.parametrize("jump", [0.05, 0.41])
def test_an_alternating_jump_is_still_a_sensor_fault_with_the_allowance(jump: float) -> None:
    """Readings off by ±jump every other tick: second differences of 2 jump, far past the 9.9 mrad the
    re-acquisition allows (noise gate 1.9 mrad + 150 rad/s² dt² = 4.2 mrad): SENSOR_FAULT after max_rejects."""
    rng = np.random.default_rng(10)
    kf = JointKalman(CFG, angle0_rad=0.3)
    for _ in range(100):
        kf.step(encoder(0.3, rng))
    faults = [kf.step(encoder(0.3 + (-1) ** i * jump, rng)).sensor_fault for i in range(CFG.max_rejects)]
    assert faults == [False] * (CFG.max_rejects - 1) + [True]
    assert kf.reacquired_total == 0


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_a_bad_reacquisition_allowance_is_refused_naming_the_field(bad: float) -> None:
    from cangrip.firmware_py.statemachine import McuConfig, check_config

    cfg = McuConfig(estimator=replace(CFG, reacquire_accel_rad_s2=bad))
    assert check_config(cfg, DT).startswith("estimator.reacquire_accel_rad_s2: must be a finite")
    assert check_config(McuConfig(), DT) == ""


def test_the_ticks_float_form_matches_filterpy_on_three_joints() -> None:
    """JointEstimator.step_floats (what the MCU's tick runs: the scalar core's fused predict, gate and
    update) against filterpy's KalmanFilter through JointEstimator.step, on three joints with known inputs,
    spikes, an abrupt stop and a NaN: the same estimates (1e-9 rad) and the same latched fault."""
    rng = np.random.default_rng(9)
    fast = JointEstimator(cfg=CFG, backend=KalmanBackend.SCALAR)
    ref = JointEstimator(cfg=CFG, backend=KalmanBackend.FILTERPY)
    for k in range(400):
        t = min(k, 300) * DT
        z = [encoder(0.3 * math.sin(4.0 * t + j) + 0.2 * j * t, rng) for j in range(3)]
        if k % 89 == 40:
            z[k % 3] += 0.3
        if k == 370:
            z[1] = math.nan
        acc = [-4.8 * math.sin(4.0 * t + j) if k < 300 else 0.0 for j in range(3)]
        q, qd, fault = fast.step_floats(z, acc)
        est = ref.step(np.array(z), np.array(acc))
        assert q == pytest.approx(est.q_rad.tolist(), abs=1e-9), k
        assert qd == pytest.approx(est.qd_rad_s.tolist(), abs=1e-6), k
        assert fault == est.sensor_fault, k
    assert fault and [jk.rejected_total for jk in fast.joints] == [jk.rejected_total for jk in ref.joints]
