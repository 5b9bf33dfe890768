"""Fault rows: frame loss (random and bursts), duplicated frames, reordered / delayed frames (incl. multiples of 16).

The truth is what the host sent (recorded before the fault bus): every command a finger accepted must be
one of those frames, once, in the host's order; the gaps the fault bus made must be the gaps the
receivers reported (E2E ``lost``); a finger whose commands stop must latch COMMAND_TIMEOUT within the
watchdog timeout + one host period and stay latched until cleared; and as that finger holds its joints on
the object, the coordinator must HOLD the object with the others at its next host tick, never carry it
on (the object and the held fingertip move at most 1 mm after the decision: the plant's truth).
"""

from __future__ import annotations

import math
from collections import defaultdict

import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc import NodeState
from cangrip.dbc.faultbus import Delay, Drop, Duplicate, FaultRule
from cangrip.hil_sim.reliability import (
    LATCHED,
    SystemRun,
    host_command_ids,
    judge_commands,
    last_command_tick,
    spontaneous_resumes,
    time_to_state_s,
)

STREAM = ("TipTarget", "ForceSetpoint")
WATCHDOG_S = 0.2  # McuConfig.watchdog_timeout_s (docs/mcu.md)
HOST_PERIOD_S = 0.02
LOSS_SEED = 11
DUP_SEED = 12


def injected_gaps(r: SystemRun, finger: int, proto: dbc.Protocol) -> tuple[int, int]:
    """(gaps, frames) the host's fault bus dropped on ``finger``'s streamed ids, counting only gaps that a
    later frame of the same id closed (a gap at the very end cannot be seen by anyone)."""
    ids = host_command_ids(proto, [finger], STREAM)
    dropped = {(e.arbitration_id, e.data) for e in r.fault_events("host", "drop")}
    per_id: dict[int, list[bool]] = defaultdict(list)
    for _t, m in r.sent("host"):
        if m.arbitration_id in ids:
            per_id[m.arbitration_id].append((m.arbitration_id, bytes(m.data)) in dropped)
    gaps = frames = 0
    for flags in per_id.values():
        run_len = 0
        for lost in flags:
            if lost:
                run_len += 1
            elif run_len:
                gaps += 1
                frames += run_len
                run_len = 0
    return gaps, frames


@pytest.fixture(scope="module")
def loss(proto: dbc.Protocol) -> SystemRun:
    f1 = host_command_ids(proto, [1], STREAM)
    f2 = host_command_ids(proto, [2], STREAM)
    f3 = host_command_ids(proto, [3], STREAM)
    rules = [Drop(p=0.08, ids=f1), Drop(p=0.03, burst=6, ids=f2), Drop(at=frozenset({40}), burst=50, ids=f3)]
    return run(scenario("loss"), seed=LOSS_SEED, faults={"host": rules})


def test_frame_loss_random_and_bursts(loss: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = loss
    gaps, frames, seen, lost = 0, 0, 0, 0
    judged = [judge_commands(r, f, proto) for f in (1, 2, 3)]
    for f in (1, 2):
        g, fr = injected_gaps(r, f, proto)
        gaps, frames = gaps + g, frames + fr
        seen += judged[f - 1].gaps_seen
        lost += judged[f - 1].lost_reported
    # finger 3: a 50-frame outage (25 host periods = 0.5 s) from the 41st streamed frame on
    outage = r.fault_events("host", "drop")
    f3_ids = host_command_ids(proto, [3], STREAM)
    first_drop_tick = round(min(e.t_s for e in outage if e.arbitration_id in f3_ids) * r.rate_hz)
    last_ok = last_command_tick(r, 3, first_drop_tick + 1)
    assert last_ok is not None
    to_safe = time_to_state_s(r, 3, proto, NodeState.TIMEOUT, last_ok)
    resumes = [x for f in (1, 2, 3) for x in spontaneous_resumes(r, f, proto)]
    states12 = {st for f in (1, 2) for _t, st in r.states(f, proto) if _t > 20}
    # the timed-out finger 3 holds its joints on the object: the coordinator must not carry the object
    # on with fingers 1 and 2 (it was dragged against finger 3: 7.3 mm, finger 3's tip dragged 7.5 mm
    # along, false blocked-joint reports on fingers 1 and 2) but hold it where it is with them
    false_blocked = sum(bool(r.summaries[f"finger{f}"].ik_resolves) for f in (1, 2))
    first_timeout = min(t for t, st in r.states(3, proto) if st is NodeState.TIMEOUT)
    decisions = [d for d in r.summaries["host"].decisions if d.tick >= first_timeout]
    truth = r.summaries["plant"].truth
    drag = [0.0, 0.0]  # object displacement and finger 3's tip motion (world) since the decision, m
    if decisions:
        at = next(x for x in truth if x.tick >= decisions[0].tick)
        for x in truth:
            if x.tick >= at.tick:
                drag[0] = max(drag[0], math.dist(x.object_pose[:2], at.object_pose[:2]))
                drag[1] = max(drag[1], math.dist(x.tips_w_m[2], at.tips_w_m[2]))
    rec = row_record(
        "frame loss random+bursts", LOSS_SEED, injected=r.fault_counts("host")["drop"], detected=seen + 1,
        wrongly_accepted=sum(j.wrongly_accepted + j.duplicates_executed + j.stale_accepted for j in judged),
        uncaught=uncaught(r), worst_safe_s=to_safe, gaps_injected=gaps, gaps_detected=seen,
        frames_lost=frames, lost_reported=lost, spontaneous_resumes=len(resumes),
        decision_after_timeout=decisions[0].action if decisions else None,
        object_moved_after_mm=1e3 * drag[0], f3_tip_moved_after_mm=1e3 * drag[1],
        blocked_reports_f1_f2=false_blocked)
    assert rec["injected"] > 20
    assert seen == gaps and lost == frames, "every closed gap is reported with its length"
    assert states12 == {NodeState.OPERATIONAL}, "short gaps are tolerated (no timeout on fingers 1, 2)"
    assert to_safe is not None and to_safe <= WATCHDOG_S + HOST_PERIOD_S + 1e-9
    states3 = [st for t, st in r.states(3, proto) if t > last_ok + to_safe * r.rate_hz]
    assert states3 and all(st in LATCHED for st in states3), "latched until cleared"
    assert rec["wrongly_accepted"] == 0 and not resumes and rec["uncaught"] == 0
    # the supervisor's reaction to a finger that times out on the object
    assert decisions and decisions[0].action == "hold", [(d.tick, d.action, d.reason) for d in decisions]
    assert decisions[0].tick - first_timeout <= HOST_PERIOD_S * r.rate_hz, "decided at the next host tick"
    assert "finger 3" in decisions[0].trigger and decisions[0].active == (True, True, False)
    assert all(d.action in ("hold", "release") for d in decisions), "never carried on while finger 3 holds"
    assert drag[0] <= 1e-3 and drag[1] <= 1e-3, "the object is held, not dragged against finger 3"
    assert false_blocked == 0 and not r.summaries["plant"].dropped


@pytest.fixture(scope="module")
def dup_delay(proto: dbc.Protocol) -> SystemRun:
    every = host_command_ids(proto, [1, 2, 3])
    f2 = host_command_ids(proto, [2], ("TipTarget",))
    f3 = host_command_ids(proto, [3], ("TipTarget",))
    rules: list[FaultRule] = [Duplicate(p=0.15, ids=every, copies=2)]
    # finger 2: held back by 1 (a swap), 15, 16, 17, 32 and 48 newer frames of its TipTarget id
    for k, at in ((1, 5), (15, 10), (16, 30), (17, 50), (32, 20), (48, 40)):
        rules.append(Delay(at=frozenset({at}), frames=k, ids=f2))
    rules.append(Delay(p=0.05, seconds=0.05, ids=f3))  # finger 3: random 50 ms holds (reordering)
    return run(scenario("dup-delay", duration_s=2.0), seed=DUP_SEED, faults={"host": rules})


def test_duplicated_frames(dup_delay: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = dup_delay
    judged = [judge_commands(r, f, proto) for f in (1, 2, 3)]
    rejected = sum(r.summaries[f"finger{f}"].rejected.get("e2e_repeated", 0) for f in (1, 2, 3))
    dup = r.fault_counts("host")["duplicate"]
    copies = 2 * dup
    rec = row_record("duplicated frames", DUP_SEED, injected=copies, detected=rejected,
                     wrongly_accepted=sum(j.duplicates_executed for j in judged), uncaught=uncaught(r),
                     duplicates_executed=sum(j.duplicates_executed for j in judged))
    assert dup > 20
    assert rec["wrongly_accepted"] == 0
    # (a copy may also fall as a wrong sequence when it overlaps a delayed frame of finger 2 or 3)
    assert rejected >= 0.95 * copies
    assert rec["uncaught"] == 0


def test_reordered_and_delayed_frames(dup_delay: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = dup_delay
    judged = [judge_commands(r, f, proto) for f in (1, 2, 3)]
    released = r.fault_counts("host")["release"]
    delayed = {(e.arbitration_id, e.data) for e in r.fault_events("host", "delay")}
    taken = {(c.arbitration_id, c.data) for f in (2, 3) for c in r.accepted[f]}
    late_rejected = len(delayed - taken)
    # finger 2's stream goes on while a frame is held back by 1..48 frames: each one is superseded
    tip2 = proto.info("TipTarget", 2).frame_id
    held2 = {d for d in delayed if d[0] == tip2}
    rec = row_record("reordered/delayed (1,15,16,17,32,48 frames; 50 ms)", DUP_SEED,
                     injected=r.fault_counts("host")["delay"], detected=late_rejected,
                     wrongly_accepted=sum(j.stale_accepted + j.wrongly_accepted for j in judged),
                     uncaught=uncaught(r), released=released,
                     stale_accepted=sum(j.stale_accepted for j in judged))
    assert rec["injected"] >= 6 and len(held2) == 6
    # (a held frame's duplicate copy may have gone ahead and been accepted in order: the judge, which
    # follows the host's send order, is the criterion)
    # (a 50 ms hold of finger 3 may come back before any newer frame was accepted: then it is in order)
    assert rec["wrongly_accepted"] == 0, "no frame accepted after a newer one (incl. 16, 32, 48 frames late)"
    assert sum(j.duplicates_executed for j in judged) == 0
    assert rec["uncaught"] == 0
