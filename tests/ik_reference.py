"""Brute-force numerical IK search for the tests only: dense grid + local refinement per subset of joints.

It knows nothing of the closed forms of firmware_py.kinematics: it minimises |FK(q) - P| (m) over the
joints allowed to move (the others fixed at q_prev), within the stops, by a dense grid followed by a
bounded local refinement. ``batch_min_distance`` is vectorised across many cases (numpy projected
Levenberg-Marquardt).

A search can miss the optimum (issue 13: case 3113 on a fresh machine), so it is only ever compared
one-sidedly: what it finds is attained inside the stops and so is never below the true minimum. The
solver is held to the exact reference of tests/ik_exact.py; this search validates that reference
(tests/test_ik_exact.py).
"""

# ruff: noqa: E741  (l is the paper's link length, kept as the public parameter name)

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

F = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
#: grid points per moving joint, by number of moving joints
GRID = {1: 1441, 2: 91, 3: 25}
#: local refinements per case (best grid points), by number of moving joints
STARTS = {1: 4, 2: 10, 3: 14}
#: iterations from every start, then the number of best starts per case refined to the end
FIRST_ITERS = 12
KEEP = 3


def fk_tip(q: F, l: F | float) -> F:
    """Tips (m), q (..., 3) rad, l broadcastable to q[..., 0]."""
    a1 = q[..., 0]
    a2 = a1 + q[..., 1]
    a3 = a2 + q[..., 2]
    return np.stack([l * (np.sin(a1) + np.sin(a2) + np.sin(a3)), l * (np.cos(a1) + np.cos(a2) + np.cos(a3))], axis=-1)


def tip_columns(q: F, l: F | float, joints: Sequence[int]) -> F:
    """d tip / d q_j for the given joints, shape (..., 2, k), analytic (angles from +y)."""
    a1 = q[..., 0]
    a2 = a1 + q[..., 1]
    a3 = a2 + q[..., 2]
    cs = [np.cos(a1), np.cos(a2), np.cos(a3)]
    ss = [np.sin(a1), np.sin(a2), np.sin(a3)]
    cols = []
    for j in joints:
        cx = l * sum(cs[k] for k in range(j, 3))
        cy = -l * sum(ss[k] for k in range(j, 3))
        cols.append(np.stack([cx, cy], axis=-1))
    return np.stack(cols, axis=-1)


def _grid_window(prev: F, lo: F, hi: F) -> tuple[F, F]:
    """Per case a search interval of at most 2π inside the stops (angles are 2π-periodic in FK)."""
    a = np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi - TWO_PI, prev - math.pi))
    b = np.where(np.isfinite(hi), hi, a + TWO_PI)
    wide = b - a > TWO_PI
    start = np.where(wide, np.clip(prev - math.pi, a, b - TWO_PI), a)
    end = np.where(wide, start + TWO_PI, b)
    return start, end


def batch_min_distance(l: F, q_prev: F, lo: F, hi: F, target: F, joints: Sequence[int], iters: int = 60) -> tuple[F, F]:
    """Minimum of |FK(q) - P| (m) over ``joints`` within [lo, hi], others at q_prev; per case.

    Shapes: l (N,), q_prev/lo/hi (N, 3), target (N, 2). Returns (distance (N,), q (N, 3)).
    """
    n = len(l)
    joints = tuple(joints)
    if not joints:
        return np.linalg.norm(fk_tip(q_prev, l) - target, axis=1), q_prev.copy()
    k = len(joints)
    m = STARTS[k]
    starts = np.empty((n, m, 3))
    chunk = max(1, 2_000_000 // GRID[k] ** k)
    for s in range(0, n, chunk):
        sl = slice(s, min(n, s + chunk))
        starts[sl] = _grid_starts(l[sl], q_prev[sl], lo[sl], hi[sl], target[sl], joints)
    # two stages: a few iterations from every start, then the best KEEP starts per case to convergence
    for stage_m, stage_iters in ((m, FIRST_ITERS), (min(KEEP, m), iters)):
        starts = starts[:, :stage_m]
        x = starts.reshape(n * stage_m, 3)
        lv = np.repeat(l, stage_m)
        pv = np.repeat(target, stage_m, axis=0)
        lov = np.repeat(lo, stage_m, axis=0)[:, joints]
        hiv = np.repeat(hi, stage_m, axis=0)[:, joints]
        x = _refine(x, lv, pv, lov, hiv, joints, stage_iters)
        d = np.linalg.norm(fk_tip(x, lv) - pv, axis=1).reshape(n, stage_m)
        order = np.argsort(d, axis=1)
        starts = np.take_along_axis(x.reshape(n, stage_m, 3), order[:, :, None], axis=1)
        d = np.take_along_axis(d, order, axis=1)
    return d[:, 0], starts[:, 0]


def _grid_starts(l: F, q_prev: F, lo: F, hi: F, target: F, joints: tuple[int, ...]) -> F:
    """The best grid-local minima of |FK - P| per case, shape (n, STARTS, 3)."""
    n = len(l)
    k = len(joints)
    g = GRID[k]
    # per-joint grid values (n, G); a fixed joint is a 1-point axis at q_prev
    axes: list[F] = []
    for j in range(3):
        if j in joints:
            a, b = _grid_window(q_prev[:, j], lo[:, j], hi[:, j])
            axes.append(a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, g)[None, :])
        else:
            axes.append(q_prev[:, j : j + 1])
    # tip as a complex number x + iy = i·l·e^{-i t1}(1 + e^{-i t2}(1 + e^{-i t3})): no trig on the grid
    e = [np.exp(-1j * ax) for ax in axes]
    z = (
        1j
        * l[:, None, None, None]
        * e[0][:, :, None, None]
        * (1.0 + e[1][:, None, :, None] * (1.0 + e[2][:, None, None, :]))
    )
    dist = np.abs(z - (target[:, 0] + 1j * target[:, 1])[:, None, None, None])  # (n, G1, G2, G3)
    # starts: the best grid-local minima (a point no larger than its grid neighbours)
    locmin = np.ones(dist.shape, dtype=bool)
    for ax in (1, 2, 3):
        if dist.shape[ax] == 1:
            continue
        d0 = np.moveaxis(dist, ax, -1)
        lm = np.moveaxis(locmin, ax, -1)
        lm[..., 1:] &= d0[..., 1:] < d0[..., :-1]  # strict on one side: one start per plateau
        lm[..., :-1] &= d0[..., :-1] <= d0[..., 1:]
    flat = np.where(locmin, dist, np.inf).reshape(n, -1)
    m = min(STARTS[k], flat.shape[1])
    best = np.argpartition(flat, m - 1, axis=1)[:, :m]
    idx = np.unravel_index(best, dist.shape[1:])
    x = np.empty((n, m, 3))
    for j in range(3):
        x[:, :, j] = np.take_along_axis(axes[j], idx[j], axis=1)
    return x


def _second(q: F, rs: F, joints: tuple[int, ...]) -> F:
    """r·d2(tip/l)/dq_a dq_b for the moving joints, shape (n, k, k)."""
    a1 = q[:, 0]
    a2 = a1 + q[:, 1]
    a3 = a2 + q[:, 2]
    # r · e(a_m) for each link m
    re = [rs[:, 0] * np.sin(a) + rs[:, 1] * np.cos(a) for a in (a1, a2, a3)]
    k = len(joints)
    out = np.empty((len(q), k, k))
    for u, ja in enumerate(joints):
        for v, jb in enumerate(joints):
            out[:, u, v] = -sum(re[m] for m in range(max(ja, jb), 3))
    return out


def _refine(x: F, l: F, p: F, lo: F, hi: F, joints: tuple[int, ...], iters: int) -> F:
    """Vectorised projected damped Newton (LM style) on 0.5|FK - P|^2 in a box (active set)."""
    k = len(joints)
    jx = list(joints)
    lam = np.full(len(x), 1e-3)
    r = fk_tip(x, l) - p
    f = 0.5 * np.einsum("ij,ij->i", r, r)
    eye = np.eye(k)
    for _ in range(iters):
        jac = tip_columns(x, l, joints) / l[:, None, None]  # scaled so that the damping is unit-free
        rs = r / l[:, None]
        grad = np.einsum("nik,ni->nk", jac, rs)
        xs = x[:, jx]
        at_lo = (xs <= lo) & (grad > 0)
        at_hi = (xs >= hi) & (grad < 0)
        fixed = at_lo | at_hi
        # Newton Hessian of 0.5|r|^2: J^T J + sum_i r_i d2r_i,
        # with d2 tip/dt_a dt_b = -sum_{m >= max(a,b)} l e(a_m)
        h = np.einsum("nik,nim->nkm", jac, jac) + lam[:, None, None] * eye
        h += _second(x, rs, joints)
        free = ~fixed
        h = h * (free[:, :, None] & free[:, None, :]) + eye * fixed[:, :, None]
        grad = np.where(fixed, 0.0, grad)
        try:
            step = -np.linalg.solve(h, grad[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # an exactly singular damped Hessian (symmetric edge cases)
            step = -np.einsum("nkm,nm->nk", np.linalg.pinv(h), grad)
        xn = x.copy()
        xn[:, jx] = np.clip(xs + step, lo, hi)
        rn = fk_tip(xn, l) - p
        fn = 0.5 * np.einsum("ij,ij->i", rn, rn)
        better = fn < f
        x = np.where(better[:, None], xn, x)
        r = np.where(better[:, None], rn, r)
        f = np.where(better, fn, f)
        lam = np.where(better, np.maximum(lam * 0.3, 1e-12), np.minimum(lam * 10.0, 1e8))
    return x
