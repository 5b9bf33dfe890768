"""Receive-path fuzzing: 100,000+ random frames, and exhaustive 1-/2-bit flips of valid E2E frames."""

from __future__ import annotations

import itertools
import random
from collections import Counter

import can

from cangrip import dbc
from cangrip.dbc import RejectReason

PROTO = dbc.load_protocol()
IDS = sorted(info.frame_id for info in PROTO.messages.values())
E2E_IDS = {info.frame_id for info in PROTO.messages.values() if info.e2e}


def _random_frame(rng: random.Random) -> can.Message:
    kind = rng.random()
    if kind < 0.02:
        return can.Message(arbitration_id=rng.choice(IDS), is_remote_frame=True, is_extended_id=False,
                           dlc=rng.randrange(9), check=False)
    if kind < 0.04:
        return can.Message(arbitration_id=rng.randrange(1 << 29), is_error_frame=True, check=False,
                           data=rng.randbytes(rng.randrange(9)))
    frame_id = rng.choice(IDS) if kind < 0.6 else rng.randrange(0x800)
    extended = rng.random() < 0.05
    if extended and rng.random() < 0.5:
        frame_id = rng.randrange(1 << 29)
    info = PROTO.by_id(frame_id)
    length = rng.randrange(16) if rng.random() < 0.3 or info is None else info.length
    return can.Message(arbitration_id=frame_id, is_extended_id=extended, data=rng.randbytes(length),
                       dlc=length, timestamp=rng.random(), check=False)


def test_fuzz_receive_never_raises_and_classifies_every_frame() -> None:
    rng = random.Random(20261212)
    rx = PROTO.receiver()
    n = 100_000
    outcomes: Counter[str] = Counter()
    e2e_random_accepted = 0
    e2e_random_right_length = 0
    for _ in range(n):
        msg = _random_frame(rng)
        got = rx.receive(msg)  # an exception here fails the test
        if isinstance(got, dbc.Accepted):
            outcomes["accepted"] += 1
            if msg.arbitration_id in E2E_IDS:
                e2e_random_accepted += 1
        else:
            assert isinstance(got.reason, RejectReason)
            outcomes[got.reason.value] += 1
        info = PROTO.by_id(msg.arbitration_id)
        if info is not None and info.e2e and len(msg.data) == info.length and not msg.is_remote_frame \
                and not msg.is_error_frame and not msg.is_extended_id:
            e2e_random_right_length += 1
    assert sum(outcomes.values()) == n
    assert outcomes["accepted"] + sum(rx.rejected.values()) == n
    assert RejectReason.MALFORMED not in rx.rejected  # no internal exception was swallowed
    # random payloads on E2E ids: about 1 in 256 passes the CRC; the counter check removes most of those
    assert e2e_random_accepted <= e2e_random_right_length / 256 * 3
    print(f"\nfuzz: {n} random frames -> {dict(outcomes)}")
    print(f"fuzz: random payloads of the right length on E2E ids: {e2e_random_right_length}, accepted "
          f"{e2e_random_accepted} (residual {e2e_random_accepted / max(1, e2e_random_right_length):.2e})")


def _valid_e2e_frames() -> list[can.Message]:
    """Every E2E layout (finger 1, FaultInject and HostTick), each with all 16 data IDs (counters 16..31)."""
    frames = []
    specs: list[tuple[str, int | None, dict[str, float | None]]] = [
             ("TipTarget", 1, {"X": 0.031, "Y": -0.044, "Phi": 1.2}),
             ("ActuatorTorque", 1, {"T1": 0.12, "T2": -0.34, "T3": 0.0}),
             ("ForceSetpoint", 1, {"Fx": 2.5, "Fy": -9.75}),
             ("NodeCommand", 1, {"Command": dbc.NodeCommand.START}),
             ("ConfigWrite", 1, {"ParamId": dbc.ParamId.OMEGA, "Index": 1, "Value": 31.4}),
             ("FaultInject", None, {"Finger": 2, "Joint": 3, "Kind": dbc.FaultKind.SEIZE, "Param": 0.0}),
             ("HostTick", None, {"Tick": 123_456}),
             ("Obstacle", 1, {"DX": 0.012, "DY": -0.0301, "R": 0.025})]
    assert {PROTO.info(b, f).name for b, f, _ in specs} == {
        i.name for i in PROTO.messages.values() if i.e2e and i.finger in (None, 1)}
    for base, finger, values in specs:
        enc = PROTO.encoder(base, finger)
        enc.counter = 16
        frames += [enc.encode(values) for _ in range(16)]
    return frames


def test_every_one_and_two_bit_flip_of_valid_e2e_frames_fails_the_crc() -> None:
    flips_tried = 0
    accepted = 0
    frames = _valid_e2e_frames()
    for msg in frames:
        assert isinstance(PROTO.decode(msg), dbc.Accepted)
        nbits = len(msg.data) * 8
        for bits in itertools.chain(((b,) for b in range(nbits)), itertools.combinations(range(nbits), 2)):
            data = bytearray(msg.data)
            for b in bits:
                data[b // 8] ^= 1 << (b % 8)
            flipped = can.Message(arbitration_id=msg.arbitration_id, data=data, dlc=len(data),
                                  is_extended_id=False, check=False)
            got = PROTO.decode(flipped)
            flips_tried += 1
            if isinstance(got, dbc.Accepted):
                accepted += 1
            else:  # the CRC alone catches it: the range checks are not needed as a backstop
                assert got.reason is RejectReason.E2E_CRC, (bits, got)
    print(f"\nbit flips: {flips_tried} 1- and 2-bit corruptions of {len(frames)} valid E2E frames "
          f"(every layout x 16 data IDs), accepted {accepted}")
    assert accepted == 0


def test_three_bit_flips_residual_is_below_a_random_crc_pass() -> None:
    rng = random.Random(3)
    frames = _valid_e2e_frames()
    trials = 30_000
    accepted = 0
    for _ in range(trials):
        msg = rng.choice(frames)
        data = bytearray(msg.data)
        for b in rng.sample(range(len(data) * 8), 3):
            data[b // 8] ^= 1 << (b % 8)
        got = PROTO.decode(can.Message(arbitration_id=msg.arbitration_id, data=data, dlc=len(data),
                                       is_extended_id=False, check=False))
        accepted += isinstance(got, dbc.Accepted)
    print(f"\n3-bit flips: {trials} random 3-bit corruptions, accepted {accepted} ({accepted / trials:.1e})")
    assert accepted / trials < 2 / 256  # a CRC-8 lets about 1/256 of random errors through
