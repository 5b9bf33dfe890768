"""The codec's compiled per-message fast paths (decode of a valid payload, pack of values that need no clamp)
change no result: every frame gives what the generic per-signal loop gives, accepted or rejected.

Random payloads of every message of both profiles (their E2E bytes made right, so the signals are what is
decided), with single bits flipped, are received by a ``Receiver`` (fast path) and by the stateless
``Protocol.decode`` (the generic loop); values far outside, at and beyond every signal's range, None, NaN and
non-numbers are packed by an ``Encoder`` (fast path) and compared with the generic loop's bytes, saturation
counts and errors. The decoded values are also checked against the DBC's own scaling, raw * factor + offset,
read from cantools.
"""

from __future__ import annotations

import math
import random

import can
import pytest

from cangrip import dbc
from cangrip.dbc.codec import Encoder, load_profile
from cangrip.dbc.e2e import protect


def _frames(proto: dbc.Protocol, rng: random.Random, per_message: int) -> list[can.Message]:
    out = []
    for info in proto.messages.values():
        for k in range(per_message):
            data = bytearray(rng.getrandbits(8) for _ in range(info.length))
            if info.e2e_data_ids is not None and k % 4:
                protect(data, data[1], info.e2e_data_ids)
            if k % 7 == 0:
                j = rng.randrange(info.length)
                data[j] ^= 1 << rng.randrange(8)
            out.append(can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=data,
                                   dlc=info.length, is_fd=info.is_fd, timestamp=0.01 * k))
    return out


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_a_receiver_decodes_every_payload_as_the_generic_loop(profile: str) -> None:
    proto = load_profile(profile)
    rng = random.Random(profile)
    frames = _frames(proto, rng, 60)
    rx = proto.receiver()
    accepted = 0
    for msg in frames:
        got = rx.receive(msg, now=msg.timestamp)
        want = proto.decode(msg)  # the generic loop, no sequence state
        if isinstance(want, dbc.Rejected) or (isinstance(got, dbc.Rejected) and got.reason in (
                dbc.RejectReason.E2E_REPEATED, dbc.RejectReason.E2E_WRONG_SEQUENCE, dbc.RejectReason.E2E_STALE)):
            if isinstance(want, dbc.Rejected):
                assert isinstance(got, dbc.Rejected) and (got.reason, got.detail) == (want.reason, want.detail)
            continue
        assert isinstance(got, dbc.Accepted), (got, want)
        assert list(got.values.items()) == list(want.values.items())
        accepted += 1
        cm = proto.db.get_message_by_frame_id(msg.arbitration_id)
        raw = cm.decode(bytes(msg.data), decode_choices=False, scaling=False)
        assert isinstance(raw, dict)
        for sig in cm.signals:
            v = got.values.get(sig.name)  # the E2E bytes are not values
            r = raw[sig.name]
            if v is not None and not sig.is_float and isinstance(r, int):
                assert v == r * float(sig.scale) + float(sig.offset)
    assert accepted >= 200  # random payloads: most break a range or an enum, the rest are decoded


def _generic(enc: Encoder, values: dict[str, object]) -> tuple[object, dict[str, int]]:
    """The generic loop's bytes (or error) and the saturation counts it adds, on a fresh encoder."""
    try:
        bits: object = enc._pack(values)  # type: ignore[arg-type]
    except TypeError as exc:  # what Encoder.pack makes of it
        bits = f"EncodeError: {enc.info.name}: a value is not a number ({exc})"
    except Exception as exc:  # an EncodeError, or what int() raises for an infinite or NaN integer
        bits = f"{type(exc).__name__}: {exc}"
    return bits, dict(enc.saturated)


@pytest.mark.parametrize("profile", ["classic", "fd"])
def test_an_encoder_packs_every_value_as_the_generic_loop(profile: str) -> None:
    proto = load_profile(profile)
    rng = random.Random(profile)
    packer = proto.packer()
    specials: list[object] = [None, math.nan, math.inf, -math.inf, 1e300, -1e300, 0, 1, -1, 2.5, 7, 255, True, "x"]
    checked = 0
    for name in proto.messages:
        enc = packer.encoder(name)
        infos = {s.name: s for s in enc.info.signals}
        for _ in range(40):
            values: dict[str, object] = {}
            for row in enc._rows:
                s = infos[row[0]]
                pick = rng.random()
                if pick < 0.15:
                    values[row[0]] = rng.choice(specials)
                elif s.kind in ("enum", "bitfield", "int"):
                    values[row[0]] = rng.randint(s.raw_min, s.raw_max)
                else:
                    span = s.maximum - s.minimum
                    values[row[0]] = rng.uniform(s.minimum - 0.1 * span, s.maximum + 0.1 * span)
            fresh = Encoder(proto, enc.info)
            want_bits, want_sat = _generic(Encoder(proto, enc.info), values)
            try:
                got: object = int.from_bytes(fresh.pack(values), "little")  # type: ignore[arg-type]
            except Exception as exc:
                got = f"{type(exc).__name__}: {exc}"
            assert got == want_bits, (name, values)
            assert dict(fresh.saturated) == want_sat, (name, values)
            checked += 1
    assert checked >= 40 * len(proto.messages)
