"""The host node in closed loop with the real finger MCU nodes and the plant node (in-process virtual bus,
lockstep): a seized joint leads to the decision the reachable set gives, and the PLANT's ground truth
shows the object doing what was decided (re-planned to the closed-form fraction; held still)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

from cangrip.hil_sim.geometry import initial_configurations
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import Scenario, ScheduledFault, Trajectory
from cangrip.host.node import DECIDE_TOL_M

L = 0.04


def _run(sc: Scenario, out: Path) -> dict[str, Any]:
    summaries, _ = asyncio.run(run_inprocess(sc, out, progress=False))
    return summaries


def test_joint1_seized_before_a_long_move_replans_to_the_reachable_fraction(tmp_path: Path) -> None:
    dx = 0.03
    sc = Scenario(duration_s=1.7, trajectory=Trajectory(kind="line", delta=(dx, 0.0, 0.0), start_s=0.3, end_s=1.5),
                  faults=[ScheduledFault(at_s=0.2, kind="seize", finger=1, joint=1)])
    # joint 1 seized at q1: the tip reaches the disc of radius 2l about M1 = l (sin q1, cos q1); finger 1's
    # target (0, 0.06 + x) in its base frame stays in it while x <= x_max (docs/explanation/algorithm.md,
    # "What each motion pattern can reach")
    q1 = float(initial_configurations(sc)[0][0])
    m1x, m1y = L * math.sin(q1), L * math.cos(q1)
    s_star = (math.sqrt((2 * L + DECIDE_TOL_M) ** 2 - m1x**2) + m1y - 0.06) / dx
    assert 0.3 < s_star < 0.8  # (0.41 since the initial configurations keep the last link off the tangent)
    s = _run(sc, tmp_path)
    host, plant = s["host"], s["plant"]
    (d,) = host["decisions"]
    assert d["action"] == "replan" and "finger 1" in d["trigger"], d["reason"]
    assert 0.2 < d["t_s"] <= 0.3
    assert d["scale"] == pytest.approx(s_star, abs=0.02)
    final = plant["truth"][-1]["object_pose"]
    assert final[0] == pytest.approx(d["scale"] * dx, abs=1e-3)  # the plant's object went s* of the way
    assert abs(final[1]) < 1e-3 and not plant["dropped"]
    assert host["rejected"] == {} and host["internal_errors"] == 0


def test_two_joints_seized_mid_move_hold_the_object_where_it_stopped(tmp_path: Path) -> None:
    sc = Scenario(duration_s=1.2, trajectory=Trajectory(kind="line", delta=(0.02, 0.0, 0.0), start_s=0.2, end_s=1.2),
                  faults=[ScheduledFault(at_s=0.45, kind="seize", finger=1, joint=2),
                          ScheduledFault(at_s=0.45, kind="seize", finger=1, joint=3)])
    s = _run(sc, tmp_path)
    host, plant = s["host"], s["plant"]
    (d,) = host["decisions"]
    assert d["action"] == "hold", d["reason"]
    print(f"\nHOLD at {d['t_s']:.3f} s, active {d['active']}: {d['reason']}")
    truth = [r for r in plant["truth"] if r["time_s"] >= d["t_s"] + 0.1]  # once the hold has settled
    x0 = truth[0]["object_pose"]
    assert 0.0005 < x0[0] < 0.01  # it had moved before the seizure
    for r in truth:  # the plant's object stays where the seized finger stopped it
        assert math.dist(r["object_pose"][:2], x0[:2]) < 5e-4, r["time_s"]
    assert host["mode"] == "hold" and not plant["dropped"]
