"""FingerCore (the whole pure MCU core) in closed loop with a rigid plant: timeout, NaN, seizure, restart."""

from __future__ import annotations

import math

import numpy as np
from oracles.rk4 import rk4

from cangrip.dbc.enums import Fault, Limit, NodeState
from cangrip.firmware_py.estimator import DEFAULT_ENCODER_LSB_RAD
from cangrip.firmware_py.model import RigidModel
from cangrip.firmware_py.statemachine import CommandKind, FingerCore, McuConfig, limit_status

DT = 0.004
PLANT = RigidModel(gravity_mps2=(0.0, -9.81))
Q0 = np.array([0.2, 0.6, 0.5])


class Plant:
    """Rigid finger with gravity; a locked joint has q̇ = q̈ = 0. Encoders quantised with noise."""

    def __init__(self, seed: int = 0) -> None:
        self.q, self.qd = Q0.copy(), np.zeros(3)
        self.locked = np.zeros(3, dtype=bool)
        self.rng = np.random.default_rng(seed)

    def encoders(self) -> np.ndarray:
        noisy = self.q + self.rng.normal(0.0, 2e-4, 3)
        return np.round(noisy / DEFAULT_ENCODER_LSB_RAD) * DEFAULT_ENCODER_LSB_RAD

    def step(self, torque: np.ndarray, sub: int = 8) -> None:
        h = DT / sub
        free = [j for j in range(3) if not self.locked[j]]

        def f(y: np.ndarray) -> np.ndarray:
            q, v = y[:3], y[3:].copy()
            rhs = torque - PLANT.bias(q, v) - PLANT.gravity(q)
            m = PLANT.mass_matrix(q)
            acc = np.zeros(3)
            acc[free] = np.linalg.solve(m[np.ix_(free, free)], rhs[free])
            v[self.locked] = 0.0
            return np.concatenate([v, acc])

        y = np.concatenate([self.q, self.qd])
        y = rk4(f, y, h, sub)
        self.q, self.qd = y[:3], y[3:]


def target(t: float) -> np.ndarray:
    return Q0 + 0.25 * np.sin(2.0 * t) * np.array([1.0, 1.0, -1.0])


def started(plant: Plant) -> FingerCore:
    core = FingerCore()
    core.boot(0.0)
    core.tick(0.0, plant.encoders(), [False] * 3)
    core.on_command(CommandKind.CONFIGURE, McuConfig(model=PLANT), 0.0)
    tr = core.on_command(CommandKind.START, None, 0.0)
    assert tr.state == NodeState.OPERATIONAL
    return core


def run(core: FingerCore, plant: Plant, k0: int, k1: int, host_alive=lambda k: True, hook=None):
    outs = []
    for k in range(k0, k1):
        t = k * DT
        if k % 5 == 0 and host_alive(k):
            core.on_command(CommandKind.TARGET, target(t + 0.02), t)
        if hook is not None:
            hook(k)
        out = core.tick(t, plant.encoders(), plant.locked.copy())
        assert np.all(np.isfinite(out.torque_nm)) and np.all(np.abs(out.torque_nm) <= 0.5)
        outs.append(out)
        plant.step(out.torque_nm)
    return outs


def test_tracks_then_host_dies_latches_timeout_holds_under_cap_and_needs_clear() -> None:
    plant = Plant()
    core = started(plant)
    outs = run(core, plant, 1, 250)
    assert all(o.state == NodeState.OPERATIONAL and o.faults == Fault(0) for o in outs)
    assert np.abs(plant.q - target(249 * DT + 0.004)).max() < 0.01  # tracking (one tick of lag allowed)
    # the host dies after its target at tick 250
    outs = run(core, plant, 250, 400, host_alive=lambda k: k == 250)
    states = [o.state for o in outs]
    k_to = 250 + states.index(NodeState.TIMEOUT)
    assert k_to == 250 + 51  # last command at tick 250; 0.200 s later is tick 300; latched at 301
    q_at = plant.q.copy()
    held = outs[k_to - 250 :]
    assert all(o.state == NodeState.TIMEOUT for o in held)
    assert all(np.abs(o.torque_nm).max() <= 0.15 + 1e-12 for o in held)  # 30 % of 0.5 N·m
    # the host comes back: targets are refused, the finger keeps holding
    run(core, plant, 400, 450)
    assert core.sm.state == NodeState.TIMEOUT
    assert np.abs(plant.q - q_at).max() < 0.02
    q_clear = plant.q.copy()
    core.on_command(CommandKind.CLEAR, None, 450 * DT)
    outs = run(core, plant, 451, 470, host_alive=lambda k: False)  # no new target yet
    assert all(o.state == NodeState.OPERATIONAL for o in outs)
    assert np.abs(plant.q - q_clear).max() < 0.01  # holds, does not resume the old stream
    outs = run(core, plant, 470, 600)  # new targets: tracking again
    assert np.abs(plant.q - target(599 * DT + 0.004)).max() < 0.01


def test_encoder_nan_gives_zero_torque_at_once_and_sensor_fault() -> None:
    plant = Plant()
    core = started(plant)
    run(core, plant, 1, 100)
    enc = plant.encoders()
    enc[1] = math.nan
    out = core.tick(100 * DT, enc, [False] * 3)
    assert out.state == NodeState.FAULT and out.faults & Fault.SENSOR_FAULT
    assert not out.torque_nm.any()
    outs = run(core, plant, 101, 150)
    assert all(not o.torque_nm.any() and o.state == NodeState.FAULT for o in outs)


def test_seized_joint_latches_joint_blocked_keeps_working_and_clear_relatches_while_seized() -> None:
    plant = Plant()
    core = started(plant)

    def seize(k: int) -> None:
        if k == 150:
            plant.locked[2] = True
            plant.qd[2] = 0.0

    outs = run(core, plant, 1, 300, hook=seize)
    k_b = next(k for k, o in enumerate(outs, start=1) if o.faults & Fault.JOINT_BLOCKED)
    assert k_b == 150  # the transducer reports it on the same tick
    assert outs[-1].blocked == (False, False, True) and outs[-1].state == NodeState.OPERATIONAL
    moving = [(jk.angle_rad, jk.velocity_rad_s) for jk in core.estimator.joints]
    assert abs(moving[0][1]) > 0.1  # joint 1 is moving
    tr = core.on_command(CommandKind.CLEAR, None, 300 * DT)
    assert tr.faults & Fault.JOINT_BLOCKED  # still seized: re-latched at once
    # only a SENSOR_FAULT restarts the estimator: this clear leaves its angles and velocities as they were
    assert [(jk.angle_rad, jk.velocity_rad_s) for jk in core.estimator.joints] == moving
    plant.locked[2] = False  # the joint frees itself
    outs = run(core, plant, 301, 400)
    assert np.abs(plant.q - target(399 * DT + 0.004)).max() < 0.01  # it caught up with the targets
    tr = core.on_command(CommandKind.CLEAR, None, 400 * DT)
    assert tr.faults == Fault(0) and core.detector.blocked == (False, False, False)


def test_restarted_mcu_moves_nothing_while_host_streams_old_targets() -> None:
    plant = Plant()
    core = started(plant)
    run(core, plant, 1, 100)
    core = FingerCore()  # crash and restart: a new core, nothing carried over
    core.boot(100 * DT)
    outs = run(core, plant, 100, 200)
    assert all(not o.torque_nm.any() for o in outs)  # never configured/started again: torque off
    assert all(o.state == NodeState.PREOP for o in outs)


def test_limit_status_flags_saturation_stops_and_unreachable() -> None:
    cfg = McuConfig()
    assert limit_status(np.zeros(3), cfg, False) == Limit(0)
    on_stop = np.array([cfg.q_max_rad[0], 0.0, 0.0])
    flags = limit_status(on_stop, cfg, True, True)
    assert flags == Limit.TORQUE_SATURATED | Limit.ON_STOP | Limit.TARGET_UNREACHABLE


def test_malformed_tick_inputs_never_raise_and_fail_safe() -> None:
    plant = Plant()
    core = started(plant)
    run(core, plant, 1, 50)
    out = core.tick(50 * DT, plant.encoders(), [False, True])  # 2 transducer flags
    assert out.faults & Fault.TRANSDUCER_FAULT and out.state == NodeState.FAULT
    assert np.abs(out.torque_nm).max() <= 0.15  # holds under the cap
    out = core.tick(51 * DT, plant.encoders(), [False] * 3, force_meas_n=[math.nan, 1.0])
    assert np.all(np.isfinite(out.torque_nm))
    out = core.tick(52 * DT, "garbage", [False] * 3)
    assert out.faults & Fault.SENSOR_FAULT and not out.torque_nm.any()


def test_transducer_false_alarm_on_a_still_joint_is_disproved_by_the_probe_and_stays_latched_while_wrong() -> None:
    """The joint holds still (constant target, no motion to contradict the transducer); its transducer
    starts saying blocked at tick 100: JOINT_BLOCKED on that tick, then the probe moves the free joint and
    TRANSDUCER_FAULT latches on the probe's last tick (FAULT: hold under the cap). A CLEAR while the
    transducer still says blocked re-latches it; once the transducer is healthy, a CLEAR clears all."""
    plant = Plant()
    core = started(plant)
    c = core.detector.cfg  # in ticks
    flags = np.zeros(3, dtype=bool)
    outs = []
    for k in range(1, 200):
        t = k * DT
        if k % 5 == 0:
            core.on_command(CommandKind.TARGET, Q0, t)
        if k == 100:
            flags[1] = True  # the false alarm: joint 2 is free
        out = core.tick(t, plant.encoders(), flags.copy())
        assert np.all(np.isfinite(out.torque_nm)) and np.all(np.abs(out.torque_nm) <= 0.5)
        outs.append((k, out))
        plant.step(out.torque_nm)
    k_b = next(k for k, o in outs if o.faults & Fault.JOINT_BLOCKED)
    k_f = next(k for k, o in outs if o.faults & Fault.TRANSDUCER_FAULT)
    assert k_b == 100 and k_f == 100 + c.probe_ticks
    last = outs[-1][1]
    assert last.state == NodeState.FAULT and last.blocked == (False, False, False)
    assert np.abs(last.torque_nm).max() <= core.cfg.hold_cap_nm + 1e-12
    tr = core.on_command(CommandKind.CLEAR, None, 200 * DT)
    assert tr.faults & Fault.TRANSDUCER_FAULT  # still wrong: re-latched
    flags[1] = False  # the transducer is healthy again
    core.tick(200 * DT, plant.encoders(), flags.copy())
    tr = core.on_command(CommandKind.CLEAR, None, 201 * DT)
    assert tr.faults == Fault(0) and tr.state == NodeState.OPERATIONAL


def test_each_exact_configuration_gets_its_own_reason() -> None:
    # check_gains keeps its answers per exact text of the gains (check_config asks it for every
    # configuration): gains that differ only by the sign of a zero, or configurations with arrays whose
    # reprs are alike, still get their own one-line reasons
    from dataclasses import replace

    from cangrip.firmware_py.control import check_gains
    from cangrip.firmware_py.gains import GainSet
    from cangrip.firmware_py.statemachine import check_config

    for zero in (0.0, -0.0, 0.0):
        g = GainSet(torque_limit_nm=(zero, 0.5, 0.5))
        assert check_gains(g).reason == f"torque_limit_nm: must be > 0, got ({zero!r}, 0.5, 0.5)"
    base = McuConfig()
    assert check_config(base) == "" and check_config(base) == ""
    assert check_config(replace(base, hold_fraction=0.0)) == "hold_fraction: must be in (0, 1], got 0.0"
    assert check_config(replace(base, hold_fraction=-0.0)) == "hold_fraction: must be in (0, 1], got -0.0"
    below = np.array([-1.0, -2.0, 2.6 - 1e-12])  # the same numpy repr (8 digits), 2e-12 rad apart
    above = np.array([-1.0, -2.0, 2.6 + 1e-12])  # q_min above q_max = 2.6 on joint 3
    assert repr(below) == repr(above)
    assert check_config(replace(base, q_min_rad=below)) == ""  # type: ignore[arg-type]
    assert check_config(replace(base, q_min_rad=above)).startswith("q_min_rad[2]: must be below")  # type: ignore[arg-type]
