"""Brute-force numerical IK reference for the tests only: dense grid + local refinement per subset of joints.

It knows nothing of the closed forms of firmware_py.kinematics: it minimises |FK(q) - P| (m) over the
joints allowed to move (the others fixed at q_prev), within the stops, by a dense grid followed by a
bounded local refinement. ``batch_min_distance`` is vectorised across many cases (numpy projected
Levenberg-Marquardt); ``case_min_distance`` refines one case with scipy's L-BFGS-B (for the edge tables).
"""

# ruff: noqa: E741  (l is the paper's link length, kept as the public parameter name)

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize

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


def case_min_distance(
    l: float,
    q_prev: Sequence[float],
    lo: Sequence[float],
    hi: Sequence[float],
    target: Sequence[float],
    joints: Sequence[int],
) -> tuple[float, F]:
    """One case: dense grid (numpy) then scipy L-BFGS-B from the best grid points; (distance m, q)."""
    d0, q0 = batch_min_distance(
        np.array([l], float),
        np.array([q_prev], float),
        np.array([lo], float),
        np.array([hi], float),
        np.array([target], float),
        joints,
    )
    joints = tuple(joints)
    if not joints:
        return float(d0[0]), q0[0]
    qp = np.array(q_prev, float)
    tp = np.array(target, float)

    def fun(x: F) -> float:
        q = qp.copy()
        q[list(joints)] = x
        return float(np.sum((fk_tip(q, l) - tp) ** 2)) / l**2

    bounds = [
        (None if not math.isfinite(lo[j]) else lo[j], None if not math.isfinite(hi[j]) else hi[j]) for j in joints
    ]
    res = minimize(fun, q0[0][list(joints)], method="L-BFGS-B", bounds=bounds, options={"ftol": 1e-30, "gtol": 1e-14})
    q = qp.copy()
    q[list(joints)] = res.x
    d = float(np.linalg.norm(fk_tip(q, l) - tp))
    if d < d0[0]:
        return d, q
    return float(d0[0]), q0[0]


@dataclass(frozen=True)
class Reference:
    """Reference verdicts for a batch of cases."""

    status: list[str]
    #: minimal number of moving joints for reachable cases (-1 otherwise)
    n_min: npt.NDArray[np.int64]
    #: nearest distance within the stops over the free joints (m)
    nearest: F
    #: per case, the subsets of moving joints of the minimal size that reach the target
    minimal: list[set[tuple[int, ...]]]
    #: cases a numerical reference cannot decide (a deciding distance within 10x of tol·l)
    ambiguous: npt.NDArray[np.bool_]


def reference_batch(
    l: F, q_prev: F, lo: F, hi: F, blocked: npt.NDArray[np.bool_], target: F, tol: float = 1e-9
) -> Reference:
    """Status, minimal number of moving joints and nearest distance for every case, by brute force.

    A distance is "reaching" when <= tol·l; cases whose deciding distance is within a factor 10 of the
    threshold (tol·l/10 < d < 10·tol·l) are flagged ambiguous (a numerical reference cannot decide them).
    """
    n = len(l)
    eps = tol * l
    free_sets = [tuple(j for j in range(3) if not blocked[i, j]) for i in range(n)]
    r = np.hypot(target[:, 0], target[:, 1])
    inf3 = np.full((n, 3), np.inf)
    # nearest over the whole free set, with stops and (where it can change the verdict) without
    near = np.empty(n)
    near_ns = np.full(n, np.inf)
    for fs in set(free_sets):
        idx = np.array([i for i in range(n) if free_sets[i] == fs])
        near[idx] = batch_min_distance(l[idx], q_prev[idx], lo[idx], hi[idx], target[idx], fs)[0]
        has_stop = np.isfinite(lo[idx][:, list(fs)]).any(axis=1) | np.isfinite(hi[idx][:, list(fs)]).any(axis=1)
        need = idx[(near[idx] > eps[idx] / 10) & (r[idx] <= 3 * l[idx] + eps[idx] * 10) & has_stop]
        near_ns[idx] = near[idx]
        if len(need):
            near_ns[need] = batch_min_distance(l[need], q_prev[need], -inf3[need], inf3[need], target[need], fs)[0]
    # minimal size of a reaching subset of moving joints, size by size, for the reachable cases only
    n_min = np.full(n, -1, dtype=np.int64)
    amb = np.zeros(n, dtype=bool)
    todo = near <= eps * 10
    minimal: list[set[tuple[int, ...]]] = [set() for _ in range(n)]
    for size in range(0, 4):
        best = np.full(n, np.inf)
        for sub in itertools.combinations(range(3), size):
            idx = np.array([i for i in range(n) if todo[i] and set(sub) <= set(free_sets[i])], dtype=np.int64)
            if len(idx) == 0:
                continue
            whole = np.array([free_sets[i] == sub for i in idx], dtype=bool)
            d = np.empty(len(idx))
            d[whole] = near[idx[whole]]
            part = idx[~whole]
            if len(part):
                d[~whole] = batch_min_distance(l[part], q_prev[part], lo[part], hi[part], target[part], sub)[0]
            best[idx] = np.minimum(best[idx], d)
            for i, di in zip(idx, d, strict=True):
                if di <= eps[i]:
                    minimal[i].add(sub)
                elif di < 10 * eps[i]:
                    amb[i] = True
        amb |= todo & (eps / 10 < best) & (best < 10 * eps)
        hit = todo & (best <= eps)
        n_min[hit] = size
        todo &= ~hit
    status = []
    for i in range(n):
        if r[i] > 3 * l[i] + eps[i]:
            status.append("unreachable_workspace")
            amb[i] |= abs(r[i] - 3 * l[i]) < 10 * eps[i]
        elif near_ns[i] > eps[i]:
            status.append("impossible_blocking")
            amb[i] |= near_ns[i] < 10 * eps[i]
        elif near[i] > eps[i]:
            status.append("joint_limits")
            amb[i] |= near[i] < 10 * eps[i]
        else:
            status.append("ok")
            amb[i] |= near[i] > eps[i] / 10
    return Reference(status=status, n_min=n_min, nearest=near, minimal=minimal, ambiguous=amb)
