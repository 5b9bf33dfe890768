"""Per-joint Kalman filters (filterpy) turning quantised, noisy encoder angles into angle and velocity.

Constant-velocity model per joint, state (angle rad, velocity rad/s), one encoder reading per tick, with
the acceleration the applied torque produces (from the MCU's model) as a known input. Each
reading is gated by its Mahalanobis distance d = |y|/sqrt(S) (y the innovation, S its variance): a reading
with d > ``gate_sigma`` is rejected (predict only) and counted. A genuine abrupt change (a joint that hits
a stop or seizes) also fails the gate, but its readings agree with each other: when the last
``reacquire_n`` rejected readings lie on a line (second difference within the gate), the filter
re-acquires from them (counted) instead of faulting. SENSOR_FAULT is raised by a NaN/Inf reading, or by
``max_rejects`` consecutive rejections that never became consistent. filterpy's KalmanFilter is the
reference implementation and the default backend; ``KalmanBackend.SCALAR`` is the same filter written out
with floats (cross-checked against filterpy in the tests, about 100x cheaper: see benchmarks/bench_mcu.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cangrip.firmware_py.control import DEFAULT_DT_S

FloatArray = NDArray[np.float64]

#: Default encoder resolution: 2^14 counts per turn, rad.
DEFAULT_ENCODER_LSB_RAD = 2.0 * math.pi / 16384


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman filter tuning.

    :param dt_s: sample period, s (one encoder reading per control tick).
    :param lsb_rad: encoder quantisation step, rad (contributes lsb²/12 to R).
    :param noise_rad: encoder white noise standard deviation, rad (the encoder's: 1e-4 rad, the plant's
        ``EncoderParams.noise_std_rad``; ConfigWrite encoder_noise). R = noise_rad² + lsb_rad²/12
        (:meth:`r_var`: the white noise plus the quantisation's uniform error, 1.2e-8 + 1.2e-8 rad² here).
    :param accel_psd: white-acceleration process noise spectral density, (rad/s²)²·s: the model error as
        a continuous-time acceleration noise, so the filter keeps its bandwidth at any tick. Each tick's
        Q_discrete_white_noise ``var`` is ``accel_psd / dt_s`` (:meth:`accel_var`: 250 (rad/s²)² at 4 ms):
        Q = var·[[dt⁴/4, dt³/2], [dt³/2, dt²]], the acceleration the MCU's model does not predict (the
        torque's known input is the model's q̈) held over a tick: σ_a = 16 rad/s² at 4 ms, above what an
        uncalibrated model misses (a 50 % mass error under a 0.1 N·m torque, the unmodelled Coulomb friction
        5 mN·m / 1.1e-3 kg·m² = 4.5 rad/s²), so that the 5σ gate does not reject genuine readings.
    :param gate_sigma: innovation gate, Mahalanobis distance (σ units).
    :param max_rejects: consecutive rejected (and mutually inconsistent) readings that raise SENSOR_FAULT.
    :param reacquire_n: consecutive rejected readings on a line that re-initialise the filter (>= 3).
    :param reacquire_accel_rad_s2: how far a genuine joint's acceleration may differ from the model's
        over one tick while the readings still count as consistent (rad/s²): the re-acquisition's line test
        allows each second difference ``reacquire_accel_rad_s2·dt²`` beyond the noise's 5σ, after
        subtracting the model's known input. The actuator's current-loop lag on a torque reversal (not in
        the MCU's model) and a contact made or lost within the tick make the model miss by up to 163 rad/s²
        on single ticks (measured: hil_sim/scenarios/avoid.yaml finger 2 at 2.33-2.36 s, tests/reliability
        host_hang finger 3 at 1.23-1.26 s), about 130 rad/s² over two (what a second difference sees):
        150 rad/s² adds 2.4 mrad at 4 ms (4.2 mrad with the noise's 1.8), 20 times below the second difference
        of an encoder alternating ±0.05 rad.
    :param init_vel_var: initial velocity variance, (rad/s)².
    """

    dt_s: float = DEFAULT_DT_S
    lsb_rad: float = DEFAULT_ENCODER_LSB_RAD
    noise_rad: float = 1.0e-4
    accel_psd: float = 1.0
    gate_sigma: float = 5.0
    max_rejects: int = 5
    reacquire_n: int = 3
    reacquire_accel_rad_s2: float = 150.0
    init_vel_var: float = 1.0

    def accel_var(self) -> float:
        """Variance of the acceleration over one tick, (rad/s²)² (Q_discrete_white_noise's ``var``)."""
        return self.accel_psd / self.dt_s

    def r_var(self) -> float:
        """Measurement variance R, rad²."""
        return self.noise_rad**2 + self.lsb_rad**2 / 12.0


@dataclass(frozen=True, slots=True)
class JointUpdate:
    """Result of one reading: estimate after the update, and what happened to the reading."""

    angle_rad: float
    velocity_rad_s: float
    accepted: bool
    mahalanobis: float
    sensor_fault: bool


class KalmanBackend(IntEnum):
    """Which implementation of the Kalman equations a JointKalman uses."""

    FILTERPY = 0  # filterpy.kalman.KalmanFilter: the reference implementation and the default
    SCALAR = 1  # the same 2-state equations written out with floats (about 100x cheaper per update)


class _FilterpyCore:
    """Constant-velocity filter on filterpy's KalmanFilter."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        # imported here, not at module level: filterpy pulls in scipy.stats (most of an MCU process's
        # import time, tens of seconds under emulation) and only this reference backend needs it
        from filterpy.common import Q_discrete_white_noise
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F = np.array([[1.0, cfg.dt_s], [0.0, 1.0]])
        kf.B = np.array([[0.5 * cfg.dt_s**2], [cfg.dt_s]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[cfg.r_var()]])
        kf.Q = Q_discrete_white_noise(dim=2, dt=cfg.dt_s, var=cfg.accel_var())
        self.kf = kf

    def set(self, x0: float, x1: float, p11: float, p12: float, p22: float) -> None:
        self.kf.x = np.array([[x0], [x1]])
        self.kf.P = np.array([[p11, p12], [p12, p22]])

    def predict(self, accel: float) -> None:
        self.kf.predict(u=np.array([[accel]]))

    def innovation(self, z: float) -> tuple[float, float]:
        """(y, S): innovation (rad) and its variance (rad²) of reading z against the prediction."""
        return z - float(self.kf.x[0, 0]), float(self.kf.P[0, 0]) + float(self.kf.R[0, 0])

    def update(self, z: float) -> None:
        self.kf.update(np.array([[z]]))

    def predict_fuse(self, z: float, accel: float, gate: float) -> float:
        """predict(accel), then update(z) if the reading's Mahalanobis distance is within ``gate``."""
        self.predict(accel)
        y, s_var = self.innovation(z)
        d = abs(y) / math.sqrt(s_var)
        if d <= gate:
            self.update(z)
        return d

    @property
    def x(self) -> tuple[float, float]:
        return float(self.kf.x[0, 0]), float(self.kf.x[1, 0])


class _ScalarCore:
    """The same filter written out with floats (no numpy): x' = F x, P' = F P Fᵀ + Q, then the update."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        dt = cfg.dt_s
        self.dt = dt
        self.r = cfg.r_var()
        v = cfg.accel_var()
        # Q_discrete_white_noise(2, dt, var) = var * [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]
        self.q11, self.q12, self.q22 = 0.25 * dt**4 * v, 0.5 * dt**3 * v, dt**2 * v
        self.x0 = self.x1 = 0.0
        self.p11 = self.p12 = self.p22 = 0.0

    def set(self, x0: float, x1: float, p11: float, p12: float, p22: float) -> None:
        self.x0, self.x1, self.p11, self.p12, self.p22 = x0, x1, p11, p12, p22

    def predict(self, accel: float) -> None:
        dt = self.dt
        self.x0 = self.x0 + dt * self.x1 + 0.5 * dt * dt * accel
        self.x1 = self.x1 + dt * accel
        self.p11 = self.p11 + 2.0 * dt * self.p12 + dt * dt * self.p22 + self.q11
        self.p12 = self.p12 + dt * self.p22 + self.q12
        self.p22 = self.p22 + self.q22

    def innovation(self, z: float) -> tuple[float, float]:
        return z - self.x0, self.p11 + self.r

    def predict_fuse(self, z: float, accel: float, gate: float) -> float:
        """predict(accel), then update(z) if the reading's Mahalanobis distance is within ``gate``; returns
        the distance (the same operations as the three calls)."""
        dt = self.dt
        x0 = self.x0 + dt * self.x1 + 0.5 * dt * dt * accel
        x1 = self.x1 + dt * accel
        p22 = self.p22
        p11 = self.p11 + 2.0 * dt * self.p12 + dt * dt * p22 + self.q11
        p12 = self.p12 + dt * p22 + self.q12
        p22 = p22 + self.q22
        y, s = z - x0, p11 + self.r
        d = abs(y) / math.sqrt(s)
        if d > gate:
            self.x0, self.x1, self.p11, self.p12, self.p22 = x0, x1, p11, p12, p22
            return d
        k0, k1 = p11 / s, p12 / s
        self.x0 = x0 + k0 * y
        self.x1 = x1 + k1 * y
        self.p11, self.p12, self.p22 = (1.0 - k0) * p11, (1.0 - k0) * p12, p22 - k1 * p12
        return d

    def update(self, z: float) -> None:
        y, s = z - self.x0, self.p11 + self.r
        k0, k1 = self.p11 / s, self.p12 / s
        self.x0 += k0 * y
        self.x1 += k1 * y
        self.p11, self.p12, self.p22 = (1.0 - k0) * self.p11, (1.0 - k0) * self.p12, self.p22 - k1 * self.p12

    @property
    def x(self) -> tuple[float, float]:
        return self.x0, self.x1


class JointKalman:
    """One joint's constant-velocity Kalman filter with an innovation gate, re-acquisition and NaN check."""

    def __init__(
        self,
        cfg: EstimatorConfig,
        angle0_rad: float | None = None,
        backend: KalmanBackend = KalmanBackend.FILTERPY,
    ) -> None:
        self.cfg = cfg
        self.backend = backend
        self.core: _FilterpyCore | _ScalarCore = (
            _FilterpyCore(cfg) if backend == KalmanBackend.FILTERPY else _ScalarCore(cfg)
        )
        self.initialised = False
        self.consecutive_rejects = 0
        self.rejected_total = 0
        self.reacquired_total = 0
        self.sensor_fault = False
        self._rejected: list[float] = []
        self._rejected_accel: list[float] = []  # the known input over the tick that ended at each rejected reading
        if angle0_rad is not None:
            self._init(angle0_rad)

    def _init(self, z: float) -> None:
        self.core.set(z, 0.0, self.cfg.r_var(), 0.0, self.cfg.init_vel_var)
        self.initialised = True

    def reset(self, angle_rad: float | None = None) -> None:
        """Forget the fault and the counters; restart at rest at angle_rad (None: at the next reading)."""
        self.sensor_fault = False
        self.consecutive_rejects = 0
        self._rejected.clear()
        self._rejected_accel.clear()
        self.initialised = False
        if angle_rad is not None and math.isfinite(angle_rad):
            self._init(angle_rad)

    def _reacquire(self) -> bool:
        """Re-initialise on the last ``reacquire_n`` rejected readings if they agree with each other: each
        second difference is the model's known input (dt²·(a_k + a_{k+1})/2) within the noise's gate plus
        ``reacquire_accel_rad_s2·dt²`` (a genuine motion the model did not predict is smooth, a jumping
        encoder is not)."""
        n = self.cfg.reacquire_n
        if len(self._rejected) < n:
            return False
        z = self._rejected[-n:]
        a = self._rejected_accel[-n:]
        r = self.cfg.r_var()
        dt = self.cfg.dt_s
        second = max(abs(z[i + 2] - 2.0 * z[i + 1] + z[i] - 0.5 * dt * dt * (a[i + 1] + a[i + 2]))
                     for i in range(n - 2))
        if second > self.cfg.gate_sigma * math.sqrt(6.0 * r) + self.cfg.reacquire_accel_rad_s2 * dt * dt:
            return False
        # the velocity at the last reading: the central difference (variance r / (2 dt²)) carried over the
        # known input: x2 - x0 = 2 dt v0 + dt² (3 a1 + a2) / 2 and v2 = v0 + dt (a1 + a2)
        vel = (z[-1] - z[-3]) / (2.0 * dt) + dt * (0.25 * a[-2] + 0.75 * a[-1])
        self.core.set(z[-1], vel, r, r / (2.0 * dt), r / (2.0 * dt * dt) + self.cfg.accel_var() * dt)
        self.reacquired_total += 1
        self.consecutive_rejects = 0
        self._rejected.clear()
        self._rejected_accel.clear()
        return True

    @property
    def angle_rad(self) -> float:
        return self.core.x[0]

    @property
    def velocity_rad_s(self) -> float:
        return self.core.x[1]

    def step(self, z_rad: float, accel_rad_s2: float = 0.0) -> JointUpdate:
        """Predict one tick and fuse one encoder reading (rad); a NaN/Inf reading latches sensor_fault.

        ``accel_rad_s2`` is the known input over the past tick (the acceleration the applied torque
        produces in the MCU's model); the process noise then covers only the model error.
        """
        return JointUpdate(*self.step_floats(z_rad, accel_rad_s2))

    def step_floats(self, z_rad: float, accel_rad_s2: float = 0.0) -> tuple[float, float, bool, float, bool]:
        """:meth:`step` as a tuple (angle, velocity, accepted, mahalanobis, sensor_fault)."""
        if not math.isfinite(accel_rad_s2):
            accel_rad_s2 = 0.0
        core = self.core
        if not math.isfinite(z_rad):
            self.sensor_fault = True
            if self.initialised:
                core.predict(accel_rad_s2)
            x0, x1 = core.x
            return x0, x1, False, math.inf, True
        if not self.initialised:
            self._init(z_rad)
            return z_rad, 0.0, True, 0.0, self.sensor_fault
        d = core.predict_fuse(z_rad, accel_rad_s2, self.cfg.gate_sigma)  # fused when within the gate
        if d > self.cfg.gate_sigma:
            self.consecutive_rejects += 1
            self.rejected_total += 1
            self._rejected.append(z_rad)
            self._rejected_accel.append(accel_rad_s2)
            if self._reacquire():
                x0, x1 = core.x
                return x0, x1, False, d, self.sensor_fault
            if self.consecutive_rejects >= self.cfg.max_rejects:
                self.sensor_fault = True
            x0, x1 = core.x
            return x0, x1, False, d, self.sensor_fault
        self.consecutive_rejects = 0
        if self._rejected:
            self._rejected.clear()
            self._rejected_accel.clear()
        x0, x1 = core.x
        return x0, x1, True, d, self.sensor_fault


@dataclass(frozen=True)
class JointEstimate:
    """Estimate of all joints after one tick."""

    q_rad: FloatArray
    qd_rad_s: FloatArray
    accepted: NDArray[np.bool_]
    sensor_fault: bool  # latched: any joint had a NaN/Inf reading or too many consecutive rejections


def _floats(v: ArrayLike, n: int, what: str) -> list[float]:
    """v as n Python floats (a float64 n-vector directly), or a one-line ValueError."""
    if type(v) is np.ndarray and v.shape == (n,) and v.dtype == np.float64:
        return v.tolist()
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"JointEstimator.step: expected {n} {what}, got shape {a.shape}")
    return a.tolist()


class JointEstimator:
    """A JointKalman per joint; ``step`` takes the tick's encoder angles (rad)."""

    def __init__(
        self,
        n_joints: int = 3,
        cfg: EstimatorConfig | None = None,
        backend: KalmanBackend = KalmanBackend.FILTERPY,
    ) -> None:
        self.cfg = cfg or EstimatorConfig()
        self.joints = [JointKalman(self.cfg, backend=backend) for _ in range(n_joints)]

    def reset(self, q_rad: ArrayLike | None = None) -> None:
        """Reset every joint (clears SENSOR_FAULT); restart at q_rad (rad) or at the next readings."""
        qs = [None] * len(self.joints) if q_rad is None else [float(v) for v in np.asarray(q_rad).reshape(-1)]
        for jk, q in zip(self.joints, qs, strict=True):
            jk.reset(q)

    def step(self, z_rad: ArrayLike, accel_rad_s2: ArrayLike | None = None) -> JointEstimate:
        """Fuse one tick's encoder angles (rad), given the known accelerations over the tick (rad/s²)."""
        n = len(self.joints)
        zl = _floats(z_rad, n, "encoder angles")
        al = [0.0] * n if accel_rad_s2 is None else _floats(accel_rad_s2, n, "accelerations")
        ups = [jk.step_floats(zj, aj) for jk, zj, aj in zip(self.joints, zl, al, strict=True)]
        return JointEstimate(
            q_rad=np.array([u[0] for u in ups]),
            qd_rad_s=np.array([u[1] for u in ups]),
            accepted=np.array([u[2] for u in ups]),
            sensor_fault=any(u[4] for u in ups),
        )

    def step_floats(self, z_rad: list[float], accel_rad_s2: list[float]) -> tuple[list[float], list[float], bool]:
        """:meth:`step` on lists of floats (one per joint): (angles, velocities, sensor_fault), no arrays."""
        q: list[float] = []
        qd: list[float] = []
        fault = False
        for jk, zj, aj in zip(self.joints, z_rad, accel_rad_s2, strict=True):
            x0, x1, _, _, f = jk.step_floats(zj, aj)
            q.append(x0)
            qd.append(x1)
            fault = fault or f
        return q, qd, fault

    @property
    def sensor_fault(self) -> bool:
        return any(jk.sensor_fault for jk in self.joints)
