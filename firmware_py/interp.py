"""Joint-space reference between host targets: quintic segments θ_{k-1} -> θ_k over one host period.

Two modes:
- ``CONTINUOUS`` (default): each segment starts with the velocity the previous one ended with and ends
  with the segment's mean velocity (θ_k - θ_{k-1})/T, acceleration 0 at both ends. Velocity and
  acceleration are continuous across consecutive targets, and a stream of equally spaced targets gives
  an exactly linear motion (no stop-and-go every host period).
- ``REST``: minimum-jerk segments (zero velocity and acceleration at both ends), 10s³ - 15s⁴ + 6s⁵.

After the last segment ends without a new target the reference holds θ_k with zero velocity. A target
that arrives within ``grace_s`` (default half a period) after the previous segment ended still starts from
that segment's end state (θ_{k-1}, its end velocity), so on-time targets give a C² reference; a later one
starts from rest. Angles rad, velocities rad/s, accelerations rad/s², time s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Default host period, s.
DEFAULT_HOST_PERIOD_S = 0.020


class InterpMode(IntEnum):
    CONTINUOUS = 0
    REST = 1


@dataclass(frozen=True)
class Reference:
    """q_d (rad), q̇_d (rad/s), q̈_d (rad/s²) at one instant."""

    q: FloatArray
    qd: FloatArray
    qdd: FloatArray


def quintic_coeffs(
    p0: FloatArray, v0: FloatArray, a0: FloatArray, p1: FloatArray, v1: FloatArray, a1: FloatArray, t: float
) -> FloatArray:
    """Coefficients c[0..5] (shape 6 x n) of p(τ) = Σ c_i τ^i, τ in [0, t], meeting both boundary states."""
    return np.vstack(_quintic_floats(p0, v0, a0, p1, v1, a1, t))  # type: ignore[arg-type]  # elementwise


def _quintic_floats(p0: float, v0: float, a0: float, p1: float, v1: float, a1: float,
                    t: float) -> tuple[float, float, float, float, float, float]:
    """The quintic's coefficients c0..c5 of one joint on Python floats; on arrays (elementwise, the same
    operations in the same order) the rows of :func:`quintic_coeffs`."""
    t2, t3, t4, t5 = t * t, t**3, t**4, t**5
    c0, c1, c2 = p0, v0, a0 / 2.0
    dp = p1 - (c0 + c1 * t + c2 * t2)
    dv = v1 - (c1 + 2 * c2 * t)
    da = a1 - 2 * c2
    c3 = (10 * dp - 4 * dv * t + 0.5 * da * t2) / t3
    c4 = (-15 * dp + 7 * dv * t - da * t2) / t4
    c5 = (6 * dp - 3 * dv * t + 0.5 * da * t2) / t5
    return c0, c1, c2, c3, c4, c5


class TargetInterpolator:
    """Turns targets arriving once per host period into a reference every control tick."""

    def __init__(
        self,
        q0: ArrayLike,
        period_s: float = DEFAULT_HOST_PERIOD_S,
        mode: InterpMode = InterpMode.CONTINUOUS,
        grace_s: float | None = None,
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f"TargetInterpolator: period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.grace_s = 0.5 * period_s if grace_s is None else grace_s
        self.mode = mode
        self.reset(q0)

    def reset(self, q_hold: ArrayLike) -> None:
        """Hold q_hold (rad) at rest; the next target starts from rest there."""
        q = np.asarray(q_hold, dtype=float).copy()
        if q.ndim != 1 or not np.all(np.isfinite(q)):
            raise ValueError(f"TargetInterpolator.reset: q_hold must be a finite vector, got {q_hold!r}")
        self._n = q.size
        self._end: list[float] = q.tolist()
        self._end_v: list[float] = [0.0] * self._n
        #: the segment in progress, per joint its c_0..c_5 (None: holding ``_end`` at rest)
        self._cols: list[tuple[float, float, float, float, float, float]] | None = None
        self._t0 = 0.0
        self._t_end = -math.inf  # when the last segment ended (s); -inf: at rest since reset

    @property
    def _coef(self) -> FloatArray | None:
        """The segment's coefficients as :func:`quintic_coeffs` gives them (6 x n), None when holding."""
        return None if self._cols is None else np.array(self._cols).T

    def set_target(self, theta_k: ArrayLike, now_s: float) -> None:
        """Start a segment at now_s from the current reference to theta_k (rad), ending at now_s + T."""
        th = np.asarray(theta_k, dtype=float)
        thl = th.tolist() if th.shape == (self._n,) else None
        if thl is None or not all(map(math.isfinite, thl)):
            raise ValueError(f"TargetInterpolator.set_target: need {self._n} finite angles, got {theta_k!r}")
        if self._cols is not None and now_s - self._t0 >= self.period_s:
            self._cols = None  # the segment has ended but was not sampled since
            self._t_end = self._t0 + self.period_s
        n = self._n
        z = [0.0] * n
        if self._cols is not None:
            p0, v0, a0 = self.sample_floats(now_s)  # early target: start from the current point of the segment
        elif now_s - self._t_end <= self.grace_s:
            p0, v0, a0 = self._end, self._end_v, z  # on time: continue from the end state
        else:
            p0, v0, a0 = self._end, z, z  # late: start from rest
        t = self.period_s
        if self.mode == InterpMode.REST:
            v0 = a0 = v1 = z
        else:
            v1 = [(x - p) / t for x, p in zip(thl, p0, strict=True)]
        # quintic_coeffs joint by joint, on floats (its operations are elementwise: the same values)
        self._cols = [_quintic_floats(p0[j], v0[j], a0[j], thl[j], v1[j], 0.0, t) for j in range(n)]
        self._t0 = now_s
        self._end = thl
        self._end_v = v1

    def sample(self, now_s: float) -> Reference:
        """Reference at now_s (s): inside the segment the quintic, after it a hold at θ_k at rest."""
        q, qd, qdd = self.sample_floats(now_s)
        return Reference(np.array(q), np.array(qd), np.array(qdd))

    def sample_floats(self, now_s: float) -> tuple[list[float], list[float], list[float]]:
        """:meth:`sample` as lists of floats (q_d, q̇_d, q̈_d), without the arrays."""
        cols = self._cols
        if cols is None:
            return list(self._end), [0.0] * self._n, [0.0] * self._n
        tau = now_s - self._t0
        if tau >= self.period_s:
            self._cols = None
            self._t_end = self._t0 + self.period_s
            return list(self._end), [0.0] * self._n, [0.0] * self._n
        tau = max(tau, 0.0)
        # Σ_i c_i τ^i and its derivatives on floats, summed in i order (numpy's ``powers @ c`` form is the
        # reference: tests/test_mcu_interp_floats.py, within 1e-12)
        p1, p2, p3, p4, p5 = tau, tau**2, tau**3, tau**4, tau**5
        w1, w2, w3, w4 = 2.0 * p1, 3.0 * p2, 4.0 * p3, 5.0 * p4
        u1, u2, u3 = 6.0 * p1, 12.0 * p2, 20.0 * p3
        q, qd, qdd = [], [], []
        for c0, c1, c2, c3, c4, c5 in cols:
            q.append(c0 + p1 * c1 + p2 * c2 + p3 * c3 + p4 * c4 + p5 * c5)
            qd.append(c1 + w1 * c2 + w2 * c3 + w3 * c4 + w4 * c5)
            qdd.append(2.0 * c2 + u1 * c3 + u2 * c4 + u3 * c5)
        return q, qd, qdd
