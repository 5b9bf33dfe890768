"""Fault rows of the bus: unknown ids, remote and error frames, floods; a receiver that stops reading.

Truth: the nominal run of the same scenario (lockstep runs are deterministic, so each node receives the
same frames plus exactly the foreign ones) and the fault buses' counts. Timings (wall s per tick, the
longest send) are figures printed beside the nominal run's, never asserted.
"""

from __future__ import annotations

from collections import Counter

import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc.faultbus import Foreign
from cangrip.hil_sim.busfaults import Action
from cangrip.hil_sim.reliability import SystemRun

FLOOD_SEED, STALL_SEED = 51, 52
NODES = ("host", "finger1", "finger2", "finger3")


def rx_counts(r: SystemRun, node: str) -> tuple[int, int]:
    """(accepted, rejected + ignored) frames of a node's receiver."""
    s = r.summaries[node]
    if node == "host":
        # the MCUs' own FaultDetail reports (a flood that latches E2E_ERRORS in a finger makes it say so) are
        # frames of the system, not foreign frames the host took
        return s.frames_accepted - len(s.fault_details), sum(s.rejected.values()) + s.ignored
    return sum(s.accepted.values()), sum(s.rejected.values()) + s.ignored


#: no node dies and no frame for the plant is lost in these rows, so the plant's lockstep wait can be long:
#: a tick's frames behind 1200 flood frames on a loaded shared core took more than the usual 0.5 s of wall
#: time; "a deadline was needed" then meant the machine, not the row
LOADED_DEADLINE_S = 30.0


def deadlines_met(r: SystemRun) -> bool:
    p = r.summaries["plant"]
    return (p.ticks == round(r.scenario.duration_s * r.rate_hz) and p.deadline_waits == 0
            and not any(p.missing_torque) and p.missing_host_ticks == 0)


@pytest.fixture(scope="module")
def flood() -> SystemRun:
    actions = [Action(t, "flood", node, count=300) for t in (40, 120, 200, 280) for node in NODES]
    rules = {"plant": [Foreign(p=0.01, count=10, kind="mixed")]}  # random bursts onto the bus for all
    return run(scenario("baseline"), seed=FLOOD_SEED, faults=rules, actions=actions, deadline_s=LOADED_DEADLINE_S)


def test_unknown_ids_remote_error_frames_floods(flood: SystemRun, baseline: SystemRun, row_record: RowRecord) -> None:
    r = flood
    on_bus = r.fault_counts("plant")["foreign"]
    injected = on_bus + sum(r.fault_counts(n)["foreign"] for n in NODES)
    extra_acc = extra_rej = 0
    per_node = {}
    for node in NODES:
        acc0, rej0 = rx_counts(baseline, node)
        acc1, rej1 = rx_counts(r, node)
        into = r.fault_counts(node)["foreign"] + on_bus
        if node != "host":  # the other fingers' FaultDetail reports (not filtered out on a FaultBus): ignored
            into += sum(1 for d in r.summaries["host"].fault_details if f"finger{d['finger']}" != node)
        per_node[node] = (into, rej1 - rej0, acc1 - acc0)
        extra_acc += acc1 - acc0
        extra_rej += rej1 - rej0
    ticks = round(r.scenario.duration_s * r.rate_hz)
    rec = row_record("unknown ids, remote/error frames, floods", FLOOD_SEED, injected=injected,
                     detected=extra_rej, wrongly_accepted=extra_acc, uncaught=uncaught(r),
                     deadlines_met=deadlines_met(r), wall_ms_per_tick=1e3 * r.wall_s / ticks,
                     baseline_wall_ms_per_tick=1e3 * baseline.wall_s / ticks)
    assert r.fault_counts("plant")["foreign"] > 20 and injected > 4000
    for node, (into, rejected, accepted) in per_node.items():
        assert (rejected, accepted) == (into, 0), f"{node}: every foreign frame ignored or rejected and counted"
    assert deadlines_met(r), "every control tick still met (no missing torque, no deadline wait)"
    assert rec["uncaught"] == 0


@pytest.fixture(scope="module")
def stall() -> SystemRun:
    return run(scenario("baseline"), seed=STALL_SEED, actions=[Action(10, "stall_reader", count=16)],
               deadline_s=LOADED_DEADLINE_S)


def test_receiver_that_stops_reading(stall: SystemRun, baseline: SystemRun, proto: dbc.Protocol,
                                     row_record: RowRecord) -> None:
    """The matrix's "max sender stall <= 1 period", shown by construction rather than by a wall clock
    (which on shared cores measures the scheduler): every send reaches the bus with timeout 0 (python-can's
    VirtualBus then puts into each receiver's queue with ``timeout=0``: a full queue raises at once, it
    never waits), the sends into the full queue fail and are counted, one per frame, and no frame is sent a
    tick later than without the stalled reader (the bus carries the same frames at the same simulated
    ticks). The longest send in wall time is printed as a figure beside the nominal run's."""
    r = stall
    stall_max = max(p.max_send_s for ps in r.probes.values() for p in ps)
    base_max = max(p.max_send_s for ps in baseline.probes.values() for p in ps)
    send_errors = sum(p.send_errors for ps in r.probes.values() for p in ps)
    timeouts: Counter[float | None] = Counter()
    for ps in r.probes.values():
        for p in ps:
            timeouts.update(p.send_timeouts)
    same = all(rx_counts(r, n) == rx_counts(baseline, n) for n in NODES)
    # the stalled reader joined at tick 10: it was offered every frame sent after that and took 16
    offered = sum(len(p.sent) for ps in r.probes.values() for p in ps) - r.stalled_joined_after
    on_bus = [(t, m.arbitration_id, bytes(m.data)) for t, m in r.frames]
    on_bus0 = [(t, m.arbitration_id, bytes(m.data)) for t, m in baseline.frames]
    rec = row_record("a receiver that stops reading", STALL_SEED, injected=1, detected=send_errors,
                     wrongly_accepted=0, uncaught=uncaught(r), deadlines_met=deadlines_met(r),
                     overflowed_queue=r.stalled_pending, sends=sum(timeouts.values()),
                     sends_with_timeout_0=timeouts[0.0], frames_offered_to_stalled=offered,
                     same_frames_same_ticks=on_bus == on_bus0, max_send_ms=1e3 * stall_max,
                     baseline_max_send_ms=1e3 * base_max, deadlocks=int(not deadlines_met(r)),
                     others_received_all=same)
    assert r.stalled_pending == 16, "the stalled reader's bounded queue is full"
    assert set(timeouts) == {0.0}, f"every send is non-blocking (timeout 0): {dict(timeouts)}"
    assert send_errors == offered - 16, "every send into the full queue fails at once and is counted"
    assert on_bus == on_bus0, "every frame sent at the same simulated tick as without the stalled reader"
    assert deadlines_met(r), "no deadlock: every tick completes in lockstep"
    assert same, "every other node receives exactly what it receives without the stalled reader"
    assert rec["uncaught"] == 0
