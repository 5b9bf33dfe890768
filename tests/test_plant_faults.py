"""Seized joints, blocked-joint transducers, encoder faults, sensors and determinism of the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cangrip.hil_sim.plant import (
    ActuatorParams,
    EncoderParams,
    FaultEvent,
    FaultKind,
    FingerBase,
    ForceSensorParams,
    LinkParams,
    Plant,
    PlantConfig,
    PlantConfigError,
    SeizeParams,
    ring_grasp,
)


def one_finger(**kw: object) -> Plant:
    cfg = PlantConfig(bases=(FingerBase.ccw(0.0, 0.0, 0.0),), obj=None, **kw)  # type: ignore[arg-type]
    return Plant(cfg, seed=3, q0=np.array([[0.2, 0.9, 0.6]]))


def torque_program(k: int) -> np.ndarray:
    """Torques of 0.1 N*m switching sign every 20 ticks (the unloaded finger swings by radians)."""
    s = 1.0 if (k // 20) % 2 == 0 else -1.0
    return np.array([0.1 * s, -0.1 * s, 0.1 * s])


def test_a_seized_joint_never_moves_below_breakaway() -> None:
    p = one_finger()
    p.apply_fault(FaultEvent(0, FaultKind.SEIZE, finger=0, joint=1))
    held = p.q[0, 1]
    other = []
    for k in range(250):
        p.step([torque_program(k)])
        assert p.q[0, 1] == held  # bit-exact: its speed is zero
        assert p.qd[0, 1] == 0.0
        other.append(p.q[0, [0, 2]].copy())
    assert np.ptp(np.array(other), axis=0).min() > 0.2  # the free joints swung through large angles
    assert not any(e.kind == "joint_breakaway" for e in p.events)


def test_a_seized_joint_slips_above_breakaway_and_is_logged() -> None:
    p = one_finger(seize=SeizeParams(breakaway_Nm=0.2, slip_Nm=0.1))
    p.schedule([FaultEvent(5, FaultKind.SEIZE, finger=0, joint=2)])
    for _ in range(5):
        p.step([np.zeros(3)])
    q_seized = p.q[0, 2]
    for _ in range(20):
        p.step([np.array([0.0, 0.0, 0.5])])  # 0.5 N*m > 0.2 N*m breakaway
    assert p.q[0, 2] > q_seized + 0.05
    kinds = [(e.tick, e.kind) for e in p.events]
    assert (5, "seize") in kinds
    assert any(k == "joint_breakaway" and t >= 6 for t, k in kinds)


def test_a_seized_joint_mid_motion_stops_and_a_released_joint_moves_again() -> None:
    p = one_finger(links=LinkParams(coulomb_Nm=0.0))
    for _ in range(10):
        p.step([np.array([0.0, 0.0, 0.05])])
    assert p.qd[0, 2] > 0.1
    p.apply_fault(FaultEvent(0, FaultKind.SEIZE, finger=0, joint=2))
    assert p.qd[0, 2] == 0.0
    q_held = p.q[0, 2]
    for _ in range(10):
        p.step([np.array([0.0, 0.0, 0.05])])
    assert p.q[0, 2] == q_held
    p.apply_fault(FaultEvent(0, FaultKind.RELEASE, finger=0, joint=2))
    for _ in range(10):
        p.step([np.array([0.0, 0.0, 0.05])])
    assert p.q[0, 2] > q_held + 0.01


def flags(p: Plant, joint: int) -> bool:
    return p.sensors(0).blocked[joint]


def test_transducer_reports_the_true_block_and_its_faults() -> None:
    p = one_finger()
    p.schedule(
        [
            FaultEvent(10, FaultKind.SEIZE, finger=0, joint=0),
            FaultEvent(10, FaultKind.SEIZE, finger=0, joint=1),
            FaultEvent(0, FaultKind.TRANSDUCER_STUCK, finger=0, joint=1),
            FaultEvent(0, FaultKind.TRANSDUCER_FALSE_ALARM, finger=0, joint=2),
        ]
    )
    seen: list[tuple[bool, bool, bool]] = []
    for _ in range(30):
        p.step([np.zeros(3)])
        seen.append(p.sensors(0).blocked)
    # reading k is taken at the end of the step from tick k to k+1 (its .tick is k+1)
    assert [s[0] for s in seen] == [False] * 10 + [True] * 20  # healthy: from the seizure on
    assert all(not s[1] for s in seen)  # stuck: never reports the real block
    assert all(s[2] for s in seen)  # false alarm: reports a block that is not there
    assert not p.seized[0, 2]


def test_late_transducer_reports_both_edges_after_its_delay() -> None:
    p = one_finger()
    p.schedule(
        [
            FaultEvent(0, FaultKind.TRANSDUCER_LATE, finger=0, joint=2, delay_s=0.04),  # 10 ticks
            FaultEvent(5, FaultKind.SEIZE, finger=0, joint=2),
            FaultEvent(30, FaultKind.RELEASE, finger=0, joint=2),
        ]
    )
    out = []
    for _ in range(50):
        p.step([np.zeros(3)])
        out.append((p.sensors(0).tick, p.sensors(0).blocked[2]))
    on = [t for t, b in out if b]
    # seized from tick 5 (first true reading: tick 6), 10 ticks late: readings 16..40 show it
    assert on[0] == 16 and on[-1] == 40
    assert len(on) == 25


def test_encoder_quantisation_without_noise() -> None:
    enc = EncoderParams(bits=14, noise_std_rad=0.0)
    p = one_finger(encoder=enc)
    for k in range(50):
        p.step([torque_program(k)])
        a = p.sensors(0).angles_rad
        counts = a / enc.lsb_rad
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
        assert np.all(np.abs(a - p.q[0]) <= enc.lsb_rad / 2 + 1e-15)


def test_encoder_noise_has_the_configured_spread_and_bursts_raise_it() -> None:
    enc = EncoderParams(bits=20, noise_std_rad=1e-3)
    p = one_finger(encoder=enc)  # at rest: static friction holds it, zero torque
    errs = []
    for _ in range(1500):
        p.step([np.zeros(3)])
        errs.append(p.sensors(0).angles_rad - p.q[0])
    std = np.std(np.array(errs), axis=0)
    assert np.all(np.abs(std / 1e-3 - 1) < 0.08)
    p.apply_fault(FaultEvent(0, FaultKind.ENCODER_NOISE_BURST, joint=1, magnitude=0.05, duration_s=0.4))
    burst = []
    for _ in range(100):
        p.step([np.zeros(3)])
        burst.append(p.sensors(0).angles_rad[1] - p.q[0, 1])
    assert 0.04 < np.std(burst) < 0.06
    p.step([np.zeros(3)])
    assert abs(p.sensors(0).angles_rad[1] - p.q[0, 1]) < 0.01  # the burst is over


def test_encoder_spike_and_nan() -> None:
    p = one_finger(encoder=EncoderParams(noise_std_rad=0.0))
    p.step([np.zeros(3)])
    p.apply_fault(FaultEvent(0, FaultKind.ENCODER_SPIKE, joint=0, magnitude=1.0))
    p.apply_fault(FaultEvent(0, FaultKind.ENCODER_NAN, joint=2, duration_s=0.012))  # 3 ticks
    rows = []
    for _ in range(5):
        p.step([np.zeros(3)])
        rows.append(p.sensors(0).angles_rad - p.q[0])
    assert abs(rows[0][0] - 1.0) < 1e-3 and all(abs(r[0]) < 1e-3 for r in rows[1:])
    assert [bool(np.isnan(r[2])) for r in rows] == [True, True, True, False, False]
    assert all(np.isfinite(r[1]) for r in rows)
    kinds = [(e.tick, e.kind, e.joint) for e in p.events]
    assert (1, "encoder_spike", 0) in kinds and (1, "encoder_nan", 2) in kinds


def run_noisy(seed: int) -> bytes:
    g = ring_grasp(3, 0.025, 3.0, LinkParams(), 2.0e4)
    cfg = PlantConfig(bases=g.bases, encoder=EncoderParams(noise_std_rad=2e-4))
    p = Plant(cfg, seed=seed, grasp=g)
    p.schedule(
        [
            FaultEvent(20, FaultKind.SEIZE, finger=1, joint=1),
            FaultEvent(30, FaultKind.ENCODER_NOISE_BURST, finger=2, joint=0, magnitude=0.01, duration_s=0.1),
            FaultEvent(40, FaultKind.ENCODER_NAN, finger=0, joint=2, duration_s=0.02),
        ]
    )
    out = bytearray()
    for k in range(120):
        tau = g.holding_torques + 0.05 * math.sin(0.1 * k)
        p.step(list(tau))
        for i in range(3):
            r = p.sensors(i)
            out += r.angles_rad.tobytes() + r.tip_force_N.tobytes() + bytes(r.blocked)
    return bytes(out)


def test_same_seed_gives_bit_identical_sensor_sequences() -> None:
    a, b = run_noisy(7), run_noisy(7)
    assert a == b
    assert run_noisy(8) != a


def test_force_sensor_is_quantised_and_noisy_around_the_true_force() -> None:
    g = ring_grasp(3, 0.025, 4.0, LinkParams(), 2.0e4)
    fs = ForceSensorParams(noise_std_N=0.05, resolution_N=0.01)
    p = Plant(PlantConfig(bases=g.bases, force_sensor=fs), seed=1, grasp=g)
    errs = []
    for _ in range(400):
        p.step(list(g.holding_torques))
        true = p.state.force_on_object_f_N[0]
        r = p.sensors(0).tip_force_N
        np.testing.assert_allclose(r / 0.01, np.round(r / 0.01), atol=1e-6)
        errs.append(r - true)
    e = np.array(errs)
    assert np.all(np.abs(e.mean(0)) < 0.01) and np.all(np.abs(e.std(0) / 0.05 - 1) < 0.15)
    # the finger presses along its +y axis (towards the object) with the 4 N squeeze
    np.testing.assert_allclose(p.state.force_on_object_f_N[0], [0.0, 4.0], atol=1e-6)


def test_bad_commands_are_rejected_with_a_clear_message_or_held() -> None:
    p = one_finger()
    with pytest.raises(ValueError, match=r"torques\[0\] has shape \(2,\)"):
        p.step([np.zeros(2)])
    with pytest.raises(ValueError, match="expected 1"):
        p.step([np.zeros(3), np.zeros(3)])
    p.step([np.array([0.1, 0.0, 0.0])])
    p.step([np.array([np.nan, 0.0, 0.0])])
    assert p.tau_cmd[0, 0] == 0.1
    assert p.events[-1].kind == "nonfinite_command" and p.events[-1].tick == 1
    with pytest.raises(ValueError, match=r"FaultEvent\.joint"):
        p.apply_fault(FaultEvent(0, FaultKind.SEIZE, joint=3))
    with pytest.raises(PlantConfigError, match=r"SeizeParams\.slip_Nm"):
        SeizeParams(breakaway_Nm=1.0, slip_Nm=2.0)
    with pytest.raises(PlantConfigError, match=r"PlantConfig\.substeps"):
        PlantConfig(substeps=0)


def test_torque_limit_fault_caps_the_joint_and_clear_ends_every_fault() -> None:
    m = (1e-3, 1e-3, 1e-3)
    links = LinkParams(
        model="diagonal", diag_inertia_kgm2=m, diag_damping_Nms=(0.0, 0.0, 0.0), coulomb_Nm=0.0
    )
    p = one_finger(
        links=links, actuator=ActuatorParams(time_constant_s=0.0), encoder=EncoderParams(noise_std_rad=0.0)
    )
    p.apply_fault(FaultEvent(0, FaultKind.TORQUE_LIMIT, joint=0, magnitude=0.1))
    p.apply_fault(FaultEvent(0, FaultKind.SEIZE, joint=1))
    p.apply_fault(FaultEvent(0, FaultKind.TRANSDUCER_FALSE_ALARM, joint=2))
    p.apply_fault(FaultEvent(0, FaultKind.ENCODER_NAN, joint=2, duration_s=10.0))
    cmd = np.array([0.4, 0.4, 0.4])
    for _ in range(10):
        p.step([cmd])
    # qd = T t / m exactly for a constant torque on a constant inertia (implicit Euler is exact here)
    np.testing.assert_allclose(p.qd[0], [0.1 * 0.04 / 1e-3, 0.0, 0.4 * 0.04 / 1e-3], rtol=1e-12)
    assert p.sensors(0).blocked == (False, True, True) and np.isnan(p.sensors(0).angles_rad[2])
    for j in range(3):
        p.apply_fault(FaultEvent(0, FaultKind.CLEAR, joint=j))
    qd_before = p.qd[0].copy()
    p.step([cmd])
    np.testing.assert_allclose(
        p.qd[0] - qd_before, [0.4 * 0.004 / 1e-3, 0.4 * 0.004 / 1e-3, 0.4 * 0.004 / 1e-3]
    )
    r = p.sensors(0)
    assert r.blocked == (False, False, False) and np.all(np.isfinite(r.angles_rad))
    assert [e.kind for e in p.events].count("clear") == 3


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-1.0, max_value=1.0),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(finite_or_not, min_size=3, max_size=3), min_size=3, max_size=3), st.integers(0, 3))
def test_any_command_leaves_the_state_finite_and_the_contacts_in_their_cones(
    cmd: list[list[float]], seized_joint: int
) -> None:
    p, g = Plant.with_ring_grasp(3, squeeze_N=2.0, seed=0)
    if seized_joint < 3:
        p.apply_fault(FaultEvent(0, FaultKind.SEIZE, finger=1, joint=seized_joint))
    lim = p.config.actuator.torque_limit_Nm
    for k in range(15):
        tau = [np.array(c) * (1 if k % 2 else -1) + g.holding_torques[i] for i, c in enumerate(cmd)]
        p.step(tau)
        s = p.state
        assert np.all(np.isfinite(s.q_rad)) and np.all(np.isfinite(s.object_pose))
        assert np.all(np.abs(s.torque_Nm) <= lim + 1e-12)
        assert np.all(s.tangential_force_N <= 0.8 * s.normal_force_N * (1 + 1e-12) + 1e-12)
    bad = sum(not np.all(np.isfinite(c)) for c in cmd)
    assert sum(e.kind == "nonfinite_command" for e in p.events) == 15 * bad
