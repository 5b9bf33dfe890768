"""The IK's obstacle preference (issue 18, point 5) against independent geometry.

Truths: distances by brute force (dense sampling of the links, whose error is bounded by half the sample
spacing), the two elbows of a pair from the law of cosines written here, and the solver without obstacles
for the "old inputs answer as before" property.
"""

# ruff: noqa: E741

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from cangrip.firmware_py.kinematics import Obstacles, solve
from cangrip.firmware_py.kinematics.obstacles import (
    clearance,
    clearance_batch,
    link_gaps,
    point_segment_distance,
    segment_distance,
)

L = 0.04
N_SAMPLES = 4001  # points per link: the sampled distance exceeds the true one by at most spacing / 2


def _joints(q: tuple[float, float, float], l: float = L) -> np.ndarray:
    """O, M1, M2, M3 written out here (not the package's FK)."""
    a = np.cumsum(q)
    pts = [np.zeros(2)]
    for h in a:
        pts.append(pts[-1] + l * np.array([math.sin(h), math.cos(h)]))
    return np.array(pts)


def _samples(a: np.ndarray, b: np.ndarray, n: int = N_SAMPLES) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)[:, None]
    return a + s * (b - a)


def test_point_segment_distance_brute_force() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        a, b, p = rng.uniform(-0.1, 0.1, (3, 2))
        pts = _samples(a, b)
        brute = float(np.min(np.hypot(*(pts - p).T)))
        d = point_segment_distance(p[0], p[1], a[0], a[1], b[0], b[1])
        half = 0.5 * float(np.hypot(*(b - a))) / (N_SAMPLES - 1)
        assert d <= brute + 1e-15 and brute <= d + half + 1e-15


def test_segment_distance_brute_force_including_crossings() -> None:
    rng = np.random.default_rng(2)
    crossings = 0
    for _ in range(200):
        a, b, c, d = rng.uniform(-0.05, 0.05, (4, 2))
        p1 = _samples(a, b, 801)
        p2 = _samples(c, d, 801)
        diff = p1[:, None, :] - p2[None, :, :]
        brute = float(np.min(np.hypot(diff[..., 0], diff[..., 1])))
        got = segment_distance(*a, *b, *c, *d)
        h = 0.5 * (float(np.hypot(*(b - a))) + float(np.hypot(*(d - c)))) / 800
        crossings += got == 0.0
        assert got <= brute + 1e-15 and brute <= got + h + 1e-15
    assert crossings > 10  # the crossing branch was exercised


def test_link_gaps_against_sampled_links() -> None:
    """Links 1 and 2 (and link 3 when its tip is away from the disc): the gap is the sampled distance minus
    the radii; link 3 with its tip in the disc: l cos(angle to the inward normal), negative exactly when the
    sampled link dives below its tip."""
    rng = np.random.default_rng(3)
    seen_dive = seen_touch_ok = 0
    for _ in range(400):
        q = tuple(rng.uniform(-math.pi, math.pi, 3))
        j = _joints(q)
        c = rng.uniform(-0.09, 0.09, 2)
        r = float(rng.uniform(0.0, 0.03))
        rl = float(rng.choice([0.0, 0.003]))
        obs = Obstacles.of(discs=[(c[0], c[1], r)], link_radius=rl)
        gaps = link_gaps(tuple(j[1:].ravel()), obs)
        for k in range(3):
            pts = _samples(j[k], j[k + 1])
            dist = np.hypot(*(pts - c).T)
            brute = float(dist.min())
            half = 0.5 * L / (N_SAMPLES - 1)
            tip_c = float(np.hypot(*(j[3] - c)))
            if k == 2 and tip_c <= r + rl:
                # the angle between the link (M2 -> tip) and the inward normal (tip -> c), by headings
                ang = math.atan2(*(j[3] - j[2])) - math.atan2(*(c - j[3]))
                assert gaps[2] == pytest.approx(L * math.cos(ang), abs=1e-15)
                dive = tip_c - brute  # > 0: part of the link deeper in the disc than its tip
                if dive > half:
                    seen_dive += 1
                    assert gaps[2] < 0.0
                elif gaps[2] > 1e-9:
                    seen_touch_ok += 1
                    assert dive <= half
                continue
            want = brute - r - rl
            assert gaps[k] <= want + 1e-15 and want <= gaps[k] + half + 1e-15
    assert seen_dive > 5 and seen_touch_ok > 0


def test_clearance_batch_matches_scalar() -> None:
    rng = np.random.default_rng(4)
    q = rng.uniform(-math.pi, math.pi, (500, 3))
    obs = Obstacles.of(discs=[(0.02, 0.05, 0.015), (-0.03, 0.02, 0.01)],
                       capsules=[(0.0, 0.08, 0.05, 0.09, 0.004)], link_radius=0.002)
    batch = clearance_batch(q[:, 0], q[:, 1], q[:, 2], L, obs)
    scalar = np.array([clearance(tuple(v), L, obs) for v in q])
    assert np.allclose(batch, scalar, rtol=0.0, atol=1e-15)


def _cases(n: int, seed: int) -> list[tuple[tuple[float, float, float], tuple[float, float], tuple[bool, ...]]]:
    rng = np.random.default_rng(seed)
    out = []
    masks = [(False, False, False), (True, False, False), (False, True, False), (False, False, True)]
    for _ in range(n):
        q = tuple(float(v) for v in rng.uniform(-math.pi, math.pi, 3))
        t = tuple(float(v) for v in rng.uniform(-2.5 * L, 2.5 * L, 2))
        out.append((q, t, masks[int(rng.integers(4))]))
    return out


def test_no_or_far_obstacles_answer_as_before() -> None:
    """None, an empty set and an obstacle far from every link give exactly the choice without obstacles."""
    far = Obstacles.of(discs=[(1.0, 1.0, 0.01)])
    for q, t, bl in _cases(300, 5):
        ref = solve(q, L, t, blocked=bl)
        assert solve(q, L, t, blocked=bl, obstacles=None) == ref
        assert solve(q, L, t, blocked=bl, obstacles=Obstacles()) == ref
        got = solve(q, L, t, blocked=bl, obstacles=far)
        assert (got.q, got.status, got.pattern) == (ref.q, ref.status, ref.pattern)
        assert got.collision_free and got.clearance > 0.8


def _pair_011(q: tuple[float, float, float], t: tuple[float, float]) -> list[tuple[float, float, float]]:
    """Both elbows of joints 2 and 3 (joint 1 kept), by the law of cosines written here."""
    m1 = np.array([L * math.sin(q[0]), L * math.cos(q[0])])
    d = np.array(t) - m1
    dn = float(np.hypot(*d))
    c3 = (dn * dn - 2 * L * L) / (2 * L * L)
    out = []
    for s in (1.0, -1.0):
        t3 = s * math.acos(max(-1.0, min(1.0, c3)))
        a2 = math.atan2(d[0], d[1]) - 0.5 * t3  # heading of link 2
        out.append((q[0], a2 - q[0], t3))
    return out


def _wrapdist(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return max(abs(math.remainder(x - y, 2 * math.pi)) for x, y in zip(a, b, strict=True))


def test_other_elbow_when_the_nearest_crosses_a_disc() -> None:
    """Joint 1 blocked, a disc on the nearest solution's elbow M2: the IK takes the other elbow, whose links
    clear the disc (checked by sampling), and reports the clearance."""
    q = (0.3, 0.8, 0.6)
    t = (0.05, 0.05)
    bl = (True, False, False)
    plain = solve(q, L, t, blocked=bl)
    near, other = sorted(_pair_011(q, t), key=lambda s: _wrapdist(s, q))
    assert _wrapdist(plain.q, near) < 1e-9
    m2 = plain.m2
    obs = Obstacles.of(discs=[(m2[0], m2[1], 0.004)])
    res = solve(q, L, t, blocked=bl, obstacles=obs)
    assert res.ok and _wrapdist(res.q, other) < 1e-9
    j = _joints(res.q)
    brute = min(float(np.min(np.hypot(*(_samples(j[k], j[k + 1]) - np.array(m2)).T))) for k in range(3)) - 0.004
    assert res.collision_free and abs(res.clearance - brute) <= 0.5 * L / (N_SAMPLES - 1) + 1e-15
    # no clear solution at all (a disc on both elbows): the largest clearance, reported as a collision
    both = Obstacles.of(discs=[(m2[0], m2[1], 0.004), (res.m2[0], res.m2[1], 0.004)])
    res2 = solve(q, L, t, blocked=bl, obstacles=both)
    assert res2.ok and not res2.collision_free and res2.clearance < 0.0


def test_margin_prefers_the_wider_clearance() -> None:
    q = (0.3, 0.8, 0.6)
    t = (0.05, 0.05)
    bl = (True, False, False)
    plain = solve(q, L, t, blocked=bl)
    # a disc 1 mm from the nearest solution's M2: collision free, but short of a 2 mm margin
    m2 = np.array(plain.m2)
    c = m2 + np.array([0.0, 0.005])
    obs0 = Obstacles.of(discs=[(c[0], c[1], 0.004)])
    assert solve(q, L, t, blocked=bl, obstacles=obs0).q == plain.q
    obs2 = Obstacles.of(discs=[(c[0], c[1], 0.004)], margin=0.002)
    res = solve(q, L, t, blocked=bl, obstacles=obs2)
    assert res.q != plain.q and res.clearance >= 0.002


def test_three_joint_family_avoids_the_disc() -> None:
    """Targets far out from a bent finger need all three joints: with a disc on the plain choice's M1, the
    member chosen keeps clear of it (checked by sampling), and still moves all three joints."""
    rng = np.random.default_rng(6)
    checked = 0
    for _ in range(150):
        q = tuple(float(v) for v in rng.uniform(-2.5, 2.5, 3))
        rr, a = rng.uniform(2.3 * L, 2.95 * L), rng.uniform(-math.pi, math.pi)
        t = (rr * math.sin(a), rr * math.cos(a))
        plain = solve(q, L, t)
        if not plain.ok or plain.n_moving != 3:
            continue
        m1 = plain.m1
        obs = Obstacles.of(discs=[(m1[0], m1[1], 0.003)])
        res = solve(q, L, t, obstacles=obs)
        assert res.ok and res.n_moving == 3
        assert res.collision_free
        checked += 1
        j = _joints(res.q)
        brute = min(float(np.min(np.hypot(*(_samples(j[k], j[k + 1]) - np.array(m1)).T))) for k in range(3))
        assert brute - 0.003 >= -1e-12 and abs(clearance(res.q, L, obs) - (brute - 0.003)) <= L / N_SAMPLES
    assert checked >= 20


def test_batch_obstacles_in_and_out() -> None:
    base = {"l": L, "q_prev": [0.3, 0.8, 0.6], "blocked": [True, False, False], "target": [0.05, 0.05]}
    plain = solve((0.3, 0.8, 0.6), L, (0.05, 0.05), blocked=(True, False, False))
    lines = [
        base,
        {**base, "obstacles": {"discs": [[plain.m2[0], plain.m2[1], 0.004]]}},
        {**base, "obstacles": {}},
        {**base, "obstacles": {"discs": [[0, 0]]}},
        {**base, "obstacles": {"disks": []}},
    ]
    src = "\n".join(json.dumps(x) for x in lines) + "\n"
    out = subprocess.run([sys.executable, "-m", "cangrip", "ik", "--batch", "-"], input=src, capture_output=True,
                         text=True, check=False)
    assert out.returncode == 2
    rec = [json.loads(x) for x in out.stdout.splitlines()]
    assert list(rec[0]) == ["status", "pattern", "q", "dq", "tip", "distance", "elbows"]
    assert rec[0]["q"] == list(plain.q)
    assert rec[1]["collision_free"] is True and rec[1]["clearance"] > 0 and rec[1]["q"] != rec[0]["q"]
    assert rec[2]["clearance"] is None and rec[2]["collision_free"] is True and rec[2]["q"] == rec[0]["q"]
    assert rec[3] == {"error": "line 4: obstacles.discs[0] must be a list of 3 numbers"}
    assert rec[4] == {"error": "line 5: obstacles: unknown key 'disks'"}


def test_bad_obstacles_name_what() -> None:
    with pytest.raises(ValueError, match="capsule 0"):
        Obstacles.of(capsules=[(0, 0, 1, 1, math.nan)])
    with pytest.raises(ValueError, match="margin"):
        Obstacles.of(margin=-1.0)


def test_walker_passes_the_obstacles_on() -> None:
    from cangrip.firmware_py.kinematics import IKWalker

    q, t = (0.3, 0.8, 0.6), (0.05, 0.05)
    plain = solve(q, L, t, blocked=(True, False, False))
    obs = Obstacles.of(discs=[(plain.m2[0], plain.m2[1], 0.004)])
    st = IKWalker(L, q).step(t, blocked=(True, False, False), obstacles=obs)
    assert st.advanced and st.result == solve(q, L, t, blocked=(True, False, False), obstacles=obs)
    assert st.result.q != plain.q


def test_single_target_flags_take_discs() -> None:
    plain = solve((0.3, 0.8, 0.6), L, (0.05, 0.05), blocked=(True, False, False))
    base = [sys.executable, "-m", "cangrip", "ik", "--target", "0.05", "0.05", "--q-prev", "0.3", "0.8", "0.6",
            "--blocked", "100"]
    out = subprocess.run([*base, "--disc", repr(plain.m2[0]), repr(plain.m2[1]), "0.004"], capture_output=True,
                         text=True, check=True)
    rec = json.loads(out.stdout)
    assert rec["collision_free"] is True and rec["q"] != list(plain.q)
    bad = subprocess.run([*base, "--disc", "0", "0", "-1"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "disc 0" in bad.stderr
