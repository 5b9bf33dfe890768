"""The paper's inverse kinematics with blocked joints and stops, pure and fast.

The algorithm: docs/explanation/algorithm.md, "Inverse kinematics with blocked joints".

Lengths in m, angles in rad (from +y towards +x). ``solve`` never raises for an unreachable target: the
result says why (``status``) and carries the nearest reachable configuration (algorithm.md, "Status, and
the nearest reachable point"). It raises ``ValueError`` only for malformed input (non-finite numbers,
``l <= 0``, a stop pair with lo > hi, a free joint outside its stops, an unknown tie-break).
"""

# ruff: noqa: E741  (l is the paper's link length, kept as the public parameter name)

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .geometry import PI, TWO_PI, Point, Vec, fk, wrap
from .obstacles import Obstacles, clearance_batch, link_gaps

__all__ = [
    "PATTERN_ORDER",
    "STATUSES",
    "IKResult",
    "family_refiner",
    "reachable_ignoring_stops",
    "solve",
]

atan2 = math.atan2
sin = math.sin
cos = math.cos
hypot = math.hypot
sqrt = math.sqrt
INF = math.inf

#: the statuses, in the priority order of D7 (``ok`` last)
STATUSES = ("unreachable_workspace", "impossible_blocking", "joint_limits", "ok")
#: the paper's order of the patterns (distal joints first); tuples of 0-based joint indices
PATTERN_ORDER: tuple[tuple[int, ...], ...] = ((2,), (1,), (0,), (1, 2), (0, 2), (0, 1), (0, 1, 2))
_BY_SIZE: dict[int, tuple[tuple[int, ...], ...]] = {
    k: tuple(s for s in PATTERN_ORDER if len(s) == k) for k in (1, 2, 3)
}
#: a joint "moves" iff |dq| exceeds this (rad): algorithm.md, "Minimal joint motion"
MOVE_EPS_RAD = 1e-12
#: samples of t1 per elbow for the 3-joint family (algorithm.md, "Minimal joint motion", item 4)
FAMILY_SAMPLES = 1441
#: bracket width (rad) at which the golden-section refinement of t1 stops (ΣΔθ² is then within ~1e-16)
GOLDEN_XTOL_RAD = 1e-7
#: iterations of the golden section at most (the interval shrinks by 0.618 each: far below any tolerance)
GOLDEN_MAX_ITERS = 200
#: an angle beyond this (rad) is reduced by whole turns before any search, and the turns added back after
REDUCE_ABOVE_RAD = 64.0 * math.pi
#: the link lengths ``solve`` takes, m (beyond them the tolerances underflow or overflow)
L_RANGE_M = (1e-6, 1e3)

Q = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class IKResult:
    """Outcome of one inverse-kinematics step (never an exception for an unreachable target).

    Attributes:
        status: ``"ok"``, ``"unreachable_workspace"``, ``"impossible_blocking"`` or ``"joint_limits"`` (D7).
        pattern: joints that moved, joint 1 first, e.g. ``"010"`` (|dq| > 1e-12 rad).
        q: joint angles θ_k (rad): for ``ok`` the solution, otherwise the nearest reachable configuration.
        dq: ``q - q_prev`` (rad).
        tip: FK(q) fingertip (m).
        m1, m2: elbow points M1, M2 of ``q`` (m).
        distance: |tip - target| (m).
        on_stop: per joint, whether it sits on a stop (within tol rad).
        n_moving: number of joints that moved.
        collision_free: no link penetrates an obstacle given to ``solve`` (True without obstacles).
        clearance: the smallest gap of the links to those obstacles, m (``inf`` without obstacles; for the
            last link on a disc its tip touches: the height of M2 above the tangent at the contact, see
            ``kinematics.obstacles``).
    """

    status: str
    pattern: str
    q: Q
    dq: Q
    tip: Point
    m1: Point
    m2: Point
    distance: float
    on_stop: tuple[bool, bool, bool]
    n_moving: int
    collision_free: bool = True
    clearance: float = math.inf

    @property
    def ok(self) -> bool:
        """True when the target is reached exactly (within tol·l) inside the stops."""
        return self.status == "ok"


@dataclass(slots=True)
class _Ctx:
    """The data of one solve: previous angles, stops, target and tolerances."""

    p: Q
    lo: Q
    hi: Q
    l: float
    px: float
    py: float
    eps: float
    atol: float
    pts0: tuple[float, float, float, float, float, float] = field(init=False)
    #: per candidate (by identity: the same tuple object) its joint points and its clearance of the solve's
    #: obstacles, computed once for the choice, the conditioning guard and the result
    memo: dict[int, list[Any]] = field(init=False)

    def __post_init__(self) -> None:
        self.pts0 = _points(self.p, self.l)  # joint points of q_prev, shared by every pattern
        self.memo = {}

    def points(self, q: Sequence[float]) -> tuple[float, float, float, float, float, float]:
        """:func:`_points` of q (rad), once per candidate object."""
        e = self.memo.get(id(q))
        if e is None or e[0] is not q:
            e = self.memo[id(q)] = [q, _points(q, self.l), None, None]
        pts: tuple[float, float, float, float, float, float] = e[1]
        return pts

    def clearance(self, q: Sequence[float], obs: Obstacles) -> float:
        """min(link_gaps(FK(q), obs, eps)) (m), once per candidate object and obstacle set."""
        pts = self.points(q)
        e = self.memo[id(q)]
        if e[3] is not obs:
            e[2], e[3] = min(link_gaps(pts, obs, self.eps)), obs
        clr: float = e[2]
        return clr

    def rep(self, j: int, theta: float) -> float | None:
        """The representative θ + 2πn of joint j inside its stops closest to q_prev[j], or None."""
        prev = self.p[j]
        lo = self.lo[j]
        hi = self.hi[j]
        c = prev + wrap(theta - prev)
        atol = self.atol
        if c > hi:
            if c <= hi + atol:
                return hi
            c -= TWO_PI
            if c < lo:
                return lo if c >= lo - atol else None
            return c
        if c < lo:
            if c >= lo - atol:
                return lo
            c += TWO_PI
            if c > hi:
                return hi if c <= hi + atol else None
            return c
        return c

    def tip_dist(self, t1: float, t2: float, t3: float) -> float:
        """|FK(t) - P| (m)."""
        l = self.l
        a2 = t1 + t2
        a3 = a2 + t3
        return hypot(l * (sin(t1) + sin(a2) + sin(a3)) - self.px, l * (cos(t1) + cos(a2) + cos(a3)) - self.py)

    def cost(self, q: Sequence[float]) -> float:
        """ΣΔθ² (rad²) of q against q_prev."""
        p = self.p
        return (q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2 + (q[2] - p[2]) ** 2

    def accept_geo(self, t: Sequence[float], moving: Sequence[int]) -> Q | None:
        """Map the moving joints of a geometric solution to representatives; keep it if it reaches P.

        The other joints keep their values in ``t`` (q_prev, or a stop for the 3-joint candidates).
        """
        q = list(t)
        for j in moving:
            r = self.rep(j, t[j])
            if r is None:
                return None
            q[j] = r
        if self.tip_dist(q[0], q[1], q[2]) <= self.eps:
            return (q[0], q[1], q[2])
        return None

    def accept_actual(self, q: Sequence[float]) -> Q | None:
        """Keep an already-represented configuration if it lies in the stops and reaches P."""
        for j in range(3):
            if q[j] < self.lo[j] or q[j] > self.hi[j]:
                return None
        if self.tip_dist(q[0], q[1], q[2]) <= self.eps:
            return (q[0], q[1], q[2])
        return None


def _points(q: Sequence[float], l: float) -> tuple[float, float, float, float, float, float]:
    """(x1, y1, x2, y2, x3, y3) of FK(q): :func:`geometry.fk` flat."""
    (x1, y1), (x2, y2), (x3, y3) = fk(q, l)
    return x1, y1, x2, y2, x3, y3


def _pivot(j: int, pts: tuple[float, float, float, float, float, float]) -> tuple[float, float]:
    if j == 0:
        return 0.0, 0.0
    if j == 1:
        return pts[0], pts[1]
    return pts[2], pts[3]


def _single(ctx: _Ctx, j: int) -> list[Q]:
    """Joint j alone (Ad001/Ad010/Ad100 generic form): at most one solution."""
    p = ctx.p
    pts = ctx.pts0
    cx, cy = _pivot(j, pts)
    vx = pts[4] - cx
    vy = pts[5] - cy
    dx = ctx.px - cx
    dy = ctx.py - cy
    rho = hypot(vx, vy)
    if abs(hypot(dx, dy) - rho) > ctx.eps or rho == 0.0:
        return []
    t = list(p)
    t[j] = p[j] + atan2(dx, dy) - atan2(vx, vy)
    q = ctx.accept_geo(t, (j,))
    return [q] if q is not None else []


def _pair(ctx: _Ctx, i: int, j: int, qb: Sequence[float]) -> list[Q]:
    """Joints i < j from the base configuration qb (the others fixed there): admissible solutions.

    Generic solver (algorithm.md, "Solving a pattern") of the pairs (Ad011, Ad101, Ad110) with both elbows
    ('+' first) and its degenerate cases.
    """
    eps = ctx.eps
    pts = ctx.pts0 if qb is ctx.p else _points(qb, ctx.l)
    bx, by = _pivot(i, pts)
    cx, cy = _pivot(j, pts)
    v1x = cx - bx
    v1y = cy - by
    v2x = pts[4] - cx
    v2y = pts[5] - cy
    a = hypot(v1x, v1y)
    b = hypot(v2x, v2y)
    dx = ctx.px - bx
    dy = ctx.py - by
    d = hypot(dx, dy)
    if d > a + b + eps or d < abs(a - b) - eps:
        return []
    out: list[Q] = []
    moving = (i, j)
    hd_d = atan2(dx, dy)
    if a > 0.0 and b > 0.0:
        h1 = atan2(v1x, v1y)
        h2 = atan2(v2x, v2y)
        cg = (d * d - a * a - b * b) / (2.0 * a * b)
        g = math.acos(-1.0 if cg < -1.0 else (1.0 if cg > 1.0 else cg))
        for gam in (g, -g) if 0.0 < g < PI else (g,):
            t = list(qb)
            t[j] = qb[j] + gam - (h2 - h1)
            t[i] = qb[i] + hd_d - atan2(b * sin(gam), a + b * cos(gam)) - h1
            q = ctx.accept_geo(t, moving)
            if q is not None:
                out.append(q)
        if d <= eps and abs(a - b) <= eps:  # fold: the tip on B whatever t_i; keep t_i
            t = list(qb)
            t[j] = qb[j] + PI - (h2 - h1)
            q = ctx.accept_geo(t, (j,))
            if q is not None:
                out.append(q)
    if b <= eps:  # joint j (nearly) irrelevant: keep it, rotate joint i
        t = list(qb)
        t[i] = qb[i] + hd_d - atan2(pts[4] - bx, pts[5] - by)
        q = ctx.accept_geo(t, (i,))
        if q is not None:
            out.append(q)
    if a <= eps and b > 0.0:  # pivot j (nearly) on pivot i: only t_i + t_j matters; split it
        sigma = wrap(hd_d - atan2(v2x, v2y))
        p = ctx.p
        li = ctx.lo[i] - qb[i]
        hi_ = ctx.hi[i] - qb[i]
        lj = ctx.lo[j] - qb[j]
        hj = ctx.hi[j] - qb[j]
        for n in (0, -1, 1, -2, 2):
            s = sigma + TWO_PI * n
            lo_i = max(li, s - hj)
            up_i = min(hi_, s - lj)
            if lo_i > up_i:
                continue
            # minimise (qb_i + di - p_i)^2 + (qb_j + s - di - p_j)^2 over di
            di = 0.5 * (s + (p[i] - qb[i]) - (p[j] - qb[j]))
            di = min(max(di, lo_i), up_i)
            t = list(qb)
            t[i] = qb[i] + di
            t[j] = qb[j] + s - di
            q = ctx.accept_actual(t)
            if q is not None:
                out.append(q)
    return out


def _conditioning(ctx: _Ctx, q: Sequence[float], s: Sequence[int]) -> float:
    """σ_min / l of the moving joints' Jacobian at q (2 joints; ``inf`` otherwise): how much tip motion a
    joint step gives there. 0 at the pair's singularity (its two lever arms M3 - pivot aligned), where the
    joint rates needed to follow a moving target grow as 1 / σ_min."""
    if len(s) != 2:
        return INF
    pts = ctx.points(q)
    bx, by = _pivot(s[0], pts)
    cx, cy = _pivot(s[1], pts)
    ux, uy = pts[4] - bx, pts[5] - by
    vx, vy = pts[4] - cx, pts[5] - cy
    det = abs(ux * vy - uy * vx)
    f = ux * ux + uy * uy + vx * vx + vy * vy
    smax = sqrt(0.5 * (f + sqrt(max(f * f - 4.0 * det * det, 0.0))))
    return 0.0 if smax == 0.0 else det / smax / ctx.l


def _well_conditioned(ctx: _Ctx, cands: list[tuple[int, float, Q]], k: int, min_cond: float
                      ) -> list[tuple[int, float, Q]]:
    """The candidates (pattern index among the size-k patterns, ΣΔθ², q) of the patterns whose moving
    joints keep σ_min >= min_cond·l (not near their singularity); when none does, those of the
    best-conditioned pattern (the smallest joint rates, and no hand-over back to a pattern nearer its
    singularity). All of them when min_cond is 0. Decided per pattern: its elbows and representatives share
    the pair's geometry (the same σ_min but for rounding), so the usual rule still picks among them."""
    if min_cond <= 0.0 or k != 2 or not cands:
        return cands
    sig: dict[int, float] = {}
    for idx, _, q in cands:
        sig[idx] = max(sig.get(idx, 0.0), _conditioning(ctx, q, _BY_SIZE[k][idx]))
    well = {i for i, g in sig.items() if g >= min_cond}
    if not well:
        top = max(sig.values())
        well = {i for i, g in sig.items() if g >= top - 1e-9}
    return [c for c in cands if c[0] in well]


def _best(ctx: _Ctx, sols: list[Q]) -> tuple[float, Q] | None:
    """Smallest ΣΔθ² (first one on an exact tie)."""
    best: tuple[float, Q] | None = None
    for q in sols:
        c = ctx.cost(q)
        if best is None or c < best[0]:
            best = (c, q)
    return best


def _family_at(ctx: _Ctx, t1g: float, sign: float) -> Q | None:
    """The 3-joint family member at the geometric angle t1g, elbow ``sign`` (011 closed form), or None."""
    t1 = ctx.rep(0, t1g)
    if t1 is None:
        return None
    l = ctx.l
    dx = ctx.px - l * sin(t1)
    dy = ctx.py - l * cos(t1)
    d = hypot(dx, dy)
    if d > 2.0 * l + ctx.eps:
        return None
    c3 = (d * d - 2.0 * l * l) / (2.0 * l * l)
    t3 = sign * math.acos(-1.0 if c3 < -1.0 else (1.0 if c3 > 1.0 else c3))
    t2 = ctx.p[1] if d == 0.0 else atan2(dx, dy) - 0.5 * t3 - t1
    r2 = ctx.rep(1, t2)
    if r2 is None:
        return None
    r3 = ctx.rep(2, t3)
    if r3 is None:
        return None
    return (t1, r2, r3)


_OFFSETS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}


def _offsets(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample offsets of t1 around q_prev (rad) over [-π, π], with their sin, cos and squares (cached)."""
    if n not in _OFFSETS:
        off = np.linspace(-PI, PI, n)
        _OFFSETS[n] = (off, np.sin(off), np.cos(off), off * off)
    return _OFFSETS[n]


def _rep_vec(theta: np.ndarray, prev: float, lo: float, hi: float) -> np.ndarray:
    """Vectorised representative (NaN when none is admissible)."""
    c = theta - TWO_PI * np.floor((theta - prev + PI) / TWO_PI)
    if lo == -INF and hi == INF:
        return c
    c = np.where(c > hi, c - TWO_PI, np.where(c < lo, c + TWO_PI, c))
    return np.where((c >= lo) & (c <= hi), c, np.nan)


def _golden(fn: Callable[[float], float], a: float, b: float, xtol: float) -> float:
    """Golden-section minimum of the scalar function fn on [a, b]."""
    invphi = 0.6180339887498949
    c = b - invphi * (b - a)
    d = a + invphi * (b - a)
    fc = fn(c)
    fd = fn(d)
    for _ in range(GOLDEN_MAX_ITERS):
        if not b - a > xtol:
            break
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = fn(d)
    return 0.5 * (a + b)


def _parabolic(fn: Callable[[float], float], x0: float, x1: float, x2: float, f0: float, f1: float, f2: float) -> float:
    """Successive parabolic interpolation (4 steps at most) from a sampled bracket x0 < x1 < x2."""
    iters = 4
    for _ in range(iters):
        den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
        if den == 0.0:
            break
        x = x1 - 0.5 * ((x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)) / den
        if not (x0 < x < x2) or abs(x - x1) < 1e-12:
            break
        fx = fn(x)
        if fx < f1:
            if x < x1:
                x2, f2 = x1, f1
            else:
                x0, f0 = x1, f1
            x1, f1 = x, fx
        elif x < x1:
            x0, f0 = x, fx
        else:
            x2, f2 = x, fx
    return x1


#: "golden" (own golden section), "parabolic" (successive parabolic interpolation on the sampled bracket)
#: or "scipy" (scipy.optimize.minimize_scalar bounded)
_REFINER = ["golden"]


def family_refiner(name: str | None = None) -> str:
    """Get (and with ``name`` set) the 1-D refinement of the 3-joint family: golden, parabolic or scipy."""
    if name is not None:
        if name not in ("golden", "parabolic", "scipy"):
            raise ValueError(f"family_refiner: unknown refiner {name!r} (golden, parabolic or scipy)")
        _REFINER[0] = name
    return _REFINER[0]


def _three(ctx: _Ctx, obs: Obstacles | None = None) -> list[Q]:
    """All three joints free, θ* not imposed: exact existence by the candidate set (algorithm.md, "Joint stops
    and angle representatives"), plus the
    sampled and refined near-optimal member of the 1-D family ("Minimal joint motion", item 4).

    With obstacles, the sampled members whose links keep less than the margin are left out of the search
    (unless every member is), and the refinement keeps to the clear ones."""
    l = ctx.l
    px, py = ctx.px, ctx.py
    p = ctx.p
    lo, hi = ctx.lo, ctx.hi
    sols: list[Q] = []
    # (a) each joint held at each finite stop, the other two by the pair solver
    others = ((1, 2), (0, 2), (0, 1))
    for j in range(3):
        for s in (lo[j], hi[j]):
            if math.isfinite(s):
                qb = list(p)
                qb[j] = s
                sols.extend(_pair(ctx, others[j][0], others[j][1], qb))
    # (b) t1 at q_prev, the stops, the arc ends and the singular point, 011 closed form, both elbows
    r = hypot(px, py)
    psi = atan2(px, py)
    t1s = [p[0], lo[0], hi[0]]
    if r > 0.0:
        kap = (r * r - 3.0 * l * l) / (2.0 * l * r)
        if -1.0 <= kap <= 1.0 + ctx.eps / l:
            ac = math.acos(min(kap, 1.0))
            t1s += [psi + ac, psi - ac]
        if abs(r - l) <= ctx.eps:
            t1s.append(psi)
    for t1 in t1s:
        if not math.isfinite(t1):
            continue
        for sign in (1.0, -1.0):
            q = _family_at(ctx, t1, sign)
            if q is not None and ctx.tip_dist(*q) <= ctx.eps:
                sols.append(q)
    # sampled family + 1-D refinement around the best admissible sample
    off, sin_off, cos_off, off2 = _offsets(FAMILY_SAMPLES)
    ts = p[0] + off  # geometric t1 over the whole circle
    unbounded1 = lo[0] == -INF and hi[0] == INF
    r1 = ts if unbounded1 else _rep_vec(ts, p[0], lo[0], hi[0])
    if FAMILY_SAMPLES and (unbounded1 or not np.isnan(r1).all()):
        s0, c0_ = sin(p[0]), cos(p[0])
        dx = px - l * (s0 * cos_off + c0_ * sin_off)  # sin(p0 + off) by the addition formula
        dy = py - l * (c0_ * cos_off - s0 * sin_off)
        dd = dx * dx + dy * dy
        two_l2 = 2.0 * l * l
        c3 = (dd - two_l2) * (1.0 / two_l2)
        np.clip(c3, -1.0, 1.0, out=c3)
        g = np.arccos(c3)
        hdd = np.arctan2(dx, dy)
        inside = dd <= 4.0 * l * l
        base = off2 if unbounded1 else (r1 - p[0]) ** 2
        best_i = -1
        best_s = 1.0
        best_c = INF
        best_cost = base
        for sign in (1.0, -1.0):
            t3 = sign * g
            r2 = _rep_vec(hdd - 0.5 * t3 - ts, p[1], lo[1], hi[1])
            r3 = _rep_vec(t3, p[2], lo[2], hi[2])
            cost = base + (r2 - p[1]) ** 2 + (r3 - p[2]) ** 2
            cost[~inside | np.isnan(cost)] = INF  # beyond the 2l disk or no admissible representative
            if obs is not None:  # members whose links come closer to an obstacle than the margin: left out
                finite = np.isfinite(cost)
                if finite.any():
                    t1v = np.where(finite, r1, 0.0) if not unbounded1 else ts
                    clr = clearance_batch(t1v, np.nan_to_num(r2), np.nan_to_num(r3), l, obs, ctx.eps)
                    clear = finite & (clr >= obs.margin - ctx.eps)
                    if clear.any():
                        cost = np.where(clear, cost, INF)
            k = int(np.argmin(cost))
            if cost[k] < best_c:
                best_c = float(cost[k])
                best_i = k
                best_s = sign
                best_cost = cost
        if best_i >= 0:
            q0 = _family_at(ctx, float(ts[best_i]), best_s)
            if q0 is not None and ctx.tip_dist(*q0) <= ctx.eps:
                sols.append(q0)
            lo_b = float(ts[max(best_i - 1, 0)])
            hi_b = float(ts[min(best_i + 1, FAMILY_SAMPLES - 1)])
            sign_ = best_s

            def f(x: float) -> float:
                q = _family_at(ctx, x, sign_)
                if q is None:
                    return 1e9
                if obs is not None and _clear(ctx, q, obs) < obs.margin - ctx.eps:
                    return 1e8 + ctx.cost(q)
                return ctx.cost(q)

            if hi_b > lo_b:
                i0 = max(best_i - 1, 0)
                i2 = min(best_i + 1, FAMILY_SAMPLES - 1)
                c0, c2 = float(best_cost[i0]), float(best_cost[i2])
                if _REFINER[0] == "parabolic" and i0 < best_i < i2 and math.isfinite(c0 + c2):
                    xr = _parabolic(f, lo_b, float(ts[best_i]), hi_b, c0, best_c, c2)
                elif _REFINER[0] == "scipy":
                    from scipy.optimize import minimize_scalar

                    xr = float(minimize_scalar(f, bounds=(lo_b, hi_b), method="bounded", options={"xatol": 1e-10}).x)
                else:
                    xr = _golden(f, lo_b, hi_b, GOLDEN_XTOL_RAD)
                qr = _family_at(ctx, xr, sign_)
                if qr is not None and ctx.tip_dist(*qr) <= ctx.eps:
                    sols.append(qr)
    return sols


def _clear(ctx: _Ctx, q: Sequence[float], obs: Obstacles | None) -> float:
    """Clearance (m) of q from the obstacles (inf without)."""
    if obs is None:
        return INF
    return ctx.clearance(q, obs)


def _choose(ctx: _Ctx, cands: list[tuple[int, float, Q]], obs: Obstacles, tie_break: str, k: int = 0,
            min_cond: float = 0.0) -> Q:
    """Among the solutions of the minimal size (pattern index in the paper's order, ΣΔθ², q): those that keep
    the margin; else the collision-free ones; else those of the largest clearance. Among them the
    well-conditioned ones (``_well_conditioned``), then the usual rule."""
    eps = ctx.eps
    clr = [_clear(ctx, q, obs) for _, _, q in cands]
    keep = [c for c, g in zip(cands, clr, strict=True) if g >= obs.margin - eps]
    if not keep:
        keep = [c for c, g in zip(cands, clr, strict=True) if g >= -eps]
    if not keep:
        top = max(clr)
        keep = [c for c, g in zip(cands, clr, strict=True) if g >= top]
    keep = _well_conditioned(ctx, keep, k, min_cond)
    if tie_break == "paper":
        return min(keep, key=lambda c: (c[0], c[1]))[2]
    return min(keep, key=lambda c: c[1])[2]


def _ad111(ctx: _Ctx, phi: float) -> list[Q]:
    """Ad111 with the orientation t1+t2+t3 = phi imposed, both elbows; empty when |W| > 2l or stopped."""
    l = ctx.l
    wx = ctx.px - l * sin(phi)
    wy = ctx.py - l * cos(phi)
    w = hypot(wx, wy)
    if w > 2.0 * l + ctx.eps:
        return []
    c2 = (w * w - 2.0 * l * l) / (2.0 * l * l)
    g = math.acos(-1.0 if c2 < -1.0 else (1.0 if c2 > 1.0 else c2))
    out: list[Q] = []
    hw = atan2(wx, wy) if w > 0.0 else ctx.p[0]
    for t2 in (g, -g) if 0.0 < g < PI else (g,):
        t1 = hw - 0.5 * t2
        q = ctx.accept_geo((t1, t2, phi - t1 - t2), (0, 1, 2))
        if q is not None:
            out.append(q)
    return out


def reachable_ignoring_stops(q_prev: Vec, l: float, target: Vec, free: Sequence[int], eps: float) -> bool:
    """Whether the target (m) lies in the reachable set of the free joints, stops ignored
    (algorithm.md, "What each motion pattern can reach")."""
    pts = _points((float(q_prev[0]), float(q_prev[1]), float(q_prev[2])), l)
    px, py = float(target[0]), float(target[1])
    x1, y1, x2, y2, x3, y3 = pts
    fs = tuple(sorted(free))
    if fs == ():
        return hypot(px - x3, py - y3) <= eps
    if fs == (2,):
        return abs(hypot(px - x2, py - y2) - l) <= eps
    if fs == (1,):
        return abs(hypot(px - x1, py - y1) - hypot(x3 - x1, y3 - y1)) <= eps
    if fs == (0,):
        return abs(hypot(px, py) - hypot(x3, y3)) <= eps
    if fs == (1, 2):
        return hypot(px - x1, py - y1) <= 2.0 * l + eps
    r = hypot(px, py)
    if fs == (0, 2):
        l12 = hypot(x2, y2)
        return abs(l12 - l) - eps <= r <= l12 + l + eps
    if fs == (0, 1):
        l23 = hypot(x3 - x1, y3 - y1)
        return abs(l23 - l) - eps <= r <= l23 + l + eps
    return r <= 3.0 * l + eps


def _nearest(ctx: _Ctx, free: Sequence[int]) -> Q:
    """Nearest reachable configuration (algorithm.md, "Status, and the nearest reachable point"): exact KKT
    enumeration over {keep, lo, hi, interior}."""
    p = ctx.p
    lo, hi = ctx.lo, ctx.hi
    l = ctx.l
    px, py = ctx.px, ctx.py
    opts: list[list[tuple[str, float]]] = []
    for j in free:
        o = [("k", p[j])]
        if math.isfinite(lo[j]) and lo[j] != p[j]:
            o.append(("v", lo[j]))
        if math.isfinite(hi[j]) and hi[j] != p[j]:
            o.append(("v", hi[j]))
        o.append(("i", 0.0))
        opts.append(o)
    best_q: Q = (p[0], p[1], p[2])
    best_d = ctx.tip_dist(*best_q)
    best_n = 0
    best_c = 0.0
    tie = 1e-12 * l

    def consider(q: Sequence[float], d: float = -1.0) -> None:
        """Keep q if nearer (ties: fewer moving joints, then smaller ΣΔθ²); d < 0: compute it by FK."""
        nonlocal best_q, best_d, best_n, best_c
        if d < 0.0:
            d = ctx.tip_dist(q[0], q[1], q[2])
        if d > best_d + tie:
            return
        n = sum(1 for j in range(3) if abs(q[j] - p[j]) > MOVE_EPS_RAD)
        c = ctx.cost(q)
        if d < best_d - tie or n < best_n or (n == best_n and c < best_c):
            best_q, best_d, best_n, best_c = (q[0], q[1], q[2]), d, n, c

    def arc(q: list[float], j: int) -> None:
        """Consider joint j turned so the tip points at P (closest admissible, else the nearer stop)."""
        pts = _points(q, l)
        cx, cy = _pivot(j, pts)
        vx, vy = pts[4] - cx, pts[5] - cy
        dx, dy = px - cx, py - cy
        th = q[j] + atan2(dx, dy) - atan2(vx, vy)
        r = ctx.rep(j, th)
        exact = r is not None and lo[j] < r < hi[j]  # not clamped onto a stop: the tip is on the ray to P
        if r is None:
            r = lo[j] if abs(wrap(lo[j] - th)) <= abs(wrap(hi[j] - th)) else hi[j]
        q = list(q)
        q[j] = r
        # on the ray from C_j through P the distance is | |P - C_j| - |M3 - C_j| | (FK otherwise)
        consider(q, abs(hypot(dx, dy) - hypot(vx, vy)) if exact else -1.0)

    for combo in itertools.product(*opts):
        q = list(p)
        interior = []
        for j, (kind, v) in zip(free, combo, strict=True):
            if kind == "i":
                interior.append(j)
            else:
                q[j] = v
        if not interior:
            consider(q)
            continue
        s = tuple(interior)
        if len(s) == 1:
            arc(q, s[0])
            continue
        if s == (0, 1):
            distal = [{1: -0.5 * q[2]}, {1: PI - 0.5 * q[2]}]
        elif s == (0, 2):
            distal = [{2: -0.5 * q[1]}, {2: PI - 0.5 * q[1]}]
        elif s == (1, 2):
            distal = [{2: 0.0}, {2: PI}]
        else:
            distal = [{1: a, 2: b} for a in (0.0, PI) for b in (0.0, PI)]
        for vals in distal:
            qq = list(q)
            okv = True
            for j, v in vals.items():
                r = ctx.rep(j, v)
                if r is None:
                    okv = False
                    break
                qq[j] = r
            if okv:
                arc(qq, s[0])
    return best_q


def _parse_limits(limits: object) -> tuple[Q, Q]:
    lo = [-INF, -INF, -INF]
    hi = [INF, INF, INF]
    if limits is None:
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])
    try:
        pairs = list(limits)  # type: ignore[call-overload]
    except TypeError:
        raise ValueError("solve: limits must be 3 pairs (lo, hi) or None") from None
    if len(pairs) != 3:
        raise ValueError(f"solve: limits must have 3 pairs (lo, hi), got {len(pairs)}")
    for j, pair in enumerate(pairs):
        if pair is None:
            continue
        a, b = pair
        if a is None and b is None:
            continue
        a = -INF if a is None else float(a)
        b = INF if b is None else float(b)
        if math.isnan(a) or math.isnan(b) or a > b:
            raise ValueError(f"solve: joint {j + 1} stops must satisfy lo <= hi, got [{a}, {b}]")
        lo[j], hi[j] = a, b
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


def _result(status: str, ctx: _Ctx, q: Q, obs: Obstacles | None = None) -> IKResult:
    p = ctx.p
    pts = ctx.points(q)
    x1, y1, x2, y2, x3, y3 = pts
    clr = INF if obs is None else ctx.clearance(q, obs)
    dq = (q[0] - p[0], q[1] - p[1], q[2] - p[2])
    mv = (abs(dq[0]) > MOVE_EPS_RAD, abs(dq[1]) > MOVE_EPS_RAD, abs(dq[2]) > MOVE_EPS_RAD)
    atol = ctx.atol
    lo, hi = ctx.lo, ctx.hi
    return IKResult(
        status=status,
        pattern=("1" if mv[0] else "0") + ("1" if mv[1] else "0") + ("1" if mv[2] else "0"),
        q=q,
        dq=dq,
        tip=(x3, y3),
        m1=(x1, y1),
        m2=(x2, y2),
        distance=hypot(x3 - ctx.px, y3 - ctx.py),
        on_stop=(
            abs(q[0] - lo[0]) <= atol or abs(q[0] - hi[0]) <= atol,
            abs(q[1] - lo[1]) <= atol or abs(q[1] - hi[1]) <= atol,
            abs(q[2] - lo[2]) <= atol or abs(q[2] - hi[2]) <= atol,
        ),
        n_moving=mv[0] + mv[1] + mv[2],
        collision_free=clr >= -ctx.eps,
        clearance=clr,
    )


def solve(
    q_prev: Vec,
    l: float,
    target: Vec,
    *,
    limits: Sequence[Sequence[float | None] | None] | None = None,
    blocked: Sequence[bool] = (False, False, False),
    phi: float | None = None,
    tol: float = 1e-9,
    tie_break: str = "paper",
    obstacles: Obstacles | None = None,
    min_conditioning: float = 0.0,
) -> IKResult:
    """One step of the paper's IK: the minimal motion of the free joints that puts the tip on ``target``.

    Args:
        q_prev: θ_{k-1}, three joint angles (rad).
        l: link length (m), the same for the three links.
        target: P = (x, y) (m).
        limits: per joint ``(lo, hi)`` stops (rad); None (or a None bound) for no stop.
        blocked: per joint, True when the joint is seized (it keeps q_prev exactly).
        phi: optional imposed orientation θ* = t1+t2+t3 (rad) for the 3-joint case (Ad111, D2).
        tol: length tolerance relative to l (ε = tol·l); also the clamping distance to a stop (rad).
        tie_break: between patterns of the minimal size: "paper" (order 001, 010, 100, 011, 101, 110,
            111) or "min_displacement" (smallest ΣΔθ²).
        obstacles: discs and capsules (finger base frame, m) the links should keep ``obstacles.margin``
            from: among the solutions with the fewest moving joints (every pattern of that size, both
            elbows, every admissible representative) those that keep it are preferred, then the
            collision-free ones, then the largest clearance; the tie-break applies among them. None or
            empty: exactly the choice without obstacles.
        min_conditioning: c in [0, 1]: between the two-joint patterns, an answer whose moving joints have
            σ_min(J) < c·l (near the pair's singularity, where following a moving target takes joint
            steps of |Δp|/σ_min) yields to the first pattern of the order (or the smallest ΣΔθ²) that keeps
            σ_min >= c·l, else to the best-conditioned pattern. 0 (default): the paper's choice exactly.

    Returns:
        An IKResult; for a target not reachable exactly, the nearest reachable configuration.
    """
    try:
        if len(q_prev) != 3 or len(target) != 2 or len(blocked) != 3:
            raise ValueError
        p0, p1, p2 = float(q_prev[0]), float(q_prev[1]), float(q_prev[2])
        px, py = float(target[0]), float(target[1])
        b0, b1, b2 = bool(blocked[0]), bool(blocked[1]), bool(blocked[2])
    except (TypeError, ValueError):
        raise ValueError("solve: q_prev and blocked need 3 values, target 2 numbers") from None
    l = float(l)
    if not (math.isfinite(l) and l > 0.0):
        raise ValueError(f"solve: link length l must be finite and > 0, got {l}")
    if not L_RANGE_M[0] <= l <= L_RANGE_M[1]:
        raise ValueError(f"solve: link length l = {l} m is outside [{L_RANGE_M[0]:g}, {L_RANGE_M[1]:g}] m")
    if not (math.isfinite(p0 + p1 + p2) and math.isfinite(px + py)):  # a sum of finite floats stays finite
        raise ValueError(f"solve: non-finite q_prev {q_prev!r} or target {target!r}")
    if not (math.isfinite(tol) and tol >= 0.0):
        raise ValueError(f"solve: tol must be finite and >= 0, got {tol}")
    if tie_break not in ("paper", "min_displacement"):
        raise ValueError(f"solve: tie_break must be 'paper' or 'min_displacement', got {tie_break!r}")
    if not (math.isfinite(min_conditioning) and 0.0 <= min_conditioning <= 1.0):
        raise ValueError(f"solve: min_conditioning must be in [0, 1], got {min_conditioning}")
    guard = float(min_conditioning)
    lo, hi = _parse_limits(limits)
    p = (p0, p1, p2)
    free = [j for j, b in enumerate((b0, b1, b2)) if not b]
    for j in free:
        if p[j] < lo[j] - tol or p[j] > hi[j] + tol:
            raise ValueError(f"solve: q_prev[{j}] = {p[j]} is outside its stops [{lo[j]}, {hi[j]}]")
    if max(abs(p0), abs(p1), abs(p2)) > REDUCE_ABOVE_RAD:
        # FK is 2π-periodic: solve on q_prev (and the stops) less whole turns, then add the turns back, so
        # that no search runs on angles whose float spacing is coarser than its tolerance
        turns = tuple(TWO_PI * round(v / TWO_PI) if abs(v) > REDUCE_ABOVE_RAD else 0.0 for v in p)
        res = solve((p0 - turns[0], p1 - turns[1], p2 - turns[2]), l, (px, py),
                    limits=[(lo[j] - turns[j], hi[j] - turns[j]) for j in range(3)], blocked=(b0, b1, b2), phi=phi,
                    tol=tol, tie_break=tie_break, obstacles=obstacles, min_conditioning=min_conditioning)
        q = (p[0] if res.dq[0] == 0.0 else res.q[0] + turns[0], p[1] if res.dq[1] == 0.0 else res.q[1] + turns[1],
             p[2] if res.dq[2] == 0.0 else res.q[2] + turns[2])
        return replace(res, q=q)
    eps = tol * l
    ctx = _Ctx(p, lo, hi, l, px, py, eps, tol)
    obs = obstacles if obstacles else None
    # 000: the target is the current tip (valid for every mask, D5)
    if ctx.tip_dist(p0, p1, p2) <= eps:
        return _result("ok", ctx, p, obs)
    fset = set(free)
    r = hypot(px, py)
    if r <= 3.0 * l + eps:
        for k in range(1, len(free) + 1):
            found: list[tuple[int, float, Q]] = []
            cands: list[tuple[int, float, Q]] = []
            for idx, s in enumerate(_BY_SIZE[k]):
                if not fset.issuperset(s):
                    continue
                if k == 1:
                    sols = _single(ctx, s[0])
                elif k == 2:
                    sols = _pair(ctx, s[0], s[1], p)
                else:
                    sols = _ad111(ctx, float(phi)) if phi is not None and math.isfinite(phi) else []
                    if obs is not None and sols and all(_clear(ctx, q, obs) < obs.margin - eps for q in sols):
                        sols = sols + _three(ctx, obs)  # θ* would collide: the free choice too
                    if not sols:
                        sols = _three(ctx, obs)
                if obs is not None:
                    cands.extend((idx, ctx.cost(q), q) for q in sols)
                    continue
                best = _best(ctx, sols)
                if best is not None:
                    if tie_break == "paper" and (
                            guard == 0.0 or k != 2 or _conditioning(ctx, best[1], s) >= guard):
                        return _result("ok", ctx, best[1])
                    found.append((idx, best[0], best[1]))
            if found:
                found = _well_conditioned(ctx, found, k, guard)
                key = (lambda c: (c[0], c[1])) if tie_break == "paper" else (lambda c: c[1])
                return _result("ok", ctx, min(found, key=key)[2])
            if cands and obs is not None:
                return _result("ok", ctx, _choose(ctx, cands, obs, tie_break, k, guard), obs)
        status = "joint_limits" if reachable_ignoring_stops(p, l, (px, py), free, eps) else "impossible_blocking"
    else:
        status = "unreachable_workspace"
    return _result(status, ctx, _nearest(ctx, free), obs)
