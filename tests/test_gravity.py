"""The shipped gravity scenario: the rig's boot fixture holds the disc until every finger is operational,
then the grasp holds and carries it against its weight; a seizure under gravity is detected and handled.

Truth: the plant's own records of the object (its truth, one per host tick), the planned motion written
out here (a minimum-jerk line from the initial pose), the fingers' Status frames on the bus, and the
scenario's fault schedule.
"""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc import Fault
from cangrip.hil_sim.reliability import SystemRun, run_system
from cangrip.hil_sim.scenario import Scenario, ScheduledFault, load_scenario
from cangrip.hil_sim.yamlschema import SchemaError, load_text

#: the sag figure: the disc stays within this of its plan (measured 1.80 mm carried, 2.19 mm with a seizure)
SAG_MAX_M = 0.0025


@pytest.fixture(scope="module")
def proto() -> dbc.Protocol:
    return dbc.load_protocol()


def run(sc: Scenario) -> SystemRun:
    return asyncio.run(run_system(sc, seed=1))


def plan(sc: Scenario, t: float) -> np.ndarray:
    """The planned object position at t, m: the line's delta with minimum-jerk time scaling."""
    tr = sc.trajectory
    tau = min(1.0, max(0.0, (t - tr.start_s) / (tr.end_s - tr.start_s)))
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    return s * np.array(tr.delta[:2])


def pose_errors(r: SystemRun, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, (n, 2) object position minus plan, m) from the plant's truth records."""
    truth = r.summaries["plant"].truth
    ticks = np.array([rec.tick for rec in truth])
    err = np.array([np.array(rec.object_pose[:2]) - plan(sc, rec.time_s) for rec in truth])
    return ticks, err


def first_all_operational(r: SystemRun, proto: dbc.Protocol, n: int) -> int:
    """The first tick at which the last Status of every finger says OPERATIONAL."""
    last: dict[int, int] = {}
    events = sorted((t, f, int(v["State"] or 0)) for f in range(1, n + 1) for t, v in r.statuses(f, proto))
    for t, f, state in events:
        last[f] = state
        if len(last) == n and all(s == dbc.NodeState.OPERATIONAL for s in last.values()):
            return t
    raise AssertionError("the fingers never were all operational")


@pytest.fixture(scope="module")
def gravity() -> tuple[Scenario, SystemRun]:
    sc = load_scenario("gravity")
    return sc, run(sc)


def test_the_shipped_scenario_is_a_vertical_gripper_with_a_boot_fixture() -> None:
    sc = load_scenario("gravity")
    assert sc.gravity and sc.object.fixture == "operational" and not sc.faults
    with pytest.raises(SchemaError, match=r"object.fixture: .* is not one of"):
        load_text(Scenario, "object: {fixture: always}\n", "<t>")


def test_fixture_holds_the_disc_until_every_finger_is_operational_then_the_grasp_carries_it(
    gravity: tuple[Scenario, SystemRun], proto: dbc.Protocol
) -> None:
    sc, r = gravity
    plant = r.summaries["plant"]
    k_op = first_all_operational(r, proto, sc.fingers.count)
    # the plant reads the Status frames of tick k while it waits for the torques: it releases at k + 1
    assert plant.fixture_released_tick == k_op + 1
    ticks, err = pose_errors(r, sc)
    held = ticks < plant.fixture_released_tick
    assert held.any() and np.all(err[held] == 0.0), "clamped: the disc does not move before the release"
    assert not plant.dropped
    worst = float(np.hypot(err[:, 0], err[:, 1]).max())
    print(f"\ngravity: fixture released at tick {plant.fixture_released_tick} (all operational at {k_op}); "
          f"disc within {worst * 1e3:.2f} mm of its plan, mean y error {err[:, 1].mean() * 1e3:.2f} mm")
    assert worst <= SAG_MAX_M
    # no sag left: the tip targets sit at the depth where each contact gives its set-point force (planner
    # CONTACT_STIFFNESS_NPM), so the disc is not pushed down until the position loops balance its weight
    # (measured mean y error -0.36 mm over the carry before, +0.04 mm after)
    assert abs(err[~held, 1].mean()) < 1e-4
    # the carry happened: the disc ends near the end of the line, above where it started
    assert r.summaries["plant"].final_object_pose[1] > 0.5 * sc.trajectory.delta[1]
    # no false alarm: no blocked joint, no fault on any finger, no coordinator decision
    for f in range(1, sc.fingers.count + 1):
        bad = [(t, v) for t, v in r.statuses(f, proto) if int(v["BlockedMask"] or 0) or int(v["Faults"] or 0)]
        assert not bad, f"finger {f}: {bad[:1]}"
    assert not r.summaries["host"].decisions


def test_the_carried_disc_stays_within_0_2_mm_rms_of_its_plan_without_slipping(
    gravity: tuple[Scenario, SystemRun]
) -> None:
    """Issue 18's goal, from the plant's truth: the disc's position RMS error against the plan (minimum-jerk
    line written out above) at most 0.2 mm once the fixture let go (measured 0.415 mm before the friction
    margin, the 0.5 N squeeze and the contact-depth targets, 0.046 mm after). The grasp is why: the forces the
    tips really exert balance the disc's weight (sum F = m g within what its acceleration needs), every
    contact stays loaded and inside its friction cone with room to spare, and none slips after the release
    settles (before: 45 and 35 slip ticks on fingers 1 and 3, |t.F| / n.F at 0.79 of mu = 0.8)."""
    sc, r = gravity
    plant = r.summaries["plant"]
    truth = [rec for rec in plant.truth if rec.tick >= plant.fixture_released_tick]
    _ticks, err = pose_errors(r, sc)
    after = err[-len(truth):]
    rms = float(np.sqrt(np.mean(np.sum(after**2, axis=1))))
    print(f"\ngravity: object RMS error {rms * 1e3:.3f} mm after the release")
    assert rms <= 2e-4
    m, mu = sc.object.mass_kg, sc.object.friction
    settled = [rec for rec in truth if rec.time_s >= 0.3]
    slips = sum(sum(rec.slipping) for rec in settled)
    assert slips <= 3, f"{slips} slipping contact-ticks after 0.3 s"
    for rec in settled:
        f = np.array(rec.force_on_object_w_N)
        if sc.trajectory.start_s <= rec.time_s <= sc.trajectory.end_s:
            continue  # carried: the sum is m (a - g), and a is not in the record
        np.testing.assert_allclose(f.sum(axis=0), [0.0, m * 9.81], atol=0.02)  # at rest: the weight, N
    ratios = []
    for rec in settled:
        c = np.array(rec.object_pose[:2])
        for tip, fi in zip(rec.tips_w_m, rec.force_on_object_w_N, strict=True):
            n = (c - np.array(tip)) / np.linalg.norm(c - np.array(tip))  # the disc's inward normal at the tip
            fn, ft = float(np.dot(fi, n)), float(np.dot(fi, [-n[1], n[0]]))
            assert fn > 0.2, "every contact stays loaded"
            ratios.append(abs(ft) / fn)
    print(f"gravity: |t.F| / n.F at most {max(ratios):.3f} (mu = {mu}), 95th percentile "
          f"{np.percentile(ratios, 95):.3f}")
    assert np.percentile(ratios, 95) < 0.9 * mu


def test_without_the_fixture_the_disc_falls_onto_the_lower_fingers_at_boot(
    gravity: tuple[Scenario, SystemRun], proto: dbc.Protocol
) -> None:
    """The fingers are pre-operational (zero torque) for the first ticks: unclamped, the disc has fallen
    by more than a millimetre before they are all operational (measured 1.6 mm at tick 10, 2.8 mm at
    tick 20), then rests on the two lower fingers; with the fixture it had not moved by then."""
    sc0, r0 = gravity
    sc = dataclasses.replace(sc0, duration_s=0.6, object=dataclasses.replace(sc0.object, fixture="none"))
    r = run(sc)
    k_op = first_all_operational(r, proto, sc.fingers.count)
    ticks, err = pose_errors(r, sc)
    fallen = -err[ticks <= k_op + 1, 1].min()
    print(f"\nno fixture: fallen {fallen * 1e3:.2f} mm by tick {k_op + 1}, worst "
          f"{np.hypot(err[:, 0], err[:, 1]).max() * 1e3:.2f} mm in 0.6 s")
    assert r.summaries["plant"].fixture_released_tick is None
    assert fallen > 0.001
    ticks0, err0 = pose_errors(r0, sc0)
    assert np.all(err0[ticks0 <= k_op + 1] == 0.0)
    assert np.hypot(err[:, 0], err[:, 1]).max() > np.hypot(err0[:, 0], err0[:, 1]).max()


@pytest.mark.parametrize("transducer", ["works", "stuck"])
def test_a_seizure_under_gravity_is_detected_and_the_coordinator_carries_on(transducer: str,
                                                                              proto: dbc.Protocol) -> None:
    """Finger 2's joint 2 seizes at 2.0 s (tick 500) while the disc is carried against its weight: reported
    by the transducer within 5 ticks, or by the motion residual alone (transducer stuck free) within
    50 ticks plus a Status period; the coordinator decides CONTINUE and the disc is not dropped."""
    sc = load_scenario("gravity")
    faults = [ScheduledFault(at_s=2.0, kind="seize", finger=2, joint=2)]
    if transducer == "stuck":
        faults.insert(0, ScheduledFault(at_s=0.1, kind="transducer_stuck", finger=2, joint=2))
    sc = dataclasses.replace(sc, faults=faults)
    r = run(sc)
    k_seize = 500
    first = next(((t, int(v["BlockedMask"] or 0), int(v["Faults"] or 0)) for t, v in r.statuses(2, proto)
                  if int(v["BlockedMask"] or 0)), None)
    assert first is not None and first[1] == 0b010 and first[2] & Fault.JOINT_BLOCKED
    # the residual alone waits for the 20 mrad error (BlockConfig.err_rad) the plan's motion builds against
    # the seized joint: with the finger's true masses in the MCU's model (issue 18) gravity no longer sags
    # the joint towards it, so that takes 20 ticks longer (measured 50 against 35 with the 20 g model)
    limit = 5 if transducer == "works" else 30 + 20 + 5
    print(f"\nseizure under gravity, transducer {transducer}: reported {first[0] - k_seize} ticks after it")
    assert k_seize < first[0] <= k_seize + limit
    others = [t for f in (1, 3) for t, v in r.statuses(f, proto) if int(v["BlockedMask"] or 0)]
    assert not others, "no blocked report on the healthy fingers"
    decisions = r.summaries["host"].decisions
    assert decisions and decisions[0].action == "continue" and decisions[0].tick >= first[0]
    assert not r.summaries["plant"].dropped
    _ticks, err = pose_errors(r, sc)
    assert float(np.hypot(err[:, 0], err[:, 1]).max()) <= SAG_MAX_M
