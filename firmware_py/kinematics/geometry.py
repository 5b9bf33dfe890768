"""Planar RRR finger geometry: forward kinematics, tip Jacobian and angle helpers (SI: m, rad).

Angles are measured from the +y axis towards +x (the paper's convention): the unit vector of a
heading ``phi`` is ``e(phi) = (sin phi, cos phi)`` and the heading of a vector is
``hd(v) = atan2(v_x, v_y)`` (note the argument order).
"""

# ruff: noqa: E741  (l is the paper's link length, kept as the public parameter name)

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

TWO_PI = 2.0 * math.pi
PI = math.pi

Point = tuple[float, float]
#: a 2- or 3-vector of floats: a sequence or a numpy array
Vec = Sequence[float] | npt.NDArray[np.float64]


def wrap(a: float) -> float:
    """Angle ``a`` (rad) wrapped into [-pi, pi)."""
    return a - TWO_PI * math.floor((a + PI) / TWO_PI)


def fk(q: Vec, l: float) -> tuple[Point, Point, Point]:
    """Joint points ``(M1, M2, M3)`` (m) of a finger with three links of length ``l`` (m) at ``q`` (rad).

    ``M3`` is the fingertip: ``x = l sin t1 + l sin(t1+t2) + l sin(t1+t2+t3)``, ``y`` the same with cos.
    """
    a1 = float(q[0])
    a2 = a1 + float(q[1])
    a3 = a2 + float(q[2])
    x1 = l * math.sin(a1)
    y1 = l * math.cos(a1)
    x2 = x1 + l * math.sin(a2)
    y2 = y1 + l * math.cos(a2)
    return (x1, y1), (x2, y2), (x2 + l * math.sin(a3), y2 + l * math.cos(a3))


def tip(q: Vec, l: float) -> Point:
    """Fingertip position (m) at joint angles ``q`` (rad) for link length ``l`` (m)."""
    return fk(q, l)[2]


def headings(q: Vec) -> tuple[float, float, float]:
    """Absolute link headings ``(t1, t1+t2, t1+t2+t3)`` (rad) of the joint angles ``q`` (rad)."""
    a1 = float(q[0])
    a2 = a1 + float(q[1])
    return a1, a2, a2 + float(q[2])


def jacobian_rows(q: Vec, l: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """:func:`jacobian` as two rows of floats (for the float paths: the MCU's control law, the host)."""
    a1, a2, a3 = headings(q)
    c1, c2, c3 = math.cos(a1), math.cos(a2), math.cos(a3)
    s1, s2, s3 = math.sin(a1), math.sin(a2), math.sin(a3)
    # column j sums the headings distal of (and including) link j, from the tip inwards
    c23, s23 = c3 + c2, s3 + s2
    return ((l * (c23 + c1), l * c23, l * c3), (-l * (s23 + s1), -l * s23, -l * s3))


def jacobian(q: Vec, l: float) -> npt.NDArray[np.float64]:
    """Tip Jacobian d(x, y)/d(t1, t2, t3) (2x3, m/rad) at ``q`` (rad), links of length ``l`` (m).

    ``J = [[l(c1+c12+c123), l(c12+c123), l c123], [-l(s1+s12+s123), -l(s12+s123), -l s123]]``.
    """
    return np.array(jacobian_rows(q, l))


def fk_batch(q: npt.ArrayLike, l: float) -> npt.NDArray[np.float64]:
    """Tips (m) of many configurations: ``q`` has shape (..., 3) in rad; returns shape (..., 2)."""
    qa = np.asarray(q, dtype=float)
    a1 = qa[..., 0]
    a2 = a1 + qa[..., 1]
    a3 = a2 + qa[..., 2]
    x = l * (np.sin(a1) + np.sin(a2) + np.sin(a3))
    y = l * (np.cos(a1) + np.cos(a2) + np.cos(a3))
    return np.stack([x, y], axis=-1)


def jacobian_batch(q: npt.ArrayLike, l: float) -> npt.NDArray[np.float64]:
    """Tip Jacobians (m/rad) of many configurations: ``q`` has shape (..., 3) in rad; returns (..., 2, 3).

    The same sums as :func:`jacobian_rows` (from the tip inwards), element-wise over the batch.
    """
    qa = np.asarray(q, dtype=float)
    a1 = qa[..., 0]
    a2 = a1 + qa[..., 1]
    a3 = a2 + qa[..., 2]
    c1, c2, c3 = np.cos(a1), np.cos(a2), np.cos(a3)
    s1, s2, s3 = np.sin(a1), np.sin(a2), np.sin(a3)
    c23, s23 = c3 + c2, s3 + s2
    return np.stack(
        [np.stack([l * (c23 + c1), l * c23, l * c3], -1), np.stack([-l * (s23 + s1), -l * s23, -l * s3], -1)], -2
    )
