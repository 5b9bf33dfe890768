"""Receive checks that mutation testing (tools/mutate.py) showed unpinned: the age deadline as the codec sets
it up, the frame-type and length checks one condition at a time, range edges, offsets, counts.

Expected values come from the DBC (cycle times, ranges, data IDs), from crccheck and from hand-written
byte vectors, never from the codec's own output.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from types import SimpleNamespace

import can
import crccheck.crc
import pytest

from cangrip import dbc
from cangrip.dbc import RejectReason

PROTO = dbc.load_protocol()
TIP = PROTO.info("TipTarget", 1)  # E2E, cycle 20 ms, id 0x025, 8 bytes
CMD = PROTO.info("NodeCommand", 1)  # E2E, event-driven, id 0x021, 3 bytes


def _data_id(info: dbc.MessageInfo, counter: int) -> int:
    attrs = PROTO.db.get_message_by_name(info.name).dbc
    assert attrs is not None
    return int(str(attrs.attributes["E2EDataIDs"].value).split(",")[counter & 0x0F])


def _e2e(info: dbc.MessageInfo, counter: int, body: bytes, timestamp: float = 0.0, **kw: object) -> can.Message:
    """An E2E frame built by hand: crccheck's CRC-8 AUTOSAR over counter + body + the DBC's data ID."""
    crc = crccheck.crc.Crc8Autosar.calc(bytes([counter]) + body + bytes([_data_id(info, counter)]))
    data = bytes([crc, counter]) + body
    return can.Message(arbitration_id=info.frame_id, data=data, dlc=len(data), is_extended_id=False,
                       timestamp=timestamp, check=False, **kw)  # type: ignore[arg-type]


TIP_BODY = struct.pack("<hhh", 1000, -2000, 0)  # X 0.01 m, Y -0.02 m, Phi 0 rad
CMD_BODY = bytes([dbc.NodeCommand.START])


def _statuses(rx: dbc.Receiver, frames: list[can.Message]) -> list[RejectReason | None]:
    out = []
    for f in frames:
        got = rx.receive(f)
        out.append(got.reason if isinstance(got, dbc.Rejected) else None)
    return out


# ---------------------------------------------------------------------------------------------- ages
def test_automatic_age_is_max_of_100_ms_and_max_delta_plus_1_cycles() -> None:
    # TipTarget's cycle is 20 ms: max_delta 3 -> max(0.1, 4 x 0.02) = 0.1 s
    for gap, reason in ((0.09, None), (0.11, RejectReason.E2E_STALE)):
        rx = PROTO.receiver()
        assert _statuses(rx, [_e2e(TIP, 0, TIP_BODY, 1.0), _e2e(TIP, 1, TIP_BODY, 1.0 + gap)]) == [None, reason]
    # max_delta 7 -> 8 x 0.02 = 0.16 s
    for gap, reason in ((0.15, None), (0.17, RejectReason.E2E_STALE)):
        rx = PROTO.receiver(max_delta=7)
        assert _statuses(rx, [_e2e(TIP, 0, TIP_BODY, 1.0), _e2e(TIP, 1, TIP_BODY, 1.0 + gap)]) == [None, reason]


def test_a_float_age_applies_to_cyclic_frames_only() -> None:
    rx = PROTO.receiver(max_age_s=0.3)
    assert _statuses(rx, [_e2e(TIP, 0, TIP_BODY, 1.0), _e2e(TIP, 1, TIP_BODY, 1.25),
                          _e2e(TIP, 2, TIP_BODY, 1.6)]) == [None, None, RejectReason.E2E_STALE]
    # an event frame keeps no deadline: a NodeCommand a minute later is in sequence
    assert _statuses(rx, [_e2e(CMD, 7, CMD_BODY, 0.0), _e2e(CMD, 8, CMD_BODY, 60.0)]) == [None, None]
    checker = rx.checker(CMD.frame_id)
    assert checker is not None and checker.max_age_s is None
    tip = rx.checker(TIP.frame_id)
    assert tip is not None and tip.max_age_s == 0.3 and tip.period_s == 0.02


def test_age_mapping_full_name_over_base_name_and_automatic_otherwise() -> None:
    rx = PROTO.receiver(max_age_s={"TipTarget": 0.5, "TipTarget_F2": 0.2, "ForceSetpoint_F1": None})
    ages = {name: rx.checker(PROTO.info(*name).frame_id).max_age_s  # type: ignore[union-attr]
            for name in (("TipTarget", 1), ("TipTarget", 2), ("ForceSetpoint", 1), ("ForceSetpoint", 2),
                         ("NodeCommand", 1))}
    assert ages == {("TipTarget", 1): 0.5, ("TipTarget", 2): 0.2, ("ForceSetpoint", 1): None,
                    ("ForceSetpoint", 2): 0.1, ("NodeCommand", 1): None}
    # and the checker of a mapped frame uses it: 0.4 s of silence is within TipTarget_F1's 0.5 s
    assert _statuses(rx, [_e2e(TIP, 0, TIP_BODY, 1.0), _e2e(TIP, 1, TIP_BODY, 1.4)]) == [None, None]


def test_receiver_built_directly_has_max_delta_3() -> None:
    rx = dbc.Receiver(PROTO, None)
    assert _statuses(rx, [_e2e(CMD, 0, CMD_BODY), _e2e(CMD, 3, CMD_BODY), _e2e(CMD, 7, CMD_BODY)]) == [
        None, None, RejectReason.E2E_WRONG_SEQUENCE]


def test_now_overrides_the_frame_timestamp() -> None:
    # receiver time, not the frame's timestamp: frames stamped 10 s apart that arrive 20 ms apart
    rx = PROTO.receiver()
    assert isinstance(rx.receive(_e2e(TIP, 0, TIP_BODY, 0.0), now=5.0), dbc.Accepted)
    assert isinstance(rx.receive(_e2e(TIP, 1, TIP_BODY, 10.0), now=5.02), dbc.Accepted)
    got = rx.receive(_e2e(TIP, 2, TIP_BODY, 5.04), now=9.0)  # stamped fresh, but 4 s late by the receiver
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.E2E_STALE


def test_lost_is_per_frame_not_cumulative() -> None:
    rx = PROTO.receiver(max_delta=7)
    lost = []
    for counter in (0, 2, 5, 6):  # 1 lost, then 2, then none
        got = rx.receive(_e2e(CMD, counter, CMD_BODY))
        assert isinstance(got, dbc.Accepted)
        lost.append((got.counter, got.lost))
    assert lost == [(0, 0), (2, 1), (5, 2), (6, 0)]


# ---------------------------------------------------------------------------------------------- frame checks
def test_can_fd_frame_is_the_wrong_type() -> None:
    msg = _e2e(TIP, 0, TIP_BODY, is_fd=True)
    got = PROTO.decode(msg)
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.WRONG_FRAME_TYPE and got.detail == "CAN FD"
    got = PROTO.receiver().receive(msg)
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.WRONG_FRAME_TYPE


def test_length_checks_data_and_dlc_separately() -> None:
    good = _e2e(TIP, 0, TIP_BODY)
    assert isinstance(PROTO.decode(good), dbc.Accepted)
    wrong_dlc = can.Message(arbitration_id=TIP.frame_id, data=good.data, dlc=7, is_extended_id=False, check=False)
    short = can.Message(arbitration_id=TIP.frame_id, data=good.data[:7], dlc=8, is_extended_id=False, check=False)
    for msg in (wrong_dlc, short):
        got = PROTO.decode(msg)
        assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.WRONG_LENGTH


def test_every_counter_selects_its_own_data_id() -> None:
    # 256 hand-built frames (counter 0..255, data ID = E2EDataIDs[counter % 16]) are all accepted in
    # sequence; the same frames with the data ID of the counter next door all fail the CRC
    rx = PROTO.receiver()
    for counter in range(256):
        got = rx.receive(_e2e(CMD, counter, CMD_BODY))
        assert isinstance(got, dbc.Accepted) and got.counter == counter, counter
        body = bytes([counter]) + CMD_BODY + bytes([_data_id(CMD, counter + 1)])
        bad = bytes([crccheck.crc.Crc8Autosar.calc(body)]) + body[:-1]
        got = PROTO.decode(can.Message(arbitration_id=CMD.frame_id, data=bad, dlc=3, is_extended_id=False))
        assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.E2E_CRC, counter


def test_float32_range_edges_are_inclusive() -> None:
    cw = PROTO.info("ConfigWrite", 1)  # Value: float32 [-1e6|1e6], ParamId 1..18, Index 0..3
    above = struct.unpack("<f", struct.pack("<I", struct.unpack("<I", struct.pack("<f", 1e6))[0] + 1))[0]
    assert above > 1e6
    for value, reason in ((1e6, None), (-1e6, None), (above, RejectReason.OUT_OF_RANGE),
                          (-above, RejectReason.OUT_OF_RANGE), (math.inf, RejectReason.NON_FINITE)):
        got = PROTO.decode(_e2e(cw, 0, bytes([dbc.ParamId.OMEGA, 1]) + struct.pack("<f", value)))
        assert (got.reason if isinstance(got, dbc.Rejected) else None) is reason, value
        if reason is None:
            assert isinstance(got, dbc.Accepted) and got.values["Value"] == value


def test_integer_range_edges_are_inclusive() -> None:
    # ActuatorTorque T1: raw -25000..25000 (+-0.5 N*m at 2e-5); FaultInject.Finger 0..8 (4 bits)
    at = PROTO.info("ActuatorTorque", 1)
    for raw, ok in ((-25000, True), (25000, True), (-25001, False), (25001, False)):
        got = PROTO.decode(_e2e(at, 0, struct.pack("<hhh", raw, 0, 0)))
        assert isinstance(got, dbc.Accepted) == ok, raw
        if ok:
            assert isinstance(got, dbc.Accepted) and got.values["T1"] == pytest.approx(raw * 2e-5, abs=1e-12)
    fi = PROTO.info("FaultInject", None)
    for finger, ok in ((0, True), (8, True), (9, False)):
        body = bytes([finger | (1 << 4), dbc.FaultKind.SEIZE]) + struct.pack("<f", 0.0)
        assert isinstance(PROTO.decode(_e2e(fi, 0, body)), dbc.Accepted) == ok, finger


OFFSET_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 1 Temp: 3 A
 SG_ Celsius : 0|8@1+ (0.5,-40) [-40|80] "degC" B
 SG_ Flags : 8|8@1+ (1,0) [0|255] "" B
 SG_ Mode : 16|8@1+ (1,0) [0|10] "" B
BA_DEF_ SG_ "CangripBitfield" ENUM "No","Yes";
BA_DEF_DEF_ "CangripBitfield" "No";
BA_ "CangripBitfield" SG_ 1 Flags 1;
VAL_ 1 Flags 1 "a" 4 "b" ;
VAL_ 1 Mode 0 "off" 3 "on" ;
"""


def test_scale_and_offset_decode_and_bitfield_and_enum_checks(tmp_path: Path) -> None:
    path = tmp_path / "offset.dbc"
    path.write_text(OFFSET_DBC)
    proto = dbc.load_protocol(path)

    def dec(*data: int) -> dbc.Accepted | dbc.Rejected:
        return proto.decode(can.Message(arbitration_id=1, data=bytes(data), dlc=3, is_extended_id=False))

    got = dec(100, 0x05, 3)  # 100 * 0.5 - 40 = 10 degC; flags a|b; mode on
    assert isinstance(got, dbc.Accepted) and got.values == {"Celsius": 10.0, "Flags": 5, "Mode": 3}
    got = dec(0, 0, 0)  # the raw 0 is the physical minimum, -40 degC
    assert isinstance(got, dbc.Accepted) and got.values["Celsius"] == -40.0
    got = dec(241, 0, 0)  # 241 * 0.5 - 40 = 80.5 > 80
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.OUT_OF_RANGE
    got = dec(100, 0x02, 0)  # bit 1 is not a defined flag
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.OUT_OF_RANGE and "Flags" in got.detail
    got = dec(100, 0, 2)  # 2 is in [0|10] but not in Mode's VAL_ table
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.INVALID_ENUM


# ---------------------------------------------------------------------------------------------- stateless decode
def test_decode_reports_the_counter_of_e2e_frames_only() -> None:
    got = PROTO.decode(_e2e(TIP, 0x9A, TIP_BODY, 2.5))
    assert isinstance(got, dbc.Accepted) and got.counter == 0x9A and got.timestamp == 2.5
    assert got.values == {"X": pytest.approx(0.01), "Y": pytest.approx(-0.02), "Phi": 0.0}
    sync = can.Message(arbitration_id=0x001, data=bytes([4, 3, 2, 1]), dlc=4, is_extended_id=False)
    got = PROTO.decode(sync)
    assert isinstance(got, dbc.Accepted) and got.counter is None and got.values == {"Tick": 0x01020304}


def test_decode_unknown_error_and_malformed() -> None:
    got = PROTO.decode(can.Message(arbitration_id=0x7FF, data=b"\x00", dlc=1, is_extended_id=False))
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.UNKNOWN_ID and got.detail == "id 0x7FF"
    err = can.Message(arbitration_id=0x1FFFFFFF, is_error_frame=True, timestamp=3.0)
    for result in (PROTO.decode(err), PROTO.receiver().receive(err)):
        assert isinstance(result, dbc.Rejected) and result.reason is RejectReason.ERROR_FRAME
        assert result.timestamp == 3.0
    # not a can.Message at all: MALFORMED, with the id -1 and time 0.0 when it has neither
    for result in (PROTO.decode(object()), PROTO.receiver().receive(object())):  # type: ignore[arg-type]
        assert isinstance(result, dbc.Rejected) and result.reason is RejectReason.MALFORMED
        assert (result.arbitration_id, result.timestamp) == (-1, 0.0) and "AttributeError" in result.detail
    # an id and a time that are not numbers are not reported as if they were
    odd = SimpleNamespace(arbitration_id="0x25", timestamp="now")
    for result in (PROTO.decode(odd), PROTO.receiver().receive(odd)):  # type: ignore[arg-type]
        assert isinstance(result, dbc.Rejected) and result.reason is RejectReason.MALFORMED
        assert (result.arbitration_id, result.timestamp) == (-1, 0.0)
