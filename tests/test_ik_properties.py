"""Property tests of firmware_py.kinematics.solve against forward kinematics and the exact reference.

The reference (tests/ik_exact.py) is an exact finite enumeration, not a search, so the comparisons are
two-sided: the same status, the same minimal number of moving joints and minimal patterns, the same nearest
distance (within solve's tie rule), the same fewest moving joints among nearest configurations. Every result
is also verified directly: FK, dq, blocked joints exactly kept, stops respected.
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ik_exact import TIE, exact_reference, fk_tip

from cangrip.firmware_py.kinematics import PATTERN_ORDER, solve

PAPER_RANK = {s: i for i, s in enumerate(PATTERN_ORDER)}
#: solve's nearest may exceed the exact minimum by its tie allowance (TIE·l: fewer moving joints win) and
#: both may round by ~1e-15·l
NEAREST_TOL = 2 * TIE


def make_cases(n: int, seed: int) -> dict[str, np.ndarray]:
    """Random lengths, angles (some beyond ±π), stops, masks; half random targets, half FK of moved joints."""
    rng = np.random.default_rng(seed)
    l = rng.uniform(0.01, 0.1, n)
    q = rng.uniform(-np.pi, np.pi, (n, 3)) * np.where(rng.uniform(size=(n, 1)) < 0.1, 1.6, 1.0)
    kind = rng.integers(0, 4, (n, 3))  # 0 none, 1 both, 2 lower only, 3 upper only
    lo = np.where((kind == 1) | (kind == 2), q - rng.uniform(0.0, 2.5, (n, 3)), -np.inf)
    hi = np.where((kind == 1) | (kind == 3), q + rng.uniform(0.0, 2.5, (n, 3)), np.inf)
    blocked = rng.uniform(size=(n, 3)) < 0.35
    target = np.empty((n, 2))
    from_fk = rng.uniform(size=n) < 0.5
    r = 3.3 * l * np.sqrt(rng.uniform(size=n))
    a = rng.uniform(-np.pi, np.pi, n)
    target[:] = np.stack([r * np.sin(a), r * np.cos(a)], axis=1)
    moved = (rng.uniform(size=(n, 3)) < 0.6) & ~blocked
    qq = q + np.where(moved, rng.uniform(-np.pi, np.pi, (n, 3)), 0.0)
    target[from_fk] = fk_tip(qq[from_fk], l[from_fk])
    return {"l": l, "q": q, "lo": lo, "hi": hi, "blocked": blocked, "target": target}


def limits_of(lo: np.ndarray, hi: np.ndarray) -> list[tuple[float | None, float | None]]:
    return [
        (float(lo[j]) if math.isfinite(lo[j]) else None, float(hi[j]) if math.isfinite(hi[j]) else None)
        for j in range(3)
    ]


def check_against_reference(c: dict[str, np.ndarray], tie_break: str = "paper") -> Counter[str]:
    """Solve every case, compare with the exact reference; returns the tally (fails on the first disagreement).

    Cases on a knife edge of the tolerance test (a deciding distance within a factor ik_exact.KNIFE of tol·l,
    or a nearest tie within that factor of TIE·l) are counted as "ambiguous" and only verified directly.
    """
    n = len(c["l"])
    l, qp, lo, hi, bl, tg = c["l"], c["q"], c["lo"], c["hi"], c["blocked"], c["target"]
    ref = exact_reference(l, qp, lo, hi, bl, tg)
    results = [
        solve(qp[i], float(l[i]), tg[i], limits=limits_of(lo[i], hi[i]), blocked=tuple(bool(b) for b in bl[i]),
              tie_break=tie_break)
        for i in range(n)
    ]

    def where(i: int) -> str:
        return (
            f"case {i}: l={float(l[i])} q_prev={qp[i].tolist()} lo={lo[i].tolist()} hi={hi[i].tolist()}"
            f" blocked={bl[i].tolist()} P={tg[i].tolist()}: {results[i]}"
        )

    def first(bad: np.ndarray) -> str:
        return where(int(np.flatnonzero(bad)[0])) if bad.any() else ""

    # invariants of every result, checked against FK and the inputs (vectorised)
    q = np.array([r.q for r in results])
    dq = np.array([r.dq for r in results])
    tip = fk_tip(q, l)
    dist = np.hypot(*(tip - tg).T)
    res_tip = np.array([r.tip for r in results])
    res_dist = np.array([r.distance for r in results])
    moving = np.array([[ch == "1" for ch in r.pattern] for r in results])
    n_moving = np.array([r.n_moving for r in results])
    bad = np.any(np.abs(dq - (q - qp)) > 1e-15, axis=1)
    assert not bad.any(), f"dq != q - q_prev: {first(bad)}"
    bad = np.any(np.abs(res_tip - tip) > 1e-12 * l[:, None], axis=1) | (np.abs(res_dist - dist) > 1e-12 * l)
    assert not bad.any(), f"tip or distance != FK: {first(bad)}"
    bad = np.any(bl & (q != qp), axis=1)
    assert not bad.any(), f"a blocked joint moved: {first(bad)}"
    bad = np.any(~bl & ((q < lo) | (q > hi)), axis=1)
    assert not bad.any(), f"outside the stops: {first(bad)}"
    bad = np.any(moving != (np.abs(dq) > 1e-12), axis=1) | (n_moving != moving.sum(axis=1))
    assert not bad.any(), f"pattern or n_moving != the joints that moved: {first(bad)}"
    # never nearer than the exact minimum (no configuration inside the stops can be), knife edge or not
    bad = res_dist < ref.nearest - 1e-14 * l
    assert not bad.any(), f"nearer than the exact minimum: {first(bad)}"
    # the verdicts, two-sided against the exact reference
    tally: Counter[str] = Counter()
    for i, res in enumerate(results):
        tally["ambiguous" if ref.ambiguous[i] else res.status] += 1
        if ref.ambiguous[i]:
            continue
        assert res.status == ref.status[i], f"status vs reference {ref.status[i]}: {where(i)}"
        li = float(l[i])
        if res.status == "ok":
            assert res.distance <= 1e-9 * li, where(i)
            assert res.n_moving == ref.n_min[i], f"not the reference minimum {ref.n_min[i]}: {where(i)}"
            s = tuple(j for j in range(3) if res.pattern[j] == "1")
            if s:
                assert s in ref.minimal[i], f"pattern not minimal {ref.minimal[i]}: {where(i)}"
                if tie_break == "paper":
                    want = min(ref.minimal[i], key=PAPER_RANK.__getitem__)
                    assert s == want, f"paper order wants {want}: {where(i)}"
        else:
            assert abs(res.distance - ref.nearest[i]) <= NEAREST_TOL * li, (
                f"nearest {res.distance / li} l vs exact {ref.nearest[i] / li} l: {where(i)}"
            )
            assert res.n_moving == ref.fewest[i], (
                f"moves more joints than a nearest configuration needs ({ref.fewest[i]}): {where(i)}"
            )
    return tally


def test_bulk_20000_random_cases_agree_with_reference() -> None:
    cases = make_cases(20_000, seed=20261212)
    tally = check_against_reference(cases)
    # knife edges of the tolerance test: random targets essentially never land within 10x of tol·l
    assert tally["ambiguous"] <= 2, tally
    for status in ("ok", "unreachable_workspace", "impossible_blocking", "joint_limits"):
        assert tally[status] > 500, tally  # every status is exercised in bulk


def test_degenerate_cases_agree_with_reference() -> None:
    """Folds (angles 0, ±π, ±2π/3...), zero-width, touching and wider-than-2π stops, targets on O, M1, M2 and
    on the l, 2l, 3l circles: the exact reference's continua, where a search would be least reliable."""
    from test_ik_exact import validation_cases

    tally = check_against_reference(validation_cases(4000, seed=2027))
    assert tally["ambiguous"] <= 2, tally
    for status in ("ok", "unreachable_workspace", "impossible_blocking", "joint_limits"):
        assert tally[status] > 50, tally


def test_min_displacement_tie_break_agrees_with_reference() -> None:
    tally = check_against_reference(make_cases(2_000, seed=7), tie_break="min_displacement")
    assert tally["ok"] > 500


@st.composite
def edgy_case(draw: st.DrawFn) -> dict[str, np.ndarray]:
    """Angles on special values (0, ±π, ±π/2, ±2π/3), stops touching q_prev, targets on circles/points."""
    special = st.sampled_from([0.0, math.pi, -math.pi, math.pi / 2, -math.pi / 2, 2 * math.pi / 3, -2 * math.pi / 3])
    ang = st.one_of(special, st.floats(-math.pi, math.pi))
    l = draw(st.sampled_from([0.04, 0.01, 0.1, 1.0]))
    q = np.array([draw(ang) for _ in range(3)])
    lo = np.array([draw(st.sampled_from([-np.inf, q[j], q[j] - draw(st.floats(0, 2))])) for j in range(3)])
    hi = np.array([draw(st.sampled_from([np.inf, q[j], q[j] + draw(st.floats(0, 2))])) for j in range(3)])
    bl = np.array([draw(st.booleans()) for _ in range(3)])
    pick = draw(st.integers(0, 5))
    qq = q.copy()
    for j in range(3):
        if not bl[j] and draw(st.booleans()):
            qq[j] = draw(ang)
    pts = [np.zeros(2), fk_tip(np.array([q[0], 0, 0]), l) / 3, fk_tip(q, l), fk_tip(qq, l)]
    if pick < 4:
        tg = pts[pick]
    elif pick == 4:
        a = draw(ang)
        tg = draw(st.sampled_from([3.0, 1.0, 2.0, 3.0001])) * l * np.array([math.sin(a), math.cos(a)])
    else:
        tg = np.array([draw(st.floats(-3.2, 3.2)), draw(st.floats(-3.2, 3.2))]) * l
    return {
        "l": np.array([l]),
        "q": q[None],
        "lo": lo[None],
        "hi": hi[None],
        "blocked": bl[None],
        "target": tg[None],
    }


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(edgy_case())
def test_edge_ish_cases_agree_with_reference(case: dict[str, np.ndarray]) -> None:
    check_against_reference(case)


@pytest.mark.parametrize("bad", [{"l": 0.0}, {"l": math.nan}, {"target": (math.inf, 0.0)}])
def test_bad_input_is_a_clear_value_error(bad: dict[str, object]) -> None:
    args: dict[str, object] = {"q_prev": (0.0, 0.0, 0.0), "l": 0.04, "target": (0.0, 0.1)}
    args.update(bad)
    with pytest.raises(ValueError, match="solve:"):
        solve(args["q_prev"], args["l"], args["target"])  # type: ignore[arg-type]


def test_q_prev_outside_stops_is_rejected_with_the_joint_named() -> None:
    with pytest.raises(ValueError, match=r"q_prev\[1\]"):
        solve((0.0, 1.0, 0.0), 0.04, (0.0, 0.1), limits=[None, (-0.5, 0.5), None])
    with pytest.raises(ValueError, match="joint 3"):
        solve((0.0, 0.0, 0.0), 0.04, (0.0, 0.1), limits=[None, None, (1.0, -1.0)])
