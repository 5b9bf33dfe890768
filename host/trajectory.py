"""Object trajectories r(t) = (x_m, y_m, theta_rad) with their first and second time derivatives.

Every trajectory runs over ``0 <= t <= duration_s`` and is at rest outside it (clamped to its end poses,
zero velocity and acceleration). Kinds:

- ``Line``: straight from one pose to another with minimum-jerk time scaling
  ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` (zero velocity and acceleration at both ends).
- ``Circle``: along a circular arc of the object's centre, the polar angle (and optionally the
  orientation) scaled by the same minimum-jerk profile.
- ``ViaPoints``: through timed via-points, one minimum-jerk rest-to-rest segment between neighbours
  (the object stops at each via-point; velocity and acceleration are continuous everywhere).
- ``Spline``: a C2 clamped cubic spline (scipy ``CubicSpline``) through timed samples, e.g. from a file:
  ``load_trajectory(path)`` reads CSV with the header ``t,x,y,theta`` or JSON lines
  ``{"t": .., "x": .., "y": .., "theta": ..}`` (s, m, m, rad; times strictly increasing).
- ``Hold``: a pose kept still. ``Rescaled``: the rest of another trajectory from a time on, with its
  motion scaled about a pose (used by the planner to re-plan).
"""

from __future__ import annotations

import csv
import json
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cangrip.hil_sim.geometry import POSE_EXPECTED, finite_array, positive
from cangrip.hil_sim.yamlschema import TextFileError, read_text_bounded

FloatArray = NDArray[np.float64]

HOST_PERIOD_S = 0.02
"""The host coordinator's period, s (it samples trajectories at this rate)."""


class TrajectoryError(ValueError):
    """A trajectory cannot be built as asked, or a trajectory file is malformed."""


@dataclass(frozen=True)
class Sample:
    """One sample at time ``t_s``: pose (x_m, y_m, theta_rad), its velocity (m/s, m/s, rad/s) and its
    acceleration (m/s^2, m/s^2, rad/s^2), each shape (3,)."""

    t_s: float
    pose: FloatArray
    vel: FloatArray
    acc: FloatArray


def min_jerk(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Minimum-jerk scaling s(tau) and its derivatives ds/dtau, d2s/dtau2, for tau clipped to [0, 1]."""
    u = np.clip(tau, 0.0, 1.0)
    s = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u**2 * (1.0 - u) ** 2
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    return s, ds, dds


def _pose(value: Sequence[float] | FloatArray, what: str) -> FloatArray:
    return finite_array(value, (3,), what, POSE_EXPECTED, TrajectoryError)


def _duration(value: float, what: str) -> float:
    return positive(value, what, "a duration > 0 s", TrajectoryError)


class Trajectory(ABC):
    """An object trajectory over [0, duration_s]."""

    duration_s: float

    @abstractmethod
    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Poses, velocities and accelerations at the times ``t_s`` (k,), each (k, 3)."""

    def sample(self, t_s: float) -> Sample:
        """The pose, velocity and acceleration at time ``t_s``."""
        p, v, a = self.evaluate(np.array([float(t_s)]))
        return Sample(float(t_s), p[0], v[0], a[0])

    def times(self, period_s: float = HOST_PERIOD_S, t_from_s: float = 0.0) -> FloatArray:
        """The host ticks from ``t_from_s`` to the end (inclusive), every ``period_s``."""
        _duration(period_s, "period_s")
        n = max(math.floor((self.duration_s - t_from_s) / period_s + 1e-9), 0)
        return np.asarray(t_from_s + period_s * np.arange(n + 1), dtype=np.float64)


def _scaled(start: FloatArray, delta: FloatArray, duration: float, t: FloatArray) -> tuple[
        FloatArray, FloatArray, FloatArray]:
    s, ds, dds = min_jerk(np.asarray(t, dtype=float) / duration)
    return (start + s[:, None] * delta, (ds / duration)[:, None] * delta,
            (dds / duration**2)[:, None] * delta)


@dataclass(frozen=True)
class Line(Trajectory):
    """From pose ``start`` to pose ``end`` in ``duration_s`` s, minimum-jerk scaled."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    duration_s: float
    #: the start pose and end - start as arrays, made once (the arrays every evaluate() built again)
    _start_delta: tuple[FloatArray, FloatArray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _pose(self.start, "Line.start")
        _pose(self.end, "Line.end")
        _duration(self.duration_s, "Line.duration_s")
        a = np.array(self.start, dtype=float)  # a copy: the caller's array stays writable
        d = np.asarray(self.end, dtype=float) - a
        a.setflags(write=False)
        d.setflags(write=False)
        object.__setattr__(self, "_start_delta", (a, d))

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        a, d = self._start_delta
        return _scaled(a, d, self.duration_s, t_s)


@dataclass(frozen=True)
class Circle(Trajectory):
    """The centre moves on the circle ``center_m`` + ``radius_m`` (cos phi, sin phi), phi going from
    ``start_angle_rad`` by ``sweep_rad`` (CCW positive), and the orientation from ``theta0_rad`` by
    ``theta_sweep_rad``, both minimum-jerk scaled over ``duration_s``."""

    center_m: tuple[float, float]
    radius_m: float
    start_angle_rad: float
    sweep_rad: float
    duration_s: float
    theta0_rad: float = 0.0
    theta_sweep_rad: float = 0.0

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, dtype=float)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise TrajectoryError(f"Circle.center_m: expected 2 finite numbers, got {self.center_m!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise TrajectoryError(f"Circle.radius_m: expected a radius > 0 m, got {self.radius_m!r}")
        for name in ("start_angle_rad", "sweep_rad", "theta0_rad", "theta_sweep_rad"):
            if not math.isfinite(getattr(self, name)):
                raise TrajectoryError(f"Circle.{name}: expected a finite number, got {getattr(self, name)!r}")
        _duration(self.duration_s, "Circle.duration_s")

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        ang, dang, ddang = _scaled(np.array([self.start_angle_rad, self.theta0_rad]),
                                   np.array([self.sweep_rad, self.theta_sweep_rad]), self.duration_s, t_s)
        phi, w, al = ang[:, 0], dang[:, 0], ddang[:, 0]
        c, s, r = np.cos(phi), np.sin(phi), self.radius_m
        pos = np.stack([self.center_m[0] + r * c, self.center_m[1] + r * s, ang[:, 1]], axis=1)
        vel = np.stack([-r * s * w, r * c * w, dang[:, 1]], axis=1)
        acc = np.stack([-r * (c * w**2 + s * al), r * (c * al - s * w**2), ddang[:, 1]], axis=1)
        return pos, vel, acc


def _knots(times: Sequence[float] | FloatArray, poses: Sequence[Sequence[float]] | FloatArray,
           what: str) -> tuple[FloatArray, FloatArray]:
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float)
    if t.ndim != 1 or len(t) < 2 or p.shape != (len(t), 3):
        raise TrajectoryError(f"{what}: expected >= 2 times and as many (x, y, theta) poses, got "
                              f"{t.shape} times and {p.shape} poses")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise TrajectoryError(f"{what}: times and poses must be finite")
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise TrajectoryError(f"{what}: times must increase strictly (knot {k}: {t[k]} after {t[k - 1]})")
    return t - t[0], p


@dataclass(frozen=True)
class ViaPoints(Trajectory):
    """Through poses ``poses[k]`` at times ``times_s[k]`` (shifted so the first is 0), a minimum-jerk
    rest-to-rest segment between neighbours."""

    times_s: tuple[float, ...]
    poses: tuple[tuple[float, float, float], ...]
    duration_s: float = field(init=False)
    #: the knots (from 0) and their poses as arrays, checked and made once
    _knots: tuple[FloatArray, FloatArray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        t, p = _knots(self.times_s, self.poses, "ViaPoints")
        p = p.copy()  # the caller's array stays writable
        t.setflags(write=False)
        p.setflags(write=False)
        object.__setattr__(self, "duration_s", float(t[-1]))
        object.__setattr__(self, "_knots", (t, p))

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        knots, poses = self._knots
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, knots[-1])
        seg = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
        dur = knots[seg + 1] - knots[seg]
        s, ds, dds = min_jerk((t - knots[seg]) / dur)
        delta = poses[seg + 1] - poses[seg]
        return (poses[seg] + s[:, None] * delta, (ds / dur)[:, None] * delta,
                (dds / dur**2)[:, None] * delta)


class Spline(Trajectory):
    """A clamped cubic spline (zero velocity at both ends, C2 inside) through timed poses."""

    def __init__(self, times_s: Sequence[float] | FloatArray, poses: Sequence[Sequence[float]] | FloatArray,
                 what: str = "Spline") -> None:
        # imported here: only splines need scipy.interpolate (seconds of imports in the emulated vcan guest)
        from scipy.interpolate import CubicSpline

        t, p = _knots(times_s, poses, what)
        self.duration_s = float(t[-1])
        self._spline = CubicSpline(t, p, axis=0, bc_type="clamped")
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        t = np.asarray(t_s, dtype=float)
        inside = ((t >= 0.0) & (t <= self.duration_s))[:, None]
        tc = np.clip(t, 0.0, self.duration_s)
        pos = self._spline(tc)
        return pos, np.where(inside, self._d1(tc), 0.0), np.where(inside, self._d2(tc), 0.0)


@dataclass(frozen=True)
class Hold(Trajectory):
    """Keep ``pose`` still for ``duration_s`` s."""

    pose: tuple[float, float, float]
    duration_s: float = 1.0

    def __post_init__(self) -> None:
        _pose(self.pose, "Hold.pose")
        _duration(self.duration_s, "Hold.duration_s")

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        k = len(np.asarray(t_s))
        return np.tile(np.asarray(self.pose, dtype=float), (k, 1)), np.zeros((k, 3)), np.zeros((k, 3))


@dataclass(frozen=True)
class Rescaled(Trajectory):
    """The rest of ``base`` from ``t_from_s`` on (this trajectory's t = 0 is base's ``t_from_s``), with
    its motion scaled by ``scale`` about ``about`` (default: base's pose at ``t_from_s``):
    r(t) = about + scale (r_base(t_from + t) - about). ``shift_m`` is added to x, y."""

    base: Trajectory
    t_from_s: float
    scale: float = 1.0
    about: tuple[float, float, float] | None = None
    shift_m: tuple[float, float] = (0.0, 0.0)
    duration_s: float = field(init=False)
    #: the pose scaled about (``about``, or base's pose at ``t_from_s``) and the shift, computed once: base is
    #: a pure function of time, so these are the arrays every evaluate() built again
    _about_shift: tuple[FloatArray, FloatArray] | None = field(init=False, default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_from_s) and 0.0 <= self.t_from_s <= self.base.duration_s):
            raise TrajectoryError(
                f"Rescaled.t_from_s: expected 0..{self.base.duration_s} s, got {self.t_from_s!r}"
            )
        if not (math.isfinite(self.scale) and self.scale >= 0.0):
            raise TrajectoryError(f"Rescaled.scale: expected a finite number >= 0, got {self.scale!r}")
        if self.about is not None:
            _pose(self.about, "Rescaled.about")
        object.__setattr__(self, "duration_s", max(self.base.duration_s - self.t_from_s, 1e-9))

    def evaluate(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        p, v, a = self.base.evaluate(np.asarray(t_s, dtype=float) + self.t_from_s)
        if self._about_shift is None:
            about = (self.base.sample(self.t_from_s).pose if self.about is None
                     else np.asarray(self.about, dtype=float))
            about.setflags(write=False)
            shift = np.array([self.shift_m[0], self.shift_m[1], 0.0])
            shift.setflags(write=False)
            object.__setattr__(self, "_about_shift", (about, shift))
        about, shift = self._about_shift  # type: ignore[misc]
        return about + self.scale * (p - about) + shift, self.scale * v, self.scale * a


FIELDS = ("t", "x", "y", "theta")
#: the largest trajectory file read, bytes (16 MiB: about 300,000 timed poses)
MAX_TRAJECTORY_BYTES = 16 * 1024 * 1024


def _number(text: object, where: str, name: str) -> float:
    try:
        value = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise TrajectoryError(f"{where} field '{name}': expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise TrajectoryError(f"{where} field '{name}': expected a finite number, got {text!r}")
    return value


def load_trajectory(path: str | Path) -> Spline:
    """Read timed poses from a CSV file (header ``t,x,y,theta``; s, m, m, rad) or a JSON-lines file
    (``.jsonl``/``.ndjson``, one object with those keys per line), and fit a ``Spline`` through them.
    Errors name the file, the line and the field."""
    path = Path(path)
    rows: list[tuple[float, ...]] = []
    try:
        text = read_text_bounded(path, MAX_TRAJECTORY_BYTES)
    except TextFileError as exc:
        raise TrajectoryError(f"{path}{f':{exc.line}' if exc.line else ''}: {exc.reason}") from exc
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        for lineno, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise TrajectoryError(f"{where}: not JSON ({exc.msg})") from None
            if not isinstance(obj, dict):
                raise TrajectoryError(f"{where}: expected an object with keys t, x, y, theta")
            for name in FIELDS:
                if name not in obj:
                    raise TrajectoryError(f"{where} field '{name}': missing")
            rows.append(tuple(_number(obj[name], where, name) for name in FIELDS))
    else:
        reader = csv.reader(text.splitlines())
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != list(FIELDS):
            raise TrajectoryError(f"{path}:1: expected the header 't,x,y,theta', got {header!r}")
        for lineno, rec in enumerate(reader, start=2):
            if not rec or not "".join(rec).strip():
                continue
            where = f"{path}:{lineno}"
            if len(rec) != len(FIELDS):
                raise TrajectoryError(f"{where}: expected 4 fields t,x,y,theta, got {len(rec)}")
            rows.append(tuple(_number(v.strip(), where, name) for v, name in zip(rec, FIELDS, strict=True)))
    if len(rows) < 2:
        raise TrajectoryError(f"{path}: expected at least 2 samples, got {len(rows)}")
    arr = np.array(rows)
    bad = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if len(bad):
        raise TrajectoryError(f"{path}: sample {bad[0] + 2} field 't': times must increase strictly "
                              f"({arr[bad[0] + 1, 0]} after {arr[bad[0], 0]})")
    return Spline(arr[:, 0], arr[:, 1:], what=str(path))
