"""Link collisions: every link of every finger as a capsule against the object (a disc) and against the
other fingers' links, once per tick (compiled with numba, about a microsecond for three fingers).

Each link is the segment between two joint points (O-M1, M1-M2, M2-M3, world frame) thickened by the
link radius ρ (``CollisionParams.link_radius_m``). Depths (m, > 0 = penetration):

- link 1 or 2 against the disc (centre c, radius R): ``R + ρ - dist(link, c)``;
- link 3 against the disc while its tip touches it (``|tip - c| <= R + ρ``): the tip is the contact, so only
  the part of the link deeper in the disc than its tip counts: ``|tip - c| - dist(link, c)`` (0 when the
  link comes in from outside, whatever ρ: a capsule along an inward link is no deeper than its tip's end);
  with the tip away from the disc, as links 1 and 2;
- link a of finger i against link b of finger j != i: ``2ρ - dist(link a, link b)``.

The IK's clearance (``firmware_py.kinematics.obstacles``) is -depth, except for the touching last link (there M2's
height above the tangent, of the same sign). A box
object is not checked against the links (only the fingers against each other).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit

__all__ = ["link_depths"]


def _jit(fn: Callable[..., Any]) -> Any:
    """``njit(cache=True)``, or plain ``njit`` where numba finds no writable cache folder."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:
        return njit(fn)


@_jit
def _pseg(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:  # pragma: no cover
    dx = bx - ax
    dy = by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0.0 else ((px - ax) * dx + (py - ay) * dy) / den
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


@_jit
def _segseg(ax: float, ay: float, bx: float, by: float,
            cx: float, cy: float, dx: float, dy: float) -> float:  # pragma: no cover
    ex = bx - ax
    ey = by - ay
    fx = dx - cx
    fy = dy - cy
    r1 = ex * (cy - ay) - ey * (cx - ax)
    r2 = ex * (dy - ay) - ey * (dx - ax)
    r3 = fx * (ay - cy) - fy * (ax - cx)
    r4 = fx * (by - cy) - fy * (bx - cx)
    if r1 * r2 < 0.0 and r3 * r4 < 0.0:
        return 0.0
    return min(min(_pseg(ax, ay, cx, cy, dx, dy), _pseg(bx, by, cx, cy, dx, dy)),
               min(_pseg(cx, cy, ax, ay, bx, by), _pseg(dx, dy, ax, ay, bx, by)))


@_jit
def link_depths(q: np.ndarray, base_pos: np.ndarray, base_R: np.ndarray, link_m: float, disc: bool,
                cx: float, cy: float, radius: float, rho: float, pts: np.ndarray,
                out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Depths of every link (module doc) into ``out`` (n, 3, n + 1): column 0 the object, column 1 + j the
    deepest of finger j's links (``-inf`` on the diagonal and without a disc). ``q`` (n, 3) rad,
    ``base_pos`` (n, 2) m, ``base_R`` (n, 2, 2) the bases' rotations (world = pos + R local); ``pts``
    (n, 4, 2) receives the joint points O, M1, M2, M3 in the world."""
    n = q.shape[0]
    for i in range(n):
        a = 0.0
        x = 0.0
        y = 0.0
        pts[i, 0, 0] = base_pos[i, 0]
        pts[i, 0, 1] = base_pos[i, 1]
        for k in range(3):
            a += q[i, k]
            x += link_m * math.sin(a)
            y += link_m * math.cos(a)
            pts[i, k + 1, 0] = base_pos[i, 0] + base_R[i, 0, 0] * x + base_R[i, 0, 1] * y
            pts[i, k + 1, 1] = base_pos[i, 1] + base_R[i, 1, 0] * x + base_R[i, 1, 1] * y
    for i in range(n):
        tip_c = math.hypot(pts[i, 3, 0] - cx, pts[i, 3, 1] - cy)
        for k in range(3):
            d = -math.inf
            if disc:
                dist = _pseg(cx, cy, pts[i, k, 0], pts[i, k, 1], pts[i, k + 1, 0], pts[i, k + 1, 1])
                d = tip_c - dist if k == 2 and tip_c <= radius + rho else radius + rho - dist
            out[i, k, 0] = d
            for j in range(n):
                if j == i:
                    out[i, k, 1 + j] = -math.inf
                    continue
                best = -math.inf
                for m in range(3):
                    s = _segseg(pts[i, k, 0], pts[i, k, 1], pts[i, k + 1, 0], pts[i, k + 1, 1],
                                pts[j, m, 0], pts[j, m, 1], pts[j, m + 1, 0], pts[j, m + 1, 1])
                    if 2.0 * rho - s > best:
                        best = 2.0 * rho - s
                out[i, k, 1 + j] = best
