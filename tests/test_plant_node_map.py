"""hil_sim.plant_map: the plant in the host's grasp geometry, the fault schedule and the frame maps."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import cangrip.hil_sim.geometry as hg
from cangrip import dbc
from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim.geometry import stops_from_scenario
from cangrip.hil_sim.plant import FaultKind, LinkParams, Plant, PlantEvent
from cangrip.hil_sim.plant_map import (
    FOREVER_S,
    PlantMapError,
    build_plant,
    event_frame,
    fault_schedule,
    faults_from_frame,
    host_every_ticks,
    host_grasp,
    initial_grasp,
    plant_config,
    wrap_angle,
)
from cangrip.hil_sim.scenario import FingerSetup, ObjectSetup, Scenario, ScheduledFault

PROTO = dbc.load_protocol()


def _choices(base: str, sig: str) -> dict[int, str]:
    return dict(next(s for s in PROTO.info(base).signals if s.name == sig).choices)


KIND_NAMES = _choices("FaultInject", "Kind")
EVENT_RAW = {v: k for k, v in _choices("PlantEvent", "Event").items()}
EV_KIND_RAW = {v: k for k, v in _choices("PlantEvent", "Kind").items()}

SCENARIOS = {
    "default": Scenario(),
    "box4": Scenario(fingers=FingerSetup(count=4, base_radius_m=0.09),
                     object=ObjectSetup(shape="box", size_m=(0.05, 0.04))),
    "two": Scenario(fingers=FingerSetup(count=2, link_length_m=0.05, base_radius_m=0.1),
                    object=ObjectSetup(radius_m=0.03, friction=0.5)),
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_plant_tips_start_on_the_host_contacts_pressed_by_the_squeeze(name: str) -> None:
    sc = SCENARIOS[name]
    plant, grasp, hgrasp = build_plant(sc, squeeze_N=2.0)
    cfg = plant.config
    depth = 2.0 / cfg.contact.normal_stiffness_Npm
    want = hgrasp.contact_points_world((0, 0, 0)) + depth * hgrasp.normals_world((0, 0, 0))
    # the plant's own forward kinematics in its own frames lands on the host's contacts
    assert np.allclose(plant.tips_world(), want, rtol=0, atol=1e-12)
    # and the MCU's FK (base frame) reaches the host's tip target pressed along the inward normal
    for i in range(plant.n):
        target = hgrasp.bases[i].to_local(want[i])
        assert np.allclose(fk(grasp.q0[i], sc.fingers.link_length_m)[2], target, rtol=0, atol=1e-12)
    st = plant.state
    assert st.contact.all() and np.allclose(st.normal_force_N, 2.0, rtol=1e-9)
    assert cfg.contact.friction_coefficient == sc.object.friction
    assert cfg.links.link_length_m == sc.fingers.link_length_m


@pytest.mark.parametrize("name", ["default", "two"])
def test_holding_torques_keep_a_frictionless_grasp_at_rest(name: str) -> None:
    # no joint friction: only correct holding torques (J^T F) keep the fingers and the object still
    sc = SCENARIOS[name]
    cfg = plant_config(sc)
    cfg = dataclasses.replace(cfg, links=LinkParams(link_length_m=sc.fingers.link_length_m, coulomb_Nm=0.0))
    hgr = host_grasp(sc)
    g = initial_grasp(hgr, cfg, stops_from_scenario(sc), 1.5)
    plant = Plant(cfg, grasp=g)
    for _ in range(100):
        plant.step(list(g.holding_torques))
    st = plant.state
    assert np.abs(st.q_rad - g.q0).max() < 1e-7
    assert np.abs(st.object_pose).max() < 1e-9
    # the contact forces balance on the object (sum of forces and of moments about its centre ~ 0)
    f = st.force_on_object_w_N
    assert np.allclose(f.sum(0), 0, atol=1e-9) and np.allclose(np.linalg.norm(f, axis=1), 1.5, rtol=1e-6)
    # a wrong torque (0.01 N*m too little on one joint) does move: the check above can fail
    bad = g.holding_torques.copy()
    bad[0, 1] -= 0.01
    plant = Plant(cfg, grasp=g)
    for _ in range(100):
        plant.step(list(bad))
    assert np.abs(plant.state.q_rad - g.q0).max() > 1e-3


def test_bases_are_the_hosts_with_the_heading_converted() -> None:
    hgr = host_grasp(Scenario())
    cfg = plant_config(Scenario(), hgr)
    for hb, pb in zip(hgr.bases, cfg.bases, strict=True):
        assert (pb.x_m, pb.y_m) == hb.position_m
        # a base-frame point maps to the same world point through either frame
        p_local = np.array([0.013, 0.047])
        c, s = math.cos(pb.angle_rad), math.sin(pb.angle_rad)
        plant_world = np.array([pb.x_m, pb.y_m]) + np.array([[c, -s], [s, c]]) @ p_local
        assert np.allclose(plant_world, hb.to_world(p_local), rtol=0, atol=1e-15)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_initial_angles_stay_inside_the_stops(name: str) -> None:
    sc = SCENARIOS[name]
    _, grasp, hgrasp = build_plant(sc)
    for q in grasp.q0:
        for v, (lo, hi) in zip(q, sc.fingers.limits_rad, strict=True):
            assert (lo is None or v > lo) and (hi is None or v < hi)
    if name == "default":  # why not the knuckle (h + a, -2a, a): its middle joint is beyond the stop
        knuckle = hg.knuckle_configuration(hgrasp.tip_targets((0, 0, 0))[0], sc.fingers.link_length_m)
        assert knuckle[1] < sc.fingers.limits_rad[1][0]  # type: ignore[operator]


def test_a_grasp_the_stops_forbid_is_a_named_error() -> None:
    sc = Scenario(fingers=FingerSetup(limits_rad=((-0.3, 0.3), (-0.3, 0.3), (-0.3, 0.3))))
    with pytest.raises(PlantMapError, match="finger 1"):
        build_plant(sc)


def test_fault_schedule_ticks_durations_and_numbering() -> None:
    faults = [
        ScheduledFault(at_s=0.2, kind="seize", finger=2, joint=3, duration_s=0.1),
        ScheduledFault(at_s=0.3, kind="encoder_noise", finger=1, joint=1, param=0.01),
        ScheduledFault(at_s=0.4, kind="transducer_late", finger=3, joint=2, param=0.02),
        ScheduledFault(at_s=0.5, kind="torque_limit", finger=1, joint=2, param=0.1, duration_s=0.2),
    ]
    sc = Scenario(duration_s=1.0, control_rate_hz=500, faults=faults)
    evs = fault_schedule(sc)
    got = [(e.tick, e.kind, e.finger, e.joint) for e in evs]
    assert got == [
        (100, FaultKind.SEIZE, 1, 2), (150, FaultKind.RELEASE, 1, 2),
        (150, FaultKind.ENCODER_NOISE_BURST, 0, 0), (200, FaultKind.TRANSDUCER_LATE, 2, 1),
        (250, FaultKind.TORQUE_LIMIT, 0, 1), (350, FaultKind.TORQUE_LIMIT, 0, 1),
    ]
    by = {(e.tick, e.kind): e for e in evs}
    assert by[(150, FaultKind.ENCODER_NOISE_BURST)].magnitude == 0.01
    assert by[(150, FaultKind.ENCODER_NOISE_BURST)].duration_s == FOREVER_S
    assert by[(200, FaultKind.TRANSDUCER_LATE)].delay_s == 0.02
    assert by[(250, FaultKind.TORQUE_LIMIT)].magnitude == 0.1
    assert by[(350, FaultKind.TORQUE_LIMIT)].magnitude == 0.5  # the end restores the full torque
    for e in evs:
        e.validate(3)


def test_faultinject_values_every_finger_and_joint_and_errors() -> None:
    evs = faults_from_frame({"Finger": 0, "Joint": 0, "Kind": 1, "Param": 0.0}, 3, 7, KIND_NAMES)
    assert sorted((e.finger, e.joint) for e in evs) == [(i, j) for i in range(3) for j in range(3)]
    assert all(e.tick == 7 and e.kind is FaultKind.SEIZE for e in evs)
    (e,) = faults_from_frame({"Finger": 2, "Joint": 1, "Kind": 9, "Param": 0.25}, 3, 0, KIND_NAMES)
    assert (e.kind, e.finger, e.joint, e.magnitude) == (FaultKind.TORQUE_LIMIT, 1, 0, 0.25)
    (e,) = faults_from_frame({"Finger": 1, "Joint": 2, "Kind": 8, "Param": 0.0}, 3, 0, KIND_NAMES)
    assert e.kind is FaultKind.ENCODER_NAN and e.duration_s == FOREVER_S
    with pytest.raises(PlantMapError, match=r"FaultInject\.Finger: 4 but the plant has 3"):
        faults_from_frame({"Finger": 4, "Joint": 1, "Kind": 1, "Param": 0.0}, 3, 0, KIND_NAMES)
    # every DBC fault kind maps onto a plant fault kind
    for raw in KIND_NAMES:
        assert faults_from_frame({"Finger": 1, "Joint": 1, "Kind": raw, "Param": 0.0}, 3, 0, KIND_NAMES)


def test_event_frames_encode_through_the_dbc() -> None:
    enc = PROTO.encoder("PlantEvent")
    cases = [
        (PlantEvent(12, "seize", 1, 2), {"Event": 4, "Finger": 2, "Joint": 3, "Kind": 1, "Tick": 12}),
        (PlantEvent(13, "release", 0, 0), {"Event": 5, "Finger": 1, "Joint": 1, "Kind": 2, "Tick": 13}),
        (PlantEvent(14, "transducer_ok", 2, 1), {"Event": 5, "Finger": 3, "Joint": 2, "Kind": 10, "Tick": 14}),
        (PlantEvent(15, "slip_start", 0), {"Event": 1, "Finger": 1, "Joint": 0, "Kind": 0, "Tick": 15}),
        (PlantEvent(16, "contact_lost", 2), {"Event": 2, "Finger": 3, "Joint": 0, "Kind": 0, "Tick": 16}),
        (PlantEvent(17, "contact_made", 2), {"Event": 3, "Finger": 3, "Joint": 0, "Kind": 0, "Tick": 17}),
    ]
    for ev, want in cases:
        values = event_frame(ev, EVENT_RAW, EV_KIND_RAW)
        assert values == want
        res = PROTO.decode(enc.encode(values))
        assert isinstance(res, dbc.Accepted) and res.values == want
    for kind in ("slip_end", "joint_breakaway", "joint_restick", "dropped", "regrasped", "nonfinite_command"):
        assert event_frame(PlantEvent(1, kind, 0), EVENT_RAW, EV_KIND_RAW) is None


def test_wrap_angle_and_host_period() -> None:
    rng = np.random.default_rng(3)
    for a in rng.uniform(-20, 20, 200):
        w = wrap_angle(float(a))
        assert -math.pi < w <= math.pi and math.isclose(w, math.atan2(math.sin(a), math.cos(a)), abs_tol=1e-12)
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(math.pi) == math.pi
    assert host_every_ticks(0.02, 0.004) == 5
    with pytest.raises(PlantMapError, match="whole number"):
        host_every_ticks(0.021, 0.004)


def test_fault_events_from_a_scenario_are_valid_for_the_plant() -> None:
    sc = Scenario(faults=[ScheduledFault(at_s=1.0, kind=k, finger=1) for k in
                          ("seize", "release", "transducer_stuck", "transducer_false_alarm", "transducer_late",
                           "encoder_noise", "encoder_spike", "encoder_nan", "torque_limit", "clear")])
    plant, _, _ = build_plant(sc)
    for _ in range(252):
        plant.step([np.zeros(3)] * 3)
    kinds = {e.kind for e in plant.events if e.tick == 250}
    assert kinds == {k.value for k in FaultKind if k is not FaultKind.TRANSDUCER_OK}


def _initial_configuration_numpy(target_m, link_m, stops, n_headings=721):  # type: ignore[no-untyped-def]
    """The numpy form initial_configuration had before it was written in floats (the reference)."""
    p = np.asarray(target_m, dtype=float)
    lo = np.array([s[0] for s in stops], dtype=float)
    hi = np.array([s[1] for s in stops], dtype=float)
    best = None
    for psi in np.linspace(-math.pi, math.pi, n_headings):
        w = p - link_m * np.array([math.sin(psi), math.cos(psi)])
        for elbow in (1.0, -1.0):
            r2 = float(w @ w)
            c2 = (r2 - 2.0 * link_m**2) / (2.0 * link_m**2)
            if not -1.0 <= c2 <= 1.0:
                continue
            t2 = elbow * math.acos(c2)
            t1 = math.atan2(float(w[0]), float(w[1])) - t2 / 2.0
            t3 = math.remainder(float(psi) - t1 - t2, 2 * math.pi)
            t1 = math.remainder(t1, 2 * math.pi)
            q = np.array([t1, t2, t3])
            margin = float(np.min(np.minimum(q - lo, hi - q)))
            if best is None or margin > best[0] + 1e-12:
                best = (margin, (t1, t2, t3))
    return None if best is None or best[0] < 0.0 else best[1]


def test_initial_configuration_is_bit_identical_to_its_numpy_form() -> None:
    import random

    from cangrip.hil_sim.geometry import ScenarioMapError, initial_configuration

    rng = random.Random(3)
    stop_sets = [((-3.2, 3.2),) * 3, ((-1.5, 1.5), (0.0, 2.4), (-2.0, 2.0)), ((-0.5, 2.0), (-2.5, 0.1), (-1.0, 1.0))]
    found = 0
    for _ in range(40):
        link = rng.choice([0.035, 0.04, 0.05])
        r, a = rng.uniform(0.0, 3.1 * link), rng.uniform(-math.pi, math.pi)
        target, stops = (r * math.sin(a), r * math.cos(a)), rng.choice(stop_sets)
        want = _initial_configuration_numpy(target, link, stops)
        if want is None:
            with pytest.raises(ScenarioMapError):
                initial_configuration(target, link, stops)
        else:
            assert initial_configuration(target, link, stops) == want  # the same floats, bit for bit
            found += 1
    assert found >= 20
