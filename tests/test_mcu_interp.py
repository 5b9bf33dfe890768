"""Interpolated joint reference: closed-form min-jerk, exact linear motion, continuity and derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from cangrip.firmware_py.interp import InterpMode, TargetInterpolator

T = 0.020
DT = 0.004


def test_rest_mode_is_minimum_jerk_closed_form() -> None:
    q0, q1 = np.array([0.1, -0.2, 0.3]), np.array([0.4, 0.0, -0.1])
    it = TargetInterpolator(q0, T, InterpMode.REST)
    it.set_target(q1, 1.0)
    for tau in np.linspace(0.0, T * 0.999, 37):
        s = tau / T
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        ddshape = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        r = it.sample(1.0 + tau)
        assert np.allclose(r.q, q0 + (q1 - q0) * shape, atol=1e-12)
        assert np.allclose(r.qd, (q1 - q0) * dshape, atol=1e-9)
        assert np.allclose(r.qdd, (q1 - q0) * ddshape, atol=1e-6)
    end = it.sample(1.0 + T)
    assert np.array_equal(end.q, q1) and not end.qd.any() and not end.qdd.any()


def test_continuous_mode_equally_spaced_targets_give_exact_linear_motion() -> None:
    q0 = np.array([0.0, 0.5, -0.5])
    v = np.array([1.0, -0.5, 0.25])  # rad/s
    it = TargetInterpolator(q0, T)
    # start with the segment's end velocity already v (a stream in progress): prime with one segment
    it.set_target(q0 + v * T, 0.0)
    for k in range(1, 6):
        it.sample(k * T - 1e-9)
        it.set_target(q0 + v * (k + 1) * T, k * T)
        for tick in range(5):
            t = k * T + tick * DT
            r = it.sample(t)
            assert np.allclose(r.q, q0 + v * (t + T) - v * T, atol=1e-12)  # q0 + v t (one period ahead)
            assert np.allclose(r.qd, v, atol=1e-9)
            assert np.allclose(r.qdd, 0.0, atol=1e-6)


def test_continuous_mode_random_targets_is_c1_and_derivatives_are_consistent() -> None:
    rng = np.random.default_rng(9)
    it = TargetInterpolator(np.zeros(3), T)
    q_prev, qd_prev = None, None
    h = 1e-5
    target = np.zeros(3)
    for k in range(10):
        target = target + rng.uniform(-0.05, 0.05, 3)
        it.set_target(target, k * T)
        for tau in np.arange(0.0, T - 2 * h, DT / 4):
            t = k * T + tau
            r = it.sample(t)
            # velocity and acceleration are the derivatives of the samples (central differences)
            rp, rm = it.sample(t + h), it.sample(max(t - h, k * T))
            if tau > h:
                assert np.allclose(r.qd, (rp.q - rm.q) / (2 * h), atol=1e-5)
                assert np.allclose(r.qdd, (rp.qd - rm.qd) / (2 * h), atol=1e-2)
            if tau == 0.0 and q_prev is not None and qd_prev is not None:
                assert np.allclose(r.q, q_prev, atol=1e-12)  # continuous across the target change
                assert np.allclose(r.qd, qd_prev, atol=1e-9)
        end = it.sample(k * T + T - 1e-12)
        assert np.allclose(end.q, target, atol=1e-9)
        q_prev, qd_prev = end.q, end.qd


def test_late_target_starts_from_rest_and_no_target_holds() -> None:
    it = TargetInterpolator(np.zeros(3), T)
    it.set_target(np.full(3, 0.1), 0.0)
    r = it.sample(0.5)  # long after the segment: hold at the target, at rest
    assert np.allclose(r.q, 0.1) and not r.qd.any()
    it.set_target(np.full(3, 0.2), 0.5)
    r0 = it.sample(0.5)
    assert np.allclose(r0.q, 0.1) and np.allclose(r0.qd, 0.0)


def test_bad_target_is_a_one_line_error() -> None:
    it = TargetInterpolator(np.zeros(3), T)
    with pytest.raises(ValueError, match="set_target: need 3 finite angles"):
        it.set_target([0.0, float("nan"), 0.0], 0.0)
    with pytest.raises(ValueError, match="period_s must be > 0"):
        TargetInterpolator(np.zeros(3), 0.0)
