"""Scenario -> grasp, initial angles, trajectory and MCU configuration, checked against hand geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cangrip import dbc
from cangrip.hil_sim.geometry import (
    NO_STOP_RAD,
    Box,
    Disc,
    Grasp,
    ScenarioMapError,
    base_poses_ccw,
    grasp_from_scenario,
    initial_configurations,
    make_grasp,
)
from cangrip.hil_sim.scenario import FingerSetup, ObjectSetup, Scenario, Trajectory, load_scenario
from cangrip.host.scenario_map import (
    Offset,
    check_plan_reach,
    distributor_from_scenario,
    mcu_config_items,
    trajectory_from_scenario,
)
from cangrip.host.trajectory import Line
from cangrip.host.trajectory import Trajectory as HostTrajectory


def _tip_world(base_xy: tuple[float, float], ccw: float, q: np.ndarray, link: float) -> np.ndarray:
    """Fingertip in the world, written out: finger frame (paper angles from +y towards +x) rotated CCW."""
    a = np.cumsum(q)
    local = link * np.array([np.sin(a).sum(), np.cos(a).sum()])
    c, s = math.cos(ccw), math.sin(ccw)
    return np.array(base_xy) + np.array([[c, -s], [s, c]]) @ local


@pytest.mark.parametrize("count", [1, 2, 3, 5, 8])
def test_disc_grasp_bases_contacts_and_initial_angles(count: int) -> None:
    sc = Scenario(fingers=FingerSetup(count=count))
    g = grasp_from_scenario(sc)
    q0 = initial_configurations(sc, g)
    poses = base_poses_ccw(g)
    assert len(poses) == count and q0.shape == (count, 3)
    for i, ((x, y, ccw), q) in enumerate(zip(poses, q0, strict=True)):
        # base on the circle of radius base_radius_m, at polar angle pi + 2 pi i / n (finger 1 on the left)
        assert math.hypot(x, y) == pytest.approx(0.085, abs=1e-12)
        ang = math.pi + 2 * math.pi * i / count
        assert (x, y) == pytest.approx((0.085 * math.cos(ang), 0.085 * math.sin(ang)), abs=1e-12)
        # the finger's +y axis points at the object's centre
        c, s = math.cos(ccw), math.sin(ccw)
        assert (-s, c) == pytest.approx((-x / 0.085, -y / 0.085), abs=1e-12)
        # the tip of the initial configuration is on the disc, on the ray towards the base
        tipw = _tip_world((x, y), ccw, q, 0.04)
        assert tipw == pytest.approx(np.array([0.025 * math.cos(ang), 0.025 * math.sin(ang)]), abs=1e-9)
        assert np.all(q > -2.6) and np.all(q < 2.6)


def test_initial_angles_respect_tight_stops() -> None:
    sc = Scenario(fingers=FingerSetup(limits_rad=((-2.0, 2.0), (-1.6, 0.2), (None, None))))
    g = grasp_from_scenario(sc)
    q0 = initial_configurations(sc, g)
    for (x, y, ccw), q, p in zip(base_poses_ccw(g), q0, g.contact_points_world((0, 0, 0)), strict=True):
        assert _tip_world((x, y), ccw, q, 0.04) == pytest.approx(p, abs=1e-9)
        assert -2.0 < q[0] < 2.0 and -1.6 < q[1] < 0.2


def test_unreachable_stops_and_bad_standoff_are_named() -> None:
    with pytest.raises(ScenarioMapError, match="finger 1: initial configuration"):
        initial_configurations(Scenario(fingers=FingerSetup(limits_rad=((2.0, 2.1), (2.0, 2.1), (2.0, 2.1)))))
    with pytest.raises(ScenarioMapError, match="base_radius_m"):
        grasp_from_scenario(Scenario(fingers=FingerSetup(base_radius_m=0.02)))


def test_box_bases_on_face_middles() -> None:
    sc = Scenario(fingers=FingerSetup(count=4), object=ObjectSetup(shape="box", size_m=(0.05, 0.04)))
    g = grasp_from_scenario(sc)
    # 4 fingers at polar angles pi, 3pi/2, 0, pi/2: the middles of the left, bottom, right, top faces
    mids = [(-0.025, 0.0), (0.0, -0.02), (0.025, 0.0), (0.0, 0.02)]
    out = [(-1, 0), (0, -1), (1, 0), (0, 1)]
    standoff = 0.085 - 0.02
    contacts = g.contact_points_world((0, 0, 0))
    for (x, y, _), m, o, p in zip(base_poses_ccw(g), mids, out, contacts, strict=True):
        assert p == pytest.approx(m, abs=1e-12)
        assert (x, y) == pytest.approx((m[0] + standoff * o[0], m[1] + standoff * o[1]), abs=1e-12)


def test_line_trajectory_is_min_jerk_between_start_and_end() -> None:
    sc = load_scenario("default")  # line delta (0.015, 0.01, 0) from 0.5 s to 5.5 s, duration 6 s
    tr = trajectory_from_scenario(sc)
    assert tr.duration_s == pytest.approx(6.0)
    for t in (0.0, 0.3, 0.5):
        s = tr.sample(t)
        assert s.pose == pytest.approx([0, 0, 0], abs=1e-15) and s.acc == pytest.approx([0, 0, 0], abs=1e-15)
    mid = tr.sample(3.0)  # min-jerk is half-way at half time, with peak speed 15/8 * delta / T
    assert mid.pose == pytest.approx([0.0075, 0.005, 0.0], abs=1e-12)
    assert mid.vel == pytest.approx(np.array([0.015, 0.01, 0.0]) * 15 / 8 / 5.0, abs=1e-12)
    assert tr.sample(5.5).pose == pytest.approx([0.015, 0.01, 0.0], abs=1e-12)
    assert tr.sample(5.9).pose == pytest.approx([0.015, 0.01, 0.0], abs=1e-12)


def test_circle_via_hold_trajectories() -> None:
    circ = dataclasses.replace(Scenario(), trajectory=Trajectory(kind="circle", radius_m=0.01, turns=1.0,
                                                                 start_s=1.0, end_s=3.0))
    tr = trajectory_from_scenario(circ)
    for t in np.linspace(0.0, 6.0, 61):
        p = tr.sample(float(t)).pose
        assert math.hypot(p[0] + 0.01, p[1]) == pytest.approx(0.01, abs=1e-12)
    assert tr.sample(2.0).pose[:2] == pytest.approx([-0.02, 0.0], abs=1e-12)  # half a turn at half time
    assert tr.sample(3.5).pose == pytest.approx([0, 0, 0], abs=1e-12)
    via = dataclasses.replace(Scenario(), trajectory=Trajectory(
        kind="via", via=[(1.0, 0.01, 0.0, 0.0), (2.0, 0.01, 0.01, 0.1)], start_s=0.5))
    tv = trajectory_from_scenario(via)
    assert tv.sample(0.5).pose == pytest.approx([0, 0, 0], abs=1e-15)
    assert tv.sample(1.5).pose == pytest.approx([0.01, 0, 0], abs=1e-12)
    assert tv.sample(2.0).pose == pytest.approx([0.01, 0.005, 0.05], abs=1e-12)  # mid-segment
    assert tv.sample(2.5).pose == pytest.approx([0.01, 0.01, 0.1], abs=1e-12)
    hold = trajectory_from_scenario(dataclasses.replace(Scenario(), trajectory=Trajectory(kind="hold")))
    assert hold.sample(4.0).pose == pytest.approx([0, 0, 0]) and hold.duration_s == pytest.approx(6.0)
    with pytest.raises(ScenarioMapError, match=r"trajectory\.path"):
        trajectory_from_scenario(dataclasses.replace(Scenario(), trajectory=Trajectory(kind="file")))


def test_distributor_gravity_follows_the_scenario() -> None:
    sc = dataclasses.replace(Scenario(), gravity=True)
    res = distributor_from_scenario(sc).solve((0.0, 0.0, 0.0))
    assert res.ok and res.forces_n is not None
    assert res.forces_n.sum(axis=0) == pytest.approx([0.0, 0.1 * 9.81], abs=1e-6)  # holds the weight


def test_config_items_encode_and_carry_the_scenario() -> None:
    stops = ((-1.0, 1.0), (None, 2.0), (-2.0, None))
    sc = Scenario(fingers=FingerSetup(link_length_m=0.05, limits_rad=stops))
    items = mcu_config_items(sc)
    by = {(it.param, it.index): it.value for it in items}
    assert by[(dbc.ParamId.LINK_LENGTH, 0)] == 0.05
    assert [by[(dbc.ParamId.JOINT_STOP_LO, j)] for j in (1, 2, 3)] == [-1.0, -NO_STOP_RAD, -2.0]
    assert [by[(dbc.ParamId.JOINT_STOP_HI, j)] for j in (1, 2, 3)] == [1.0, 2.0, NO_STOP_RAD]
    assert by[(dbc.ParamId.TORQUE_LIMIT, 1)] == 0.5
    assert len(by) == len(items)  # no parameter written twice
    proto = dbc.load_protocol()
    enc = proto.encoder("ConfigWrite", 1)
    for it in items:  # every item fits the wire format
        msg = enc.encode({"ParamId": int(it.param), "Index": it.index, "Value": it.value})
        res = proto.decode(msg)
        assert isinstance(res, dbc.Accepted)
        assert res.values["Value"] == pytest.approx(it.value, rel=1e-6)


def test_offset_moves_poses_and_keeps_derivatives() -> None:
    base = trajectory_from_scenario(load_scenario("default"))
    off = Offset(base, (0.001, -0.002, 0.05))
    for t in (0.0, 1.0, 3.0, 6.0):
        a, b = base.sample(t), off.sample(t)
        assert b.pose == pytest.approx(a.pose + np.array([0.001, -0.002, 0.05]), abs=1e-15)
        assert b.vel == pytest.approx(a.vel, abs=1e-15) and b.acc == pytest.approx(a.acc, abs=1e-15)
    assert off.duration_s == base.duration_s
    with pytest.raises(ScenarioMapError, match="Offset"):
        Offset(base, (0.0, math.nan, 0.0))


def _reach_by_sample(grasp: Grasp, plan: HostTrajectory, samples: int) -> str | None:
    """The first sampled time whose pose puts a tip target beyond reach, by each sample's own
    ``Grasp.check_reach`` (what ``check_plan_reach`` must report), or None."""
    for k in range(samples + 1):
        t = plan.duration_s * k / samples
        try:
            grasp.check_reach(plan.sample(t).pose, margin=1.0)
        except ValueError:
            return f"at t = {t:.3f} s"
    return None


@pytest.mark.parametrize("shape", [Disc(0.03), Box(0.05, 0.03)], ids=["disc", "box"])
def test_the_reach_check_refuses_exactly_the_plans_a_sample_by_sample_check_refuses(shape: Disc | Box) -> None:
    """Lines and turns swept across the reach's edge (both sides, and a hair's breadth from it): the check
    (all samples at once, sample by sample only near the edge) names the same first time, or passes."""
    grasp = make_grasp(3, shape)
    edge = 0.0
    for dx in np.linspace(0.0, 0.12, 241):  # the first x offset that leaves the reach, to 0.5 mm
        if _reach_by_sample(grasp, Line((0.0, 0.0, 0.0), (float(dx), 0.0, 0.0), 1.0), 40) is not None:
            edge = float(dx)
            break
    assert edge > 0.0
    plans: list[HostTrajectory] = [Line((0.0, 0.0, 0.0), (edge + e, 0.0, 0.0), 1.0)
                                   for e in (-1e-3, -5e-4, -1e-12, 0.0, 1e-12, 5e-4, 1e-3)]
    plans += [Line((0.0, 0.0, 0.0), (0.0, 0.0, th), 2.0) for th in (0.5, 1.5, 3.0, 6.0)]
    plans += [Line((0.0, 0.0, 0.0), (0.02, -0.03, 0.8), 1.5)]
    seen = set()
    for plan in plans:
        want = _reach_by_sample(grasp, plan, 400)
        seen.add(want is None)
        try:
            check_plan_reach(grasp, plan, 400)
            got = None
        except ScenarioMapError as exc:
            got = str(exc).split(" the object pose")[0].removeprefix("trajectory: ")
        assert got == want, plan
    assert seen == {True, False}
