"""The frames the project builds with slots set directly (``dbc.codec.new_message``) are python-can's own.

The channel's per-receiver copies, the encoders' frames and the log tap's kept copies skip ``can.Message``'s
constructor (its keyword parsing is most of a send's cost); each must be the very object that constructor
makes from the same arguments: every slot equal, of the same type, and the data a fresh bytearray.
"""

from __future__ import annotations

import uuid

import can
import pytest

from cangrip import dbc
from cangrip.dbc.codec import load_profile, new_message
from cangrip.dbc.virtual import ChannelBus

SLOTS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
         "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


def slots(m: can.Message) -> list[tuple[str, type, object]]:
    return [(s, type(getattr(m, s)), getattr(m, s)) for s in SLOTS]


FRAMES = [
    can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03", timestamp=1.5),
    can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=bytearray(8), channel="x"),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=4),
    can.Message(arbitration_id=0x10, is_extended_id=False, is_error_frame=True, dlc=8, data=bytes(8)),
    can.Message(arbitration_id=0x55, is_extended_id=False, is_fd=True, bitrate_switch=True,
                error_state_indicator=True, data=bytes(range(64))),
    can.Message(arbitration_id=0x56, is_extended_id=False, data=None),
]


@pytest.mark.parametrize("sent", FRAMES, ids=range(len(FRAMES)))
def test_each_receivers_copy_is_what_can_message_makes_of_the_senders_slots(sent: can.Message) -> None:
    ch = f"t-{uuid.uuid4().hex[:8]}"
    tx, rx = ChannelBus(ch, preserve_timestamps=True), ChannelBus(ch)
    try:
        tx.send(sent)
        got = rx.recv(0)
        assert got is not None
        want = can.Message(timestamp=sent.timestamp, arbitration_id=sent.arbitration_id,
                           is_extended_id=sent.is_extended_id, is_remote_frame=sent.is_remote_frame,
                           is_error_frame=sent.is_error_frame, channel=ch, dlc=sent.dlc,
                           data=None if sent.data is None else bytearray(sent.data), is_fd=sent.is_fd, is_rx=True,
                           bitrate_switch=sent.bitrate_switch, error_state_indicator=sent.error_state_indicator)
        assert slots(got) == slots(want)
        assert got.data is not sent.data  # the receiver's own bytes
    finally:
        tx.shutdown()
        rx.shutdown()


def test_new_message_sets_every_slot_python_cans_constructor_sets() -> None:
    data = bytearray(b"\xaa\xbb")
    got = new_message(2.0, 0x42, False, False, False, "c", 2, data, False, False, False, False)
    want = can.Message(timestamp=2.0, arbitration_id=0x42, is_extended_id=False, channel="c", dlc=2, data=data,
                       is_rx=False)
    assert slots(got) == slots(want)
    assert got.equals(want, timestamp_delta=None) and got.data is data


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_every_encoders_frame_is_the_checked_can_message_of_its_payload(profile: str) -> None:
    proto = load_profile(profile)
    packer = proto.packer()
    built = 0
    for name, info in proto.messages.items():
        enc = packer.encoder(name)
        # each signal's NoValue code where it has one, else 0 (saturated or refused: then the next message)
        values = {r[0]: None if r[8] is not None else 0 for r in enc._rows}
        try:
            msg = enc.encode(values, timestamp=0.25)
        except dbc.EncodeError:
            continue
        want = can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytearray(msg.data),
                           dlc=info.length, timestamp=0.25, is_fd=info.is_fd,
                           bitrate_switch=info.bitrate_switch if info.is_fd else False, check=True)
        assert slots(msg) == slots(want), name
        built += 1
    assert built >= 10
