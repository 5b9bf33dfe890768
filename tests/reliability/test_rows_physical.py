"""Fault rows of the mechanics and sensors: a joint blocked mid-trajectory (with a healthy and with a stuck
transducer), transducer false alarms, encoder noise, spikes and NaN; and the nominal run's false alarms.

Truth: the plant's fault schedule (the scenario), the actuator limit of the DBC, and what the fingers
report on the bus (Status.BlockedMask / Faults) and send (ActuatorTorque).
"""

from __future__ import annotations

import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc import Fault
from cangrip.hil_sim.reliability import SystemRun

BLOCK_SEED, SENSOR_SEED = 42, 41
BLOCKED = ("[{at_s: 0.6, kind: seize, finger: 2, joint: 2},"
           " {at_s: 0.1, kind: transducer_stuck, finger: 3, joint: 3},"
           " {at_s: 0.8, kind: seize, finger: 3, joint: 3}]")
SENSORS = ("[{at_s: 0.4, kind: transducer_false_alarm, finger: 1, joint: 1},"
           " {at_s: 0.5, kind: encoder_spike, finger: 2, joint: 3, param: 0.3},"
           " {at_s: 0.7, kind: encoder_spike, finger: 2, joint: 2, param: -0.5},"
           " {at_s: 0.3, kind: encoder_noise, finger: 3, joint: 1, param: 0.0005, duration_s: 0.5},"
           " {at_s: 1.0, kind: encoder_nan, finger: 2, joint: 1, duration_s: 0.1}]")


def first_blocked(r: SystemRun, proto: dbc.Protocol, finger: int) -> tuple[int, int] | None:
    """(tick, mask) of the first Status of ``finger`` reporting a blocked joint."""
    for t, v in r.statuses(finger, proto):
        if int(v["BlockedMask"] or 0):
            return t, int(v["BlockedMask"] or 0)
    return None


def torque_limit(proto: dbc.Protocol) -> float:
    return float(proto.info("ActuatorTorque", 1).signals[0].maximum)


@pytest.fixture(scope="module")
def blocked() -> SystemRun:
    return run(scenario("blocked", faults=BLOCKED), seed=BLOCK_SEED)


def test_blocked_joint_mid_trajectory(blocked: SystemRun, baseline: SystemRun, proto: dbc.Protocol,
                                      row_record: RowRecord) -> None:
    r = blocked
    f2, f3 = first_blocked(r, proto, 2), first_blocked(r, proto, 3)
    lat2 = None if f2 is None else (f2[0] - 150) / r.rate_hz
    lat3 = None if f3 is None else (f3[0] - 200) / r.rate_hz
    resolves = {f: r.summaries[f"finger{f}"].ik_resolves for f in (2, 3)}
    decisions = [d for d in r.summaries["host"].decisions if f2 is not None and d.tick >= f2[0]]
    peak = r.peak_torque_nm(proto)
    false_alarms = sum(1 for f in (1, 2, 3) for _t, v in baseline.statuses(f, proto)
                       if int(v["BlockedMask"] or 0) or int(v["Faults"] or 0))
    others = [v for f in (1,) for _t, v in r.statuses(f, proto) if int(v["BlockedMask"] or 0)]
    lats = [x for x in (lat2, lat3) if x is not None]
    rec = row_record("blocked joint mid-trajectory", BLOCK_SEED, injected=2, detected=len(lats),
                     wrongly_accepted=0, uncaught=uncaught(r), worst_safe_s=max(lats) if lats else None,
                     latency_transducer_s=lat2, latency_residual_only_s=lat3, peak_torque_nm=peak,
                     ik_resolves=sum(resolves.values()), host_decisions=len(decisions),
                     false_alarms_nominal=false_alarms, nan_on_bus=sum(r.node_frames_bad(proto).values()))
    assert f2 is not None and f2[1] == 0b010, "finger 2 reports joint 2 blocked (transducer)"
    assert f3 is not None and f3[1] == 0b100, "finger 3 reports joint 3 blocked (motion residual alone)"
    assert lat2 is not None and lat2 <= 0.05
    assert all(n >= 1 for n in resolves.values()), "IK re-solved with the joint blocked"
    assert decisions and decisions[0].tick - f2[0] <= 5, "the host re-plans at its next tick"
    assert peak <= torque_limit(proto) + 1e-9, "torques within the limit"
    assert not others, "no blocked report on the healthy finger"
    assert false_alarms == 0, "no false alarm in the nominal run"
    assert rec["figures"]["nan_on_bus"] == 0 and rec["uncaught"] == 0


@pytest.fixture(scope="module")
def sensors() -> SystemRun:
    return run(scenario("sensors", faults=SENSORS), seed=SENSOR_SEED)


def test_transducer_and_encoder_faults(sensors: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = sensors
    bad = r.node_frames_bad(proto)
    st2 = r.statuses(2, proto)
    faults_before_nan = {int(v["Faults"] or 0) for t, v in st2 if t < 250}
    sensor_fault = [t for t, v in st2 if int(v["Faults"] or 0) & Fault.SENSOR_FAULT]
    # torques finger 2 sent after its SENSOR_FAULT was latched: zero (SENSOR_FAULT gives zero torque)
    tid = proto.info("ActuatorTorque", 2).frame_id
    after = []
    for t, m in r.sent("finger2"):
        if m.arbitration_id == tid and sensor_fault and t * r.rate_hz > sensor_fault[0]:
            res = proto.decode(m)
            assert isinstance(res, dbc.Accepted)
            after.append(max(abs(float(x or 0.0)) for x in res.values.values()))
    f1 = first_blocked(r, proto, 1)
    f1_faults = sorted({dbc.Fault(int(v["Faults"] or 0)).name or "0" for _t, v in r.statuses(1, proto)})
    # the false alarm (finger 1 joint 1 at 0.4 s = tick 100): marked blocked, then the probe disproves it
    st1 = r.statuses(1, proto)
    tf1 = [(t, int(v["BlockedMask"] or 0)) for t, v in st1 if int(v["Faults"] or 0) & Fault.TRANSDUCER_FAULT]
    tf_latency = None if not tf1 else (tf1[0][0] - 100) / r.rate_hz
    f3_faults = {int(v["Faults"] or 0) for _t, v in r.statuses(3, proto)}
    rec = row_record("transducer faults, encoder noise/spikes/NaN", SENSOR_SEED, injected=5,
                     detected=(f1 is not None) + bool(sensor_fault), wrongly_accepted=0, uncaught=uncaught(r),
                     worst_safe_s=None if not sensor_fault else (sensor_fault[0] - 250) / r.rate_hz,
                     nan_on_bus=sum(bad.values()), spikes_faulted=int(faults_before_nan != {0}),
                     noise_faulted=int(f3_faults != {0}), false_alarm_reported_as=",".join(f1_faults),
                     transducer_fault_latency_s=tf_latency,
                     torque_after_sensor_fault_nm=max(after) if after else None,
                     peak_torque_nm=r.peak_torque_nm(proto))
    assert not bad, f"NaN/Inf or refused values in the nodes' own frames: {bad}"
    assert faults_before_nan == {0}, "spikes of 0.3 and 0.5 rad are gated by the estimator (no fault)"
    assert sensor_fault and (sensor_fault[0] - 250) / r.rate_hz <= 0.05, "a NaN reading latches SENSOR_FAULT"
    assert after and max(after) == 0.0, "and the finger's torque is zero: NaN never reaches an actuator"
    assert f1 is not None and f1[1] == 0b001, "the transducer's (false) alarm is reported at once"
    # probe of 15 ticks + the verdict tick + the next Status (every 5 ticks): within 25 ticks = 0.1 s
    assert tf_latency is not None and tf_latency <= 0.1, "and within 0.1 s disproved: TRANSDUCER_FAULT"
    assert tf1[0][1] == 0, "the joint's blocked mark is withdrawn (the encoder showed it free)"
    assert f3_faults == {0}, "0.5 mrad encoder noise is tolerated"
    assert rec["figures"]["peak_torque_nm"] <= torque_limit(proto) + 1e-9
    assert rec["uncaught"] == 0
