"""The host's finger supervisor (pure) fed with real codec frames: heartbeat timeout at 3 periods, boot
deadline, reset (boot-up from a finger heard from before), recovery, latest status fields."""

from __future__ import annotations

import pytest

from cangrip import dbc
from cangrip.dbc import Accepted, Fault, NodeState
from cangrip.host.supervisor import EventKind, Presence, Supervisor, SupervisorEvent

PROTO = dbc.load_protocol()
PERIOD = float(PROTO.info("Heartbeat", 1).cycle_time_s or 0.0)  # 0.1 s from the DBC


def frame(base: str, finger: int, **values: float | None) -> Accepted:
    """A real frame through the encoder and the stateless decoder."""
    res = PROTO.decode(PROTO.encoder(base, finger).encode(values))
    assert isinstance(res, Accepted), res
    return res


def hb(finger: int, state: NodeState, faults: int = 0) -> Accepted:
    return frame("Heartbeat", finger, State=int(state), Faults=faults)


def kinds(events: list[SupervisorEvent]) -> list[EventKind]:
    return [e.kind for e in events]


def test_heartbeat_timeout_is_three_periods_of_silence() -> None:
    sup = Supervisor([1, 2], PERIOD)
    assert sup.timeout_s == pytest.approx(3 * 0.1)
    sup.start(0.0)
    assert kinds(sup.on_frame(hb(1, NodeState.BOOT), 0.0)) == [EventKind.BOOTED, EventKind.STATE]
    sup.on_frame(hb(2, NodeState.BOOT), 0.0)
    sup.on_frame(hb(1, NodeState.OPERATIONAL), 0.1)
    sup.on_frame(hb(2, NodeState.OPERATIONAL), 0.1)
    # finger 1 goes on sending; finger 2 falls silent after 0.1 s; Status frames do not feed the consumer
    events: list[tuple[int, SupervisorEvent]] = []
    for k in range(26, 200):
        t = k * 0.004
        if k % 25 == 0:
            sup.on_frame(hb(1, NodeState.OPERATIONAL), t)
        if k % 5 == 0:
            sup.on_frame(frame("Status", 2, State=2, IkStatus=0, Faults=0, Limits=0, MovedPattern=0,
                               BlockedMask=0, TargetSeq=0, Distance=0.0), t)
        events += [(k, e) for e in sup.check(t)]
    assert [(k, e.kind, e.finger) for k, e in events] == [(101, EventKind.LOST, 2)]  # 0.404 - 0.1 > 0.3
    assert sup.views[2].presence is Presence.LOST and sup.views[2].timeouts == 1
    assert sup.views[1].presence is Presence.ALIVE
    # a heartbeat brings it back
    assert kinds(sup.on_frame(hb(2, NodeState.OPERATIONAL), 0.9)) == [EventKind.RECOVERED]
    assert sup.views[2].presence is Presence.ALIVE


def test_boot_deadline_then_late_boot() -> None:
    sup = Supervisor([1, 2, 3], PERIOD, boot_deadline_s=1.0)
    sup.start(0.2)
    for f in (1, 2):
        sup.on_frame(hb(f, NodeState.BOOT), 0.2)
    out = []
    for k in range(50, 400):
        t = k * 0.004
        for f in (1, 2):
            if k % 25 == 0:
                sup.on_frame(hb(f, NodeState.PREOP), t)
        out += [(k, e.kind, e.finger) for e in sup.check(t)]
    assert out == [(301, EventKind.BOOT_MISSING, 3)]  # 1.204 - 0.2 > 1.0, reported once
    ev = sup.on_frame(hb(3, NodeState.BOOT), 1.7)
    assert ev[0].kind is EventKind.BOOTED and "after the boot deadline" in ev[0].detail
    assert sup.views[3].presence is Presence.ALIVE


def test_boot_up_from_a_finger_heard_before_is_a_reset() -> None:
    sup = Supervisor([1], PERIOD)
    sup.start(0.0)
    sup.on_frame(hb(1, NodeState.BOOT), 0.0)
    sup.on_frame(hb(1, NodeState.OPERATIONAL), 0.1)
    ev = sup.on_frame(hb(1, NodeState.BOOT), 0.5)
    assert kinds(ev) == [EventKind.RESET, EventKind.STATE]
    assert sup.views[1].resets == 1 and sup.views[1].boots == 2 and sup.views[1].state is NodeState.BOOT
    # a finger first heard from while running (the host restarted) is not a boot and not a reset
    sup2 = Supervisor([1], PERIOD)
    assert kinds(sup2.on_frame(hb(1, NodeState.OPERATIONAL), 0.3)) == [EventKind.APPEARED, EventKind.STATE]


def test_latest_status_fields_and_new_fault_bits_only() -> None:
    sup = Supervisor([2], PERIOD)
    st = dict(State=2, IkStatus=3, Limits=int(dbc.Limit.ON_STOP), MovedPattern=1, TargetSeq=17, Distance=0.00123)
    ev = sup.on_frame(frame("Status", 2, Faults=int(Fault.JOINT_BLOCKED), BlockedMask=0b010, **st), 1.0)
    assert kinds(ev) == [EventKind.STATE, EventKind.FAULTS, EventKind.BLOCKED]
    again = sup.on_frame(frame("Status", 2, Faults=int(Fault.JOINT_BLOCKED | Fault.COMMAND_TIMEOUT),
                               BlockedMask=0b010, **st), 1.02)
    assert kinds(again) == [EventKind.FAULTS] and "COMMAND_TIMEOUT" in again[0].detail
    assert "JOINT_BLOCKED" not in again[0].detail  # only the new bit
    sup.on_frame(frame("JointAngles", 2, Theta1=0.1, Theta2=-0.2, Theta3=0.3), 1.02)
    sup.on_frame(frame("JointMeasured", 2, Q1=0.11, Q2=None, Q3=0.31), 1.02)
    sup.on_frame(frame("TipReport", 2, X=0.01, Y=0.06), 1.02)
    sup.on_frame(frame("Elbows", 2, M1X=0.02, M1Y=0.03, M2X=-0.01, M2Y=0.05), 1.02)
    v = sup.views[2]
    assert v.blocked == (False, True, False) and v.ik_status is dbc.IkStatus.JOINT_LIMITS
    assert v.target_seq == 17 and v.distance_m == pytest.approx(0.00123, abs=1e-5)
    assert v.planned_rad == pytest.approx((0.1, -0.2, 0.3), abs=1e-4)
    assert v.measured_rad is not None and v.measured_rad[1] is None and v.measured_complete is None
    assert v.tip_report_m == pytest.approx((0.01, 0.06), abs=1e-5)
    assert v.elbows_m == ((pytest.approx(0.02), pytest.approx(0.03)), (pytest.approx(-0.01), pytest.approx(0.05)))
    assert v.last_status_s == 1.02 and v.limits == int(dbc.Limit.ON_STOP)
    # a finger number the supervisor does not watch is ignored
    assert Supervisor([1], PERIOD).on_frame(hb(5, NodeState.BOOT), 0.0) == []
    with pytest.raises(ValueError, match="heartbeat_period_s"):
        Supervisor([1], 0.0)
