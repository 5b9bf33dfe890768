"""Fault rows of whole nodes: one finger bus-off then recovery, a finger MCU crash and restart, the host
crash (and return) and the host hang.

Truth: the scripted action ticks, the host's own sends, and what every finger reports in its Status
frames on the bus. A finger may leave a latched state only by an accepted CLEAR/RESET (or a restart),
and go operational only by an accepted START (``spontaneous_resumes``).
"""

from __future__ import annotations

import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc import Accepted, NodeState
from cangrip.hil_sim.reliability import (
    LATCHED,
    Action,
    SystemRun,
    last_command_tick,
    spontaneous_resumes,
    time_to_state_s,
)

WATCHDOG_S, HOST_PERIOD_S = 0.2, 0.02
BUSOFF_SEED, CRASH_SEED, HOST_SEED = 31, 32, 33
BUSOFF_TICK, BUSOFF_S = 100, 0.3
CRASH_TICK, RESTART_TICK = 150, 200
HOST_CRASH, HOST_BACK, HOST_HANG, HANG_S = 75, 200, 325, 0.35


def host_events(r: SystemRun, kind: str, finger: int) -> list[int]:
    return [e.tick for k, s in r.summaries.items() if k.startswith("host") and s is not None
            for e in s.events if e.kind == kind and e.finger == finger]


def accepted_cmd(r: SystemRun, finger: int, command: int, after: int) -> list[int]:
    return [c.tick for c in r.accepted[finger]
            if c.base == "NodeCommand" and int(c.values["Command"] or 0) == command and c.tick >= after]


@pytest.fixture(scope="module")
def busoff() -> SystemRun:
    return run(scenario("busoff"), seed=BUSOFF_SEED, deadline_s=0.02,
               actions=[Action(BUSOFF_TICK, "bus_off", "finger2", param=BUSOFF_S)])


def test_one_node_bus_off_then_recovery(busoff: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = busoff
    counts = r.fault_counts("finger2")
    lost = host_events(r, "lost", 2)
    latency = (lost[0] - BUSOFF_TICK) / r.rate_hz if lost else None
    tip2 = proto.info("TipTarget", 2).frame_id
    streamed_after = [t for t, m in r.sent("host") if m.arbitration_id == tip2 and lost and t * r.rate_hz > lost[0]]
    others = {st for f in (1, 3) for t, st in r.states(f, proto) if t > 20}
    others_faults = sorted({int(v["Faults"] or 0) for f in (1, 3) for t, v in r.statuses(f, proto)})
    resumes = spontaneous_resumes(r, 2, proto)
    rec = row_record("one node bus-off then recovery", BUSOFF_SEED,
                     injected=counts["bus_off_tx"] + counts["bus_off_rx"], detected=len(lost),
                     wrongly_accepted=0, uncaught=uncaught(r), worst_safe_s=latency,
                     detection_latency_s=latency, recovered=counts["recovered"],
                     streamed_after_loss=len(streamed_after), spontaneous_resumes=len(resumes),
                     other_fingers_faults=others_faults)
    assert counts["bus_off"] == 1 and counts["recovered"] == 1 and rec["injected"] > 50
    assert lost, "the host saw finger 2's heartbeat loss"
    assert latency is not None and latency <= 0.3 + 0.1 + HOST_PERIOD_S, "within the heartbeat timeout + 1 period"
    assert host_events(r, "recovered", 2), "and its heartbeat coming back"
    assert not streamed_after and not resumes, "marked, no auto-resume"
    assert r.states(2, proto)[-1][1] in LATCHED
    assert others == {NodeState.OPERATIONAL}, "the other fingers are unaffected"
    assert rec["uncaught"] == 0


@pytest.fixture(scope="module")
def mcu_crash() -> SystemRun:
    return run(scenario("mcu-crash"), seed=CRASH_SEED, deadline_s=0.02,
               actions=[Action(CRASH_TICK, "crash", "finger1"), Action(RESTART_TICK, "restart", "finger1")])


def test_finger_mcu_crash_and_restart(mcu_crash: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = mcu_crash
    new = r.probes["finger1"][-1]
    boot = [m for _t, m in new.sent if m.arbitration_id == proto.info("Heartbeat", 1).frame_id][:1]
    boot_state = proto.decode(boot[0]) if boot else None
    starts = accepted_cmd(r, 1, 1, RESTART_TICK)
    start = starts[0] if starts else None
    # torques the restarted MCU sent before it accepted START (must all be zero: torque off in PREOP)
    torque_id = proto.info("ActuatorTorque", 1).frame_id
    before = []
    for t, m in new.sent:
        if m.arbitration_id == torque_id and (start is None or t * r.rate_hz <= start):
            res = proto.decode(m)
            assert isinstance(res, Accepted)
            before.append(max(abs(float(v or 0.0)) for v in res.values.values()))
    # joint drift of finger 1 (plant encoders) from the restart to the START
    enc_id = proto.info("Encoders", 1).frame_id
    qs = []
    for t, m in r.sent("plant"):
        if m.arbitration_id == enc_id and RESTART_TICK <= t * r.rate_hz <= (start or 10**9):
            res = proto.decode(m)
            assert isinstance(res, Accepted)
            qs.append([float(res.values[f"Q{j}"] or 0.0) for j in (1, 2, 3)])
    drift = max(abs(a - b) for q in qs for a, b in zip(q, qs[0], strict=True)) if qs else None
    resumes = spontaneous_resumes(r, 1, proto, restarts=[RESTART_TICK])
    reset = host_events(r, "reset", 1)
    unintended = sum(1 for x in before if x > 0.0) + len(resumes)
    rec = row_record("finger MCU crash and restart", CRASH_SEED, injected=1, detected=len(reset),
                     wrongly_accepted=0, uncaught=uncaught(r), unintended_motion=unintended,
                     torque_frames_before_start=len(before), joint_drift_before_start_rad=drift,
                     rearmed_at_tick=start)
    assert boot_state is not None and isinstance(boot_state, Accepted)
    assert int(boot_state.values["State"] or 0) == NodeState.BOOT, "announces boot-up"
    assert reset and reset[0] >= RESTART_TICK, "the host flags the reset"
    assert start is not None, "and re-arms it"
    assert [st for t, st in r.states(1, proto) if RESTART_TICK <= t <= start] and all(
        st in (NodeState.PREOP, NodeState.BOOT) for t, st in r.states(1, proto) if RESTART_TICK <= t <= start)
    assert r.states(1, proto)[-1][1] == NodeState.OPERATIONAL
    assert unintended == 0, "boots safe: torque off until started, the old command never resumes"
    assert rec["uncaught"] == 0


@pytest.fixture(scope="module")
def host_down() -> SystemRun:
    return run(scenario("host-down", duration_s=2.0), seed=HOST_SEED, deadline_s=0.02,
               actions=[Action(HOST_CRASH, "crash", "host"), Action(HOST_BACK, "restart", "host"),
                        Action(HOST_HANG, "bus_off", "host", param=HANG_S, silent=True)])


def _latched_after(r: SystemRun, proto: dbc.Protocol, tick: int) -> tuple[int, float | None]:
    n, worst = 0, 0.0
    for f in (1, 2, 3):
        last = last_command_tick(r, f, tick + 1)
        t = None if last is None else time_to_state_s(r, f, proto, NodeState.TIMEOUT, last)
        if t is not None:
            n += 1
            worst = max(worst, t)
    return n, (worst if n else None)


def test_host_crash_and_return(host_down: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = host_down
    latched, worst = _latched_after(r, proto, HOST_CRASH)
    resumes = [x for f in (1, 2, 3) for x in spontaneous_resumes(r, f, proto)]
    clears = {f: accepted_cmd(r, f, 3, HOST_BACK) for f in (1, 2, 3)}
    held = all(st in LATCHED for f in (1, 2, 3) for t, st in r.states(f, proto)
               if HOST_CRASH + 60 <= t < (clears[f] or [10**9])[0])
    rearmed = [f for f in (1, 2, 3) if any(st == NodeState.OPERATIONAL for t, st in r.states(f, proto)
                                            if HOST_BACK < t < HOST_HANG)]
    rec = row_record("host crash (and return)", HOST_SEED, injected=1, detected=latched, wrongly_accepted=0,
                     uncaught=uncaught(r), worst_safe_s=worst, fingers_latched=latched,
                     spontaneous_resumes=len(resumes), rearmed_after_return=len(rearmed))
    assert latched == 3, "every finger latches the timeout"
    assert worst is not None and worst <= WATCHDOG_S + HOST_PERIOD_S + 1e-9
    assert held and not resumes, "latched while the host is away and after it returns, until cleared"
    assert rearmed == [1, 2, 3], "the returning host re-arms every finger (stop, clear, stop, configure, start)"
    assert rec["uncaught"] == 0


def test_host_hang(host_down: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = host_down
    latched, worst = _latched_after(r, proto, HOST_HANG)
    resumes = [x for f in (1, 2, 3) for x in spontaneous_resumes(r, f, proto)]
    end = round(r.scenario.duration_s * r.rate_hz)
    after = {st for f in (1, 2, 3) for t, st in r.states(f, proto) if HOST_HANG + 60 <= t < end}
    counts = r.fault_counts("host")
    rec = row_record("host hang (deaf and mute 0.35 s)", HOST_SEED,
                     injected=counts["bus_off_tx"] + counts["bus_off_rx"], detected=latched, wrongly_accepted=0,
                     uncaught=uncaught(r), worst_safe_s=worst, fingers_latched=latched,
                     spontaneous_resumes=len(resumes))
    assert latched == 3 and worst is not None and worst <= WATCHDOG_S + HOST_PERIOD_S + 1e-9
    assert after and after <= set(LATCHED) | {NodeState.PREOP, NodeState.STOPPED}, "never operational again by itself"
    assert not resumes and rec["uncaught"] == 0
