"""The node's IK keeps away from a two-joint pattern's singularity (``solve(min_conditioning=)``).

The regression: in the 1 s split8 run finger 8 followed 0.9 mm tip steps with the paper's 011 pair
(θ1 fixed) stretching towards θ3 = 0; the joint step per target grew as 1/σ_min of the pair's Jacobian
(0.03 -> 0.17 rad) and the switch to 101 when 011 ran out of reach stepped the joint velocity: the
estimator latched an encoder jump.

Truths, written here: the tip by FK, the Jacobian's columns and σ_min by numpy's SVD (tests/ik_reference.py),
the first-order bound |Δq| <= |Δp| / σ_min, and the admissible two-joint solutions enumerated from the law of
cosines (tests/ik_exact.py's candidate generator).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from ik_exact import _two_link, fk_points
from ik_reference import fk_tip, tip_columns

from cangrip.firmware_py.kinematics import PATTERN_ORDER, IKResult, Obstacles, clearance, solve
from cangrip.firmware_py.wire import IK_MIN_CONDITIONING

L = 0.04
LIMITS = [(-math.pi / 2, math.pi / 2), (-2.6, 2.6), (-2.6, 2.6)]
PAIRS: list[tuple[int, ...]] = [s for s in PATTERN_ORDER if len(s) == 2]


def _tip(q: tuple[float, float, float]) -> np.ndarray:
    return fk_tip(np.asarray(q, dtype=float), L)


def _sigma(q: tuple[float, float, float], joints: tuple[int, ...]) -> float:
    """σ_min / l of the moving joints' Jacobian at q (numpy SVD)."""
    j = tip_columns(np.asarray(q, dtype=float), L, joints)
    return float(np.linalg.svd(j, compute_uv=False)[-1]) / L


def _moving(pattern: str) -> tuple[int, ...]:
    return tuple(j for j in range(3) if pattern[j] == "1")


def _walk(q0: tuple[float, float, float], step: tuple[float, float], n: int, c: float
          ) -> list[tuple[tuple[float, float, float], np.ndarray, IKResult]]:
    """The split8 finger-8 situation: tip targets in a line, the object's disc just above each target."""
    out = []
    q = q0
    p0 = _tip(q0)
    for k in range(1, n + 1):
        tgt = p0 + k * np.asarray(step)
        obs = Obstacles.of(discs=[(tgt[0], tgt[1] + 0.025, 0.025)])
        res = solve(q, L, (float(tgt[0]), float(tgt[1])), limits=LIMITS, obstacles=obs, min_conditioning=c)
        out.append((q, tgt, res))
        q = res.q
    return out


Q8 = (1.5029, -1.6042, -1.0164)  # finger 8 at 0.24 s of the 1 s split8 run (JointAngles_F8)
STEP8 = (-0.0009, 0.00019)  # its TipTarget step per host tick around 0.6 s, m


def test_the_paper_order_alone_runs_the_pair_into_its_singularity() -> None:
    """Without the guard: the regression (011 kept while σ_min falls; the joint step per tip step blows up)."""
    walk = _walk(Q8, STEP8, 22, 0.0)
    assert all(r.ok for _, _, r in walk)
    ratios = [float(np.linalg.norm(r.dq)) / float(np.linalg.norm(STEP8)) for _, _, r in walk]
    sig = [_sigma(r.q, _moving(r.pattern)) for _, _, r in walk]
    assert min(sig) < 0.1 and max(ratios) > 150.0  # rad per m of tip: > 0.13 rad for 0.9 mm


def test_the_node_guard_bounds_the_joint_step_by_the_tip_step() -> None:
    """With the node's guard: every answer reaches its target (FK), keeps clear of the disc, moves the
    minimal number of joints (as the paper's answer), its moving joints keep σ_min >= c·l (SVD), and the
    joint step obeys the first-order bound |Δq| <= |Δp| / σ_min; no chatter between patterns."""
    c = IK_MIN_CONDITIONING
    assert 0.0 < c <= 0.5
    walk = _walk(Q8, STEP8, 40, c)
    paper = _walk(Q8, STEP8, 40, 0.0)
    dp = float(np.linalg.norm(STEP8))
    patterns = []
    for (q_prev, tgt, r), (_, _, r0) in zip(walk, paper, strict=True):
        assert r.ok
        assert np.linalg.norm(_tip(r.q) - tgt) <= 1e-9 * L * 10
        assert clearance(r.q, L, Obstacles.of(discs=[(tgt[0], tgt[1] + 0.025, 0.025)]), 1e-9 * L) >= -1e-9 * L
        assert r.n_moving == r0.n_moving == 2
        mv = _moving(r.pattern)
        s_new, s_old = _sigma(r.q, mv), _sigma(q_prev, mv)
        assert s_new >= c - 1e-12
        dq = float(np.linalg.norm(r.dq))
        assert dq <= 1.05 * dp / (min(s_new, s_old) * L)
        assert dq <= 1.05 * dp / (0.9 * c * L)  # the step that left the paper's pattern included
        patterns.append(r.pattern)
    switches = sum(a != b for a, b in itertools.pairwise(patterns))
    assert switches <= 1, patterns


def _pair_solutions(q_prev: tuple[float, float, float], target: np.ndarray, pair: tuple[int, ...]
                    ) -> list[tuple[float, float, float]]:
    """Every admissible (inside the stops, tip on the target) answer of a pair, by the law of cosines."""
    qp = np.asarray([q_prev], dtype=float)
    pts = fk_points(qp, L)
    out = []
    for di, dj in _two_link(qp, pair[0], pair[1], pts, np.asarray([target], dtype=float)):
        q = list(q_prev)
        ok = True
        for j, d in ((pair[0], float(np.ravel(di)[0])), (pair[1], float(np.ravel(dj)[0]))):
            v = q_prev[j] + math.remainder(d, 2.0 * math.pi)
            cands = [v + t for t in (-2.0 * math.pi, 0.0, 2.0 * math.pi) if LIMITS[j][0] <= v + t <= LIMITS[j][1]]
            if not cands:
                ok = False
                break
            q[j] = min(cands, key=lambda x: abs(x - q_prev[j]))
        qq = (q[0], q[1], q[2])
        if ok and np.linalg.norm(_tip(qq) - target) <= 1e-7 * L:
            out.append(qq)
    return out


def test_the_guard_leaves_a_pattern_only_for_a_better_conditioned_one() -> None:
    """Random small target steps: the guarded answer moves as many joints as the paper's. It differs only
    when the paper's pair is within c of its singularity, and then it is either the first pattern of the
    paper's order that keeps σ_min >= c·l, or, when no pair's admissible answer (law of cosines, here) does,
    the best-conditioned of them."""
    c = IK_MIN_CONDITIONING
    rng = np.random.default_rng(3)
    changed = fallback = 0
    for _ in range(400):
        q = tuple(float(rng.uniform(lo + 0.05, hi - 0.05)) for lo, hi in LIMITS)
        q3 = (q[0], q[1], q[2])
        d = rng.normal(size=2)
        tgt = _tip(q3) + d / np.linalg.norm(d) * rng.uniform(1e-4, 2e-3)
        if np.linalg.norm(tgt) > 2.9 * L:
            continue
        r0 = solve(q3, L, (float(tgt[0]), float(tgt[1])), limits=LIMITS)
        r1 = solve(q3, L, (float(tgt[0]), float(tgt[1])), limits=LIMITS, min_conditioning=c)
        assert r1.status == r0.status and r1.n_moving == r0.n_moving
        if not r0.ok or r0.n_moving != 2:
            assert r1.q == r0.q
            continue
        assert np.linalg.norm(_tip(r1.q) - tgt) <= 1e-8 * L
        s0, s1 = _sigma(r0.q, _moving(r0.pattern)), _sigma(r1.q, _moving(r1.pattern))
        every = {pair: [_sigma(x, pair) for x in _pair_solutions(q3, tgt, pair)] for pair in PAIRS}
        assert s1 >= max(max(v, default=0.0) for v in every.values()) - 1e-9 or s1 >= c - 1e-9
        if r1.q == r0.q:
            assert s0 >= c - 1e-9 or all(g < c + 1e-9 for v in every.values() for g in v)
            continue
        changed += 1
        assert s0 < c + 1e-9
        if s1 >= c - 1e-9:  # the first well-conditioned pattern of the paper's order
            first = next(pair for pair in PAIRS if any(g >= c - 1e-9 for g in every[pair]))
            assert _moving(r1.pattern) == first
        else:
            fallback += 1
    assert changed >= 5  # the guard did something to check
    print(f"\nguard: {changed} answers changed, {fallback} of them to the best-conditioned pair")


def test_min_conditioning_out_of_range_is_named() -> None:
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match="min_conditioning"):
            solve((0.1, 0.2, 0.3), L, (0.01, 0.1), min_conditioning=bad)
