"""The CAN FD profile (dbc/gripper_fd.dbc): generated from the classic tables, read by cantools as FD frames
with bit-rate switching, every classic message carried with the classic scaling, SecOC room reserved."""

from __future__ import annotations

import can
import cantools
import pytest

from cangrip import dbc
from cangrip.dbc import generate
from cangrip.dbc.codec import FD_DBC, FD_SIZES, Packer, load_profile

FD = load_profile("fd")
CLASSIC = dbc.load_protocol()
HOST_COMMANDS = ("NodeCommand", "TipTarget", "ForceSetpoint", "ConfigWrite", "HostTick", "FaultInject")


def test_the_committed_fd_dbc_is_what_the_generator_writes() -> None:
    assert FD_DBC.read_text(encoding="ascii") == generate.render_fd()


def test_cantools_reads_every_frame_as_fd_with_bit_rate_switching() -> None:
    db = cantools.database.load_file(str(FD_DBC), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    assert db.messages
    for m in db.messages:
        assert m.is_fd, m.name
        assert m.length in FD_SIZES and m.length <= 64
        assert m.dbc is not None and m.dbc.attributes["CANFD_BRS"].value == 1
    assert db.dbc is not None and db.dbc.attributes["BaudrateCANFD"].value == 5_000_000
    assert FD.is_fd and FD.bitrate == 1_000_000 and FD.data_bitrate == 5_000_000
    assert not CLASSIC.is_fd and not CLASSIC.parts


def test_every_classic_message_travels_in_one_fd_frame_with_its_signals_unchanged() -> None:
    """Each classic message (every finger) is an FD frame or a part of one: same signal names, scale, offset,
    range, kind, enum values and width; same sender and cycle time."""
    for name, info in CLASSIC.messages.items():
        if info.base == "Auth":  # classic only: the companion frame of a command; on FD its MAC is in the frame
            assert FD.info("Command", info.finger).mac is not None
            continue
        fd_info = FD.info(info.base, info.finger)
        assert fd_info.name == name
        assert [s.name for s in fd_info.signals] == [s.name for s in info.signals]
        for a, b in zip(fd_info.signals, info.signals, strict=True):
            assert (a.length, a.signed, a.scale, a.offset, a.minimum, a.maximum, a.kind, a.no_value_raw,
                    dict(a.choices)) == (b.length, b.signed, b.scale, b.offset, b.minimum, b.maximum, b.kind,
                                         b.no_value_raw, dict(b.choices)), f"{name}.{a.name}"
        assert fd_info.cycle_time_s == info.cycle_time_s and fd_info.sender == info.sender
        assert (fd_info.e2e_data_ids is None) == (info.e2e_data_ids is None)


def test_bundles_are_what_travels_together() -> None:
    f = 3
    assert FD.frame_name(f"Encoders_F{f}") == FD.frame_name(f"TipForce_F{f}") == f"Sensors_F{f}"
    assert FD.frame_name(f"TipTarget_F{f}") == FD.frame_name(f"ForceSetpoint_F{f}") == f"Command_F{f}"
    assert {FD.frame_name(f"{b}_F{f}") for b in ("Status", "JointAngles", "JointMeasured", "Elbows",
                                                  "TipReport")} == {f"Report_F{f}"}
    assert FD.frame_name(f"ActuatorTorque_F{f}") == f"ActuatorTorque_F{f}"
    # the plant -> finger and finger -> plant frames keep their priority (ids) among the finger's frames
    assert FD.info("Sensors", f).frame_id == CLASSIC.info("Encoders", f).frame_id
    assert FD.info("ActuatorTorque", f).frame_id == CLASSIC.info("ActuatorTorque", f).frame_id


def test_signals_do_not_overlap_and_fit_the_frame() -> None:
    db = cantools.database.load_file(str(FD_DBC), strict=True)
    assert isinstance(db, cantools.database.can.Database)
    for m in db.messages:
        used = 0
        for s in m.signals:
            bits = ((1 << s.length) - 1) << s.start
            assert not used & bits, f"{m.name}.{s.name} overlaps"
            used |= bits
            assert s.start + s.length <= 8 * m.length


@pytest.mark.parametrize("base", HOST_COMMANDS)
def test_host_commands_reserve_a_64_bit_mac_and_a_32_bit_freshness(base: str) -> None:
    finger = None if base in ("HostTick", "FaultInject") else 1
    info = FD.messages[FD.frame_name(FD.name(base, finger))]
    assert info.freshness is not None and info.freshness[1] == 32
    assert info.mac is not None and info.mac[1] == 64
    assert info.mac[0] + 64 <= 8 * info.length
    assert info.e2e  # the E2E CRC covers them (the authentication layer fills them before the CRC)
    names = {s.name for s in info.signals}
    assert not names & {"Freshness", "MAC"}  # never given to the codec


def test_e2e_data_ids_differ_between_all_fd_frames_for_every_counter() -> None:
    e2e = [m for m in FD.messages.values() if m.e2e_data_ids]
    for c in range(16):
        ids = [m.e2e_data_ids[c] for m in e2e if m.e2e_data_ids]
        assert len(set(ids)) == len(ids)


def _classic_values(name: str) -> dict[str, float | None]:
    info = CLASSIC.messages[name]
    out: dict[str, float | None] = {}
    for i, s in enumerate(info.signals):
        raw = s.raw_min + (i * 7919 + 13) % (s.raw_max - s.raw_min + 1)
        if s.kind == "float32":
            out[s.name] = float(i) - 0.5
        elif s.kind == "enum":
            out[s.name] = sorted(s.choices)[i % len(s.choices)]
        elif s.kind == "bitfield":
            out[s.name] = sorted(s.choices)[0]
        elif s.kind == "scaled":
            out[s.name] = raw * s.scale + s.offset
        else:
            out[s.name] = raw
    return out


@pytest.mark.parametrize("finger", [1, 8])
def test_packed_fd_frames_split_back_into_the_classic_messages_with_the_classic_values(finger: int) -> None:
    """Every classic message of a finger, packed by the FD profile and split again, gives exactly the values
    the classic codec gives for the same message."""
    rx_fd, rx_classic = FD.receiver(), CLASSIC.receiver()
    outs = [(CLASSIC.messages[n].base, _classic_values(n)) for n in sorted(CLASSIC.messages)
            if CLASSIC.messages[n].finger == finger
            and CLASSIC.messages[n].base != "Auth"]  # classic only: on FD the MAC is in the command frame
    frames = Packer(FD).frames(outs, finger=finger, timestamp=1.0)
    got: dict[str, dict[str, float | None]] = {}
    for _base, msg in frames:
        info = FD.by_id(msg.arbitration_id)
        assert info is not None and msg.is_fd and msg.bitrate_switch and len(msg.data) == info.length
        res = rx_fd.receive(msg)
        assert isinstance(res, dbc.Accepted), res
        for part in FD.split(res):
            got[part.name] = part.values
    assert len(frames) < len(outs)  # bundled
    for base, values in outs:
        name = f"{base}_F{finger}"
        classic = rx_classic.receive(CLASSIC.encoder(base, finger).encode(values))
        assert isinstance(classic, dbc.Accepted)
        assert got[name] == classic.values, name


def test_a_bundle_part_missing_in_a_step_keeps_its_last_values_and_never_sent_is_an_error() -> None:
    pk = Packer(FD)
    with pytest.raises(dbc.EncodeError, match="TipForce_F2 not given"):
        pk.frames([("Encoders", {"Q1": 0.1, "Q2": 0.2, "Q3": 0.3, "Transducer1": 0, "Transducer2": 0,
                                 "Transducer3": 0})], finger=2)
    pk.frames([("TipForce", {"Fx": 1.5, "Fy": -0.5}), ("Encoders", {"Q1": 0.1, "Q2": 0.2, "Q3": 0.3,
               "Transducer1": 0, "Transducer2": 0, "Transducer3": 0})], finger=2)
    (_, msg), = pk.frames([("Encoders", {"Q1": 0.4, "Q2": 0.2, "Q3": 0.3, "Transducer1": 1, "Transducer2": 0,
                                         "Transducer3": 0})], finger=2)
    res = FD.decode(msg)
    assert isinstance(res, dbc.Accepted)
    assert res.values["Fx"] == 1.5 and res.values["Q1"] == pytest.approx(0.4) and res.values["Transducer1"] == 1


def test_classic_frames_on_the_fd_profile_and_fd_frames_on_the_classic_are_the_wrong_type() -> None:
    (_, fd_msg), = Packer(FD).frames([("ActuatorTorque", {"T1": 0.1, "T2": 0.0, "T3": -0.1})], finger=1)
    classic_msg = CLASSIC.encoder("ActuatorTorque", 1).encode({"T1": 0.1, "T2": 0.0, "T3": -0.1})
    assert fd_msg.data[1:] == classic_msg.data[1:]  # same layout (the CRC differs: the profiles' data IDs)
    for proto, msg in ((FD, classic_msg), (CLASSIC, fd_msg)):
        res = proto.receiver().receive(msg)
        assert isinstance(res, dbc.Rejected) and res.reason is dbc.RejectReason.WRONG_FRAME_TYPE
    bad = can.Message(arbitration_id=fd_msg.arbitration_id, data=bytes(12), is_fd=True, bitrate_switch=True,
                      is_extended_id=False)
    res = FD.receiver().receive(bad)
    assert isinstance(res, dbc.Rejected) and res.reason is dbc.RejectReason.WRONG_LENGTH


def test_a_bundled_message_has_no_encoder_of_its_own() -> None:
    with pytest.raises(dbc.UnknownMessageError, match="travels in Sensors_F1"):
        FD.encoder("Encoders", 1)
    assert FD.names(["TipTarget", "ForceSetpoint", "NodeCommand"], [1]) == {"Command_F1", "NodeCommand_F1"}
