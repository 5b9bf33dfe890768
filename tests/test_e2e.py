"""E2E: CRC-8H2F against its check value and crccheck/cantools, the sequence checker against stream models."""

from __future__ import annotations

import itertools
from typing import Any

import crccheck.crc
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import given
from hypothesis import strategies as st

from cangrip.dbc.e2e import E2EStatus, SequenceChecker, crc8h2f, crc_ok, profile2_crc, protect


def test_crc8h2f_check_value() -> None:
    # AUTOSAR SWS CRC library: CRC8H2F check value of "123456789" is 0xDF
    assert crc8h2f(b"123456789") == 0xDF


def test_crc8h2f_autosar_examples() -> None:
    # the example table of the AUTOSAR CRC library specification (SWS_Crc), CRC8H2F column
    assert crc8h2f(bytes([0x00, 0x00, 0x00, 0x00])) == 0x12
    assert crc8h2f(bytes([0xF2, 0x01, 0x83])) == 0xC2
    assert crc8h2f(bytes([0x0F, 0xAA, 0x00, 0x55])) == 0xC6
    assert crc8h2f(bytes([0x00, 0xFF, 0x55, 0x11])) == 0x77
    assert crc8h2f(bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF])) == 0x11
    assert crc8h2f(bytes([0x92, 0x6B, 0x55])) == 0x33
    assert crc8h2f(bytes([0xFF, 0xFF, 0xFF, 0xFF])) == 0x6C


@given(st.binary(max_size=16))
def test_crc8h2f_matches_crccheck(data: bytes) -> None:
    assert crc8h2f(data) == crccheck.crc.Crc8Autosar.calc(data)


@given(st.binary(min_size=2, max_size=8), st.integers(0, 255))
def test_profile2_crc_matches_cantools(payload: bytes, data_id: int) -> None:
    assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)


def test_chained_crc_equals_one_pass() -> None:
    # AUTOSAR chaining: start value = previous result before the final xor
    head = crc8h2f(b"12345", final_xor=False)
    assert crc8h2f(b"6789", start=head) == 0xDF


def test_protect_pins_bytes() -> None:
    ids = list(range(100, 116))
    payload = bytearray([0, 0, 0x11, 0x22, 0x33])
    protect(payload, 0x25, ids)
    # counter 0x25: low nibble 5 -> data id 105; CRC over 25 11 22 33 then 105 (0x69)
    assert payload[1] == 0x25
    assert payload[0] == crccheck.crc.Crc8Autosar.calc(bytes([0x25, 0x11, 0x22, 0x33, 105]))
    assert crc_ok(payload, ids)
    assert not crc_ok(payload, [*ids[:5], 106, *ids[6:]])


def _stream(checker: SequenceChecker, counters: list[int], period: float = 0.02) -> list[E2EStatus]:
    return [checker.check(c & 0xFF, i * period) for i, c in enumerate(counters)]


def test_in_order_stream_all_ok() -> None:
    statuses = _stream(SequenceChecker(3, 0.1), list(range(600)))
    assert statuses[0] is E2EStatus.INITIAL
    assert all(s is E2EStatus.OK for s in statuses[1:])


def test_losses_within_max_delta_accepted_beyond_rejected() -> None:
    chk = SequenceChecker(max_delta=3, max_age_s=None)
    assert chk.check(10, 0) is E2EStatus.INITIAL
    assert chk.check(13, 0) is E2EStatus.OKSOMELOST  # 2 lost
    assert chk.lost == 2
    assert chk.check(13, 0) is E2EStatus.REPEATED
    assert chk.check(17, 0) is E2EStatus.WRONGSEQUENCE  # 3 lost > max
    assert chk.reference == 13  # a rejected frame does not move the reference
    assert chk.check(14, 0) is E2EStatus.OK


def _delayed_stream(delay: int, n: int = 600, delayed_at: int = 300) -> list[tuple[int, bool]]:
    """Counters as a receiver sees them when frame ``delayed_at`` is released right after ``delayed_at +
    delay`` (what dbc.faultbus.Delay(frames=...) does); the flag marks the stale frame."""
    order: list[tuple[int, bool]] = []
    for k in range(n):
        if k == delayed_at:
            continue
        order.append((k, False))
        if k == delayed_at + delay:
            order.append((delayed_at, True))
    return order


@pytest.mark.parametrize("period_s", [None, 0.02])
def test_delayed_frame_never_accepted_for_delays_up_to_252(period_s: float | None) -> None:
    # independent truth: a frame delayed by d frames is older than the reference; with an 8-bit counter
    # its delta is 256 - d, which exceeds max_delta = 3 for every d <= 252 (incl. multiples of 16), and
    # it arrives one period after the previous frame, which explains a step of 1, not 256 - d
    for delay in range(1, 253):
        chk = SequenceChecker(max_delta=3, max_age_s=0.1, period_s=period_s)
        stale_accepted = 0
        fresh_rejected = 0
        for i, (counter, stale) in enumerate(_delayed_stream(delay)):
            ok = chk.check(counter & 0xFF, i * 0.02).accepted
            stale_accepted += ok and stale
            fresh_rejected += (not ok) and not stale
        assert stale_accepted == 0, delay
        assert fresh_rejected == 0, delay  # the stale frame costs no fresh frame


def test_burst_loss_explained_by_elapsed_time_is_accepted() -> None:
    chk = SequenceChecker(max_delta=3, max_age_s=0.1, period_s=0.02)
    chk.check(10, 0.0)
    assert chk.check(15, 0.02) is E2EStatus.WRONGSEQUENCE  # 5 steps in one period: not a loss
    assert chk.check(14, 0.08) is E2EStatus.OKSOMELOST  # 3 lost in 80 ms: the clock explains it
    assert chk.lost == 3
    no_clock = SequenceChecker(max_delta=3, max_age_s=0.1)
    no_clock.check(10, 0.0)
    assert no_clock.check(14, 0.08) is E2EStatus.WRONGSEQUENCE  # without the period only max_delta


def test_silence_longer_than_age_rejects_then_resyncs() -> None:
    chk = SequenceChecker(max_delta=3, max_age_s=0.1)
    for i in range(5):
        chk.check(i, i * 0.02)
    # the stream stops at t = 0.08; a held-back frame with the next counter arrives 1 s later
    assert chk.check(5, 1.08) is E2EStatus.STALE
    assert chk.check(6, 1.10) is E2EStatus.OK
    # a restarted sender (counter from 0, behind the newest accepted 6) after a silence: its counter
    # cannot be told from a held-back old frame, so it takes a run of resync_backward = 3 in-sequence
    # frames (all rejected) before the next one is accepted
    assert [chk.check(c, 3.0 + 0.02 * c) for c in range(4)] == [E2EStatus.STALE] * 3 + [E2EStatus.OK]
    # a restarted sender whose counter is ahead of the newest accepted one re-synchronises at once
    assert chk.check(100, 5.0) is E2EStatus.STALE
    assert chk.check(101, 5.02) is E2EStatus.OK


def _accept_then_silence(n: int) -> SequenceChecker:
    """A live 20 ms stream whose last frame, counter ``n``, was accepted at t = 1 s; then silence."""
    chk = SequenceChecker(max_delta=3, max_age_s=0.1, period_s=0.02)
    for i, c in enumerate(range(n - 50, n + 1)):
        assert chk.check(c & 0xFF, i * 0.02).accepted
    return chk


@pytest.mark.parametrize("n", [7, 100, 255, 0, 1])  # incl. a counter that wraps through 0
@pytest.mark.parametrize("late", [(-1,), (-2,), (-2, -1), (-1, -2), (-3, -2), (-3, -1)])
def test_late_older_frames_after_silence_never_let_a_repeat_through(n: int, late: tuple[int, ...]) -> None:
    # the hostile sequence: n accepted, more than max_age_s of silence, one or two frames older than n
    # (held back by the bus) arrive, then a repeat of n: every one of them is rejected, and the stream
    # goes on with n + 1 as soon as it resumes
    chk = _accept_then_silence(n)
    t = 1.0 + 0.5
    for d in late:
        assert chk.check((n + d) & 0xFF, t) is E2EStatus.STALE
        t += 0.003
    assert not chk.check(n & 0xFF, t).accepted, "a repeat of the newest accepted frame after late older ones"
    assert chk.newest == n & 0xFF  # never moved backwards
    # the sender resumes with n + 1 (accepted, or only re-synchronising when the late frames left the
    # reference silent), and from n + 2 on every frame is accepted
    statuses = [chk.check((n + k) & 0xFF, t + 0.02 * k) for k in (1, 2, 3)]
    assert statuses[0] in (E2EStatus.STALE, E2EStatus.OK)
    assert statuses[1:] == [E2EStatus.OK, E2EStatus.OK]


@pytest.mark.parametrize("n", [40, 1])  # 1: n-3..n wraps through 0 (254, 255, 0, 1)
def test_old_frames_in_any_order_after_silence_accept_nothing(n: int) -> None:
    # exhaustive over short replays: after n is accepted and the stream falls silent, no sequence of up
    # to 4 frames from n-3..n (in any order, repeats allowed) accepts anything, so no repeat executes,
    # except one: 4 consecutive old frames in order (resync_backward + 1, ending with a repeat) get one
    # repeat through, the stated residual (a restarted sender looks exactly like that). A repeated
    # frame does not extend a run (each frame of it is 1..max_delta after the one before), so e.g.
    # [n-1, n-1, n-1, n] accepts nothing.
    olds = [(n + d) & 0xFF for d in (-3, -2, -1, 0)]
    for length in (1, 2, 3, 4):
        for seq in itertools.product(olds, repeat=length):
            chk = _accept_then_silence(n)
            got = [chk.check(c, 1.5 + 0.001 * i).accepted for i, c in enumerate(seq)]
            expected = [False, False, False, True] if list(seq) == olds else [False] * length
            assert got == expected, seq


def test_restarted_cyclic_sender_recovers_after_age() -> None:
    chk = SequenceChecker(max_delta=3, max_age_s=0.1)
    t = 0.0
    for c in range(100, 120):
        chk.check(c, t)
        t += 0.02
    # restart: counter back to 0 while the period stays 20 ms
    statuses = []
    for c in range(20):
        statuses.append(chk.check(c, t))
        t += 0.02
    accepted_from = next(i for i, s in enumerate(statuses) if s.accepted)
    assert all(s is E2EStatus.WRONGSEQUENCE for s in statuses[:accepted_from - 1])
    assert statuses[accepted_from - 1] is E2EStatus.STALE
    assert all(s.accepted for s in statuses[accepted_from:])
    assert accepted_from * 0.02 <= 0.1 + 0.04  # within the age deadline plus two periods


def test_event_frames_resync_after_consecutive_frames() -> None:
    chk = SequenceChecker(max_delta=3, max_age_s=None, resync_after=2)
    chk.check(200, 0.0)
    chk.check(201, 5.0)  # events: long silences are normal
    assert chk.check(202, 60.0) is E2EStatus.OK
    # the sender restarted: 0, 1 -> the second adopts the new sequence
    assert chk.check(0, 61.0) is E2EStatus.WRONGSEQUENCE
    assert chk.check(1, 61.1).accepted
    assert chk.check(2, 61.2) is E2EStatus.OK
    # a single old frame in between is rejected and does not start a resync with a fresh one
    assert chk.check(150, 62.0) is E2EStatus.WRONGSEQUENCE
    assert chk.check(3, 62.1) is E2EStatus.OK
    assert chk.check(151, 62.2) is E2EStatus.WRONGSEQUENCE


def test_checker_rejects_bad_parameters() -> None:
    kwargs: dict[str, Any]
    for kwargs in ({"max_delta": 0}, {"max_delta": 16}, {"max_age_s": 0.0}, {"max_age_s": -1.0},
                   {"resync_after": 1}, {"resync_after": 0}, {"period_s": 0.0}, {"period_s": -0.02},
                   {"resync_backward": 1}, {"resync_backward": 0}):
        with pytest.raises(ValueError, match="SequenceChecker"):
            SequenceChecker(**kwargs)


def test_checker_accepts_the_edges_of_its_parameter_ranges() -> None:
    # the documented ranges: max_delta 1..15, max_age_s and period_s > 0 (or None), resync_after >= 2,
    # resync_backward >= 2
    for kwargs in ({"max_delta": 1}, {"max_delta": 15}, {"max_age_s": 0.001}, {"max_age_s": None},
                   {"resync_after": 2}, {"period_s": 0.001}, {"period_s": None}, {"resync_backward": 2}):
        SequenceChecker(**kwargs)


@pytest.mark.parametrize("length", [*range(1, 9), 12, 16, 20, 24, 32, 48, 64, 65, 80])
def test_profile2_crc_of_every_frame_length_is_crccheck_autosar_over_the_payload_and_data_id(length: int) -> None:
    """The unrolled table loop of each length (and the loop beyond 64 bytes) against crccheck's CRC-8 AUTOSAR
    over payload[1:] + the data ID."""
    for seed in range(25):
        payload = bytes((seed * 37 + i * 101 + length) & 0xFF for i in range(length))
        data_id = (seed * 53) & 0xFF
        want = crccheck.crc.Crc8Autosar.calc(payload[1:] + bytes([data_id]))
        assert profile2_crc(payload, data_id) == want
        assert profile2_crc(bytearray(payload), data_id) == want
