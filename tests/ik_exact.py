"""Exact reference for the IK tests (test-only): the nearest reachable point by a finite KKT enumeration.

It knows nothing of firmware_py (own FK, own enumeration). For a finger of three links of length l, angles
from +y (tip = l·(sin a1 + sin a2 + sin a3, cos a1 + cos a2 + cos a3), a1 = q1, a2 = q1 + q2,
a3 = q1 + q2 + q3), it computes

    min over q of |FK(q) - P|,  each joint q_j within its stops [lo_j, hi_j],

where an angle is admissible when some representative θ + 2πk lies in [lo_j, hi_j] (FK is 2π-periodic).
A joint that may not move is a joint with lo = hi = q_prev (``fix_joints``), so one enumeration answers
every subset of moving joints.

Why the enumeration is exact. Take, among the global minimisers, one with the most joints on a stop; the
others are interior (or have no stop), so f = |FK - P|² is stationary in each of them. d tip / d q_j is the
90° rotation of (tip - C_j), C_j the pivot of joint j (C1 = O, C2 = M1, C3 = M2), so stationarity in q_j
means C_j, tip and P are collinear, or tip = P. For each stationary set S (the other joints on a stop):

- |S| = 0: one point.
- |S| = 1, S = {j}: the tip on the circle about C_j through it, on the line C_j P: nearest and farthest.
- |S| = 2, S = {i < j}: from C_i a two-link arm, links a = C_j - C_i and b = tip - C_j (the joint between
  them, if any, is fixed). tip != P: C_i, C_j, tip, P on one line, each link forward or backward (4);
  tip = P: the two elbows of the two-link inverse kinematics.
- |S| = 3: tip != P: O, M1, M2, tip, P on one line, each link forward or backward (8); tip = P: the
  1-D family FK(q) = P.

Where a set of stationary points is a continuum, the value of f is constant on each of its connected
components, and a component that lies entirely inside the stops (else one of its points on a stop is a
minimiser with more joints on a stop, found under a smaller S) must be hit by a candidate:

- a link of zero length (b = 0: the arm folded onto C_j; a = 0: C_j on C_i, only q_i + q_j matters),
  P on a pivot, or the fold tip = C_i: the component winds once round the circle of one joint angle, so
  "that joint keeps its current value" (q_prev, admissible) hits it;
- the 1-D family: a component either winds round the q1 circle (then q1 = q_prev[0] and the two elbows
  hit it) or has a smallest and a largest q1; there the tangent has dq1 = 0, so M1, M2, tip are collinear:
  q3 = 0 (|P - M1| = 2l: q1 = ψ ± acos((|P|² - 3l²)/(2l|P|)), ψ the heading of P) or q3 = π (tip = M1 = P:
  q1 = ψ, any q2: q2 = q_prev[1]).

Every candidate is a configuration inside the stops whose distance is computed by FK, so the minimum over
the candidates is attained (an upper bound of the true minimum) and, by the above, not above it. Extra
candidates (the "keep" variants are added everywhere, with no degeneracy thresholds) never hurt.

``exact_reference`` builds on it the verdicts of solve: status, minimal number of moving joints and the
minimal patterns, the nearest distance and the fewest moving joints among nearest configurations.
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F = npt.NDArray[np.float64]
B = npt.NDArray[np.bool_]
TWO_PI = 2.0 * math.pi
PI = math.pi


def fk_points(q: F, l: F | float) -> tuple[F, F, F]:
    """Joint points M1, M2 and the tip (each (..., 2), m) of q (..., 3) rad; l broadcastable to q[..., 0]."""
    a1 = q[..., 0]
    a2 = a1 + q[..., 1]
    a3 = a2 + q[..., 2]
    m1 = np.stack([l * np.sin(a1), l * np.cos(a1)], axis=-1)
    m2 = m1 + np.stack([l * np.sin(a2), l * np.cos(a2)], axis=-1)
    return m1, m2, m2 + np.stack([l * np.sin(a3), l * np.cos(a3)], axis=-1)


def fk_tip(q: F, l: F | float) -> F:
    """Tips (m) of q (..., 3) rad."""
    return fk_points(q, l)[2]


def heading(v: F) -> F:
    """Heading of vectors v (..., 2) measured from +y towards +x (atan2(x, y); 0 for the zero vector)."""
    return np.arctan2(v[..., 0], v[..., 1])


def representative(theta: F, lo: F, hi: F) -> F:
    """A representative θ + 2πk inside [lo, hi] per element, NaN where there is none (the smallest >= lo)."""
    with np.errstate(invalid="ignore"):
        r = np.where(
            np.isfinite(lo),
            lo + np.mod(theta - lo, TWO_PI),
            np.where(np.isfinite(hi), hi - np.mod(hi - theta, TWO_PI), theta),
        )
        return np.where((r >= lo) & (r <= hi), r, np.nan)


def fix_joints(q_prev: F, lo: F, hi: F, moving: B | Sequence[int]) -> tuple[F, F]:
    """Stops (lo, hi) with every joint not in ``moving`` pinned at q_prev (lo = hi = q_prev).

    ``moving``: an (N, 3) boolean array, or a tuple of joint indices for every case.
    """
    if not isinstance(moving, np.ndarray):
        m = np.zeros(q_prev.shape, dtype=bool)
        m[:, list(moving)] = True
        moving = m
    return np.where(moving, lo, q_prev), np.where(moving, hi, q_prev)


def _two_link(qb: F, i: int, j: int, pts: tuple[F, F, F], target: F) -> Iterator[tuple[F | float, F | float]]:
    """(δ_i, δ_j) of the candidates with joints i < j stationary, from the base configuration qb."""
    origin = np.zeros_like(target)
    piv = (origin, pts[0], pts[1])
    ci, cj, tip = piv[i], piv[j], pts[2]
    va, vb = cj - ci, tip - cj
    a = np.hypot(va[:, 0], va[:, 1])
    b = np.hypot(vb[:, 0], vb[:, 1])
    h1, h2 = heading(va), heading(vb)
    rel = h2 - h1  # the current heading of link b relative to link a
    w = target - ci
    d = np.hypot(w[:, 0], w[:, 1])
    hw = heading(w)
    # tip != P: both links on the line C_i P, each forward or backward
    for al in (hw, hw + PI):
        for be in (hw, hw + PI):
            yield al - h1, be - al - rel
    # tip = P: the two elbows (clipped: beyond the annulus this is the stretched or folded arm)
    with np.errstate(invalid="ignore", divide="ignore"):
        cg = np.clip((d * d - a * a - b * b) / (2.0 * a * b), -1.0, 1.0)
    g = np.arccos(cg)
    for gam in (g, -g):
        al = hw - np.arctan2(b * np.sin(gam), a + b * np.cos(gam))
        yield al - h1, gam - rel
    # continua: P = C_i or the fold tip = C_i (q_i free), a = 0 (only q_i + q_j matters), b = 0 (q_j free)
    yield 0.0, -rel
    yield 0.0, PI - rel
    yield 0.0, hw - h2
    yield 0.0, hw + PI - h2
    yield hw - h1, 0.0
    yield hw + PI - h1, 0.0


def _three_link(qb: F, l: F, target: F) -> Iterator[F]:
    """Candidate configurations (absolute angles) with all three joints stationary."""
    hw = heading(target)
    r = np.hypot(target[:, 0], target[:, 1])
    cur1, cur2 = qb[:, 0], qb[:, 1]
    zero = np.zeros_like(hw)
    # tip != P: every link on the line O P (P = O: any line, here the current heading of link 1)
    for s1, s2, s3 in itertools.product((0.0, PI), repeat=3):
        yield np.stack([hw + s1, s2 - s1 + zero, s3 - s2 + zero], axis=1)
    for s2, s3 in itertools.product((0.0, PI), repeat=2):
        yield np.stack([cur1, s2 + zero, s3 - s2 + zero], axis=1)
    # tip = P: the 1-D family at q1 = q_prev[0] (components winding round q1), at the q1 extremes
    # (q3 = 0: ψ ± κ; q3 = π: ψ) and at ψ + π (spare), both elbows, and the fold keeping q2
    with np.errstate(invalid="ignore", divide="ignore"):
        kap = np.clip((r * r - 3.0 * l * l) / (2.0 * l * r), -1.0, 1.0)
    kappa = np.arccos(kap)
    for t1 in (cur1, hw + kappa, hw - kappa, hw, hw + PI):
        m1 = np.stack([l * np.sin(t1), l * np.cos(t1)], axis=1)
        w = target - m1
        dd2 = w[:, 0] ** 2 + w[:, 1] ** 2
        g3 = np.arccos(np.clip((dd2 - 2.0 * l * l) / (2.0 * l * l), -1.0, 1.0))
        hw1 = heading(w)
        for t3 in (g3, -g3):
            yield np.stack([t1, hw1 - t1 - 0.5 * t3, t3], axis=1)
        yield np.stack([t1, cur2, PI + zero], axis=1)


def _candidates(qb: F, stationary: tuple[int, ...], l: F, target: F) -> Iterator[F]:
    """Configurations (N, 3) whose stationary joints carry geometric angles (not yet representatives)."""
    k = len(stationary)
    if k == 0:
        yield qb
        return
    if k == 3:
        yield from _three_link(qb, l, target)
        return
    pts = fk_points(qb, l)
    if k == 1:
        j = stationary[0]
        c = np.zeros_like(target) if j == 0 else pts[j - 1]
        hv = heading(pts[2] - c)
        hw = heading(target - c)
        for delta in (0.0, hw - hv, hw + PI - hv):
            q = qb.copy()
            q[:, j] += delta
            yield q
        return
    i, j = stationary
    for di, dj in _two_link(qb, i, j, pts, target):
        q = qb.copy()
        q[:, i] += di
        q[:, j] += dj
        yield q


def nearest(l: F, q_prev: F, lo: F, hi: F, target: F) -> tuple[F, F]:
    """Exact min of |FK(q) - P| (m) over q within [lo, hi] (per joint, angles mod 2π), per case.

    Shapes: l (N,), q_prev/lo/hi (N, 3), target (N, 2); q_prev gives the "current" values used on continua
    (it must be admissible). Returns (distance (N,), an attaining configuration q (N, 3) inside the stops).
    """
    l = np.asarray(l, float)
    q_prev = np.asarray(q_prev, float)
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    target = np.asarray(target, float)
    n = len(l)
    best_d = np.full(n, np.inf)
    best_q = q_prev.copy()
    # per joint and case, which options exist: interior (a proper arc), the lower stop, the upper stop
    # (a zero-width arc, e.g. a joint that may not move, has only its lower stop)
    valid = {"S": lo < hi, "lo": np.isfinite(lo), "hi": np.isfinite(hi) & (hi != lo)}
    with np.errstate(invalid="ignore", divide="ignore"):
        for assign in itertools.product(("S", "lo", "hi"), repeat=3):
            rows = valid[assign[0]][:, 0] & valid[assign[1]][:, 1] & valid[assign[2]][:, 2]
            sel = np.flatnonzero(rows)
            if len(sel) == 0:
                continue
            qb = q_prev[sel]
            lo_s, hi_s = lo[sel], hi[sel]
            for j, a in enumerate(assign):
                if a != "S":
                    qb[:, j] = (lo_s if a == "lo" else hi_s)[:, j]
            stationary = tuple(j for j, a in enumerate(assign) if a == "S")
            l_s, t_s = l[sel], target[sel]
            d_s, q_s = best_d[sel], best_q[sel]
            for cand in _candidates(qb, stationary, l_s, t_s):
                q = cand.copy()
                for j in stationary:
                    q[:, j] = representative(cand[:, j], lo_s[:, j], hi_s[:, j])
                tip = fk_tip(q, l_s)
                d = np.hypot(tip[:, 0] - t_s[:, 0], tip[:, 1] - t_s[:, 1])
                better = d < d_s  # False for NaN (no admissible representative)
                d_s = np.where(better, d, d_s)
                q_s[better] = q[better]
            best_d[sel] = d_s
            best_q[sel] = q_s
    return best_d, best_q


def min_distance(l: F, q_prev: F, lo: F, hi: F, target: F, moving: B | Sequence[int]) -> tuple[F, F]:
    """Exact min of |FK(q) - P| over the ``moving`` joints within their stops, the others at q_prev."""
    flo, fhi = fix_joints(np.asarray(q_prev, float), np.asarray(lo, float), np.asarray(hi, float), moving)
    return nearest(l, q_prev, flo, fhi, target)


#: a deciding distance d with KNIFE^-1 < d / (tol·l) < KNIFE is a knife edge: the solver's tolerance test
#: and the reference's rounding may fall on either side (random targets essentially never land there)
KNIFE = 10.0
#: nearest configurations tie when their distances differ by at most TIE·l (solve's tie rule, §4.5)
TIE = 1e-12


@dataclass(frozen=True)
class ExactReference:
    """Exact verdicts for a batch of cases."""

    status: list[str]
    #: minimal number of moving joints for reachable cases (-1 otherwise)
    n_min: npt.NDArray[np.int64]
    #: per case, the subsets of moving joints of the minimal size that reach the target (reachable cases)
    minimal: list[set[tuple[int, ...]]]
    #: nearest distance within the stops over the free joints (m), and a configuration attaining it
    nearest: F
    nearest_q: F
    #: fewest moving joints among configurations within TIE·l of the nearest distance (non-ok cases)
    fewest: npt.NDArray[np.int64]
    #: cases on a knife edge of the tolerance test (status, minimal size or nearest tie undecidable)
    ambiguous: B


def exact_reference(l: F, q_prev: F, lo: F, hi: F, blocked: B, target: F, tol: float = 1e-9) -> ExactReference:
    """Status, minimal moving joints, minimal patterns and nearest distance of every case, exactly."""
    l = np.asarray(l, float)
    n = len(l)
    eps = tol * l
    free = ~np.asarray(blocked, bool)
    r = np.hypot(target[:, 0], target[:, 1])
    near, near_q = min_distance(l, q_prev, lo, hi, target, free)
    inf3 = np.full((n, 3), np.inf)
    near_ns, _ = min_distance(l, q_prev, -inf3, inf3, target, free)  # stops ignored
    # every subset of the free joints: rows (case, subset), one enumeration for all
    rows: list[tuple[int, tuple[int, ...]]] = []
    for i in range(n):
        fs = [j for j in range(3) if free[i, j]]
        for size in range(len(fs) + 1):
            rows.extend((i, sub) for sub in itertools.combinations(fs, size))
    idx = np.array([i for i, _ in rows], dtype=np.int64)
    mv = np.zeros((len(rows), 3), dtype=bool)
    for k, (_, sub) in enumerate(rows):
        mv[k, list(sub)] = True
    d_sub, _ = min_distance(l[idx], q_prev[idx], lo[idx], hi[idx], target[idx], mv)
    by_case: list[list[tuple[tuple[int, ...], float]]] = [[] for _ in range(n)]
    for (i, sub), d in zip(rows, d_sub, strict=True):
        by_case[i].append((sub, float(d)))
    status: list[str] = []
    n_min = np.full(n, -1, dtype=np.int64)
    fewest = np.full(n, -1, dtype=np.int64)
    minimal: list[set[tuple[int, ...]]] = [set() for _ in range(n)]
    amb = np.zeros(n, dtype=bool)

    def knife(d: float, e: float) -> bool:
        return e / KNIFE < d < KNIFE * e

    for i in range(n):
        e = float(eps[i])
        if r[i] > 3.0 * l[i] + e:
            status.append("unreachable_workspace")
            amb[i] = abs(r[i] - 3.0 * l[i]) < KNIFE * e
        elif near_ns[i] > e:
            status.append("impossible_blocking")
            amb[i] = knife(float(near_ns[i]), e)
        elif near[i] > e:
            status.append("joint_limits")
            amb[i] = knife(float(near[i]), e)
        else:
            status.append("ok")
            amb[i] = knife(float(near[i]), e)
        if status[i] == "ok":
            reach = [(sub, d) for sub, d in by_case[i] if d <= e]
            k = min(len(sub) for sub, _ in reach)
            n_min[i] = k
            minimal[i] = {sub for sub, d in reach if len(sub) == k}
            amb[i] |= any(knife(d, e) for sub, d in by_case[i] if len(sub) <= k)
        else:
            tie = TIE * float(l[i])
            fewest[i] = min(len(sub) for sub, d in by_case[i] if d <= near[i] + tie)
            amb[i] |= any(near[i] + tie / KNIFE < d < near[i] + KNIFE * tie for _, d in by_case[i])
    return ExactReference(
        status=status, n_min=n_min, minimal=minimal, nearest=near, nearest_q=near_q, fewest=fewest, ambiguous=amb
    )
