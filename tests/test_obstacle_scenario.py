"""The shipped `avoid` scenario (issue 18, point 5): along the disc's push towards finger 1 the nearest IK
solution would turn finger 1's last link into the disc; with the host's Obstacle frames the MCU keeps its
links clear and the plant reports no collision.

Truths: the links sampled from the plant's true joint angles (series.csv) against the disc's true pose,
and the IK without obstacles chained over the same targets, checked by the same sampling.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

import cangrip.host.node as host_node
from cangrip.firmware_py.kinematics import solve
from cangrip.hil_sim import api
from cangrip.hil_sim.geometry import grasp_from_scenario, initial_configurations, stops_from_scenario
from cangrip.hil_sim.scenario import load_scenario

SCEN = Path(__file__).resolve().parent.parent / "hil_sim" / "scenarios" / "avoid.yaml"
R = 0.025
RHO = 0.003  # the plant's default link radius (CollisionParams)
N = 801


def _dives(q: tuple[float, ...], base: object, centre: np.ndarray, link_m: float) -> tuple[float, float]:
    """(deepest capsule depth of links 1-2 into the disc, deepest dive of link 3 below its tip), m, by
    sampling the links written out here. With the tip off the disc (more than a millimetre from its outline)
    the second is how deep link 3 itself (its centre line) is inside the disc: "below the tip" means nothing there."""
    a = np.cumsum(q)
    loc = [np.zeros(2)]
    for h in a:
        loc.append(loc[-1] + link_m * np.array([math.sin(h), math.cos(h)]))
    w = base.to_world(np.array(loc))  # type: ignore[attr-defined]
    s = np.linspace(0.0, 1.0, N)[:, None]
    d = [float(np.min(np.hypot(*((w[k] + s * (w[k + 1] - w[k])) - centre).T))) for k in range(3)]
    tip_c = float(np.hypot(*(w[3] - centre)))
    body = max(R + RHO - d[0], R + RHO - d[1])
    return body, (tip_c - d[2] if tip_c - R < 1e-3 else R - d[2])


def test_the_nearest_solutions_would_turn_finger_1_into_the_disc() -> None:
    sc = load_scenario(SCEN)
    g = grasp_from_scenario(sc)
    q = tuple(initial_configurations(sc, g)[0])
    stops = stops_from_scenario(sc)
    worst = 0.0
    for x in np.linspace(0.0, -0.03, 200):  # the push, the disc's pose (x, 0, 0)
        pose = np.array([x, 0.0, 0.0])
        res = solve(q, g.link_m, g.tip_targets(pose)[0], limits=stops)
        assert res.ok
        q = res.q
        worst = max(worst, _dives(q, g.bases[0], pose[:2], g.link_m)[1])
    assert worst > 5e-4  # more than half a millimetre deep


@pytest.mark.parametrize("obstacles", [True, False])
def test_avoid_runs_clear_with_the_obstacle_and_collides_without(tmp_path: Path, obstacles: bool,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    if not obstacles:  # the host sends no Obstacle frame: the MCUs' IK knows nothing of the disc
        monkeypatch.setattr(host_node.HostCore, "_obstacle_offsets", lambda self, pose: None)
    rep = api.run(SCEN, out=tmp_path)
    assert rep.outcome == "carried"
    sc = load_scenario(SCEN)
    g = grasp_from_scenario(sc)
    deepest = 0.0
    with open(tmp_path / "series.csv", newline="") as f:
        for row in csv.DictReader(f):
            centre = np.array([float(row["object_x_m"]), float(row["object_y_m"])])
            for i in range(3):
                q = tuple(float(row[f"f{i + 1}_q{j}_rad"]) for j in (1, 2, 3))
                body, dive = _dives(q, g.bases[i], centre, g.link_m)
                deepest = max(deepest, dive)
                assert body < 0.0  # links 1 and 2 always clear of the disc
    if obstacles:
        # no fault injected, none detected: the abrupt but genuine motion of finger 2 at 2.33-2.36 s (torque
        # reversals while its tip hits and leaves the disc) is re-acquired by the estimator, not an encoder jump
        assert rep.faults_injected == [] and rep.faults_detected == []
        assert rep.collisions == []
        assert deepest <= 1e-6  # no link below its tip at any host tick
        assert rep.finger(1).ik_status_counts == {"ok": 247}
    else:
        (c,) = rep.collisions
        assert (c.finger, c.link, c.other) == (1, 3, "object")
        # the plant saw it every tick, the series only every host tick: never deeper than the plant
        assert 5e-4 < deepest <= c.depth_m + 1e-9
