"""Fault rows: bit flips (1-3 bits) and random payloads, wrong lengths (0-7, 9-15 bytes), masquerade, and
out-of-range values in a valid frame.

One whole-system run carries the first three (finger 1: bit flips of the host's commands; finger 2:
wrong lengths of the host's commands and of the SYNC / Encoders it receives; finger 3's TipTarget frames
sent on finger 2's id). The truth is what the host sent: a frame a finger accepted that the host never
sent as such is wrongly accepted. The random-payload residual and the out-of-range row are measured on
the MCU's own receiver and program (the frame-level part of the node), against CRC-8's 2^-8 and the
DBC's ranges.
"""

from __future__ import annotations

import math
import random
import struct

import can
import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc import Accepted, NodeState
from cangrip.dbc.e2e import protect
from cangrip.dbc.faultbus import BitFlip, Masquerade, WrongLength
from cangrip.firmware_py.node import MCU_FRAMES, McuProgram
from cangrip.hil_sim.reliability import SystemRun, host_command_ids

SEED = 21


@pytest.fixture(scope="module")
def corrupt(proto: dbc.Protocol) -> SystemRun:
    f1 = host_command_ids(proto, [1])
    f2 = host_command_ids(proto, [2])
    tip3 = host_command_ids(proto, [3], ("TipTarget",))
    host_rules = [
        BitFlip(p=0.35, ids=f1, min_bits=1, max_bits=3),
        WrongLength(p=0.2, ids=f2, lengths=tuple(range(16))),
        Masquerade(p=0.3, ids=tip3, to_id=proto.info("TipTarget", 2).frame_id),
    ]
    io2 = frozenset({proto.info("SYNC").frame_id, proto.info("Encoders", 2).frame_id})
    f2_rules = [WrongLength(p=0.02, ids=io2, lengths=(*range(8), *range(9, 16)), direction="recv")]
    return run(scenario("corrupt"), seed=SEED, faults={"host": host_rules, "finger2": f2_rules},
               deadline_s=0.05)


def _not_sent(r: SystemRun, finger: int) -> list[bytes]:
    sent = {(m.arbitration_id, bytes(m.data)) for _t, m in r.sent("host")}
    return [c.data for c in r.accepted[finger] if (c.arbitration_id, c.data) not in sent]


def test_bit_flips(corrupt: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = corrupt
    flips = r.fault_events("host", "bitflip")
    by_bits = {n: sum(1 for e in flips if len(e.detail.split()[1].split(",")) == n) for n in (1, 2, 3)}
    rejected = r.summaries["finger1"].rejected.get("e2e_crc", 0)
    wrong = _not_sent(r, 1)
    rec = row_record("bit flips 1-3 bits", SEED, injected=len(flips), detected=rejected,
                     wrongly_accepted=len(wrong), uncaught=uncaught(r), flips_1bit=by_bits[1],
                     flips_2bit=by_bits[2], flips_3bit=by_bits[3],
                     e2e_errors_latched=bool(r.summaries["finger1"].faults & int(dbc.Fault.E2E_ERRORS)))
    assert min(by_bits.values()) >= 5, "each of 1, 2, 3 flipped bits injected several times"
    assert rec["wrongly_accepted"] == 0
    assert rejected == len(flips), "every flipped frame fails the CRC (CRC-8H2F detects all 1-3-bit errors)"
    assert rec["figures"]["e2e_errors_latched"], "the finger reports E2E errors (Status.Faults)"
    assert rec["uncaught"] == 0


def test_random_payload_residual(proto: dbc.Protocol, row_record: RowRecord) -> None:
    """Random 8-byte payloads on TipTarget_F1 into a finger receiver that is following a live stream."""
    rng = random.Random(SEED)
    n = 60_000
    rx = proto.receiver(proto.names(MCU_FRAMES, [1]) | {"SYNC"})
    enc = proto.encoder("TipTarget", 1)
    fid = enc.info.frame_id
    ids = enc.info.e2e_data_ids
    assert ids is not None
    crc_pass = accepted = 0
    t = 0.0
    for _ in range(n):
        t += 0.02
        live = enc.encode({"X": 0.0, "Y": 0.06, "Phi": None})
        assert isinstance(rx.receive(live, now=t), Accepted)
        data = bytes(rng.getrandbits(8) for _ in range(8))
        crc_pass += dbc.e2e.crc_ok(data, ids)
        res = rx.receive(can.Message(arbitration_id=fid, data=data, is_extended_id=False), now=t + 0.001)
        if isinstance(res, Accepted):
            accepted += 1
            enc.counter = (res.counter or 0) + 1  # the live sender's next frame follows the accepted one
    rate_crc, rate = crc_pass / n, accepted / n
    sigma = math.sqrt(n * 2**-8 * (1 - 2**-8))
    rec = row_record("random payloads (residual)", SEED, injected=n, detected=n - accepted,
                     wrongly_accepted=accepted, uncaught=0, crc_pass_rate=rate_crc, residual_rate=rate,
                     crc8_ideal=2**-8)
    assert abs(crc_pass - n * 2**-8) <= 5 * sigma, "CRC-8 lets about 1 in 256 random payloads through"
    assert accepted <= crc_pass / 10, "sequence and range checks remove most of what the CRC lets through"
    assert rec["uncaught"] == 0


def test_wrong_length(corrupt: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = corrupt
    ev_host = r.fault_events("host", "wrong_length")
    ev_rx = r.fault_events("finger2", "wrong_length")
    lengths = sorted({int(e.detail.split("->")[1].split()[0]) for e in ev_host + ev_rx})
    summary = r.summaries["finger2"]
    rejected = summary.rejected.get("wrong_length", 0)
    wrong = [d for d in _not_sent(r, 2) if len(d) != 8]  # commands of other lengths than sent
    bad_len = [c for c in r.accepted[2] if len(c.data) != proto.by_id(c.arbitration_id).length]  # type: ignore[union-attr]
    syncs = sum(1 for _t, m in r.sent("plant") if m.arbitration_id == proto.info("SYNC").frame_id)
    sync_bad = sum(1 for e in ev_rx if e.arbitration_id == proto.info("SYNC").frame_id)
    rec = row_record("wrong length 0-7, 9-15", SEED, injected=len(ev_host) + len(ev_rx), detected=rejected,
                     wrongly_accepted=len(bad_len) + len(wrong), uncaught=uncaught(r), lengths=len(lengths),
                     sync_missing=summary.sync_missing, ticks_run=summary.ticks)
    assert rec["injected"] >= 30 and len(lengths) >= 12
    assert rec["wrongly_accepted"] == 0
    assert rejected == rec["injected"], "every frame of a wrong length is rejected"
    assert summary.accepted["SYNC"] == syncs - sync_bad, "every other SYNC accepted"
    assert summary.sync_missing == sync_bad - summary.encoders_before_sync
    assert rec["uncaught"] == 0


def test_masquerade(corrupt: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    r = corrupt
    ev = r.fault_events("host", "masquerade")
    moved = {e.data for e in ev}
    tip2 = proto.info("TipTarget", 2).frame_id
    accepted = [c for c in r.accepted[2] if c.arbitration_id == tip2 and c.data in moved]
    crc = r.summaries["finger2"].rejected.get("e2e_crc", 0)
    rec = row_record("masquerade F3 -> F2 id", SEED, injected=len(ev), detected=crc,
                     wrongly_accepted=len(accepted), uncaught=uncaught(r))
    assert len(ev) >= 10
    assert rec["wrongly_accepted"] == 0
    assert crc == len(ev), "each masqueraded frame fails finger 2's CRC (other data ID)"


HOSTTICK_SEED = 22


def test_corrupted_host_tick(proto: dbc.Protocol, row_record: RowRecord) -> None:
    """HostTick (the lockstep batch marker) is E2E-protected: a corrupted one is rejected and counted by
    the plant, closes no tick (the plant waits for its deadline, as for a lost one), and the run goes on.
    Truth: the host's fault bus's own record of the HostTick frames it flipped."""
    ht = frozenset({proto.info("HostTick").frame_id})
    r = run(scenario("corrupt-hosttick"), seed=HOSTTICK_SEED,
            faults={"host": [BitFlip(p=0.15, ids=ht, min_bits=1, max_bits=3)]}, deadline_s=0.05)
    flips = r.fault_events("host", "bitflip")
    plant = r.summaries["plant"]
    ticks = round(r.scenario.duration_s * r.rate_hz)
    rec = row_record("corrupted HostTick (1-3 bit flips)", HOSTTICK_SEED, injected=len(flips),
                     detected=plant.host_tick_rejected, wrongly_accepted=plant.host_tick_mismatch,
                     uncaught=uncaught(r), ticks_run=plant.ticks, missing_host_ticks=plant.missing_host_ticks,
                     e2e_crc=plant.rejected.get("e2e_crc", 0), dropped=plant.dropped)
    assert len(flips) >= 5 and all(e.arbitration_id in ht for e in flips)
    assert plant.host_tick_rejected == len(flips), "every corrupted HostTick rejected and counted"
    assert plant.rejected.get("e2e_crc", 0) == len(flips), "... by its CRC"
    assert plant.host_tick_mismatch == 0, "no corrupted HostTick taken for another tick"
    assert plant.missing_host_ticks == len(flips), "each one closes no tick; every other one does"
    assert plant.ticks == ticks and not plant.dropped, "the run completes, the object held"
    assert rec["uncaught"] == 0


def _program(proto: dbc.Protocol) -> tuple[McuProgram, dbc.Receiver]:
    prog = McuProgram(proto, 1)
    prog.boot()
    return prog, proto.receiver(proto.names(MCU_FRAMES, [1]) | {"SYNC"})


def _crafted(proto: dbc.Protocol, base: str, counter: int, fields: dict[str, int], raw_f32: dict[str, float]
             ) -> can.Message:
    """A frame with a right CRC and counter whose raw fields are set by hand (bypassing the encoder's
    saturation): ``fields`` raw integers at the DBC's bit positions, ``raw_f32`` float32 values."""
    info = proto.info(base, 1)
    db_msg = proto.db.get_message_by_name(info.name)
    bits = 0
    for sig in db_msg.signals:
        if sig.name in fields:
            bits |= (fields[sig.name] & ((1 << sig.length) - 1)) << sig.start
        elif sig.name in raw_f32:
            bits |= int.from_bytes(struct.pack("<f", raw_f32[sig.name]), "little") << sig.start
    data = bytearray(bits.to_bytes(info.length, "little"))
    assert info.e2e_data_ids is not None
    protect(data, counter, info.e2e_data_ids)
    return can.Message(arbitration_id=info.frame_id, data=data, is_extended_id=False)


def test_out_of_range_values_in_valid_frames(proto: dbc.Protocol, row_record: RowRecord) -> None:
    """CRC and counter right, a value outside the DBC's range / enum / finite: rejected after decode."""
    prog, rx = _program(proto)
    cases = [
        ("NodeCommand", {"Command": 9}, {}),  # not in the VAL_ table
        ("NodeCommand", {"Command": 0}, {}),
        ("ConfigWrite", {"ParamId": 14, "Index": 0}, {"Value": float("nan")}),
        ("ConfigWrite", {"ParamId": 14, "Index": 0}, {"Value": float("inf")}),
        ("ConfigWrite", {"ParamId": 14, "Index": 0}, {"Value": 3e7}),  # beyond [-1e6, 1e6]
        ("ConfigWrite", {"ParamId": 99, "Index": 0}, {"Value": 1.0}),
    ]
    tip = proto.info("TipTarget", 1)
    xsig = next(s for s in tip.signals if s.name == "X")
    hi_raw = round(xsig.maximum / xsig.scale) + 1
    if hi_raw < (1 << 15):
        cases.append(("TipTarget", {"X": hi_raw, "Y": 6000, "Phi": -32768}, {}))
    counters = {"NodeCommand": 0, "ConfigWrite": 0, "TipTarget": 0}
    accepted = 0
    reasons: dict[str, int] = {}
    for base, fields, f32 in cases:
        msg = _crafted(proto, base, counters[base], fields, f32)
        counters[base] += 1
        res = rx.receive(msg, now=0.0)
        if isinstance(res, Accepted):
            accepted += 1
            prog.on_accepted(res)
        else:
            reasons[res.reason.value] = reasons.get(res.reason.value, 0) + 1
    rec = row_record("out-of-range values in a valid frame", 0, injected=len(cases),
                     detected=sum(reasons.values()), wrongly_accepted=accepted, uncaught=0, **reasons)
    assert rec["wrongly_accepted"] == 0
    assert set(reasons) <= {"out_of_range", "invalid_enum", "non_finite"}, "rejected after decode, by value"
    assert prog.state == NodeState.PREOP and not prog.summary.commands
