"""`cangrip console` send and dump, in script mode on a bus without a plant: the frame that reached the bus is
the one the line says (built here by hand from the line's bytes, as can-utils' cansend would send it; by-name
frames decoded with cantools straight from dbc/gripper.dbc, their CRC checked with dbc/e2e.py), bad lines are
refused with one line and nothing on the bus, and dump prints what it hears by the DBC's value names."""

from __future__ import annotations

from typing import Any

import can
import cantools
import pytest
from console_harness import run_script

from cangrip import dbc
from cangrip.dbc.e2e import crc_ok
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.console import ConsoleError, parse_line

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))


def _msg(can_id: int, data: bytes = b"", *, ext: bool = False, **kw: Any) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=ext, **kw)


def _same(got: can.Message, want: can.Message) -> bool:
    return (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.dlc, bytes(got.data), got.is_fd,
            got.bitrate_switch, got.error_state_indicator) == (
        want.arbitration_id, want.is_extended_id, want.is_remote_frame, want.dlc, bytes(want.data), want.is_fd,
        want.bitrate_switch, want.error_state_indicator)


# the examples of cansend's usage text (can-utils cansend.c) and the corners of lib.c's parse_canframe
CANSEND_LINES = [
    ("5A1#11.2233.44556677.88", _msg(0x5A1, bytes.fromhex("1122334455667788"))),
    ("123#DEADBEEF", _msg(0x123, bytes.fromhex("DEADBEEF"))),
    ("5AA#", _msg(0x5AA)),
    ("1F334455#1122334455667788", _msg(0x1F334455, bytes.fromhex("1122334455667788"), ext=True)),
    ("00000123#", _msg(0x123, ext=True)),  # 8 digits: extended even when the value fits 11 bits
    ("123#R", _msg(0x123, is_remote_frame=True, dlc=0)),
    ("00000123#R3", _msg(0x123, ext=True, is_remote_frame=True, dlc=3)),
    ("123#.11.22.", _msg(0x123, b"\x11\x22")),  # a '.' before each byte is optional, a trailing one too
    ("7ff#aBcD", _msg(0x7FF, b"\xab\xcd")),
]
FD_LINES = [
    ("213##311223344", _msg(0x213, bytes.fromhex("11223344"), is_fd=True, bitrate_switch=True,
                            error_state_indicator=True)),
    ("123##0", _msg(0x123, is_fd=True)),
    ("123##1" + "AA" * 9, _msg(0x123, b"\xaa" * 9 + bytes(3), is_fd=True, bitrate_switch=True)),  # 9 -> 12
]


async def _run(script: str, *, bus: can.BusABC, peer: can.BusABC, host: bool = False,
               peer_frames: list[can.Message] | None = None, then: str = ""
               ) -> tuple[int, str, str, list[can.Message]]:
    """Run ``script``, send ``peer_frames`` from the peer, run ``then``; status, stdout, stderr, frames the
    peer got."""
    return await run_script(bus, peer, script, host=host, after=peer_frames or (), then=then)


def _pair(vchannel: str) -> tuple[can.BusABC, can.BusABC]:
    return make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")


@pytest.mark.parametrize(("line", "want"), CANSEND_LINES + FD_LINES, ids=[t for t, _ in CANSEND_LINES + FD_LINES])
def test_a_cansend_line_parses_to_the_frame_cansend_sends(line: str, want: can.Message) -> None:
    cmd = parse_line(f"send {line}  # a comment", 1)
    assert cmd is not None and _same(cmd.args["raw"], want)


async def test_raw_frames_reach_the_bus_as_written(vchannel: str) -> None:
    status, out, err, got = await _run("\n".join(f"send {t}" for t, _ in CANSEND_LINES), bus=make_bus(
        f"virtual:{vchannel}"), peer=make_bus(f"virtual:{vchannel}"))
    assert status == 0, err
    assert len(got) == len(CANSEND_LINES)
    for rx, (text, want) in zip(got, CANSEND_LINES, strict=True):
        assert _same(rx, want), text
    assert "raw 5A1#1122334455667788: sent at once (no plant clock)" in out


async def test_fd_frames_go_on_an_fd_bus(vchannel: str) -> None:
    bus = can.Bus(interface="virtual", channel=vchannel, protocol=can.CanProtocol.CAN_FD)
    peer = can.Bus(interface="virtual", channel=vchannel, protocol=can.CanProtocol.CAN_FD)
    status, _, err, got = await _run("\n".join(f"send {t}" for t, _ in FD_LINES), bus=bus, peer=peer)
    assert status == 0, err
    assert len(got) == len(FD_LINES)
    for rx, (text, want) in zip(got, FD_LINES, strict=True):
        assert _same(rx, want), text


@pytest.mark.parametrize(("line", "names"), [
    ("send 12#11", ["3 hex digits (standard) or 8 (extended)"]),
    ("send 1234#11", ["3 hex digits (standard) or 8 (extended), got 4"]),
    ("send 12345#11", ["CAN XL"]),
    ("send 12G#11", ["ID:", "'G' is not a hex digit"]),
    ("send 800#11", ["ID:", "above 0x7FF"]),
    ("send 20000000#11", ["ID:", "above 29 bits"]),
    ("send 123#1", ["DATA:", "odd number of hex digits"]),
    ("send 123#11..22", ["DATA:", "'.' is not a hex digit"]),
    ("send 123#zz", ["DATA:", "'z' is not a hex digit"]),
    ("send 123#112233445566778899", ["DATA:", "more than 8 bytes"]),
    ("send 123#1122334455667788_9", ["DATA:", "raw DLC"]),
    ("send 123#R9", ["remote frame", "DLC 0..8"]),
    ("send 123##", ["flags nibble"]),
    ("send 123#11 456#22", ["one ID#DATA word, got 2"]),
    ("send", ["expected ID#DATA"]),
    ("send TipTarget_F2 X", ["expected SIG=VALUE, got 'X'"]),
    ("send TipTarget_F2 X=1 X=2", ["X: given twice"]),
    ("send TipTarget_F2 X=nan", ["X:", "not finite"]),
])
def test_bad_send_lines_say_what_is_wrong(line: str, names: list[str]) -> None:
    with pytest.raises(ConsoleError) as exc:
        parse_line(line, 3)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("send: ")
    for n in names:
        assert n in msg, msg


@pytest.mark.parametrize(("line", "names"), [
    ("send 123##1AA", ["FD frame", "classic CAN bus"]),
    ("send TipTarget_F9 X=1", ["no message 'TipTarget_F9'", "did you mean TipTarget_F8"]),
    ("send TipTarget_F2 Xx=0.01", ["TipTarget_F2 has no signal 'Xx'", "did you mean X"]),
    ("send FaultInject Kind=melt", ["FaultInject.Kind: 'melt' is not one of", "seize"]),
    ("send TipTarget_F2 X=seize", ["TipTarget_F2.X: a number is expected"]),
    ("send TipTarget_F2 X=5", ["TipTarget.X = 5 m outside the DBC's"]),
    ("send TipTarget_F2 X=1e300", ["TipTarget.X", "outside the DBC's"]),
])
async def test_refused_frames_leave_the_bus_empty(vchannel: str, line: str, names: list[str]) -> None:
    status, _, err, got = await _run(line, bus=make_bus(f"virtual:{vchannel}"),
                                     peer=make_bus(f"virtual:{vchannel}"))
    assert status == 1 and got == []
    assert len(err.splitlines()) == 1, err
    for n in names:
        assert n in err, err


def _decoded(m: can.Message) -> tuple[str, dict[str, Any]]:
    msg = DB.get_message_by_frame_id(m.arbitration_id)
    return msg.name, DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)


def _data_ids(name: str) -> list[int]:
    return [int(v) for v in DB.get_message_by_name(name).dbc.attributes["E2EDataIDs"].value.split(",")]


async def test_by_name_frames_carry_the_values_the_counter_and_the_crc(vchannel: str) -> None:
    script = ("send TipTarget_F2 X=0.01 Y=0.05\n"
              "send FaultInject Kind=seize Finger=2 Joint=3 Param=0.5\n"
              "send nodecommand_f1 Command=start\n"  # names are case-insensitive
              "send NodeCommand_F1 Command=clear_faults\n"
              "start 1\n")  # the console's own command shares the frame id's counter
    status, out, err, got = await _run(script, bus=make_bus(f"virtual:{vchannel}"),
                                       peer=make_bus(f"virtual:{vchannel}"))
    assert status == 0, err
    decoded = [_decoded(m) for m in got]
    assert [n for n, _ in decoded] == ["TipTarget_F2", "FaultInject", "NodeCommand_F1", "NodeCommand_F1",
                                       "NodeCommand_F1"]
    tip = decoded[0][1]
    sig = DB.get_message_by_name("TipTarget_F2").get_signal_by_name("X")
    assert tip["X"] == pytest.approx(0.01, abs=sig.scale) and tip["Y"] == pytest.approx(0.05, abs=sig.scale)
    fi_kind = DB.get_message_by_name("FaultInject").get_signal_by_name("Kind").choices
    seize = next(int(raw) for raw, nm in fi_kind.items() if str(nm) == "seize")
    fi = decoded[1][1]
    assert (fi["Kind"], fi["Finger"], fi["Joint"], fi["Param"]) == (seize, 2, 3, pytest.approx(0.5))
    cmd = DB.get_message_by_name("NodeCommand_F1").get_signal_by_name("Command").choices
    raw_of = {str(nm): int(raw) for raw, nm in cmd.items()}
    assert [d["Command"] for _, d in decoded[2:]] == [raw_of["start"], raw_of["clear_faults"], raw_of["start"]]
    assert [d["Counter"] for _, d in decoded[2:]] == [0, 1, 2]
    for m, (name, _) in zip(got, decoded, strict=True):
        assert crc_ok(bytes(m.data), _data_ids(name)), name
    assert f"TipTarget_F2 045#{bytes(got[0].data).hex().upper()}: sent at once (no plant clock)" in out


def _frames() -> list[can.Message]:
    proto = dbc.load_protocol()
    st = proto.encoder("Status", 2).encode({"State": 2, "IkStatus": 0, "Faults": 4, "Limits": 0,
                                            "MovedPattern": 0, "BlockedMask": 2, "TargetSeq": 9,
                                            "Distance": 0.001})
    enc = proto.encoder("Encoders", 2).encode({"Q1": 0.0, "Q2": 0.5, "Q3": 0.0, "Transducer1": 0,
                                               "Transducer2": 1, "Transducer3": 0})
    st1 = proto.encoder("Status", 1).encode({"State": 1, "IkStatus": 0, "Faults": 0, "Limits": 0,
                                             "MovedPattern": 0, "BlockedMask": 0, "TargetSeq": 0,
                                             "Distance": 0.0})
    return [st, enc, st1]


def _dbc_name(msg: str, sig: str, raw: int) -> str:
    return str(DB.get_message_by_name(msg).get_signal_by_name(sig).choices[raw])


async def test_dump_prints_matching_frames_by_value_names_until_off(vchannel: str) -> None:
    frames = _frames()
    status, out, err, _ = await _run("dump Status_*", bus=make_bus(f"virtual:{vchannel}"),
                                     peer=make_bus(f"virtual:{vchannel}"), peer_frames=frames,
                                     then="wait 0.05\ndump off\n")
    assert status == 0, err
    lines = [ln for ln in out.splitlines() if not ln.startswith("clock") and not ln.startswith("waited")]
    assert lines[0].startswith("dump: Status_* (8 message(s) of the DBC), until 'dump off'")
    assert lines[-1] == "dump: off"
    shown = lines[1:-1]
    assert [ln.split()[0] for ln in shown] == ["Status_F2", "Status_F1"]  # Encoders_F2 is filtered out
    assert f"State={_dbc_name('Status_F2', 'State', 2)}" in shown[0]
    assert "TargetSeq=9" in shown[0] and "Faults=" in shown[0]
    assert f"State={_dbc_name('Status_F1', 'State', 1)}" in shown[1]


async def test_dump_n_stops_after_n_frames(vchannel: str) -> None:
    frames = _frames()
    status, out, err, _ = await _run("dump 1 encoders_f2 Status_F1", bus=make_bus(f"virtual:{vchannel}"),
                                     peer=make_bus(f"virtual:{vchannel}"), peer_frames=frames,
                                     then="wait 0.05\ndump off\n")
    assert status == 0, err
    body = [ln for ln in out.splitlines() if ln.startswith(("Encoders", "Status", "dump"))]
    assert body[0] == "dump: encoders_f2 Status_F1 (2 message(s) of the DBC), the next 1 frames"
    assert body[1].startswith("Encoders_F2 Q1=0 Q2=0.5")
    assert body[2:] == ["dump: off (its frames printed)", "dump: was off"]


async def test_dump_of_no_message_is_refused_with_a_did_you_mean(vchannel: str) -> None:
    status, _, err, _ = await _run("dump Stauts_F1", bus=make_bus(f"virtual:{vchannel}"),
                                   peer=make_bus(f"virtual:{vchannel}"))
    assert status == 1
    assert err.strip().startswith("s.txt:1: dump: 'Stauts_F1' matches no message in gripper.dbc; "
                                  "did you mean Status_F1")
    assert len(err.splitlines()) == 1
