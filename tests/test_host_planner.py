"""Fault-handling decisions on constructed cases whose right answer follows from closed-form geometry
(the reachable sets of docs/explanation/algorithm.md, computed here by hand) and from explicit force witnesses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip.hil_sim.geometry import GRAVITY_MPS2, Box, Disc, Grasp, knuckle_configuration, make_grasp
from cangrip.host.forces import ForceDistributor
from cangrip.host.planner import Action, FingerState, FingerStatus, PlannerError, decide, grasp_frames, setpoints
from cangrip.host.trajectory import Hold, Line

L = 0.04
M = 0.1
ALPHA = math.acos(0.25)
Q_NOMINAL = (ALPHA, -2 * ALPHA, ALPHA)  # tip at (0, l (2 cos a + 1)) = (0, 0.06): the nominal target
OK = FingerStatus(FingerState.OPERATIONAL, Q_NOMINAL)


def fk(q: tuple[float, float, float]) -> list[np.ndarray]:
    a = np.cumsum(q)
    pts = [np.zeros(2)]
    for ai in a:
        pts.append(pts[-1] + L * np.array([math.sin(ai), math.cos(ai)]))
    return pts[1:]


def setup(n: int = 3) -> tuple[Grasp, ForceDistributor]:
    grasp = make_grasp(n, Disc(0.025), mass_kg=M)
    return grasp, ForceDistributor(grasp, gravity_mps2=GRAVITY_MPS2)


def test_nominal_configuration_touches_the_contact() -> None:
    grasp, _ = setup()
    np.testing.assert_allclose(fk(Q_NOMINAL)[2], grasp.tip_targets((0, 0, 0))[0], atol=1e-15)


def finger0_local_targets(dx: np.ndarray) -> np.ndarray:
    """Finger 0 sits on the left, its +y axis along world +x: moving the object by dx along x moves its
    tip target from (0, 0.06) to (0, 0.06 + dx) in its base frame."""
    return np.stack([np.zeros_like(dx), 0.06 + dx], axis=1)


def test_blocked_finger_that_can_still_follow_continues() -> None:
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), 1.0)
    # joint 1 blocked: the tip can reach the disk of radius 2l about M1 (docs/explanation/algorithm.md, BAA)
    m1 = fk(Q_NOMINAL)[0]
    dx = np.linspace(0.0, 0.01, 51)
    assert np.all(np.hypot(*(finger0_local_targets(dx) - m1).T) <= 2 * L)  # so it can follow: CONTINUE
    fingers = [FingerStatus(FingerState.OPERATIONAL, Q_NOMINAL, (True, False, False)), OK, OK]
    d = decide(grasp, fingers, traj, 0.0, dist)
    assert d.action is Action.CONTINUE, d.reason
    assert d.scale == 1.0 and d.cannot_follow == ()
    assert d.f_max_n[0] < d.f_max_n[1]  # the blocked finger carries less
    assert d.trajectory is not None
    np.testing.assert_allclose(d.trajectory.sample(0.6).pose, traj.sample(0.6).pose, atol=1e-15)


def test_blocked_finger_that_cannot_follow_gets_the_largest_scaled_plan() -> None:
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.03, 0.0, 0.0), 1.0)
    m1 = fk(Q_NOMINAL)[0]
    # the target (0, 0.06 + dx) stays within 2l (+ tol) of M1 iff dx <= s* * 0.03
    tol = 1e-4
    dx_max = math.sqrt((2 * L + tol) ** 2 - m1[0] ** 2) + m1[1] - 0.06
    s_star = dx_max / 0.03
    assert 0.5 < s_star < 0.75  # the full 3 cm cannot be followed
    fingers = [FingerStatus(FingerState.OPERATIONAL, Q_NOMINAL, (True, False, False)), OK, OK]
    d = decide(grasp, fingers, traj, 0.0, dist, tol_m=tol)
    assert d.action is Action.REPLAN, d.reason
    assert d.cannot_follow == (0,)
    assert s_star - 2e-3 <= d.scale <= s_star + 1e-9
    assert "finger 0" in d.reason
    assert d.trajectory is not None
    poses, _, _ = d.trajectory.evaluate(np.linspace(0, d.trajectory.duration_s, 101))
    assert np.all(np.hypot(*(finger0_local_targets(poses[:, 0]) - m1).T) <= 2 * L + tol)


@pytest.mark.parametrize("blocked", [(False, True, True), (True, True, True)])
def test_blocked_finger_with_no_useful_motion_holds(blocked: tuple[bool, bool, bool]) -> None:
    """Joints 2-3 blocked: the tip moves only on the circle of radius |M3| = 0.06 about the base (notes
    4.2, ABB); all blocked: it cannot move. The object moving along x pushes the target radially off
    that set, so no scaled plan works: HOLD, which the three fingers can do against gravity."""
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.02, 0.0, 0.0), 1.0)
    fingers = [FingerStatus(FingerState.OPERATIONAL, Q_NOMINAL, blocked), OK, OK]
    d = decide(grasp, fingers, traj, 0.0, dist)
    assert d.action is Action.HOLD, d.reason
    assert isinstance(d.trajectory, Hold)
    np.testing.assert_allclose(d.trajectory.pose, (0.0, 0.0, 0.0))
    assert d.forces is not None and d.forces.forces_n is not None
    f = d.forces.forces_n
    np.testing.assert_allclose(f.sum(axis=0), [0.0, M * 9.81], atol=1e-9)  # holds the weight
    assert float(np.linalg.norm(f[0])) > 0  # the blocked finger still takes part


@pytest.mark.parametrize("left", [0, 1, 2])
def test_two_fingers_out_on_three_finger_grasp_against_gravity_releases(left: int) -> None:
    """One disc contact can only push through the centre (zero moment means a purely normal force), and
    no contact normal of this grasp is vertical: the weight cannot be held."""
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), 1.0)
    states = [FingerState.LOST, FingerState.FAULTED]
    fingers = []
    for i in range(3):
        state = FingerState.OPERATIONAL if i == left else states.pop()
        fingers.append(FingerStatus(state, Q_NOMINAL))
    d = decide(grasp, fingers, traj, 0.3, dist)
    assert d.action is Action.RELEASE, d.reason
    assert d.trajectory is None
    assert "release" in d.reason


def test_lost_finger_with_force_closure_left_continues_with_the_others() -> None:
    """4 fingers (left, bottom, right, top); the top one is lost. A witness distribution exists at every
    sample: bottom pushes m (g + a_y) up, left/right squeeze f_min + max(+-m a_x, 0), all normal."""
    grasp, dist = setup(4)
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.005, 0.0), 1.0)
    _, _, acc = traj.evaluate(traj.times())
    assert np.all(M * (acc[:, 1] + 9.81) >= dist.f_min_n)
    assert np.all(dist.f_min_n + M * np.abs(acc[:, 0]) <= 10.0)
    fingers = [OK, OK, OK, FingerStatus(FingerState.LOST, Q_NOMINAL)]
    d = decide(grasp, fingers, traj, 0.0, dist)
    assert d.action is Action.CONTINUE, d.reason
    assert d.active == (True, True, True, False)
    assert d.forces is not None and d.forces.forces_n is not None
    np.testing.assert_array_equal(d.forces.forces_n[3], [0.0, 0.0])
    np.testing.assert_allclose(d.forces.forces_n.sum(axis=0), [0.0, M * 9.81], atol=1e-9)


def test_finger_holding_in_place_turns_continue_into_hold_with_the_others() -> None:
    """4 fingers, the top one out. LOST, the others can carry the object along the line (the witness of
    the test above): CONTINUE. HOLDING (timed out on the object, its joints held), the same motion would
    drag the object against its tip: HOLD at the current pose with the other three, never CONTINUE or
    REPLAN; the same witness (bottom pushes m g up, left/right squeeze) holds the object still."""
    grasp, dist = setup(4)
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.005, 0.0), 1.0)
    lost = decide(grasp, [OK, OK, OK, FingerStatus(FingerState.LOST, Q_NOMINAL)], traj, 0.4, dist)
    assert lost.action is Action.CONTINUE, lost.reason
    d = decide(grasp, [OK, OK, OK, FingerStatus(FingerState.HOLDING, Q_NOMINAL)], traj, 0.4, dist,
               first_finger=1)
    assert d.action is Action.HOLD, d.reason
    assert "finger(s) 4 timed out or faulted holding" in d.reason and "holding in place: 4" in d.reason
    assert d.active == (True, True, True, False) and d.scale == 0.0 and d.cannot_follow == (3,)
    assert isinstance(d.trajectory, Hold)
    np.testing.assert_allclose(d.trajectory.sample(0.5).pose, traj.sample(0.4).pose, atol=1e-15)
    assert d.forces is not None and d.forces.forces_n is not None
    np.testing.assert_array_equal(d.forces.forces_n[3], [0.0, 0.0])
    np.testing.assert_allclose(d.forces.forces_n.sum(axis=0), [0.0, M * 9.81], atol=1e-9)


@pytest.mark.parametrize("left", [0, 1, 2])
def test_holding_finger_with_too_few_others_against_gravity_releases(left: int) -> None:
    """Three fingers, one holding in place and one lost: the single operational contact cannot hold the
    weight (as in the two-fingers-out case above), so the hold is not possible: RELEASE."""
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), 1.0)
    states = [FingerState.LOST, FingerState.HOLDING]
    fingers = [FingerStatus(FingerState.OPERATIONAL if i == left else states.pop(), Q_NOMINAL) for i in range(3)]
    d = decide(grasp, fingers, traj, 0.3, dist)
    assert d.action is Action.RELEASE, d.reason


def test_no_operational_finger_releases_and_bad_input_says_what() -> None:
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), 1.0)
    lost = FingerStatus(FingerState.LOST, Q_NOMINAL)
    assert decide(grasp, [lost] * 3, traj, 0.0, dist).action is Action.RELEASE
    with pytest.raises(PlannerError, match="fingers"):
        decide(grasp, [OK] * 2, traj, 0.0, dist)
    with pytest.raises(PlannerError, match=r"fingers\[1\]\.q_rad"):
        decide(grasp, [OK, FingerStatus(q_rad=(0.0, math.nan, 0.0)), OK], traj, 0.0, dist)
    outside = FingerStatus(q_rad=Q_NOMINAL, limits_rad=((0.0, 0.1), (-3.0, 3.0), (-3.0, 3.0)))
    with pytest.raises(PlannerError, match=r"fingers\[2\].*stops"):
        decide(grasp, [OK, OK, outside], traj, 0.0, dist)
    with pytest.raises(PlannerError, match="t_now_s"):
        decide(grasp, [OK] * 3, traj, 2.0, dist)


def test_actuator_torque_limit_turns_a_fast_spin_into_a_slower_replan() -> None:
    """A 1 rad spin in 0.2 s (peak 577 rad/s^2) needs more joint torque than 0.045 N*m somewhere along
    the way but holding still (with the default 0.5 N squeeze) needs less: with the torque rows the
    planner slows the motion down (REPLAN, 0 < scale < 1); without them it goes on unchanged."""
    grasp = make_grasp(3, Disc(0.025), mass_kg=M)
    dist = ForceDistributor(grasp, gravity_mps2=GRAVITY_MPS2, tau_max_nm=0.045)
    qs = [knuckle_configuration(t) for t in grasp.tip_targets((0.0, 0.0, 0.0))]
    fingers = [FingerStatus(FingerState.OPERATIONAL, q) for q in qs]
    traj = Line((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.2)
    assert decide(grasp, fingers, traj, 0.0, dist, torque_limits=False).action is Action.CONTINUE
    d = decide(grasp, fingers, traj, 0.0, dist)
    assert d.action is Action.REPLAN, d.reason
    assert 0.05 <= d.scale < 1.0
    assert "no feasible force distribution" in d.reason


@pytest.mark.parametrize("stiffness", [None, 2.0e4, 5.0e3])
def test_tick_setpoints_are_the_world_forces_and_contacts_seen_from_each_base(stiffness: float | None) -> None:
    """Forces: the world distribution in each base frame. Targets: each contact point, pressed F_n / k along
    its inward normal (the disc's: from the contact towards the centre) into a contact of stiffness k, the
    depth at which a compliant contact gives the set-point's normal force F_n (None: on the surface)."""
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.005, 0.2), 1.0)
    sp = setpoints(grasp, traj, 0.4, dist, contact_stiffness_npm=stiffness)
    assert sp.result.ok and sp.result.forces_n is not None
    pose = traj.sample(0.4).pose
    rot = np.array([[math.cos(pose[2]), -math.sin(pose[2])], [math.sin(pose[2]), math.cos(pose[2])]])
    for b, c, tip, f_local, f_world in zip(grasp.bases, grasp.contacts, sp.tip_targets_m, sp.forces_local_n,
                                           sp.result.forces_n, strict=True):
        h = b.heading_rad
        x_axis, y_axis = np.array([math.cos(h), -math.sin(h)]), np.array([math.sin(h), math.cos(h)])
        np.testing.assert_allclose(f_local[0] * x_axis + f_local[1] * y_axis, f_world, atol=1e-12)
        contact = pose[:2] + rot @ np.asarray(c.point_m)
        inward = (pose[:2] - contact) / np.linalg.norm(pose[:2] - contact)
        depth = 0.0 if stiffness is None else float(f_world @ inward) / stiffness
        assert stiffness is None or 1e-6 < depth < 1e-3  # a loaded contact: micrometres deep
        np.testing.assert_allclose(np.asarray(b.position_m) + tip[0] * x_axis + tip[1] * y_axis,
                                   contact + depth * inward, atol=1e-12)
    lost = setpoints(grasp, traj, 0.4, dist, active=[True, False, False])  # one finger cannot hold it
    assert not lost.result.ok
    np.testing.assert_array_equal(lost.forces_local_n, np.zeros((3, 2)))


def test_setpoints_name_a_bad_contact_stiffness() -> None:
    grasp, dist = setup()
    traj = Line((0.0, 0.0, 0.0), (0.01, 0.0, 0.0), 1.0)
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(PlannerError, match="contact_stiffness_npm"):
            setpoints(grasp, traj, 0.4, dist, contact_stiffness_npm=bad)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_grasp_frames_are_the_grasps_own_frame_changes_bit_for_bit(n: int) -> None:
    """The host's per-grasp constants change nothing: every result equals the Grasp method's, byte for byte."""
    rng = np.random.default_rng(n)
    for shape in (Disc(0.03), Box(0.04, 0.025)):
        grasp = make_grasp(n, shape, pose0=(0.01, -0.02, 0.3), first_angle_rad=2.0)
        fr = grasp_frames(grasp)
        assert grasp_frames(grasp) is fr
        for _ in range(20):
            pose = rng.normal(0.0, [0.02, 0.02, 1.0])
            v = rng.normal(0.0, 3.0, (n, 2))
            for got, want in ((fr.tip_targets(pose), grasp.tip_targets(pose)),
                              (fr.contact_points_world(pose), grasp.contact_points_world(pose)),
                              (fr.normals_world(pose), grasp.normals_world(pose)),
                              (fr.vectors_to_local(v), grasp.vectors_to_local(v))):
                assert got.shape == want.shape and got.tobytes() == want.tobytes()
    with pytest.raises(ValueError, match="pose"):
        fr.tip_targets((0.0, math.nan, 0.0))


@pytest.mark.parametrize("case", ["one finger against gravity", "torque-limited spin", "nominal"])
def test_plan_check_short_cut_answers_as_the_full_check(case: str) -> None:
    """``_Checker.ok`` first solves the forces at the plan's first sample without the torque rows and
    answers False at once when that is infeasible; over a range of motion scales its answer is the full
    check's (every finger follows and every sample's forces, torque rows included, are feasible)."""
    from cangrip.host.planner import _Checker
    from cangrip.host.trajectory import Rescaled

    grasp = make_grasp(3, Disc(0.025), mass_kg=M)
    tau = 0.045 if case == "torque-limited spin" else None
    dist = ForceDistributor(grasp, gravity_mps2=GRAVITY_MPS2, **({} if tau is None else {"tau_max_nm": tau}))
    qs = [knuckle_configuration(t) for t in grasp.tip_targets((0.0, 0.0, 0.0))]
    states = [FingerState.OPERATIONAL] * 3
    if case == "one finger against gravity":
        states = [FingerState.OPERATIONAL, FingerState.LOST, FingerState.FAULTED]
    fingers = [FingerStatus(s, q) for s, q in zip(states, qs, strict=True)]
    traj = (Line((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.2) if tau is not None
            else Line((0.0, 0.0, 0.0), (0.005, 0.0, 0.0), 0.4))
    active = tuple(s is FingerState.OPERATIONAL for s in states)
    chk = _Checker(grasp, fingers, dist, active, dist.f_max_n.copy(), 0.02, 1e-4, True)
    answers = []
    for scale in (1.0, 0.5, 0.25, 0.1, 0.02):
        plan = Rescaled(traj, 0.0, scale)
        misses, _, bad, _ = chk.check(plan)
        full = not misses and bad is None
        assert chk.ok(plan) is full, (case, scale)
        answers.append(full)
    # the three cases are the three kinds: never feasible, feasible only when slowed, always feasible
    expected = {"one finger against gravity": {False}, "torque-limited spin": {False, True}, "nominal": {True}}
    assert set(answers) == expected[case], answers
