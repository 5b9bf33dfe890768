"""MCU life cycle: every latched state and its clear, restart never resumes, watchdog fed only by commands."""

from __future__ import annotations

import numpy as np
import pytest

from cangrip.dbc.enums import Fault, NodeState
from cangrip.firmware_py.gains import GainSet, MotionGains
from cangrip.firmware_py.statemachine import (
    AnnounceBoot,
    ApplyConfig,
    CommandKind,
    DriveMode,
    FaultLatched,
    Hold,
    McuConfig,
    McuStateMachine,
    NewTarget,
    Refused,
    TorqueOff,
)

Q = np.array([0.1, 0.2, 0.3])
TH = np.array([0.2, 0.3, 0.1])
HP = 0.020  # host period, s


def kinds(tr) -> list[type]:
    return [type(a) for a in tr.actions]


def reason(tr) -> str:
    """The reason of the transition's first action, which must be a Refused."""
    act = tr.actions[0]
    assert isinstance(act, Refused)
    return act.reason


def operational(t0: float = 0.0) -> McuStateMachine:
    sm = McuStateMachine()
    assert kinds(sm.boot(t0)) == [AnnounceBoot, TorqueOff]
    assert kinds(sm.on_command(CommandKind.CONFIGURE, None, t0)) == [ApplyConfig]
    tr = sm.on_command(CommandKind.START, None, t0, q_now=Q)
    assert tr.state == NodeState.OPERATIONAL and kinds(tr) == [Hold]
    return sm


def test_boot_preop_operational_and_hold_until_first_target() -> None:
    sm = McuStateMachine()
    assert sm.state == NodeState.BOOT and sm.drive_mode == DriveMode.OFF
    assert kinds(sm.on_command(CommandKind.TARGET, TH, 0.0)) == [Refused]  # not booted
    sm.boot(0.0)
    assert sm.state == NodeState.PREOP
    assert kinds(sm.on_command(CommandKind.TARGET, TH, 0.0)) == [Refused]  # not operational
    assert "not configured" in reason(sm.on_command(CommandKind.START, None, 0.0, q_now=Q))
    sm.on_command(CommandKind.CONFIGURE, None, 0.0)
    sm.on_command(CommandKind.START, None, 0.0, q_now=Q)
    assert sm.drive_mode == DriveMode.HOLD and np.array_equal(sm.hold_q, Q)
    assert sm.torque_cap_nm == pytest.approx(0.5)
    tr = sm.on_command(CommandKind.TARGET, TH, 0.01)
    assert kinds(tr) == [NewTarget] and sm.drive_mode == DriveMode.TRACK


def test_watchdog_latches_after_timeout_and_holds_under_30_percent_cap() -> None:
    sm = operational()
    for k in range(1, 20):  # targets every host period keep it alive
        sm.on_command(CommandKind.TARGET, TH, k * HP)
        assert sm.tick(k * HP + 0.004, q_now=Q).state == NodeState.OPERATIONAL
    last = 19 * HP
    assert sm.tick(last + 0.200, q_now=Q).state == NodeState.OPERATIONAL  # exactly the timeout: still ok
    tr = sm.tick(last + 0.204, q_now=TH)
    assert tr.state == NodeState.TIMEOUT and tr.faults == Fault.COMMAND_TIMEOUT
    assert kinds(tr) == [FaultLatched, Hold]
    hold = tr.actions[1]
    assert isinstance(hold, Hold) and np.array_equal(hold.q_rad, TH) and hold.cap_nm == pytest.approx(0.15)
    assert sm.drive_mode == DriveMode.HOLD and sm.torque_cap_nm == pytest.approx(0.15)


def test_only_commands_feed_the_watchdog_ticks_and_faults_do_not() -> None:
    """The node calls on_command only for accepted frames; ticks and fault reports never feed the dog."""
    sm = operational(0.0)
    for k in range(1, 60):
        sm.on_fault(Fault(0), k * 0.004, "nothing")  # no-op reports
        tr = sm.tick(k * 0.004, q_now=Q)
    assert tr.state == NodeState.TIMEOUT
    assert sm.commands_accepted == 2  # CONFIGURE and START


def test_timeout_stays_latched_when_host_returns_until_clear_then_holds_until_new_target() -> None:
    sm = operational()
    sm.on_command(CommandKind.TARGET, TH, 0.01)
    sm.on_command(CommandKind.FORCE, [2.0, -1.0], 0.01)
    sm.tick(0.5, q_now=Q)
    assert sm.state == NodeState.TIMEOUT
    assert not sm.force_setpoint_n.any()  # the force set-point is dropped with the target
    # the host comes back and streams targets again: refused, still latched
    for k in range(10):
        tr = sm.on_command(CommandKind.TARGET, TH + 0.01 * k, 0.6 + k * HP)
        assert kinds(tr) == [Refused] and tr.state == NodeState.TIMEOUT
        sm.tick(0.6 + k * HP, q_now=Q)
    assert sm.state == NodeState.TIMEOUT and sm.target is None
    tr = sm.on_command(CommandKind.CLEAR, None, 0.9, q_now=Q + 0.05)
    assert tr.state == NodeState.OPERATIONAL and tr.faults == Fault(0) and kinds(tr) == [Hold]
    assert sm.drive_mode == DriveMode.HOLD and sm.target is None  # the old target is not resumed
    assert sm.tick(0.9 + 0.1, q_now=Q).state == NodeState.OPERATIONAL  # watchdog fed by the clear
    tr = sm.on_command(CommandKind.TARGET, TH, 0.95)
    assert kinds(tr) == [NewTarget] and sm.drive_mode == DriveMode.TRACK


@pytest.mark.parametrize(
    ("fault", "mode"),
    [
        (Fault.SENSOR_FAULT, DriveMode.OFF),
        (Fault.INTERNAL, DriveMode.OFF),
        (Fault.TRANSDUCER_FAULT, DriveMode.HOLD),
    ],
)
def test_stopping_faults_latch_fault_state_and_only_clear_leaves(
    fault: Fault, mode: DriveMode
) -> None:
    sm = operational()
    sm.on_command(CommandKind.TARGET, TH, 0.01)
    tr = sm.on_fault(fault, 0.02, "detector", q_now=Q)
    assert tr.state == NodeState.FAULT and tr.faults == fault and sm.drive_mode == mode
    assert FaultLatched in kinds(tr)
    # nothing but CLEAR leaves it: targets refused, more ticks, START refused
    assert kinds(sm.on_command(CommandKind.TARGET, TH, 0.03)) == [Refused]
    assert kinds(sm.on_command(CommandKind.START, None, 0.04, q_now=Q)) == [Refused]
    for k in range(100):
        assert sm.tick(0.05 + k * 0.004, q_now=Q).state == NodeState.FAULT
    tr = sm.on_command(CommandKind.CLEAR, None, 1.0, q_now=Q)
    assert tr.state == NodeState.OPERATIONAL and tr.faults == Fault(0)
    assert sm.target is None and sm.drive_mode == DriveMode.HOLD


def test_joint_blocked_is_latched_but_finger_keeps_working() -> None:
    sm = operational()
    tr = sm.on_fault(Fault.JOINT_BLOCKED, 0.01, "joint 2 blocked", q_now=Q)
    assert tr.state == NodeState.OPERATIONAL and tr.faults == Fault.JOINT_BLOCKED
    assert kinds(sm.on_command(CommandKind.TARGET, TH, 0.02)) == [NewTarget]
    assert sm.faults & Fault.JOINT_BLOCKED  # still latched
    assert sm.on_fault(Fault.JOINT_BLOCKED, 0.03, "again").actions == ()  # reported once
    tr = sm.on_command(CommandKind.CLEAR, None, 0.04, q_now=Q)
    # nothing had stopped: the clear only resets the bit, the finger keeps following its target
    assert tr.state == NodeState.OPERATIONAL and sm.faults == Fault(0)
    assert sm.drive_mode == DriveMode.TRACK


def test_refused_config_latches_config_refused_with_reason_and_clear_returns_to_preop() -> None:
    sm = McuStateMachine()
    sm.boot(0.0)
    bad = McuConfig(gains=GainSet(motion=MotionGains(xi=(-1.0, 9.0, 9.0), p=None)))
    tr = sm.on_command(CommandKind.CONFIGURE, bad, 0.0)
    assert tr.state == NodeState.FAULT and tr.faults == Fault.CONFIG_REFUSED
    refused = tr.actions[0]
    assert isinstance(refused, Refused) and "Hurwitz" in refused.reason and "\n" not in refused.reason
    assert sm.refused_reason == refused.reason and sm.drive_mode == DriveMode.OFF
    assert kinds(sm.on_command(CommandKind.CONFIGURE, McuConfig(), 0.1)) == [Refused]  # latched
    tr = sm.on_command(CommandKind.CLEAR, None, 0.2, q_now=Q)
    assert tr.state == NodeState.PREOP and tr.faults == Fault(0)
    assert kinds(sm.on_command(CommandKind.CONFIGURE, McuConfig(), 0.3)) == [ApplyConfig]


@pytest.mark.parametrize(
    ("cfg", "needle"),
    [
        (McuConfig(link_m=0.0), "link_m"),
        (McuConfig(q_min_rad=(0.0, 0.0, 0.0), q_max_rad=(1.0, -1.0, 1.0)), "q_min_rad[1]"),
        (McuConfig(watchdog_timeout_s=0.0), "watchdog_timeout_s"),
        (McuConfig(hold_fraction=1.5), "hold_fraction"),
    ],
)
def test_config_field_errors_name_the_field(cfg: McuConfig, needle: str) -> None:
    sm = McuStateMachine()
    sm.boot(0.0)
    tr = sm.on_command(CommandKind.CONFIGURE, cfg, 0.0)
    assert needle in reason(tr)


def test_restarted_mcu_never_resumes_the_old_command() -> None:
    """Crash mid-motion: a new instance boots safe; the host's stale target stream moves nothing."""
    old = operational()
    old.on_command(CommandKind.TARGET, TH, 0.01)
    assert old.drive_mode == DriveMode.TRACK
    new = McuStateMachine()  # the restarted MCU: fresh state, nothing carried over
    new.boot(0.5)
    moved = 0
    for k in range(20):  # the host keeps sending the old target
        tr = new.on_command(CommandKind.TARGET, TH, 0.5 + k * HP)
        moved += NewTarget in kinds(tr)
        new.tick(0.5 + k * HP, q_now=Q)
    assert moved == 0 and new.state == NodeState.PREOP and new.drive_mode == DriveMode.OFF
    new.on_command(CommandKind.CONFIGURE, None, 1.0)
    new.on_command(CommandKind.START, None, 1.0, q_now=Q)
    assert new.drive_mode == DriveMode.HOLD and new.target is None  # holds until a new target


def test_stop_goes_back_to_preop_torque_off_and_disarms_watchdog() -> None:
    sm = operational()
    tr = sm.on_command(CommandKind.STOP, None, 0.01)
    assert tr.state == NodeState.PREOP and kinds(tr) == [TorqueOff]
    assert sm.tick(10.0, q_now=Q).state == NodeState.PREOP  # the watchdog only runs in OPERATIONAL


def test_bad_values_in_an_accepted_command_are_refused_not_raised() -> None:
    sm = operational()
    for bad in ([0.1, 0.2], [0.1, float("nan"), 0.0], "x"):
        try:
            tr = sm.on_command(CommandKind.TARGET, bad, 0.01)
        except ValueError:
            pytest.fail("on_command raised on bad values")
        assert kinds(tr) == [Refused]
    tr = sm.on_command(CommandKind.TARGET, [3.0, 0.0, 0.0], 0.02)  # outside the default stops
    assert "target[0]" in reason(tr)
    assert sm.on_command(CommandKind.FORCE, [1.0, 2.0], 0.03).actions == ()
    assert np.array_equal(sm.force_setpoint_n, [1.0, 2.0])
