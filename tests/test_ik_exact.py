"""The exact nearest-point reference (tests/ik_exact.py) validated against searches and closed forms.

A search (a dense grid, or the grid + Newton refinement of tests/ik_reference.py) can miss the optimum but
never beats it: every configuration it evaluates lies inside the stops. So the exact value must never be
above what a search finds (beyond rounding), must be attained by a configuration inside the stops whose FK
is checked here, and a dense grid must come within its Lipschitz bound of it.
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import math

import numpy as np
import pytest
from ik_exact import exact_reference, min_distance, nearest
from ik_reference import batch_min_distance
from ik_reference import fk_tip as search_fk_tip

PI = math.pi
SPECIAL = np.array([0.0, PI, -PI, PI / 2, -PI / 2, 2 * PI / 3, -2 * PI / 3])
#: rounding allowance between two FK evaluations of (nearly) the same distance, relative to l
ROUND = 1e-12


def fk_rounding(q: np.ndarray, l: np.ndarray) -> np.ndarray:
    """A bound (m) on the rounding of FK at angles q (..., 3): the sums a2 = q1 + q2, a3 = a2 + q3 and the
    arguments of sin/cos are rounded to a relative 2^-52, so their error grows with |q| (a search without
    stops may wander to 1e4 rad and more, where a kept joint is effectively moved by ~1e-12 rad)."""
    return 3.0 * l * 8.0 * 2.0**-52 * (1.0 + np.abs(q).sum(axis=-1))


def validation_cases(n: int, seed: int) -> dict[str, np.ndarray]:
    """Random and degenerate cases: special angles (folds), zero-width, touching, one-sided and wider-than-2π
    stops, blocked joints, targets at random, by FK, on O, M1, M2 and on the l, 2l, 3l circles."""
    rng = np.random.default_rng(seed)
    l = rng.uniform(0.01, 0.1, n)
    q = rng.uniform(-PI, PI, (n, 3))
    sp = rng.uniform(size=(n, 3)) < 0.25
    q[sp] = rng.choice(SPECIAL, size=int(sp.sum()))
    kind = rng.integers(0, 7, (n, 3))  # none, both, lower, upper, zero width, touching q, wide (> 2π)
    width = rng.uniform(0.0, 2.5, (n, 3))
    lo = np.full((n, 3), -np.inf)
    hi = np.full((n, 3), np.inf)
    both = kind == 1
    lo[both | (kind == 2)] = (q - width)[both | (kind == 2)]
    hi[both | (kind == 3)] = (q + width)[both | (kind == 3)]
    zero = kind == 4
    lo[zero] = hi[zero] = q[zero]
    touch = kind == 5
    lo[touch] = q[touch]
    hi[touch] = (q + width)[touch]
    wide = kind == 6
    lo[wide] = (q - 3.5)[wide]
    hi[wide] = (q + 3.5)[wide]
    blocked = rng.uniform(size=(n, 3)) < 0.3
    a1 = q[:, 0]
    m1 = np.stack([l * np.sin(a1), l * np.cos(a1)], 1)
    m2 = m1 + np.stack([l * np.sin(a1 + q[:, 1]), l * np.cos(a1 + q[:, 1])], 1)
    ang = rng.uniform(-PI, PI, n)
    e = np.stack([np.sin(ang), np.cos(ang)], 1)
    moved = q + np.where(rng.uniform(size=(n, 3)) < 0.6, rng.uniform(-PI, PI, (n, 3)), 0.0)
    pick = rng.integers(0, 8, n)
    options = [
        3.3 * l[:, None] * np.sqrt(rng.uniform(size=(n, 1))) * e,  # random in the 3.3 l disk
        search_fk_tip(moved, l),  # FK of moved joints (reachable when they are free and inside)
        search_fk_tip(moved, l),
        np.zeros((n, 2)),  # the origin (pivot of joint 1)
        m1,  # pivot of joint 2
        m2,  # pivot of joint 3
        l[:, None] * rng.choice([1.0, 2.0, 3.0], size=(n, 1)) * e,  # on the l, 2l, 3l circles
        m1 + l[:, None] * rng.choice([1.0, 2.0], size=(n, 1)) * e,  # on circles about M1
    ]
    target = np.choose(pick[:, None], options)
    return {"l": l, "q": q, "lo": lo, "hi": hi, "blocked": blocked, "target": target}


def grid_window(lo: float, hi: float) -> tuple[float, float]:
    """A window inside the stops that holds a representative of every admissible angle."""
    if math.isfinite(lo) and math.isfinite(hi) and hi - lo < 2 * PI:
        return lo, hi
    if math.isfinite(lo):
        return lo, lo + 2 * PI
    if math.isfinite(hi):
        return hi - 2 * PI, hi
    return -PI, PI


GRID_POINTS = {1: 2001, 2: 129, 3: 33}


def grid_min(
    l: float, qp: np.ndarray, lo: np.ndarray, hi: np.ndarray, tg: np.ndarray, free: tuple[int, ...]
) -> tuple[float, float]:
    """Min of |FK - P| over a grid (endpoints included) of the free joints' windows, and its Lipschitz bound:
    the optimum lies within half a spacing h_j of a grid point per joint, and |d tip / d q_j| <= (3 - j) l."""
    axes = []
    bound = 0.0
    for j in range(3):
        if j in free:
            a, b = grid_window(float(lo[j]), float(hi[j]))
            g = GRID_POINTS[len(free)]
            axes.append(np.linspace(a, b, g))
            bound += (3 - j) * l * (b - a) / (g - 1) / 2
        else:
            axes.append(np.array([qp[j]]))
    t1, t2, t3 = np.meshgrid(*axes, indexing="ij")
    a2 = t1 + t2
    a3 = a2 + t3
    x = l * (np.sin(t1) + np.sin(a2) + np.sin(a3)) - tg[0]
    y = l * (np.cos(t1) + np.cos(a2) + np.cos(a3)) - tg[1]
    return float(np.sqrt(np.min(x * x + y * y))), bound


def test_exact_is_attained_never_beaten_by_search_and_within_the_grid_bound() -> None:
    c = validation_cases(2500, seed=1313)
    n = len(c["l"])
    free = ~c["blocked"]
    d, q = min_distance(c["l"], c["q"], c["lo"], c["hi"], c["target"], free)
    # attained: a configuration inside the stops, blocked joints exactly kept, at distance d by FK
    assert np.all(np.isfinite(d))
    assert np.array_equal(q[~free], c["q"][~free])
    assert np.all((q[free] >= c["lo"][free]) & (q[free] <= c["hi"][free]))
    tip = search_fk_tip(q, c["l"])
    np.testing.assert_allclose(np.hypot(*(tip - c["target"]).T), d, rtol=0, atol=1e-14 * c["l"].max())
    # never beaten: the grid + Newton search of ik_reference (configurations inside the stops)
    sets = [tuple(j for j in range(3) if free[i, j]) for i in range(n)]
    found = 0
    for fs in set(sets):
        idx = np.array([i for i in range(n) if sets[i] == fs])
        ds, qs = batch_min_distance(c["l"][idx], c["q"][idx], c["lo"][idx], c["hi"][idx], c["target"][idx], fs)
        li = c["l"][idx]
        below = ds < d[idx] - ROUND * li - fk_rounding(qs, li)
        assert not below.any(), [
            (int(i), float(a), float(b)) for i, a, b in zip(idx[below], ds[below], d[idx][below], strict=True)
        ]
        found += int(np.sum(ds <= d[idx] + ROUND * li))
    print(f"the search found the exact value in {found} of {n} cases")  # not asserted: a search may miss
    # a dense grid of the free joints' windows: never below, and within its Lipschitz bound above
    for i in range(0, n, 10):  # every tenth case (the 3-joint grids are the cost)
        fs = sets[i]
        if not fs:
            continue
        l = float(c["l"][i])
        g, bound = grid_min(l, c["q"][i], c["lo"][i], c["hi"][i], c["target"][i], fs)
        assert g >= d[i] - ROUND * l, (i, g, d[i])
        assert g <= d[i] + bound + ROUND * l, (i, g, d[i], bound)


def test_issue_13_case_3113() -> None:
    """The search reference missed this optimum on a fresh machine (0.005 l); the solver's 2.38e-5 m with joint
    2 on its lower stop is the exact nearest distance."""
    l = 0.09743445260272159
    qp = np.array([[2.703939006601196, -3.569225626410765, -3.1364172985961263]])
    lo = np.array([[2.4246026700771415, -5.1414274208024615, -np.inf]])
    hi = np.array([[np.inf, -3.3567919059955247, np.inf]])
    p = np.array([[0.040894107851797964, -0.08794422529096707]])
    d, q = min_distance(np.array([l]), qp, lo, hi, p, (1, 2))
    assert float(d[0]) == pytest.approx(2.3803812026e-05, rel=1e-9)
    assert q[0, 0] == qp[0, 0] and q[0, 1] == lo[0, 1]  # joint 1 blocked, joint 2 on its lower stop
    assert float(np.hypot(*(search_fk_tip(q[0], l) - p[0]))) == pytest.approx(float(d[0]), abs=1e-15)
    ref = exact_reference(np.array([l]), qp, lo, hi, np.array([[True, False, False]]), p)
    assert ref.status == ["joint_limits"] and ref.fewest[0] == 2 and not ref.ambiguous[0]


L = 0.04


def one(q, target, lo=(-np.inf,) * 3, hi=(np.inf,) * 3) -> float:
    """Exact nearest distance (m) of one case, every joint within [lo, hi]."""
    d, _ = nearest(
        np.array([L]), np.array([q], float), np.array([lo], float), np.array([hi], float), np.array([target], float)
    )
    return float(d[0])


def e(a: float) -> np.ndarray:
    return np.array([math.sin(a), math.cos(a)])


def test_closed_forms_including_the_degenerate_continua() -> None:
    q = (0.3, -0.5, 1.0)
    fixed = (q[0], q[0]), (q[1], q[1]), (q[2], q[2])
    # beyond 3l: stretched towards P
    assert one(q, 4 * L * e(1.0)) == pytest.approx(L, abs=1e-15)
    # joint 1 alone (the others pinned): | |P| - |tip| |, anywhere on the circle about O
    r3 = float(np.hypot(*search_fk_tip(np.array(q), L)))
    lo1 = (-np.inf, fixed[1][0], fixed[2][0])
    hi1 = (np.inf, fixed[1][1], fixed[2][1])
    assert one(q, 0.5 * L * e(2.0), lo1, hi1) == pytest.approx(r3 - 0.5 * L, abs=1e-15)
    # P = O with joint 1 alone: every angle is as good (the continuum round the q1 circle)
    assert one(q, (0.0, 0.0), lo1, hi1) == pytest.approx(r3, abs=1e-15)
    # t2 = π pinned (M2 = O): only t1 + t3 matters, the tip on the l circle with heading t1 + π + t3
    qf = (0.2, PI, 0.1)
    lo13 = (-0.3, PI, -0.2)
    hi13 = (0.4, PI, 0.3)  # t1 + t3 in [-0.5, 0.7]: tip headings π + [-0.5, 0.7]
    assert one(qf, 2.5 * L * e(PI + 0.3), lo13, hi13) == pytest.approx(1.5 * L, abs=1e-15)
    end = L * e(PI + 0.7)
    assert one(qf, 2.5 * L * e(PI + 1.2), lo13, hi13) == pytest.approx(
        float(np.hypot(*(2.5 * L * e(PI + 1.2) - end))), abs=1e-15
    )
    # t3 = π pinned (tip = M1): joint 2 irrelevant, joint 1 moves M1 on the l circle
    qt = (0.1, 0.7, PI)
    lo12 = (-np.inf, -np.inf, PI)
    hi12 = (np.inf, np.inf, PI)
    assert one(qt, 0.3 * L * e(2.0), lo12, hi12) == pytest.approx(0.7 * L, abs=1e-15)
    # the fold onto a pivot: P = M1 reached by t3 = π, t2 free (joint 1 pinned)
    m1 = L * e(0.1)
    assert one((*qt[:2], 0.0), m1, (0.1, -np.inf, -np.inf), (0.1, np.inf, np.inf)) <= 1e-16
    # all free, P = O: reachable (t2 = t3 = 2π/3, a triangle); with t2, t3 in [0, 1] not: |tip|² =
    # l²(3 + 2 cos t2 + 2 cos t3 + 2 cos(t2 + t3)) falls in both, so the nearest is t2 = t3 = 1 (t1 free)
    assert one(q, (0.0, 0.0)) <= 1e-16
    near = float(np.hypot(*search_fk_tip(np.array([0.0, 1.0, 1.0]), L)))
    assert one((0.0, 0.5, 0.5), (0.0, 0.0), (-np.inf, 0.0, 0.0), (np.inf, 1.0, 1.0)) == pytest.approx(near, abs=1e-15)


def test_targets_built_by_fk_of_a_subset_are_reached_by_at_most_that_subset() -> None:
    rng = np.random.default_rng(77)
    n = 1500
    l = rng.uniform(0.01, 0.1, n)
    q = rng.uniform(-PI, PI, (n, 3))
    lo = q - rng.uniform(0.0, 2.5, (n, 3))
    hi = q + rng.uniform(0.0, 2.5, (n, 3))
    blocked = rng.uniform(size=(n, 3)) < 0.3
    moved = (rng.uniform(size=(n, 3)) < 0.6) & ~blocked
    qq = np.where(moved, rng.uniform(lo, hi), q)  # inside the stops
    ref = exact_reference(l, q, lo, hi, blocked, search_fk_tip(qq, l))
    assert all(s == "ok" for s in ref.status)
    assert np.all(ref.n_min <= moved.sum(axis=1))
    assert np.all(ref.nearest <= 1e-14 * l)
