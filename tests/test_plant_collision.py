"""The plant's link collision check (issue 18, point 5) against independent geometry.

Truth: each link sampled densely (the sampled distance exceeds the true one by at most half the spacing),
the joint points written out here from the paper's forward kinematics and the bases' rotations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip import dbc
from cangrip.hil_sim.plant import CollisionParams, LinkParams, ObjectParams, Plant, PlantConfig, ring_grasp
from cangrip.hil_sim.plant.dynamics import rotation
from cangrip.hil_sim.plant.plant import c_kernel_available, kernel_functions
from cangrip.hil_sim.plant_map import event_frame

L = 0.04
N = 2001
M = 401  # samples of the other finger's links (finger-finger pairs)


def _world_points(q: np.ndarray, pos: np.ndarray, ang: float) -> np.ndarray:
    a = np.cumsum(q)
    loc = [np.zeros(2)]
    for h in a:
        loc.append(loc[-1] + L * np.array([math.sin(h), math.cos(h)]))
    c, s = math.cos(ang), math.sin(ang)
    R = np.array([[c, -s], [s, c]])
    return np.array([pos + R @ p for p in loc])


def _samples(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + np.linspace(0.0, 1.0, N)[:, None] * (b - a)


@pytest.mark.parametrize("kernel", ["numba", "c"])
def test_link_depths_against_sampled_links(kernel: str) -> None:
    if kernel == "c" and not c_kernel_available():
        pytest.skip("the C kernel is not built (tools/build_ckernel.py)")
    link_depths = kernel_functions(kernel)[1]
    rng = np.random.default_rng(7)
    half = 0.5 * L / (N - 1)
    n = 3
    counted = {"disc": 0, "dive": 0, "finger": 0}
    for case in range(80):
        q = rng.uniform(-math.pi, math.pi, (n, 3))
        pos = rng.uniform(-0.06, 0.06, (n, 2))
        ang = rng.uniform(-math.pi, math.pi, n)
        radius = float(rng.uniform(0.005, 0.03))
        c = rng.uniform(-0.03, 0.03, 2)
        if case % 2:  # a disc on finger 1's tip: the distal link's dive rule
            c = _world_points(q[0], pos[0], ang[0])[3] + rng.uniform(-0.5, 0.5, 2) * radius
        rho = float(rng.choice([0.0, 0.003]))
        out = np.empty((n, 3, n + 1))
        pts = np.empty((n, 4, 2))
        link_depths(q, pos, rotation(ang), L, True, c[0], c[1], radius, rho, pts, out)
        world = [_world_points(q[i], pos[i], ang[i]) for i in range(n)]
        for i in range(n):
            assert np.allclose(pts[i], world[i], atol=1e-15)
            tip_c = float(np.hypot(*(world[i][3] - c)))
            for k in range(3):
                s = _samples(world[i][k], world[i][k + 1])
                dist = float(np.min(np.hypot(*(s - c).T)))
                want = tip_c - dist if (k == 2 and tip_c <= radius + rho) else radius + rho - dist
                counted["dive" if (k == 2 and tip_c <= radius + rho) else "disc"] += 1
                assert want - 1e-15 <= out[i, k, 0] <= want + half + 1e-15
                for j in range(n):
                    if j == i:
                        assert out[i, k, 1 + j] == -math.inf
                        continue
                    best = -math.inf
                    s2 = s[:: (N - 1) // (M - 1)]
                    for m in range(3):
                        t = world[j][m] + np.linspace(0.0, 1.0, M)[:, None] * (world[j][m + 1] - world[j][m])
                        d = np.hypot(s2[:, None, 0] - t[None, :, 0], s2[:, None, 1] - t[None, :, 1])
                        best = max(best, 2 * rho - float(d.min()))
                    counted["finger"] += 1
                    # both links sampled at M points: half a spacing on each bounds the error
                    assert best - 1e-15 <= out[i, k, 1 + j] <= best + L / (M - 1) + 1e-15
    assert min(counted.values()) > 20


def _plant_with(q_override: dict[int, tuple[float, float, float]]) -> Plant:
    links = LinkParams()
    g = ring_grasp(3, 0.025, 2.0, links, 2e4)
    q0 = g.q0.copy()
    for i, q in q_override.items():
        q0[i] = q
    cfg = PlantConfig(bases=g.bases, obj=ObjectParams(mass_kg=1e9, inertia_kgm2=1e9),
                      collision=CollisionParams(link_radius_m=0.003))
    return Plant(cfg, seed=1, q0=q0)


def test_an_episode_is_one_event_with_its_deepest_depth_and_length() -> None:
    # finger 1 straight at the disc: link 3 goes through the centre, 0.12 m reach from 0.085 m away
    p = _plant_with({0: (0.0, 0.0, 0.0)})
    depth0 = float(p.link_depths()[0].max())
    for _ in range(5):
        p.step([np.zeros(3)] * 3)
    evs = [e for e in p.events if e.kind == "collision"]
    assert evs and all(e.finger == 0 for e in evs)
    eps = [c for c in p.collisions if c["finger"] == 1]
    assert {c["link"] for c in eps} == {e.joint + 1 for e in evs}
    assert all(c["ticks"] == 5 and c["tick"] == 1 and c["other"] == "object" for c in eps)
    assert max(c["depth_m"] for c in eps) >= depth0 * 0.99 > 0.0
    # the DBC code of the event: Event "collision", Joint = the link
    proto = dbc.load_protocol()
    info = proto.info("PlantEvent")
    ev_raw = {v: k for k, v in next(s for s in info.signals if s.name == "Event").choices.items()}
    kind_raw = {v: k for k, v in next(s for s in info.signals if s.name == "Kind").choices.items()}
    frame = event_frame(evs[0], ev_raw, kind_raw)
    assert frame is not None and frame["Event"] == ev_raw["collision"] and frame["Joint"] == evs[0].joint + 1


def test_a_grasp_with_clear_links_reports_nothing_and_disabled_skips_it() -> None:
    p = _plant_with({})
    for _ in range(3):
        p.step([np.zeros(3)] * 3)
    assert p.collisions == [] and not [e for e in p.events if e.kind == "collision"]
    links = LinkParams()
    g = ring_grasp(3, 0.025, 2.0, links, 2e4)
    q0 = g.q0.copy()
    q0[0] = (0.0, 0.0, 0.0)
    off = Plant(PlantConfig(bases=g.bases, collision=CollisionParams(enabled=False)), seed=1, q0=q0)
    off.step([np.zeros(3)] * 3)
    assert off.collisions == []
