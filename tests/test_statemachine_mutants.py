"""MCU life cycle pinned where mutation testing (tools/mutate.py) found it loose: the watchdog's exact deadline,
what each latched fault makes the actuators do, what every clear returns to, and that only CLEAR clears.

Expectations come from the module docstring of firmware_py/statemachine.py and the constants' documented
values (watchdog 0.2 s + 1 ns slack, hold cap 30 % of the smallest limit), never from the state machine.
"""

from __future__ import annotations

import numpy as np
import pytest

from cangrip.dbc.enums import Fault, FaultReason, NodeState
from cangrip.firmware_py.gains import GainSet
from cangrip.firmware_py.statemachine import (
    ApplyConfig,
    CommandKind,
    DriveMode,
    FaultCause,
    FaultLatched,
    FingerCore,
    Hold,
    McuConfig,
    McuStateMachine,
    NewTarget,
    Refused,
    TorqueOff,
)

Q = np.array([0.1, 0.2, 0.3])
Q2 = np.array([0.15, 0.25, 0.35])
TH = np.array([0.2, 0.3, 0.1])


def kinds(tr) -> list[type]:
    return [type(a) for a in tr.actions]


def operational(t0: float = 0.0, cfg: McuConfig | None = None) -> McuStateMachine:
    sm = McuStateMachine()
    sm.boot(t0)
    assert kinds(sm.on_command(CommandKind.CONFIGURE, cfg, t0)) == [ApplyConfig]
    assert sm.on_command(CommandKind.START, None, t0, q_now=Q).state == NodeState.OPERATIONAL
    return sm


def test_fresh_mcu_has_no_command_no_reason_and_a_zero_force() -> None:
    sm = McuStateMachine()
    assert sm.state == NodeState.BOOT and sm.faults == Fault(0) and sm.config is None
    assert sm.last_command_s is None and sm.refused_reason == "" and sm.commands_accepted == 0
    assert sm.target is None and sm.hold_q is None
    assert np.array_equal(sm.force_setpoint_n, np.zeros(2))
    # a second boot-up event changes nothing
    sm.boot(0.0)
    tr = sm.boot(0.1)
    assert tr.state == NodeState.PREOP and tr.actions == ()


# ---------------------------------------------------------------------------------------------- watchdog
def test_watchdog_deadline_is_timeout_plus_1_ns() -> None:
    # the last command at t = 0 (START): "no command for more than 0.2 s (+ 1 ns slack)" latches
    for elapsed, fires in ((0.2 + 1e-9, False), (0.2 + 0.7e-9, False), (0.2 + 1.5e-9, True)):
        sm = operational(0.0)
        assert (sm.tick(elapsed, q_now=Q).state == NodeState.TIMEOUT) == fires, elapsed


def test_watchdog_reports_the_age_of_the_last_command_and_holds_where_the_joint_is() -> None:
    sm = operational(1.0)
    sm.on_command(CommandKind.FORCE, [2.0, -1.0], 1.0)
    tr = sm.tick(1.25, q_now=Q2)
    assert tr.state == NodeState.TIMEOUT and kinds(tr) == [FaultLatched, Hold]
    latched, hold = tr.actions
    assert isinstance(latched, FaultLatched) and latched.faults == Fault.COMMAND_TIMEOUT
    assert latched.detail == "watchdog: no valid command for 0.250 s"
    assert isinstance(hold, Hold) and np.array_equal(hold.q_rad, Q2) and hold.cap_nm == pytest.approx(0.15)
    assert np.array_equal(sm.hold_q, Q2) and np.array_equal(sm.force_setpoint_n, np.zeros(2))
    # without a position this tick, it holds the last held one (the START position)
    sm = operational(1.0)
    tr = sm.tick(1.25)
    hold = tr.actions[1]
    assert isinstance(hold, Hold) and np.array_equal(hold.q_rad, Q)


def test_keepalive_feeds_the_watchdog_and_does_nothing_else() -> None:
    sm = operational(0.0)
    for k in range(1, 11):
        tr = sm.on_command(CommandKind.KEEPALIVE, None, 0.15 * k)
        assert tr.actions == () and tr.state == NodeState.OPERATIONAL
        assert sm.tick(0.15 * k + 0.1, q_now=Q).state == NodeState.OPERATIONAL
    assert sm.last_command_s == pytest.approx(1.5) and sm.commands_accepted == 12


def test_retarget_is_checked_like_a_target_but_does_not_feed_the_watchdog() -> None:
    sm = McuStateMachine()
    tr = sm.retarget(TH, 0.0)
    assert kinds(tr) == [Refused] and tr.actions[0].reason == "node: not booted"  # type: ignore[union-attr]
    sm = operational(0.0)
    tr = sm.retarget(TH, 0.1)
    assert kinds(tr) == [NewTarget] and np.array_equal(sm.target, TH)
    assert sm.last_command_s == 0.0 and sm.commands_accepted == 2
    assert sm.tick(0.25, q_now=Q).state == NodeState.TIMEOUT


# ---------------------------------------------------------------------------------------------- commands
def test_refused_commands_name_the_reason_and_change_nothing() -> None:
    sm = McuStateMachine()
    sm.boot(0.0)
    for kind, values, needle in ((CommandKind.STOP, None, "stop: not operational (state PREOP)"),
                                 (CommandKind.FORCE, [1.0, 2.0], "force: not operational"),
                                 (CommandKind.FORCE, [1.0], "force: need 2 finite values"),
                                 (CommandKind.FORCE, [1.0, float("inf")], "force: need 2 finite values"),
                                 (99, None, "command: unknown kind 99")):
        tr = sm.on_command(kind, values, 0.1)  # type: ignore[arg-type]
        assert kinds(tr) == [Refused] and needle in tr.actions[0].reason, kind  # type: ignore[union-attr]
        assert tr.state == NodeState.PREOP and np.array_equal(sm.force_setpoint_n, np.zeros(2))
    sm.on_command(CommandKind.CONFIGURE, None, 0.2)
    tr = sm.on_command(CommandKind.START, None, 0.3, q_now=None)
    assert kinds(tr) == [Refused] and "no valid position estimate" in tr.actions[0].reason  # type: ignore[union-attr]
    assert tr.state == NodeState.PREOP


def test_targets_on_the_stops_are_accepted_and_the_first_bad_joint_is_named() -> None:
    cfg = McuConfig()
    sm = operational()
    for th in (np.array(cfg.q_max_rad), np.array(cfg.q_min_rad)):
        assert kinds(sm.on_command(CommandKind.TARGET, th, 0.01)) == [NewTarget]
    tr = sm.on_command(CommandKind.TARGET, np.array([0.0, 3.0, 3.0]), 0.02)
    assert kinds(tr) == [Refused] and tr.actions[0].reason.startswith("target[1]:")  # type: ignore[union-attr]


def test_stop_drops_the_target_and_start_holds() -> None:
    sm = operational()
    sm.on_command(CommandKind.TARGET, TH, 0.01)
    tr = sm.on_command(CommandKind.STOP, None, 0.02)
    assert kinds(tr) == [TorqueOff] and sm.target is None and sm.drive_mode == DriveMode.OFF
    tr = sm.on_command(CommandKind.START, None, 0.03, q_now=Q2)
    assert kinds(tr) == [Hold] and sm.drive_mode == DriveMode.HOLD and np.array_equal(sm.hold_q, Q2)


# ---------------------------------------------------------------------------------------------- latching
def test_what_each_stopping_fault_does_to_the_actuators() -> None:
    # SENSOR_FAULT / INTERNAL: torque off (and the target is dropped at once); TRANSDUCER_FAULT: hold where
    # the joint is under the 30 % cap
    for fault in (Fault.SENSOR_FAULT, Fault.INTERNAL):
        sm = operational()
        sm.on_command(CommandKind.TARGET, TH, 0.01)
        tr = sm.on_fault(fault, 0.02, "detector", q_now=Q2)
        assert kinds(tr) == [FaultLatched, TorqueOff] and sm.target is None and sm.drive_mode == DriveMode.OFF
        assert tr.actions[0] == FaultLatched(fault, "detector")
    sm = operational()
    sm.on_command(CommandKind.TARGET, TH, 0.01)
    tr = sm.on_fault(Fault.TRANSDUCER_FAULT, 0.02, "detector", q_now=Q2)
    assert kinds(tr) == [FaultLatched, Hold] and sm.target is None
    hold = tr.actions[1]
    assert isinstance(hold, Hold) and np.array_equal(hold.q_rad, Q2) and hold.cap_nm == pytest.approx(0.15)
    assert sm.torque_cap_nm == pytest.approx(0.15)


def test_a_fault_in_boot_is_latched_and_a_fault_in_preop_clears_back_to_preop() -> None:
    sm = McuStateMachine()
    tr = sm.on_fault(Fault.SENSOR_FAULT, 0.0, "early")
    assert tr.state == NodeState.BOOT and tr.faults == Fault.SENSOR_FAULT and kinds(tr) == [FaultLatched]
    sm = operational()
    sm.on_command(CommandKind.STOP, None, 0.01)
    tr = sm.on_fault(Fault.TRANSDUCER_FAULT, 0.02, "detector", q_now=Q2)
    assert tr.state == NodeState.FAULT and kinds(tr) == [FaultLatched, TorqueOff]
    tr = sm.on_command(CommandKind.CLEAR, None, 0.03, q_now=Q2)
    assert tr.state == NodeState.PREOP and kinds(tr) == [TorqueOff] and sm.hold_q is None


def test_a_second_fault_keeps_where_clear_returns_to() -> None:
    # FAULT entered from OPERATIONAL; a second stopping fault while in FAULT does not make it "from FAULT"
    sm = operational()
    sm.on_fault(Fault.TRANSDUCER_FAULT, 0.01, "a", q_now=Q)
    tr = sm.on_fault(Fault.SENSOR_FAULT, 0.02, "b", q_now=Q)
    assert tr.faults == Fault.TRANSDUCER_FAULT | Fault.SENSOR_FAULT
    assert tr.actions[0] == FaultLatched(Fault.SENSOR_FAULT, "b")  # only the new bit is reported
    tr = sm.on_command(CommandKind.CLEAR, None, 0.03, q_now=Q2)
    assert tr.state == NodeState.OPERATIONAL and tr.faults == Fault(0) and kinds(tr) == [Hold]


def test_refused_config_reports_only_its_own_bit_and_clears_to_preop_after_an_earlier_timeout() -> None:
    sm = operational()
    sm.tick(0.5, q_now=Q)  # COMMAND_TIMEOUT: CLEAR would return to OPERATIONAL
    sm.on_command(CommandKind.CLEAR, None, 0.6, q_now=Q)
    sm.on_command(CommandKind.STOP, None, 0.7)
    sm.on_fault(Fault.JOINT_BLOCKED, 0.75, "joint 1")  # latched, PREOP goes on
    tr = sm.on_command(CommandKind.CONFIGURE, McuConfig(hold_fraction=2.0), 0.8)
    assert tr.state == NodeState.FAULT and kinds(tr) == [Refused, FaultLatched, TorqueOff]
    latched = tr.actions[1]
    assert isinstance(latched, FaultLatched) and latched.faults == Fault.CONFIG_REFUSED
    assert "hold_fraction" in sm.refused_reason
    tr = sm.on_command(CommandKind.CLEAR, None, 0.9, q_now=Q)
    assert tr.state == NodeState.PREOP and kinds(tr) == [TorqueOff] and sm.refused_reason == ""


def test_clear_without_a_position_holds_nothing_until_a_target() -> None:
    sm = operational()
    sm.tick(0.5, q_now=Q)
    tr = sm.on_command(CommandKind.CLEAR, None, 0.6, q_now=None)
    assert tr.state == NodeState.OPERATIONAL and kinds(tr) == [TorqueOff]
    assert sm.hold_q is None and sm.drive_mode == DriveMode.OFF
    tr = sm.on_command(CommandKind.TARGET, TH, 0.62)
    assert kinds(tr) == [NewTarget] and sm.drive_mode == DriveMode.TRACK


def test_clear_with_nothing_latched_is_a_no_op() -> None:
    sm = operational()
    sm.on_command(CommandKind.TARGET, TH, 0.01)
    tr = sm.on_command(CommandKind.CLEAR, None, 0.02, q_now=Q2)
    assert tr.actions == () and tr.state == NodeState.OPERATIONAL and np.array_equal(sm.target, TH)


def test_caps_use_the_configured_smallest_limit() -> None:
    cfg = McuConfig(gains=GainSet(torque_limit_nm=(0.5, 0.4, 0.3)))
    assert cfg.hold_cap_nm == pytest.approx(0.3 * 0.3)
    sm = operational(cfg=cfg)
    assert sm.torque_cap_nm == pytest.approx(0.3)  # holding in OPERATIONAL: the actuator limit
    tr = sm.tick(0.5, q_now=Q)
    hold = tr.actions[1]
    assert isinstance(hold, Hold) and hold.cap_nm == pytest.approx(0.09)


# ---------------------------------------------------------------------------------------------- FingerCore
def test_only_clear_clears_the_detector_marks() -> None:
    """A mark latched by the transducer stays through any other command; CLEAR (transducer free) clears it."""
    core = FingerCore()
    core.boot(0.0)
    core.tick(0.0, Q, [False] * 3)
    core.on_command(CommandKind.CONFIGURE, None, 0.0)
    core.on_command(CommandKind.START, None, 0.0)
    core.on_command(CommandKind.TARGET, Q, 0.004)
    out = core.tick(0.004, Q, [False, True, False])
    assert out.blocked == (False, True, False) and out.faults == Fault.JOINT_BLOCKED
    out = core.tick(0.008, Q, [False] * 3)  # the transducer clears; the mark is latched
    for kind, values in ((CommandKind.TARGET, Q), (CommandKind.KEEPALIVE, None), (CommandKind.FORCE, [0.0, 0.0])):
        core.on_command(kind, values, 0.012)
        assert core.detector.blocked == (False, True, False) and core.sm.faults == Fault.JOINT_BLOCKED
    tr = core.on_command(CommandKind.CLEAR, None, 0.016)
    assert tr.faults == Fault(0) and core.detector.blocked == (False, False, False)


def test_clear_after_an_encoder_nan_forgets_the_sensor_fault() -> None:
    """SENSOR_FAULT is latched by the estimator too: a CLEAR once the encoders are good again restarts it,
    so the next good tick stays OPERATIONAL (holding, no fault)."""
    core = FingerCore()
    core.boot(0.0)
    core.tick(0.0, Q, [False] * 3)
    core.on_command(CommandKind.CONFIGURE, None, 0.0)
    core.on_command(CommandKind.START, None, 0.0)
    out = core.tick(0.004, [0.1, float("nan"), 0.3], [False] * 3)
    assert out.state == NodeState.FAULT and out.faults == Fault.SENSOR_FAULT and not out.torque_nm.any()
    core.tick(0.008, Q, [False] * 3)
    tr = core.on_command(CommandKind.CLEAR, None, 0.012)
    assert tr.state == NodeState.OPERATIONAL and tr.faults == Fault(0)
    for k in range(1, 6):
        out = core.tick(0.012 + 0.004 * k, Q, [False] * 3)
        assert out.state == NodeState.OPERATIONAL and out.faults == Fault(0), k


def test_each_latch_names_its_check_and_the_joint_numbered_from_1() -> None:
    """The causes the node sends as FaultDetail: the watchdog's age against its 0.2 s; a transducer saying
    blocked while its joint moves at 1 rad/s (>= the documented 0.3 rad/s for 0.04 s); a CLEAR while that
    transducer still says blocked re-latches both, naming joint 3 (joints are 1..3 on the wire)."""
    sm = operational(1.0)
    (latched,) = [a for a in sm.tick(1.25, q_now=Q).actions if isinstance(a, FaultLatched)]
    assert latched.causes == (FaultCause(FaultReason.WATCHDOG, 0, pytest.approx(0.25), 0.2),)
    core = FingerCore()
    core.boot(0.0)
    core.tick(0.0, Q, [False] * 3)
    core.on_command(CommandKind.CONFIGURE, None, 0.0)
    core.on_command(CommandKind.START, None, 0.0)
    causes: list[FaultCause] = []
    for k in range(1, 40):  # joint 3 turns at 1 rad/s while its transducer says blocked
        t = 0.004 * k
        core.on_command(CommandKind.TARGET, [Q[0], Q[1], Q[2] + t], t)
        out = core.tick(t, [Q[0], Q[1], Q[2] + t], [False, False, True])
        causes += [c for a in out.events if isinstance(a, FaultLatched) for c in a.causes]
    assert [c.reason for c in causes] == [FaultReason.BLOCKED_TRANSDUCER, FaultReason.TRANSDUCER_MOVING]
    assert causes[0].joint == causes[1].joint == 3
    assert causes[1].value == pytest.approx(1.0, rel=0.05) and causes[1].limit == 0.3
    tr = core.on_command(CommandKind.CLEAR, None, 0.2)
    again = [c for a in tr.actions if isinstance(a, FaultLatched) for c in a.causes]
    assert again == [FaultCause(FaultReason.STILL_BLOCKED, 3), FaultCause(FaultReason.TRANSDUCER_STILL_WRONG, 3)]
