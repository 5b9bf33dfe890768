"""E2E edges that mutation testing (tools/mutate.py) showed unpinned: every expectation is read off the rules
in dbc/e2e.py's docstring or computed by crccheck, never taken from the checker itself.

Times are binary fractions (0.25, 0.5, 1.25 ...) wherever a comparison is at its boundary, so that the
float arithmetic is exact and ``elapsed == deadline`` really is equal.
"""

from __future__ import annotations

import crccheck.crc

from cangrip.dbc.e2e import E2EStatus, SequenceChecker, crc_ok, profile2_crc

IDS = list(range(100, 116))
ST, OK, LOST, REP, WRONG = (E2EStatus.STALE, E2EStatus.OK, E2EStatus.OKSOMELOST, E2EStatus.REPEATED,
                            E2EStatus.WRONGSEQUENCE)


def _live(n: int, t_end: float = 1.0, max_delta: int = 3, period: float = 0.02) -> SequenceChecker:
    """A live stream whose last accepted frame is counter ``n`` at ``t_end``; then silence (age 0.1 s)."""
    chk = SequenceChecker(max_delta=max_delta, max_age_s=0.1, period_s=period)
    for i, c in enumerate(range(n - 10, n + 1)):
        assert chk.check(c & 0xFF, t_end - (10 - i) * period).accepted
    return chk


# ---------------------------------------------------------------------------------------------- CRC
def test_crc_ok_on_the_shortest_frame_and_shorter_payloads() -> None:
    # 2 bytes (CRC + counter) is the shortest E2E frame; its CRC covers the counter and the data ID only
    for counter in (0x00, 0x07, 0x3C):
        crc = crccheck.crc.Crc8Autosar.calc(bytes([counter, IDS[counter & 0x0F]]))
        assert profile2_crc(bytes([0, counter]), IDS[counter & 0x0F]) == crc
        assert crc_ok(bytes([crc, counter]), IDS)
        assert not crc_ok(bytes([crc ^ 0x01, counter]), IDS)
    assert not crc_ok(b"", IDS)
    assert not crc_ok(b"\xdb", IDS)  # one byte: no counter, never a valid frame (and no IndexError)


# ---------------------------------------------------------------------------------------------- defaults
def test_default_checker_is_max_delta_3_no_age_resync_after_2() -> None:
    # SequenceChecker() = max_delta 3, no age deadline (event frames), resync_after 2
    chk = SequenceChecker()
    assert chk.reference is None and chk.newest is None and chk.lost == 0  # before the first frame
    assert chk.check(10, 0.0) is E2EStatus.INITIAL
    assert chk.check(13, 500.0) is LOST  # 2 lost, after any silence (no deadline)
    assert chk.lost == 2
    assert chk.check(17, 500.1) is WRONG  # 3 lost > max_delta - 1
    assert chk.check(18, 500.2) is LOST  # the second in-sequence frame of the new sequence adopts it
    assert chk.reference == 18 and chk.newest == 18


def test_first_frame_starts_the_age_clock() -> None:
    # the age is measured from the first (INITIAL) frame's time, not from 0: a stream that starts at
    # t = 10 s is fresh 20 ms later
    chk = SequenceChecker(max_delta=3, max_age_s=0.1)
    assert chk.check(5, 10.0) is E2EStatus.INITIAL
    assert chk.check(6, 10.02) is OK


# ---------------------------------------------------------------------------------------------- age
def test_age_deadline_boundary_equal_is_fresh() -> None:
    # STALE only when now - t_ref > max_age_s: exactly the deadline is still in time
    chk = SequenceChecker(max_delta=3, max_age_s=0.25)
    chk.check(0, 1.0)
    assert chk.check(1, 1.25) is OK  # elapsed 0.25 == max_age_s
    assert chk.check(2, 1.5 + 2.0 ** -20) is ST  # elapsed just over


def test_a_repeat_after_a_silence_does_not_refresh_the_age() -> None:
    # a repeat of the newest accepted frame after a silence is "not ahead": it neither moves the
    # reference nor its time, so the stream is still silent and the next fresh frame only re-synchronises
    n = 60
    chk = _live(n)
    assert chk.check(n, 1.5) is ST
    assert chk.check(n + 1, 1.502) is ST  # ahead of the newest: the forward re-synchronisation
    assert chk.check(n + 2, 1.504) is OK


def test_forward_resync_is_against_the_newest_accepted_not_the_reference() -> None:
    # n accepted; silence; n+5 (STALE) moves the reference forward but was never accepted; silence again;
    # n+3 is ahead of the newest ACCEPTED frame (n), so it re-synchronises forward too, and n+4 is OK
    n = 30
    chk = _live(n)
    assert chk.check(n + 5, 2.0) is ST
    assert chk.newest == n
    assert chk.check(n + 3, 3.0) is ST
    assert chk.check(n + 4, 3.02) is OK


def test_ahead_means_1_to_127_steps_after_the_newest() -> None:
    # "ahead of it (1 <= (counter - newest) mod 256 < 128)": 127 steps re-synchronise forward at once;
    # 128 steps count as older (a run of resync_backward = 3 in-sequence frames is needed)
    for n in (20, 200):
        chk = _live(n)
        assert chk.check((n + 127) & 0xFF, 1.5) is ST
        assert chk.check((n + 128) & 0xFF, 1.52) is OK
        chk = _live(n)
        assert chk.check((n + 128) & 0xFF, 1.5) is ST
        assert chk.check((n + 129) & 0xFF, 1.502) is ST  # still silent: the first frame moved nothing
        assert chk.check((n + 130) & 0xFF, 1.504) is ST  # the third of the run: backward re-sync
        assert chk.check((n + 131) & 0xFF, 1.506) is OK


def test_backward_run_steps_up_to_max_delta_and_counts_from_its_first_frame() -> None:
    # each frame of the run is 1..max_delta after the one before: steps of exactly max_delta (3) extend it
    n = 100
    chk = _live(n)
    assert [chk.check(c, 1.5 + 0.002 * i) for i, c in enumerate((50, 53, 56, 59))] == [ST, ST, ST, LOST]
    assert chk.lost == 2 and chk.newest == 59
    # a step of 4 restarts it; a run of unrelated counters (50, 51, 52 are not near newest 100) works too
    chk = _live(n)
    assert [chk.check(c, 1.5 + 0.002 * i) for i, c in enumerate((50, 54, 55, 56, 57))] == [ST, ST, ST, ST, OK]


def test_forward_resync_ends_a_backward_run() -> None:
    # n accepted; silence; n-2, n-1 (a run of 2), n+1 (ahead: forward re-sync, never accepted); silence;
    # n: "consecutive" frames means none in between, so n starts a new run (1) and n+1 after it is
    # only the forward re-synchronisation again
    n = 77
    chk = _live(n)
    assert [chk.check(c, 1.5 + 0.001 * i) for i, c in enumerate((n - 2, n - 1, n + 1))] == [ST, ST, ST]
    assert chk.check(n, 2.0) is ST
    assert chk.check(n + 1, 2.001) is ST
    assert chk.check(n + 2, 2.003) is OK


# ---------------------------------------------------------------------------------------------- burst loss
def test_burst_loss_bound_is_elapsed_over_period_plus_1_5() -> None:
    # delta <= elapsed / period + 1.5, measured from the reference's time: period 0.5 s, reference at
    # t = 1, elapsed 1.25 s: the bound is exactly 4.0 -> 4 accepted (3 lost), 5 rejected
    for delta, status in ((4, LOST), (5, WRONG)):
        chk = SequenceChecker(max_delta=3, max_age_s=None, period_s=0.5)
        chk.check(200, 1.0)
        assert chk.check((200 + delta) & 0xFF, 2.25) is status, delta


def test_burst_loss_only_below_128_steps() -> None:
    # "any delta below 128 that the elapsed time explains": 127 after 1000 periods is a burst loss,
    # 128 is not (half the counter range: it could as well be an old frame)
    chk = SequenceChecker(max_delta=3, max_age_s=None, period_s=0.01)
    chk.check(0, 0.0)
    assert chk.check(127, 10.0) is LOST
    assert chk.lost == 126
    chk = SequenceChecker(max_delta=3, max_age_s=None, period_s=0.01)
    chk.check(0, 0.0)
    assert chk.check(128, 10.0) is WRONG


def test_event_resync_moves_the_reference_time() -> None:
    # a cyclic frame without an age deadline (max_age_s None) re-synchronised by resync_after frames:
    # the burst-loss bound then counts from the re-synchronising frame's time (t = 0.5), not the first's
    chk = SequenceChecker(max_delta=3, max_age_s=None, period_s=0.25)
    chk.check(0, 0.0)
    assert chk.check(100, 0.25) is WRONG
    assert chk.check(101, 0.5) is LOST
    # 0.5 s after the re-sync = 2 periods: bound 3.5 < 5
    assert chk.check(106, 1.0) is WRONG
    assert chk.check(102, 1.0) is OK
