"""Per-joint Kalman filters (filterpy) turning quantised, noisy encoder angles into angle and velocity.

Constant-velocity model per joint, state (angle rad, velocity rad/s), one encoder reading per tick. Each
reading is gated by its Mahalanobis distance d = |y|/sqrt(S) (y the innovation, S its variance): a reading
with d > ``gate_sigma`` is rejected (predict only) and counted. A genuine abrupt change (a joint that hits
a stop or seizes) also fails the gate, but its readings agree with each other: when the last
``reacquire_n`` rejected readings lie on a line (second difference within the gate), the filter
re-acquires from them (counted) instead of faulting. SENSOR_FAULT is raised by a NaN/Inf reading, or by
``max_rejects`` consecutive rejections that never became consistent. filterpy's KalmanFilter is the
reference implementation; ``ScalarCvKalman`` is the same filter written out by hand (benchmark, cross-check).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Default encoder resolution: 2^14 counts per turn, rad.
DEFAULT_ENCODER_LSB_RAD = 2.0 * math.pi / 16384


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter tuning.

    :param dt_s: sample period, s (one encoder reading per control tick).
    :param lsb_rad: encoder quantisation step, rad (contributes lsb²/12 to R).
    :param noise_rad: encoder white noise standard deviation, rad.
    :param accel_psd: white-acceleration process noise variance, (rad/s²)² (Q_discrete_white_noise var).
    :param gate_sigma: innovation gate, Mahalanobis distance (σ units).
    :param max_rejects: consecutive rejected (and mutually inconsistent) readings that raise SENSOR_FAULT.
    :param reacquire_n: consecutive rejected readings on a line that re-initialise the filter (>= 3).
    :param init_vel_var: initial velocity variance, (rad/s)².
    """

    dt_s: float = 0.004
    lsb_rad: float = DEFAULT_ENCODER_LSB_RAD
    noise_rad: float = 2.0e-4
    accel_psd: float = 100.0
    gate_sigma: float = 5.0
    max_rejects: int = 5
    reacquire_n: int = 3
    init_vel_var: float = 1.0

    def r_var(self) -> float:
        """Measurement variance R, rad²."""
        return self.noise_rad**2 + self.lsb_rad**2 / 12.0


@dataclass(frozen=True)
class JointUpdate:
    """Result of one reading: estimate after the update, and what happened to the reading."""

    angle_rad: float
    velocity_rad_s: float
    accepted: bool
    mahalanobis: float
    sensor_fault: bool


class JointKalman:
    """One joint's constant-velocity Kalman filter (filterpy) with an innovation gate."""

    def __init__(self, cfg: EstimatorConfig, angle0_rad: float | None = None) -> None:
        self.cfg = cfg
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.F = np.array([[1.0, cfg.dt_s], [0.0, 1.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[cfg.r_var()]])
        kf.Q = Q_discrete_white_noise(dim=2, dt=cfg.dt_s, var=cfg.accel_psd)
        kf.P = np.diag([cfg.r_var(), cfg.init_vel_var])
        self.kf = kf
        self.initialised = False
        self.consecutive_rejects = 0
        self.rejected_total = 0
        self.reacquired_total = 0
        self.sensor_fault = False
        self._rejected: list[float] = []
        if angle0_rad is not None:
            self._init(angle0_rad)

    def _init(self, z: float) -> None:
        self.kf.x = np.array([[z], [0.0]])
        self.kf.P = np.diag([self.cfg.r_var(), self.cfg.init_vel_var])
        self.initialised = True

    def _reacquire(self) -> bool:
        """Re-initialise on the last ``reacquire_n`` rejected readings if they lie on a line."""
        n = self.cfg.reacquire_n
        if len(self._rejected) < n:
            return False
        z = self._rejected[-n:]
        r = self.cfg.r_var()
        second = max(abs(z[i + 2] - 2.0 * z[i + 1] + z[i]) for i in range(n - 2))
        if second > self.cfg.gate_sigma * math.sqrt(6.0 * r):
            return False
        dt = self.cfg.dt_s
        vel = (z[-1] - z[-3]) / (2.0 * dt)
        self.kf.x = np.array([[z[-1]], [vel]])
        self.kf.P = np.array([[r, r / (2.0 * dt)], [r / (2.0 * dt), r / (2.0 * dt * dt)]]) + np.diag(
            [0.0, self.cfg.accel_psd * dt]
        )
        self.reacquired_total += 1
        self.consecutive_rejects = 0
        self._rejected.clear()
        return True

    @property
    def angle_rad(self) -> float:
        return float(self.kf.x[0, 0])

    @property
    def velocity_rad_s(self) -> float:
        return float(self.kf.x[1, 0])

    def step(self, z_rad: float) -> JointUpdate:
        """Predict one tick and fuse one encoder reading (rad); a NaN/Inf reading latches sensor_fault."""
        if not math.isfinite(z_rad):
            self.sensor_fault = True
            if self.initialised:
                self.kf.predict()
            return JointUpdate(self.angle_rad, self.velocity_rad_s, False, math.inf, True)
        if not self.initialised:
            self._init(z_rad)
            return JointUpdate(z_rad, 0.0, True, 0.0, self.sensor_fault)
        kf = self.kf
        kf.predict()
        y = z_rad - float(kf.x[0, 0])
        s_var = float(kf.P[0, 0]) + float(kf.R[0, 0])
        d = abs(y) / math.sqrt(s_var)
        if d > self.cfg.gate_sigma:
            self.consecutive_rejects += 1
            self.rejected_total += 1
            self._rejected.append(z_rad)
            if self._reacquire():
                return JointUpdate(self.angle_rad, self.velocity_rad_s, False, d, self.sensor_fault)
            if self.consecutive_rejects >= self.cfg.max_rejects:
                self.sensor_fault = True
            return JointUpdate(self.angle_rad, self.velocity_rad_s, False, d, self.sensor_fault)
        kf.update(np.array([[z_rad]]))
        self.consecutive_rejects = 0
        self._rejected.clear()
        return JointUpdate(self.angle_rad, self.velocity_rad_s, True, d, self.sensor_fault)


@dataclass(frozen=True)
class JointEstimate:
    """Estimate of all joints after one tick."""

    q_rad: FloatArray
    qd_rad_s: FloatArray
    accepted: NDArray[np.bool_]
    sensor_fault: bool  # latched: any joint had a NaN/Inf reading or too many consecutive rejections


class JointEstimator:
    """A JointKalman per joint; ``step`` takes the tick's encoder angles (rad)."""

    def __init__(self, n_joints: int = 3, cfg: EstimatorConfig | None = None) -> None:
        self.cfg = cfg or EstimatorConfig()
        self.joints = [JointKalman(self.cfg) for _ in range(n_joints)]

    def step(self, z_rad: ArrayLike) -> JointEstimate:
        z = np.asarray(z_rad, dtype=float).reshape(-1)
        if z.shape != (len(self.joints),):
            n = len(self.joints)
            raise ValueError(f"JointEstimator.step: expected {n} encoder angles, got shape {z.shape}")
        ups = [jk.step(float(zj)) for jk, zj in zip(self.joints, z, strict=True)]
        return JointEstimate(
            q_rad=np.array([u.angle_rad for u in ups]),
            qd_rad_s=np.array([u.velocity_rad_s for u in ups]),
            accepted=np.array([u.accepted for u in ups]),
            sensor_fault=any(jk.sensor_fault for jk in self.joints),
        )

    @property
    def sensor_fault(self) -> bool:
        return any(jk.sensor_fault for jk in self.joints)


class ScalarCvKalman:
    """The same gated constant-velocity filter as JointKalman, written out with floats (no numpy).

    Used by the benchmark (filterpy's cost vs a hand-written update) and by the tests as an independent
    implementation of the Kalman equations.
    """

    def __init__(self, cfg: EstimatorConfig, angle0_rad: float) -> None:
        dt = cfg.dt_s
        self.cfg = cfg
        self.dt = dt
        self.r = cfg.r_var()
        v = cfg.accel_psd
        self.q11, self.q12, self.q22 = 0.25 * dt**4 * v, 0.5 * dt**3 * v, dt**2 * v
        self.x0, self.x1 = angle0_rad, 0.0
        self.p11, self.p12, self.p22 = self.r, 0.0, cfg.init_vel_var
        self.consecutive_rejects = 0

    def step(self, z: float) -> bool:
        """Predict + gated update; returns True when the reading was accepted."""
        dt = self.dt
        x0 = self.x0 + dt * self.x1
        p11 = self.p11 + 2.0 * dt * self.p12 + dt * dt * self.p22 + self.q11
        p12 = self.p12 + dt * self.p22 + self.q12
        p22 = self.p22 + self.q22
        self.x0, self.p11, self.p12, self.p22 = x0, p11, p12, p22
        y = z - x0
        s = p11 + self.r
        if y * y > self.cfg.gate_sigma**2 * s:
            self.consecutive_rejects += 1
            return False
        k0, k1 = p11 / s, p12 / s
        self.x0 = x0 + k0 * y
        self.x1 = self.x1 + k1 * y
        self.p11, self.p12, self.p22 = (1 - k0) * p11, (1 - k0) * p12, p22 - k1 * p12
        self.consecutive_rejects = 0
        return True
