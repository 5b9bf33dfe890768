"""Codec: round trips of every signal checked against cantools' own decoding, byte-exact frames, errors."""

from __future__ import annotations

import math
import struct
from typing import Any

import can
import crccheck.crc
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cangrip import dbc
from cangrip.dbc import EncodeError, RejectReason, UnknownMessageError

PROTO = dbc.load_protocol()
DB = PROTO.db
# one instance of every message layout: system messages and finger 1 (fingers share the layout)
LAYOUTS = sorted(name for name, info in PROTO.messages.items() if info.finger in (None, 1))


def _value_strategy(sig: dbc.SignalInfo) -> st.SearchStrategy[float | None]:
    if sig.kind == "scaled":
        span = sig.maximum - sig.minimum
        inner = st.floats(sig.minimum - 0.2 * span, sig.maximum + 0.2 * span, allow_nan=False)
        return st.one_of(inner, st.none()) if sig.no_value_raw is not None else inner
    if sig.kind == "float32":
        return st.floats(sig.minimum, sig.maximum, allow_nan=False, width=32)
    if sig.kind == "enum":
        return st.sampled_from(sorted(sig.choices))
    if sig.kind == "bitfield":
        bits = sorted(sig.choices)
        return st.lists(st.sampled_from(bits), unique=True).map(sum)
    return st.integers(sig.raw_min, sig.raw_max)


def _message_values(info: dbc.MessageInfo) -> st.SearchStrategy[dict[str, float | None]]:
    return st.fixed_dictionaries({s.name: _value_strategy(s) for s in info.signals})


def _cantools(msg: can.Message, *, scaling: bool) -> dict[str, Any]:
    """cantools' own decoding of the frame (an implementation independent of dbc.codec)."""
    out = DB.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False, scaling=scaling)
    assert isinstance(out, dict)
    return out


def _cantools_raw(msg: can.Message) -> dict[str, Any]:
    return _cantools(msg, scaling=False)


@pytest.mark.parametrize("name", LAYOUTS)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_round_trip_every_signal(name: str, data: st.DataObject) -> None:
    info = PROTO.messages[name]
    values = data.draw(_message_values(info))
    enc = PROTO.encoder(info.base, info.finger)
    msg = enc.encode(values)
    assert msg.arbitration_id == info.frame_id and not msg.is_extended_id and msg.dlc == info.length
    got = PROTO.decode(msg)
    assert isinstance(got, dbc.Accepted), got
    scaled = _cantools(msg, scaling=True)
    raw = _cantools_raw(msg)
    for sig in info.signals:
        v, out = values[sig.name], got.values[sig.name]
        if v is None:
            assert out is None and raw[sig.name] == sig.no_value_raw
            continue
        assert out is not None
        if sig.kind == "scaled":
            expected = min(max(v, sig.minimum), sig.maximum)  # saturation at the DBC's range
            assert abs(out - expected) <= sig.scale / 2 + 1e-12, (sig.name, v, out)
            assert out == pytest.approx(scaled[sig.name], abs=1e-12)
        elif sig.kind == "float32":
            assert out == struct.unpack("<f", struct.pack("<f", v))[0] == scaled[sig.name]
        else:
            assert out == v == raw[sig.name]


@pytest.mark.parametrize("name", LAYOUTS)
def test_exact_multiples_encode_to_their_raw(name: str) -> None:
    # cantools issue #635: 52.8 / 0.025 = 2111.9999... truncated to 2111. Every value k * scale must give k.
    info = PROTO.messages[name]
    enc = PROTO.encoder(info.base, info.finger)
    base_values = {s.name: _default(s) for s in info.signals}
    for sig in info.signals:
        if sig.kind != "scaled":
            continue
        step = max(1, (sig.raw_max - sig.raw_min) // 4000)
        for k in range(sig.raw_min, sig.raw_max + 1, step):
            values = dict(base_values, **{sig.name: k * sig.scale + sig.offset})
            assert _cantools_raw(enc.encode(values))[sig.name] == k, (sig.name, k)


def _default(sig: dbc.SignalInfo) -> float:
    if sig.kind == "enum":
        return min(sig.choices)
    if sig.kind in ("scaled", "float32"):
        return min(max(0.0, sig.minimum), sig.maximum)
    return sig.raw_min


def test_52_8_over_0_025_style_rounding() -> None:
    # a value whose quotient lands just below an integer: 0.0528 / 1e-5 = 5279.999999999999
    assert 0.0528 / 1e-5 < 5280
    msg = PROTO.encoder("TipReport", 1).encode({"X": 0.0528, "Y": 0.0})
    assert _cantools_raw(msg)["X"] == 5280


def test_saturation_at_both_ends_is_counted() -> None:
    enc = PROTO.encoder("ActuatorTorque", 1)
    msg = enc.encode({"T1": 7.0, "T2": -7.0, "T3": 0.49999})
    got = PROTO.decode(msg)
    assert isinstance(got, dbc.Accepted)
    assert got.values["T1"] == pytest.approx(0.5, abs=1e-12)
    assert got.values["T2"] == pytest.approx(-0.5, abs=1e-12)
    assert enc.saturated == {"T1": 1, "T2": 1}
    assert _cantools_raw(msg)["T1"] == 25000 and _cantools_raw(msg)["T2"] == -25000


def _data_id(name: str, counter: int) -> int:
    attrs = DB.get_message_by_name(name).dbc
    assert attrs is not None
    return int(str(attrs.attributes["E2EDataIDs"].value).split(",")[counter & 0x0F])


def _with_crc(name: str, body: bytes) -> bytes:
    """Independent E2E: crccheck's CRC8 AUTOSAR over bytes 1.. and the DBC's data ID."""
    crc = crccheck.crc.Crc8Autosar.calc(body + bytes([_data_id(name, body[0])]))
    return bytes([crc]) + body


def test_byte_exact_frames() -> None:
    cases: list[tuple[str, int | None, dict[str, Any], bytes, int]] = [
        ("TipTarget", 1, {"X": 0.01, "Y": -0.02, "Phi": None},
         _with_crc("TipTarget_F1", bytes.fromhex("00e80330f80080")), 0x025),
        ("ActuatorTorque", 2, {"T1": 0.5, "T2": -0.25, "T3": 1.0},
         _with_crc("ActuatorTorque_F2", bytes.fromhex("00a8612ccfa861")), 0x042),
        ("Status", 3, {"State": dbc.NodeState.OPERATIONAL, "IkStatus": dbc.IkStatus.JOINT_LIMITS,
                       "Faults": dbc.Fault.JOINT_BLOCKED | dbc.Fault.COMMAND_TIMEOUT,
                       "Limits": dbc.Limit.TORQUE_SATURATED, "MovedPattern": 0b011, "BlockedMask": 0b100,
                       "TargetSeq": 200, "Distance": 0.00123},
         bytes.fromhex("32050001 23c87b00"), 0x067),
        ("SYNC", None, {"Tick": 0x01020304}, bytes.fromhex("04030201"), 0x001),
        ("ConfigWrite", 1, {"ParamId": dbc.ParamId.OMEGA, "Index": 2, "Value": 25.0},
         _with_crc("ConfigWrite_F1", bytes.fromhex("0004020000c841")), 0x02C),
        ("Encoders", 1, {"Q1": 0.5236, "Q2": None, "Q3": -1.5708, "Transducer1": 1, "Transducer2": 0,
                         "Transducer3": 1},
         bytes.fromhex("74140080a4c205"), 0x023),
    ]
    for base, finger, values, expected, frame_id in cases:
        msg = PROTO.encoder(base, finger).encode(values)
        assert msg.arbitration_id == frame_id, base
        assert bytes(msg.data) == expected, (base, msg.data.hex(), expected.hex())


def test_pinned_literal_frame_and_counter_advance() -> None:
    enc = PROTO.encoder("TipTarget", 1)
    first = enc.encode({"X": 0.01, "Y": -0.02, "Phi": None})
    assert bytes(first.data) == bytes.fromhex("db00e80330f80080")
    second = enc.encode({"X": 0.01, "Y": -0.02, "Phi": None})
    assert second.data[1] == 1 and second.data[2:] == first.data[2:]
    assert bytes(second.data) == _with_crc("TipTarget_F1", bytes.fromhex("01e80330f80080"))
    for _ in range(254):
        last = enc.encode({"X": 0.0, "Y": 0.0, "Phi": 0.0})
    assert last.data[1] == 255 and enc.counter == 0  # wraps 255 -> 0


def test_nan_is_no_value_where_the_signal_has_one() -> None:
    msg = PROTO.encoder("Encoders", 2).encode({"Q1": math.nan, "Q2": 0.1, "Q3": -math.inf,
                                              "Transducer1": 0, "Transducer2": 0, "Transducer3": 0})
    got = PROTO.decode(msg)
    assert isinstance(got, dbc.Accepted)
    assert got.values["Q1"] is None and got.values["Q3"] is None
    assert got.values["Q2"] == pytest.approx(0.1, abs=5e-5)


@pytest.mark.parametrize(("base", "finger", "values", "match"), [
    ("ActuatorTorque", 1, {"T1": 0.1, "T2": 0.1}, "missing T3"),
    ("ActuatorTorque", 1, {"T1": 0.1, "T2": 0.1, "T3": 0.1, "T4": 0.0}, "unknown T4"),
    ("ActuatorTorque", 1, {"T1": math.nan, "T2": 0.1, "T3": 0.1}, r"ActuatorTorque_F1\.T1: nan is not fin"),
    ("ActuatorTorque", 1, {"T1": None, "T2": 0.1, "T3": 0.1}, r"T1: None given"),
    ("ActuatorTorque", 1, {"T1": "0.1", "T2": 0.1, "T3": 0.1}, "not a number"),
    ("NodeCommand", 1, {"Command": 9}, r"NodeCommand_F1\.Command: 9 is not in its VAL_ table"),
    ("Status", 1, {"State": 0, "IkStatus": 0, "Faults": 0x8000, "Limits": 0, "MovedPattern": 0,
                   "BlockedMask": 0, "TargetSeq": 0, "Distance": 0.0}, "Faults: 0x8000 has undefined bits"),
    ("FaultInject", None, {"Finger": 9, "Joint": 0, "Kind": 1, "Param": 0.0}, r"Finger: 9 outside \[0, 8\]"),
    ("FaultInject", None, {"Finger": 1.5, "Joint": 0, "Kind": 1, "Param": 0.0}, "not an integer"),
    ("ConfigWrite", 1, {"ParamId": 1, "Index": 0, "Value": math.inf}, "Value: inf is not finite"),
])
def test_encode_errors_name_message_and_signal(base: str, finger: int | None, values: dict[str, Any],
                                                match: str) -> None:
    with pytest.raises(EncodeError, match=match):
        PROTO.encoder(base, finger).encode(values)


def test_unknown_messages() -> None:
    with pytest.raises(UnknownMessageError, match="per finger"):
        PROTO.encoder("TipTarget")
    with pytest.raises(UnknownMessageError, match="TipTarget_F9"):
        PROTO.encoder("TipTarget", 9)
    with pytest.raises(UnknownMessageError, match="Nope"):
        PROTO.encoder("Nope", 1)
    with pytest.raises(UnknownMessageError, match="Bogus_F1"):
        PROTO.receiver({"Bogus_F1"})


def test_load_errors_name_the_file(tmp_path: object) -> None:
    from pathlib import Path

    missing = Path(str(tmp_path)) / "missing.dbc"
    with pytest.raises(dbc.DbcError, match=r"missing\.dbc: cannot read"):
        dbc.load_protocol(missing)
    bad = Path(str(tmp_path)) / "bad.dbc"
    bad.write_text("BO_ nonsense\n")
    with pytest.raises(dbc.DbcError, match=r"bad\.dbc"):
        dbc.load_protocol(bad)


# ---------------------------------------------------------------------------------------------- receive
def _frame(frame_id: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, dlc=len(data), is_extended_id=False, check=False,
                       **kw)  # type: ignore[arg-type]


def _reason(result: dbc.Accepted | dbc.Rejected) -> RejectReason | None:
    return result.reason if isinstance(result, dbc.Rejected) else None


def test_every_rejection_reason_is_reached_and_counted() -> None:
    rx = PROTO.receiver(PROTO.names(["TipTarget", "ActuatorTorque", "Encoders", "ConfigWrite"], [1]),
                        max_age_s={"TipTarget": 0.1})
    good = PROTO.encoder("TipTarget", 1)
    m0 = good.encode({"X": 0.0, "Y": 0.05, "Phi": 0.3}, timestamp=1.0)
    cases: list[tuple[can.Message, RejectReason]] = [
        (_frame(0x7FF, b"\x00"), RejectReason.UNKNOWN_ID),
        (_frame(0x045, bytes(6)), RejectReason.NOT_ACCEPTED),  # ForceSetpoint_F2
        (can.Message(arbitration_id=0x025, is_remote_frame=True, is_extended_id=False, dlc=8),
         RejectReason.REMOTE_FRAME),
        (can.Message(arbitration_id=0x025, is_error_frame=True, is_extended_id=False),
         RejectReason.ERROR_FRAME),
        (can.Message(arbitration_id=0x025, data=m0.data, is_extended_id=True), RejectReason.WRONG_FRAME_TYPE),
        (_frame(0x025, bytes(m0.data[:7])), RejectReason.WRONG_LENGTH),
        (_frame(0x025, bytes(m0.data) + b"\x00"), RejectReason.WRONG_LENGTH),  # cantools would truncate
        (_frame(0x025, bytes([m0.data[0] ^ 1]) + bytes(m0.data[1:])), RejectReason.E2E_CRC),
    ]
    for msg, reason in cases:
        got = rx.receive(msg)
        assert isinstance(got, dbc.Rejected) and got.reason is reason, (reason, got)
    assert isinstance(rx.receive(m0), dbc.Accepted)
    assert _reason(rx.receive(m0)) is RejectReason.E2E_REPEATED
    for _ in range(5):  # counter 1..5 generated, only 5 is sent: 4 lost > max_delta 3
        late = good.encode({"X": 0.0, "Y": 0.05, "Phi": 0.3}, timestamp=1.02)
    assert _reason(rx.receive(late)) is RejectReason.E2E_WRONG_SEQUENCE
    # a frame in sequence after a silence longer than the age deadline
    rx2 = PROTO.receiver(max_age_s={"TipTarget": 0.1})
    seq = PROTO.encoder("TipTarget", 1)
    assert isinstance(rx2.receive(seq.encode({"X": 0.0, "Y": 0.0, "Phi": None}, timestamp=0.0)), dbc.Accepted)
    stale = rx2.receive(seq.encode({"X": 0.0, "Y": 0.0, "Phi": None}, timestamp=0.5))
    assert _reason(stale) is RejectReason.E2E_STALE
    got = rx2.receive(seq.encode({"X": 0.0, "Y": 0.0, "Phi": None}, timestamp=0.52))
    assert isinstance(got, dbc.Accepted)
    # out of range: torque raw 30000 (0.6 N*m > 0.5) with a right CRC
    body = bytes([0]) + struct.pack("<hhh", 30000, 0, 0)
    got = rx.receive(_frame(0x022, _with_crc("ActuatorTorque_F1", body)))
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.OUT_OF_RANGE and "T1" in got.detail
    # non-finite float32 with a right CRC
    body = bytes([0, 1, 0]) + struct.pack("<f", math.nan)
    got = rx.receive(_frame(0x02C, _with_crc("ConfigWrite_F1", body)))
    assert _reason(got) is RejectReason.NON_FINITE
    # enum raw beyond the signal's range (ParamId 99, range [1|18])
    body = bytes([1, 99, 0]) + struct.pack("<f", 1.0)
    got = rx.receive(_frame(0x02C, _with_crc("ConfigWrite_F1", body)))
    assert _reason(got) is RejectReason.OUT_OF_RANGE
    # malformed object
    got = rx.receive(object())  # type: ignore[arg-type]
    assert _reason(got) is RejectReason.MALFORMED
    reasons = set(RejectReason) - {RejectReason.INVALID_ENUM}
    assert reasons <= set(rx.rejected) | set(rx2.rejected)
    assert sum(rx.rejected.values()) == 14


SPARSE_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 1 Mode: 2 A
 SG_ Mode : 0|8@1+ (1,0) [0|10] "" B
 SG_ Level : 8|8@1- (0.5,0) [-10|10] "V" B
VAL_ 1 Mode 5 "high" 1 "low" ;
"""


def test_enum_hole_is_rejected_and_refused(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "sparse.dbc"
    path.write_text(SPARSE_DBC)
    proto = dbc.load_protocol(path)
    assert isinstance(proto.decode(_frame(1, bytes([5, 4]))), dbc.Accepted)
    got = proto.decode(_frame(1, bytes([3, 4])))  # 3 is inside [0|10] but not in the VAL_ table
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.INVALID_ENUM and "Mode" in got.detail
    got = proto.decode(_frame(1, bytes([1, 0x80])))  # Level raw -128 = -64 V, outside [-10|10]
    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.OUT_OF_RANGE
    with pytest.raises(EncodeError, match="Mode: 3 is not in its VAL_ table"):
        proto.encoder("Mode").encode({"Mode": 3, "Level": 0.0})
    assert bytes(proto.encoder("Mode").encode({"Mode": 5, "Level": -2.26}).data) == bytes([5, 0xFB])


def test_finger_a_frame_on_finger_b_id_is_rejected_for_every_counter() -> None:
    for base in ("TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite", "ActuatorTorque"):
        values = {s.name: _default(s) for s in PROTO.info(base, 1).signals}
        for a in range(1, 9):
            enc = PROTO.encoder(base, a)
            for _ in range(256):
                msg = enc.encode(values)
                for b in range(1, 9):
                    if b == a:
                        continue
                    moved = _frame(PROTO.info(base, b).frame_id, bytes(msg.data))
                    got = PROTO.decode(moved)
                    assert isinstance(got, dbc.Rejected) and got.reason is RejectReason.E2E_CRC


def test_accepted_carries_counter_and_losses() -> None:
    rx = PROTO.receiver()
    enc = PROTO.encoder("ForceSetpoint", 4)
    a = rx.receive(enc.encode({"Fx": 1.0, "Fy": -2.0}, timestamp=0.0))
    enc.encode({"Fx": 1.0, "Fy": -2.0})  # lost
    b = rx.receive(enc.encode({"Fx": 1.5, "Fy": -2.0}, timestamp=0.04))
    assert isinstance(a, dbc.Accepted) and isinstance(b, dbc.Accepted)
    assert (a.counter, a.lost, b.counter, b.lost) == (0, 0, 2, 1)
    assert (b.name, b.base, b.finger) == ("ForceSetpoint_F4", "ForceSetpoint", 4)
    assert b.values == {"Fx": pytest.approx(1.5), "Fy": pytest.approx(-2.0)}
    assert rx.accepted["ForceSetpoint_F4"] == 2
