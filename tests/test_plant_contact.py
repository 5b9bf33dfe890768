"""Object and contacts of the plant: equilibrium, stiffness, Coulomb stick/slip, contact events, drop."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cangrip.hil_sim.plant import (
    ContactParams,
    FaultEvent,
    FaultKind,
    LinkParams,
    ObjectParams,
    Plant,
    PlantConfig,
    grasp_at,
    ring_grasp,
)
from cangrip.hil_sim.plant.dynamics import jacobian, rotation

K = ContactParams().normal_stiffness_Npm
MU = ContactParams().friction_coefficient
FRICTIONLESS_JOINTS = LinkParams(coulomb_Nm=0.0)  # nothing but the contacts holds the grasp


def wrench(p: Plant) -> tuple[np.ndarray, float]:
    """Net force and moment on the object from its state (independent of the plant's integrator)."""
    s = p.state
    f = s.force_on_object_w_N
    r = s.tip_w_m - s.object_pose[:2]
    return f.sum(0), float((r[:, 0] * f[:, 1] - r[:, 1] * f[:, 0]).sum())


def seize_last_joints(p: Plant) -> None:
    """With the last joint seized each finger is a 2-link arm whose tip position fixes its posture."""
    for i in range(p.n):
        p.apply_fault(FaultEvent(0, FaultKind.SEIZE, finger=i, joint=2))


@pytest.mark.parametrize("kick_radps", [0.0, 1e-6])
def test_a_held_disc_at_rest_stays_at_rest_when_the_forces_balance(kick_radps: float) -> None:
    # Constant torques on frictionless joints are an equilibrium but an unstable one (the pushing
    # fingers buckle, growth ~31/s, see docs/plant.md); here the joints' static friction (default
    # 5 mN*m) holds the fingers' postures, the contact forces alone hold the object.
    g = ring_grasp(3, 0.025, 3.0, LinkParams(), K)
    p = Plant(PlantConfig(bases=g.bases), seed=0, grasp=g)
    p.obj_vel[2] = kick_radps  # a disturbance the grasp must absorb
    for _ in range(250):  # 1 s
        p.step(list(g.holding_torques))
    s = p.state
    tol = 1e-9 if kick_radps == 0.0 else 1e-5
    assert np.abs(s.object_pose).max() < tol
    assert np.abs(s.object_vel).max() < 1e-9
    np.testing.assert_allclose(s.normal_force_N, 3.0, rtol=1e-3)
    f, m = wrench(p)
    assert np.abs(f).max() < 1e-6 and abs(m) < 1e-8
    assert not [e for e in p.events if e.kind.startswith(("contact", "slip"))]


def test_an_unbalanced_grasp_moves_the_object_the_way_the_net_force_says() -> None:
    # finger 0 (on top, at +y) squeezes 1 N more than its holding torque: the disc accelerates along -y
    g = ring_grasp(3, 0.025, 3.0, FRICTIONLESS_JOINTS, K)
    p = Plant(PlantConfig(bases=g.bases, links=FRICTIONLESS_JOINTS), seed=0, grasp=g)
    seize_last_joints(p)
    tau = g.holding_torques.copy()
    tau[0] += jacobian(g.q0[0], 0.04).T @ np.array([0.0, 1.0])  # 1 N more along finger 0's +y
    for _ in range(10):
        p.step(list(tau))
    v = p.state.object_vel
    # (the fingers share one elbow sense, so the grasp is not mirror-symmetric: small x and spin remain)
    assert v[1] < -1e-2 and abs(v[0]) < 1e-2 * abs(v[1]) and abs(v[2]) * 0.025 < 0.05 * abs(v[1])


def test_a_box_held_by_two_fingers_stays_and_penetrates_as_the_stiffness_says() -> None:
    obj = ObjectParams(shape="box", size_m=(0.02, 0.015), mass_kg=0.1)
    pts, nrm = [(0.02, 0.004), (-0.02, 0.004)], [(1.0, 0.0), (-1.0, 0.0)]
    g = grasp_at(pts, nrm, 5.0, FRICTIONLESS_JOINTS, K)
    p = Plant(PlantConfig(bases=g.bases, links=FRICTIONLESS_JOINTS, obj=obj), seed=0, grasp=g)
    seize_last_joints(p)
    for _ in range(250):
        p.step(list(g.holding_torques))
    s = p.state
    assert np.abs(s.object_pose).max() < 1e-9
    depth = 0.02 - np.abs(s.tip_w_m[:, 0])  # the faces are x = +-0.02
    assert np.all((depth >= 1e-4) & (depth <= 5e-4))  # 5 N: 0.1-0.5 mm
    np.testing.assert_allclose(depth, 5.0 / K, rtol=1e-6)


def test_a_disc_squeezed_with_5_N_penetrates_0_1_to_0_5_mm() -> None:
    g = ring_grasp(3, 0.025, 5.0, LinkParams(), K)
    p = Plant(PlantConfig(bases=g.bases), seed=0, grasp=g)
    for _ in range(50):
        p.step(list(g.holding_torques))
    s = p.state
    depth = 0.025 - np.linalg.norm(s.tip_w_m - s.object_pose[:2], axis=1)
    assert np.all((depth >= 1e-4) & (depth <= 5e-4))


def pushing_finger(tangential_ratio: float, normal_N: float = 3.0) -> tuple[Plant, np.ndarray]:
    """One finger on the face x = 0.025 (|y| <= 0.05) of a (practically) immovable box, contact at
    (0.025, 0), pressing with a static torque J^T F, F = normal_N into the face plus
    tangential_ratio * normal_N along +y.
    Its last joint is seized, so the finger is not redundant (constant torques on a redundant finger
    leave its self-motion unrestrained) and F fixes the tip's equilibrium."""
    heavy = ObjectParams(shape="box", size_m=(0.025, 0.05), mass_kg=1e9, inertia_kgm2=1e9)
    g = grasp_at([(0.025, 0.0)], [(1.0, 0.0)], normal_N, FRICTIONLESS_JOINTS, K)
    p = Plant(PlantConfig(bases=g.bases, links=FRICTIONLESS_JOINTS, obj=heavy), seed=0, grasp=g)
    f_w = np.array([-normal_N, tangential_ratio * normal_N])
    f_f = rotation(g.bases[0].angle_rad).T @ f_w
    tau = jacobian(g.q0[0], 0.04).T @ f_f
    p.apply_fault(FaultEvent(0, FaultKind.SEIZE, finger=0, joint=2))
    return p, tau


def test_below_the_friction_limit_the_tip_sticks() -> None:
    p, tau = pushing_finger(0.5)  # 0.5 < mu = 0.8
    tips = []
    for _ in range(250):
        p.step([tau])
        tips.append(p.state.tip_w_m[0].copy())
        s = p.state
        assert s.tangential_force_N[0] <= MU * s.normal_force_N[0] * (1 + 1e-12)
    t = np.array(tips)
    assert np.linalg.norm(t[-1] - t[50]) < 1e-6  # at rest after the spring took up the load
    assert np.abs(t[:, 1]).max() < 2e-4  # only the tangential spring's deflection (~ 1.5 N / k_t)
    assert not [e for e in p.events if e.kind == "slip_start"]
    # static equilibrium of the finger (joint 3 seized): tau_12 = J_12^T R^T F in the final configuration
    s = p.state
    J12 = jacobian(s.q_rad[0], 0.04)[:, :2]
    f_w = rotation(p.config.bases[0].angle_rad) @ np.linalg.solve(J12.T, tau[:2])
    np.testing.assert_allclose(s.force_on_object_w_N[0], f_w, rtol=1e-6)
    np.testing.assert_allclose(s.force_on_object_w_N[0], [-3.0, 1.5], rtol=1e-2)


def test_above_the_friction_limit_the_tip_slips_on_the_cone() -> None:
    p, tau = pushing_finger(1.2)  # 1.2 > mu
    y_in_contact = []
    for _ in range(10):  # 40 ms
        p.step([tau])
        s = p.state
        ft, fn = s.tangential_force_N[0], s.normal_force_N[0]
        assert ft <= MU * fn * (1 + 1e-12)  # never outside the cone
        if s.contact[0]:
            assert s.slipping[0]
            y_in_contact.append(s.tip_w_m[0, 1])
            if fn > 0.5:
                assert ft >= MU * fn * 0.98  # sliding: on the cone (up to the damper's share)
    assert y_in_contact and max(y_in_contact) > 3e-4  # slid along the face, beyond any spring deflection
    assert [e.finger for e in p.events if e.kind == "slip_start"] == [0]


def test_contact_made_and_lost_are_logged() -> None:
    g = ring_grasp(3, 0.025, 0.0, LinkParams(), K)  # tips exactly on the surface
    p = Plant(PlantConfig(bases=g.bases), seed=0, grasp=g)
    push = g.holding_torques.copy()
    f_f = np.array([0.0, 1.0])  # 1 N along the finger's +y, into the disc
    push[0] = jacobian(g.q0[0], 0.04).T @ f_f
    for _ in range(20):
        p.step(list(push))
    kinds = [(e.kind, e.finger) for e in p.events]
    assert ("contact_made", 0) in kinds
    push[0] = -push[0]
    for _ in range(40):
        p.step(list(push))
    kinds = [(e.kind, e.finger) for e in p.events]
    assert ("contact_lost", 0) in kinds
    assert not p.state.contact[0]


def test_a_released_object_falls_freely_and_is_reported_dropped() -> None:
    gvec = (0.0, -9.81)
    pts, nrm = [(0.025, 0.0), (-0.025, 0.0)], [(1.0, 0.0), (-1.0, 0.0)]
    g = grasp_at(pts, nrm, 1.0, LinkParams(), K, gravity_mps2=gvec)
    cfg = PlantConfig(bases=g.bases, gravity_mps2=gvec)
    p = Plant(cfg, seed=0, grasp=g)
    # open: pull each tip 1 N away from the object (plus the gravity compensation of the links: none here)
    open_tau = []
    for i, b in enumerate(g.bases):
        f_f = rotation(b.angle_rad).T @ (1.0 * np.asarray(nrm[i]))
        open_tau.append(jacobian(g.q0[i], 0.04).T @ f_f)
    lost_at = None
    vx_prev = vy_prev = w_prev = 0.0
    for _ in range(60):
        p.step(open_tau)
        s = p.state
        if lost_at is None and not s.contact.any():
            lost_at = s.tick
        elif lost_at is not None:
            # no contact: eq. 10 reduces to free fall, dv = g dt per tick exactly
            assert math.isclose(s.object_vel[1] - vy_prev, -9.81 * 0.004, rel_tol=1e-9)
            assert s.object_vel[0] == vx_prev and s.object_vel[2] == w_prev
        vx_prev, vy_prev, w_prev = s.object_vel
    assert lost_at is not None and lost_at < 10
    dropped = [e for e in p.events if e.kind == "dropped"]
    assert len(dropped) == 1
    assert dropped[0].tick == lost_at + round(0.1 / 0.004)  # all contacts lost for > drop_after_s
    assert p.state.dropped


def test_with_ring_grasp_builds_a_plant_that_holds_its_disc() -> None:
    p, g = Plant.with_ring_grasp(4, squeeze_N=2.5, seed=2)
    assert p.n == 4 and p.state.contact.all()
    for _ in range(50):
        p.step(list(g.holding_torques))
    s = p.state
    np.testing.assert_allclose(s.normal_force_N, 2.5, rtol=1e-3)
    tips_r = np.linalg.norm(s.tip_w_m - s.object_pose[:2], axis=1)
    np.testing.assert_allclose(tips_r, 0.025 - 2.5 / K, rtol=1e-6)  # geometry: on the disc, pressed in
    with pytest.raises(ValueError, match="circular object"):
        Plant.with_ring_grasp(3, obj=ObjectParams(shape="box", size_m=(0.02, 0.02)))


def brute_force_depth(p_w: np.ndarray, pos: np.ndarray, theta: float, obj: ObjectParams) -> float:
    """Signed depth by sampling the boundary densely (positive inside), independent of contact.py."""
    t = np.linspace(0.0, 1.0, 20001)
    if obj.shape == "circle":
        r = obj.size_m[0]
        pts = np.stack([r * np.cos(2 * np.pi * t), r * np.sin(2 * np.pi * t)], -1)
        inside = np.linalg.norm(p_w - pos) < r
    else:
        a, b = obj.size_m
        corners = np.array([[a, b], [-a, b], [-a, -b], [a, -b], [a, b]])
        pts = np.concatenate(
            [c0 + np.outer(t, c1 - c0) for c0, c1 in itertools.pairwise(corners)]
        )
        pb = rotation(-theta) @ (p_w - pos)
        inside = abs(pb[0]) < a and abs(pb[1]) < b
    world = pos + pts @ rotation(theta).T
    d = float(np.min(np.linalg.norm(world - p_w, axis=1)))
    return d if inside else -d


@pytest.mark.parametrize("shape", ["circle", "box"])
def test_penetration_depth_matches_a_brute_force_distance(shape: str) -> None:
    from cangrip.hil_sim.plant.contact import penetration

    obj = ObjectParams() if shape == "circle" else ObjectParams(shape="box", size_m=(0.02, 0.012))
    rng = np.random.default_rng(4)
    for _ in range(20):
        pos = rng.uniform(-0.01, 0.01, 2)
        theta = float(rng.uniform(-np.pi, np.pi))
        pts = pos + rng.uniform(-0.035, 0.035, (8, 2))
        depth, normal = penetration(pts, pos, theta, obj)
        for k in range(8):
            bf = brute_force_depth(pts[k], pos, theta, obj)
            assert abs(depth[k] - bf) < 2e-5  # the sampling step of the boundary
            # moving the point along the normal by e changes the depth by -e (outward normal)
            e = 1e-6
            d2, _ = penetration(pts[k : k + 1] + e * normal[k], pos, theta, obj)
            assert abs(d2[0] - (depth[k] - e)) < 1e-9
