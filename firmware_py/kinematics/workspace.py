"""Workspace analysis (paper §1): the set the tip can still reach for a finger state, mask and stops (m, rad).

Vectorised over a grid of points with numpy. The sets are those of docs/explanation/algorithm.md, "What each
motion pattern can reach": a point, circles (one free joint), the 011 disk, the 101/110 annuli and the 3l
disk; with stops, the exact image of the box (pairs: both elbows with the representative test; three
joints: the candidate set of "Joint stops and angle representatives").
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from .geometry import PI, TWO_PI, Vec, fk

F = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]

#: the 8 blocking statuses in the paper's letters (A = active/free, B = blocked), joint 1 first
MASKS: tuple[str, ...] = ("AAA", "AAB", "ABA", "BAA", "ABB", "BAB", "BBA", "BBB")


def mask_blocked(mask: str) -> tuple[bool, bool, bool]:
    """'ABA' -> (False, True, False)."""
    if len(mask) != 3 or set(mask) - {"A", "B"}:
        raise ValueError(f"workspace: a mask is 3 letters A (free) / B (blocked), got {mask!r}")
    return (mask[0] == "B", mask[1] == "B", mask[2] == "B")


def _stops(limits: Sequence[Sequence[float | None] | None] | None) -> tuple[list[float], list[float]]:
    lo = [-math.inf] * 3
    hi = [math.inf] * 3
    if limits is not None:
        for j, pair in enumerate(limits):
            if pair is not None:
                lo[j] = -math.inf if pair[0] is None else float(pair[0])
                hi[j] = math.inf if pair[1] is None else float(pair[1])
    return lo, hi


def _bounded(lo: float, hi: float) -> bool:
    """Whether stops [lo, hi] exclude some angles (both finite and narrower than 2π)."""
    return math.isfinite(lo) and math.isfinite(hi) and hi - lo < TWO_PI


def _admissible(theta: F, lo: float, hi: float, atol: float) -> B:
    """Whether some representative θ + 2πn lies in [lo - atol, hi + atol]."""
    if not _bounded(lo, hi):
        return np.ones(np.shape(theta), dtype=bool)
    return np.mod(theta - (lo - atol), TWO_PI) <= (hi - lo) + 2.0 * atol


def _pair_mask(
    px: F, py: F, qb: Sequence[float], i: int, j: int, l: float, lo: list[float], hi: list[float], eps: float
) -> B:
    """Points reached by joints i < j from the base configuration qb (others fixed), within the stops."""
    m1, m2, m3 = fk(qb, l)
    piv = ((0.0, 0.0), m1, m2)
    bx, by = piv[i]
    cx, cy = piv[j]
    v1x, v1y = cx - bx, cy - by
    v2x, v2y = m3[0] - cx, m3[1] - cy
    a = math.hypot(v1x, v1y)
    b = math.hypot(v2x, v2y)
    dx = px - bx
    dy = py - by
    d = np.hypot(dx, dy)
    inside = (d <= a + b + eps) & (d >= abs(a - b) - eps)
    if a == 0.0 or b == 0.0:
        return inside & False  # a circle (measure zero on a grid)
    free_i = not _bounded(lo[i], hi[i])
    free_j = not _bounded(lo[j], hi[j])
    if free_i and free_j:
        return inside
    h1 = math.atan2(v1x, v1y)
    h2 = math.atan2(v2x, v2y)
    sel = np.flatnonzero(inside)  # work only on the points inside the annulus
    ds = d.ravel()[sel]
    g = np.arccos(np.clip((ds * ds - (a * a + b * b)) * (1.0 / (2.0 * a * b)), -1.0, 1.0))
    hd = np.arctan2(dx.ravel()[sel], dy.ravel()[sel]) if not free_i else None
    hit = np.zeros(len(sel), dtype=bool)
    atol = 1e-9
    # the offset of joint i for the '+' elbow; the '-' elbow has the opposite one (sin γ changes sign)
    delta = np.arctan2(b * np.sin(g), a + b * np.cos(g)) if hd is not None else None
    for sign in (1.0, -1.0):
        okm = _admissible(sign * g + (qb[j] - (h2 - h1)), lo[j], hi[j], atol) if not free_j else np.ones(len(sel), bool)
        if hd is not None and delta is not None:
            okm &= _admissible(hd - sign * delta + (qb[i] - h1), lo[i], hi[i], atol)
        hit |= okm
    out = np.zeros(np.shape(px), dtype=bool)
    out.ravel()[sel[hit]] = True
    return out


def reachable_mask(
    q: Vec,
    l: float,
    blocked: Sequence[bool],
    px: npt.ArrayLike,
    py: npt.ArrayLike,
    *,
    limits: Sequence[Sequence[float | None] | None] | None = None,
    tol: float = 1e-9,
) -> B:
    """Whether each point (px, py) (m) is reachable exactly by the free joints within the stops.

    One free joint (a circle) or none (a point) give an all-False mask on a generic grid (measure zero):
    draw those with :func:`single_joint_curve`.
    """
    x = np.asarray(px, dtype=float)
    y = np.asarray(py, dtype=float)
    qq = [float(v) for v in q]
    lo, hi = _stops(limits)
    eps = tol * l
    free = tuple(j for j in range(3) if not blocked[j])
    if len(free) <= 1:
        return np.zeros(np.broadcast(x, y).shape, dtype=bool)
    if len(free) == 2:
        return _pair_mask(x, y, qq, free[0], free[1], l, lo, hi, eps)
    r = np.hypot(x, y)
    disk = r <= 3.0 * l + eps
    if not any(_bounded(lo[j], hi[j]) for j in range(3)):
        return disk
    # three joints within stops: the candidate set (algorithm.md, "Joint stops and angle representatives"),
    # evaluated only where still undecided
    out = np.zeros(x.shape, dtype=bool)
    idx = np.flatnonzero(disk.ravel())
    if _bounded(lo[0], hi[0]):
        # necessary: the t1 arc where |P - M1(t1)| <= 2l (centre hd(P), half-width acos(κ/|P|)) meets the stops
        xr = x.ravel()[idx]
        yr = y.ravel()[idx]
        rr = np.hypot(xr, yr)
        with np.errstate(divide="ignore", invalid="ignore"):
            half = np.arccos(np.clip((rr * rr - 3.0 * l * l) / (2.0 * l * rr), -1.0, 1.0))
        mid = 0.5 * (lo[0] + hi[0])
        gap = np.abs(np.mod(np.arctan2(xr, yr) - mid + PI, TWO_PI) - PI)
        idx = idx[(gap <= half + 0.5 * (hi[0] - lo[0]) + 1e-9) | (rr == 0.0)]
    xs = x.ravel()[idx]
    ys = y.ravel()[idx]
    found = np.zeros(len(idx), dtype=bool)

    others = ((1, 2), (0, 2), (0, 1))
    # t1 = t1_prev (011 with stops) is needed only when t1 is unbounded: with t1 stops every admissible
    # interval of the family has an endpoint among the other candidates (algorithm.md, the same section)
    bases: list[tuple[list[float], tuple[int, int]]] = [] if _bounded(lo[0], hi[0]) else [(list(qq), (1, 2))]
    for j in range(3):
        for s in (lo[j], hi[j]):
            if math.isfinite(s):
                qb = list(qq)
                qb[j] = s
                bases.append((qb, others[j]))
    for qb, (i, k) in bases:
        rest = ~found
        if not rest.any():
            break
        sub = _pair_mask(xs[rest], ys[rest], qb, i, k, l, lo, hi, eps)
        found[np.flatnonzero(rest)[sub]] = True
    # the ends of the t1 arc (|P - M1(t1)| = 2l): the finger stretched from M1, t3 = 0
    rest = np.flatnonzero(~found)
    if len(rest):
        xr, yr = xs[rest], ys[rest]
        rr = np.hypot(xr, yr)
        with np.errstate(divide="ignore", invalid="ignore"):
            kap = np.clip((rr * rr - 3.0 * l * l) / (2.0 * l * rr), -1.0, 1.0)
        psi = np.arctan2(xr, yr)
        ac = np.arccos(kap)
        ok3 = bool(_admissible(np.zeros(1), lo[2], hi[2], 1e-9)[0])
        for t1 in (psi + ac, psi - ac):
            t2 = np.arctan2(xr - l * np.sin(t1), yr - l * np.cos(t1)) - t1
            m = _admissible(t1, lo[0], hi[0], 1e-9) & _admissible(t2, lo[1], hi[1], 1e-9)
            m &= (kap > -1.0) & ok3
            found[rest[m]] = True
    out.ravel()[idx[found]] = True
    return out


def grid(l: float, n: int = 400, margin: float = 1.05) -> tuple[F, F, float]:
    """Square n x n grid of cell centres covering the 3l disk (m); returns X, Y and the cell area (m²)."""
    half = 3.0 * l * margin
    step = 2.0 * half / n
    c = -half + step * (np.arange(n) + 0.5)
    xg, yg = np.meshgrid(c, c)
    return xg, yg, step * step


def reachable_area(
    q: Vec,
    l: float,
    blocked: Sequence[bool],
    *,
    limits: Sequence[Sequence[float | None] | None] | None = None,
    n: int = 400,
) -> float:
    """Area (m²) of the reachable set, by counting grid cells (n x n over the 3l disk)."""
    xg, yg, cell = grid(l, n)
    return float(reachable_mask(q, l, blocked, xg, yg, limits=limits).sum() * cell)


def single_joint_curve(
    q: Vec,
    l: float,
    joint: int,
    *,
    limits: Sequence[Sequence[float | None] | None] | None = None,
    n: int = 721,
) -> F:
    """Tip positions (n, 2) (m) swept by one joint alone within its stops (a circle or arc:
    algorithm.md, "What each motion pattern can reach")."""
    lo, hi = _stops(limits)
    p = float(q[joint])
    a = lo[joint] if math.isfinite(lo[joint]) else p - PI
    b = hi[joint] if math.isfinite(hi[joint]) else a + TWO_PI
    b = min(b, a + TWO_PI)
    qs = np.repeat(np.array([[float(v) for v in q]]), n, axis=0)
    qs[:, joint] = np.linspace(a, b, n)
    a1 = qs[:, 0]
    a2 = a1 + qs[:, 1]
    a3 = a2 + qs[:, 2]
    return np.stack([l * (np.sin(a1) + np.sin(a2) + np.sin(a3)), l * (np.cos(a1) + np.cos(a2) + np.cos(a3))], axis=1)
