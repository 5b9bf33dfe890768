"""Named edge cases of the IK (degenerate links, circles, stops, ±π, θ*), each against a closed-form truth
and the exact reference; plus FK, the Jacobian and the IKWalker bookkeeping.

The 3-joint member (min ΣΔθ² over a 1-D family) has no exact reference: there the comparisons with searches
(scipy SLSQP, a dense sampling of the family, scipy's bounded refiner) are one-sided (solve never worse), and
solve's result is verified directly (FK, stops, pattern)."""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import math

import numpy as np
import pytest
from ik_exact import fk_tip
from ik_reference import tip_columns
from test_ik_properties import check_against_reference

from cangrip.firmware_py.kinematics import IKWalker, fk, jacobian, solve, solver

L = 0.04
EPS = 1e-9 * L
PI = math.pi


def e(a: float) -> np.ndarray:
    return np.array([math.sin(a), math.cos(a)])


def tip(q: tuple[float, float, float] | np.ndarray, l: float = L) -> np.ndarray:
    return fk_tip(np.asarray(q, float), l)


def ref_case(q, target, blocked=(False, False, False), lo=(-np.inf,) * 3, hi=(np.inf,) * 3, l=L):
    return {
        "l": np.array([l]),
        "q": np.array([q], float),
        "lo": np.array([lo], float),
        "hi": np.array([hi], float),
        "blocked": np.array([blocked]),
        "target": np.array([target], float),
    }


def lim(lo, hi):
    return [(a if math.isfinite(a) else None, b if math.isfinite(b) else None) for a, b in zip(lo, hi, strict=True)]


Q0 = (0.3, -0.5, 1.0)
QF = (0.0, 0.9 * PI, 0.9 * PI)  # folded: the 2-joint sets miss (0, -2.5 l), only 111 reaches it
L12 = 2 * L * math.cos(0.8 / 2)  # |M2| for t2 = 0.8

# name -> (q_prev, target, blocked, lo, hi, expected status, expected pattern or None, extra check or None)
EDGE = {
    "000 BBB target is the tip": (Q0, tip(Q0), (True,) * 3, None, None, "ok", "000"),
    "000 AAA within eps": (Q0, tip(Q0) + np.array([0.5 * EPS, 0.0]), (False,) * 3, None, None, "ok", "000"),
    "BBB elsewhere": (
        Q0,
        tip(Q0) + np.array([0.01, 0.0]),
        (True,) * 3,
        None,
        None,
        "impossible_blocking",
        "000",
    ),
    "outside 3l wins over blocking": (
        Q0,
        [0.0, 3.5 * L],
        (True,) * 3,
        None,
        None,
        "unreachable_workspace",
        None,
    ),
    "outside 3l AAA nearest is stretched": (
        Q0,
        [0.0, 4 * L],
        (False,) * 3,
        None,
        None,
        "unreachable_workspace",
        None,
    ),
    "on the 3l circle": ((0.1, 0.2, 0.3), 3 * L * e(0.7), (False,) * 3, None, None, "ok", "111"),
    "t2 = pi split t1+t3 (101, a = 0)": (
        (0.4, PI, 0.3),
        L * e(0.4 + PI + 0.3 + 1.0),
        (False, True, False),
        (0.4 - 0.6, -np.inf, 0.3 - 0.6),
        (0.4 + 0.6, np.inf, 0.3 + 0.6),
        "ok",
        "101",
    ),
    "t3 = pi BAB only the tip": (
        (0.2, 0.5, PI),
        [0.01, 0.01],
        (True, False, True),
        None,
        None,
        "impossible_blocking",
        None,
    ),
    "target at M1 folds joint 3": (
        (0.3, 0.4, 0.5),
        tip((0.3, 0, 0)) / 3,
        (True, False, False),
        None,
        None,
        "ok",
        "001",
    ),
    "target at the origin (011)": ((0.1, 0.2, 0.3), [0.0, 0.0], (False,) * 3, None, None, "ok", "011"),
    "target at the origin, joint 1 only": (
        (0.1, 0.2, 0.3),
        [0.0, 0.0],
        (False, True, True),
        None,
        None,
        "impossible_blocking",
        None,
    ),
    "across +pi without stops": ((PI - 0.01, 0.3, 0.2), None, (False, True, True), None, None, "ok", "100"),
    "across +pi with stops [-pi, pi]": (
        (PI - 0.01, 0.3, 0.2),
        None,
        (False, True, True),
        (-PI, -PI, -PI),
        (PI, PI, PI),
        "ok",
        "100",
    ),
    "101 annulus outer edge": (
        (0.2, 0.8, 0.3),
        (L12 + L) * e(0.9),
        (False, True, False),
        None,
        None,
        "ok",
        "101",
    ),
    "101 annulus inner edge": (
        (0.2, 0.8, 0.3),
        (L12 - L) * e(0.9),
        (False, True, False),
        None,
        None,
        "ok",
        "101",
    ),
    "just outside the 101 annulus": (
        (0.2, 0.8, 0.3),
        (L12 + L) * (1 + 1e-6) * e(0.9),
        (False, True, False),
        None,
        None,
        "impossible_blocking",
        None,
    ),
    "joint 1 stop: joint_limits at the stop": (
        (0.2, 0.5, 0.4),
        None,
        (False, True, True),
        (0.1, -np.inf, -np.inf),
        (0.3, np.inf, np.inf),
        "joint_limits",
        "100",
    ),
    "111 needed from a folded finger": (QF, [0.0, -2.5 * L], (False,) * 3, None, None, "ok", "111"),
    "stops cut the 3-joint family": (
        QF,
        [0.0, -2.5 * L],
        (False,) * 3,
        (-0.4, 2.0, 2.0),
        (0.4, 3.0, 3.0),
        None,
        None,
    ),
    "zero-width stop on joint 2": (
        (0.0, 0.0, 1.0),
        [0.11243852478020872, -0.02340389091761848],
        (False,) * 3,
        (-np.inf, 0.0, -0.5),
        (np.inf, 0.0, np.inf),
        "ok",
        "101",
    ),
}


def _target(name: str, q: tuple[float, float, float], target: object) -> np.ndarray:
    if target is not None:
        return np.asarray(target, float)
    if name.startswith("across"):  # the tip rotated by +0.02 rad about O: t1 crosses +pi
        c, s = math.cos(-0.02), math.sin(-0.02)
        x, y = tip(q)
        return np.array([c * x - s * y, s * x + c * y])
    return tip((q[0] + 0.5, q[1], q[2]))  # joint 1 stop case: needs +0.5 rad, the stop allows +0.1


@pytest.mark.parametrize("name", list(EDGE))
def test_named_edge_case(name: str) -> None:
    q, target, blocked, lo, hi, status, pattern = EDGE[name]
    lo = lo if lo is not None else (-np.inf,) * 3
    hi = hi if hi is not None else (np.inf,) * 3
    target = _target(name, q, target)
    res = solve(q, L, target, limits=lim(lo, hi), blocked=blocked)
    if status is not None:
        assert res.status == status, res
    if pattern is not None:
        assert res.pattern == pattern, res
    # the exact reference agrees on status, minimal size and patterns, nearest distance and fewest moving joints
    check_against_reference(ref_case(q, target, blocked, lo, hi))
    # closed-form truths per case
    if name == "outside 3l AAA nearest is stretched":
        assert res.distance == pytest.approx(L, abs=EPS)
        assert np.allclose(res.tip, [0.0, 3 * L], atol=EPS)
    if name == "on the 3l circle":
        assert [math.remainder(v, 2 * PI) for v in res.q] == pytest.approx([0.7, 0.0, 0.0], abs=1e-4)
    if name.startswith("t2 = pi split"):
        assert res.dq == pytest.approx((0.5, 0.0, 0.5), abs=1e-12)  # the min-ΣΔθ² split of the 1.0 rad turn
    if name == "target at M1 folds joint 3":
        assert math.remainder(res.q[2], 2 * PI) == pytest.approx(PI, abs=1e-9) or math.remainder(
            res.q[2], 2 * PI
        ) == pytest.approx(-PI, abs=1e-9)
    if name == "across +pi without stops":
        assert res.dq[0] == pytest.approx(0.02, abs=1e-12)
    if name == "across +pi with stops [-pi, pi]":
        assert res.dq[0] == pytest.approx(0.02 - 2 * PI, abs=1e-12)  # the other representative
    if name == "just outside the 101 annulus":
        assert res.distance == pytest.approx(1e-6 * (L12 + L), rel=1e-6)
    if name == "joint 1 stop: joint_limits at the stop":
        assert res.q[0] == 0.3 and res.on_stop == (True, False, False)
        r3 = float(np.hypot(*tip(q)))
        assert res.distance == pytest.approx(2 * r3 * math.sin(0.4 / 2), rel=1e-12)  # chord of the missing 0.4 rad
    if name == "BBB elsewhere":
        assert res.distance == pytest.approx(0.01, abs=1e-15) and res.q == q


def test_three_joint_existence_is_exact_without_sampling(monkeypatch: pytest.MonkeyPatch) -> None:
    """The candidate set of §4.2 alone decides 3-joint reachability within stops (sampling switched off)."""
    from test_ik_properties import make_cases

    monkeypatch.setattr(solver, "FAMILY_SAMPLES", 0)
    c = make_cases(1500, seed=99)
    c["blocked"][:] = False  # all three joints free
    tally = check_against_reference(c)
    assert tally["ok"] > 300 and tally["joint_limits"] > 100, tally


def test_imposed_orientation_phi() -> None:
    target = np.array([0.0, -2.5 * L])
    free = solve(QF, L, target)
    for phi in (PI, 3.0, -3.1):
        res = solve(QF, L, target, phi=phi)
        assert res.status == "ok" and res.distance <= EPS
        assert math.remainder(sum(res.q) - phi, 2 * PI) == pytest.approx(0.0, abs=1e-12)  # θ* imposed
        w = target - L * e(phi)
        assert float(np.hypot(*w)) <= 2 * L  # Ad111 feasibility held
    # |W| > 2l: infeasible θ*, falls back to the free (minimal ΣΔθ²) choice
    res = solve(QF, L, target, phi=0.0)
    assert float(np.hypot(*(target - L * e(0.0)))) > 2 * L
    assert res.status == "ok" and res.q == free.q


def test_paper_and_min_displacement_tie_breaks_differ_where_they_should() -> None:
    # a point on both joint 3's circle (centre M2, radius l) and joint 1's circle (centre O, radius |M3|)
    q = (0.0, 0.0, 1.2)
    m2 = np.array(fk(q, L)[1])
    r = float(np.hypot(*tip(q)))
    # circle-circle intersection in closed form
    d = float(np.hypot(*m2))
    a = (r * r - L * L + d * d) / (2 * d)
    h = math.sqrt(r * r - a * a)
    u = m2 / d
    v = np.array([-u[1], u[0]])
    cands = [a * u + h * v, a * u - h * v]
    p = max(cands, key=lambda c: float(np.hypot(*(c - tip(q)))))
    paper = solve(q, L, p)
    mind = solve(q, L, p, tie_break="min_displacement")
    assert paper.pattern == "001"  # paper order: 001 before 100
    assert paper.status == mind.status == "ok"
    assert sum(x * x for x in mind.dq) <= sum(x * x for x in paper.dq) + 1e-15
    assert mind.pattern in ("001", "100")


def test_fk_closed_forms() -> None:
    assert fk((0, 0, 0), L)[2] == pytest.approx((0.0, 3 * L), abs=1e-15)
    assert fk((PI / 2, 0, 0), L)[2] == pytest.approx((3 * L, 0.0), abs=1e-15)
    m1, m2, m3 = fk((0.0, PI / 2, PI / 2), L)
    assert m1 == pytest.approx((0.0, L), abs=1e-15)
    assert m2 == pytest.approx((L, L), abs=1e-15)
    assert m3 == pytest.approx((L, 0.0), abs=1e-15)


def test_jacobian_matches_central_differences_of_fk() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(-PI, PI, 3)
        num = np.empty((2, 3))
        h = 1e-6
        for j in range(3):
            dq = np.zeros(3)
            dq[j] = h
            num[:, j] = (tip(q + dq) - tip(q - dq)) / (2 * h)
        assert np.allclose(jacobian(q, L), num, atol=1e-9)


def test_walker_advances_only_on_success_and_keeps_fk_points() -> None:
    q0 = (0.2, 0.4, 0.3)
    w = IKWalker(L, q0)
    assert w.k == 1 and np.allclose(w.m3, tip(q0))  # D10: initialised from θ0
    qs = [(0.25, 0.4, 0.3), (0.25, 0.5, 0.35), (0.25, 0.45, 0.4)]
    targets = [tip(q) for q in qs]
    steps = w.run(
        [targets[0], [0.0, 5 * L], targets[1], targets[2], [0.01, 0.01]],
        [(False,) * 3, (False,) * 3, (True, False, False), (True, False, False), (True, True, True)],
    )
    assert [s.k for s in steps] == [1, 2, 2, 3, 4]  # k unchanged after the unreachable target (D11)
    assert [s.advanced for s in steps] == [True, False, True, True, False]
    assert steps[1].result.status == "unreachable_workspace" and "STEP 6" in steps[1].message
    assert steps[4].result.status == "impossible_blocking" and "STEP 31" in steps[4].message
    assert steps[2].result.dq[0] == 0.0 and steps[3].result.dq[0] == 0.0  # joint 1 blocked from step 3 on
    assert w.k == 4
    assert np.allclose(w.m3, tip(w.q), atol=1e-15) and np.allclose(w.m3, targets[2], atol=EPS)
    assert np.allclose(w.m1, fk(w.q, L)[0]) and np.allclose(w.m2, fk(w.q, L)[1])


def test_walker_names_the_joints_on_stops() -> None:
    w = IKWalker(L, (0.2, 0.5, 0.4), limits=[(0.1, 0.3), None, None])
    st = w.step(tip((0.7, 0.5, 0.4)), (False, True, True))
    assert st.result.status == "joint_limits" and st.message.endswith("for L1") and not st.advanced
    assert w.q == (0.2, 0.5, 0.4) and w.k == 1


def _three_joint_cases(n: int, seed: int, stops: bool) -> list[tuple[np.ndarray, np.ndarray, list]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray, list]] = []
    while len(out) < n:
        q = rng.uniform(-PI, PI, 3)
        lo = q - rng.uniform(0.3, 2.5, 3) if stops else np.full(3, -np.inf)
        hi = q + rng.uniform(0.3, 2.5, 3) if stops else np.full(3, np.inf)
        p = rng.uniform(-3 * L, 3 * L, 2)
        res = solve(q, L, p, limits=lim(lo, hi))
        if res.ok and res.pattern == "111":
            out.append((q, p, lim(lo, hi)))
    return out


def verify_111(res: solver.IKResult, q: np.ndarray, p: np.ndarray, lims: list) -> float:
    """solve's 3-joint answer checked directly (ok, every joint moved, FK on P, inside the stops); its ΣΔθ²."""
    assert res.ok and res.pattern == "111", res
    assert float(np.hypot(*(tip(res.q) - p))) <= EPS, res
    for j, (a, b) in enumerate(lims):
        assert (a is None or res.q[j] >= a) and (b is None or res.q[j] <= b), (j, res)
    assert res.dq == pytest.approx(tuple(np.array(res.q) - q), abs=1e-15)
    return float(np.sum(np.square(res.dq)))


def nearest_rep(theta: np.ndarray, prev: float, lo: float, hi: float) -> np.ndarray:
    """The representative θ + 2πk inside [lo, hi] nearest prev (prev inside), NaN where there is none."""
    c = prev + (theta - prev + PI) % (2 * PI) - PI
    best = np.full_like(c, np.nan)
    for cand in (c + 2 * PI, c - 2 * PI, c):  # c last: |c - prev| <= π is the nearest when admissible
        best = np.where((cand >= lo) & (cand <= hi), cand, best)
    return best


def family_samples_min_cost(q: np.ndarray, p: np.ndarray, lims: list, n: int = 20_001) -> float:
    """min ΣΔθ² over a dense sampling of the family FK(t) = P: t1 on n points of the circle, both elbows,
    every joint at its representative nearest q_prev inside the stops. Each sample is verified by FK, so
    this is an upper bound of the optimum (inf when no sample is admissible)."""
    lo = [-np.inf if a is None else a for a, _ in lims]
    hi = [np.inf if b is None else b for _, b in lims]
    t1 = q[0] + np.linspace(-PI, PI, n)
    w = p[None, :] - L * np.stack([np.sin(t1), np.cos(t1)], axis=1)
    c3 = (np.sum(w * w, axis=1) - 2 * L * L) / (2 * L * L)
    inside = np.abs(c3) <= 1.0
    best = math.inf
    for sign in (1.0, -1.0):
        t3 = sign * np.arccos(np.clip(c3, -1.0, 1.0))
        t2 = np.arctan2(w[:, 0], w[:, 1]) - t1 - 0.5 * t3
        cand = np.stack([nearest_rep(t, q[j], lo[j], hi[j]) for j, t in enumerate((t1, t2, t3))], axis=1)
        good = inside & ~np.isnan(cand).any(axis=1)
        good &= np.hypot(*(fk_tip(np.nan_to_num(cand), L) - p).T) <= EPS
        if good.any():
            best = min(best, float(np.min(np.sum((cand[good] - q) ** 2, axis=1))))
    return best


@pytest.mark.parametrize("stops", [False, True])
def test_three_joint_choice_is_never_worse_than_searches(stops: bool) -> None:
    """min ΣΔθ² s.t. FK(q) = P within the stops: neither scipy SLSQP from many starts nor a dense sampling of
    the family finds a clearly lower value (one-sided: a search may miss, it never beats the optimum)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(11)
    sampled = 0
    for q, p, lims in _three_joint_cases(8, 21 + stops, stops):
        res = solve(q, L, p, limits=lims)
        mine = verify_111(res, q, p, lims)
        dense = family_samples_min_cost(q, p, lims)
        assert mine <= dense + 1e-6, (q, p, mine, dense)
        sampled += math.isfinite(dense)
        bounds = [(a if a is not None else -10.0, b if b is not None else 10.0) for a, b in lims]
        for _ in range(25):
            x0 = np.array([rng.uniform(lo_, hi_) for lo_, hi_ in bounds]) if stops else q + rng.uniform(-PI, PI, 3)
            r = minimize(
                lambda x, q=q: float(np.sum((x - q) ** 2)),
                x0,
                jac=lambda x, q=q: 2.0 * (x - q),
                method="SLSQP",
                bounds=bounds,
                constraints=[
                    {
                        "type": "eq",
                        "fun": lambda x, p=p: (tip(x) - p) / L,
                        "jac": lambda x: tip_columns(np.asarray(x, float), L, (0, 1, 2)) / L,
                    }
                ],
                options={"ftol": 1e-14, "maxiter": 200},
            )
            # a comparison point only if it is one: on P and inside the bounds (whatever SLSQP reports)
            feasible = float(np.hypot(*(tip(r.x) - p))) <= EPS and all(
                a <= x <= b for x, (a, b) in zip(r.x, bounds, strict=True)
            )
            if feasible:
                assert mine <= float(np.sum((r.x - q) ** 2)) + 1e-6, (q, p, mine, r.x)
    # the dense sampling of the family is a deterministic geometric construction, not a search: with these
    # seeds every case has admissible samples (so the comparison above is never vacuous)
    assert sampled == 8


def test_golden_refiner_is_never_worse_than_scipys() -> None:
    """The default refiner (own golden section) against scipy's bounded minimize_scalar on the same bracket:
    both results verified, the default's ΣΔθ² never above scipy's (one-sided: scipy is a search too)."""
    for q, p, lims in _three_joint_cases(20, 5, True):
        old = solver.family_refiner()
        try:
            solver.family_refiner("scipy")
            a = solve(q, L, p, limits=lims)
            solver.family_refiner("golden")
            b = solve(q, L, p, limits=lims)
        finally:
            solver.family_refiner(old)
        scipy_cost = verify_111(a, q, p, lims)
        golden_cost = verify_111(b, q, p, lims)
        assert golden_cost <= scipy_cost + 1e-9, (q, p, golden_cost, scipy_cost)
