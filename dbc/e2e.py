"""E2E protection, AUTOSAR profile-2 style: CRC-8H2F, an alive counter, data IDs, the receive-side check.

Frame layout (every E2E-protected frame of gripper.dbc): byte 0 = CRC, byte 1 = ``Counter``. The CRC is
CRC-8H2F (polynomial 0x2F, init 0xFF, final xor 0xFF; ``crc8h2f(b"123456789") == 0xDF``) over bytes
1..n-1 followed by one data-ID byte that is never sent: ``data_ids[Counter & 0x0F]``, a 16-entry list
per frame id (the DBC's ``E2EDataIDs`` attribute, written by ``dbc/generate.py``). Because the data ID
for a given counter differs between any two E2E frame ids, a frame put on another frame id (masquerade)
always fails its CRC (the difference is one byte, a burst of at most 8 bits, which a CRC-8 always
detects). A bit flip in the counter's low nibble also changes the data ID, i.e. adds an error byte at
the end of the CRC input; the generator picks the 16 IDs of each frame so that no 1- or 2-bit error is
hidden that way (with arbitrary IDs 92 of the 156,736 such flips of our frames pass the CRC).

Deviation from profile 2, on purpose: the counter is 8 bits (the whole byte 1), not 4. Profile 2 uses
only the low nibble, which aliases every 16 frames: a frame delayed by 15 or 16 frames looks fresh.
With 8 bits, a frame delayed by 2..(256 - max_delta) frames in a live stream is a WRONGSEQUENCE. The
low nibble still indexes the data-ID list exactly as profile 2 does.

Receive check (:class:`SequenceChecker`, one per frame id):

- first frame: INITIAL (accepted, becomes the reference);
- ``now - t_ref > max_age_s`` (the stream was silent for longer than the age deadline): STALE, rejected;
  the counter relation to an old reference means nothing after a silence (a held-back frame arriving
  late looks fresh). CAN carries no sender timestamp: ``now`` is the receiver's clock (by default the
  frame's receive timestamp). What the STALE frame does to the reference depends on its counter
  against the *newest accepted* one (``newest``):

  - ahead of it (``1 <= (counter - newest) mod 256 < 128``): it re-synchronises the reference forward
    (a frame never accepted before); the next in-sequence frame is accepted;
  - not ahead (a repeat of the newest, or older: a frame the bus held back, or a sender that restarted
    from 0): the reference is **not** moved backwards. Only a run of ``resync_backward`` (default 3)
    consecutive in-sequence such frames (each 1..max_delta after the one before; the run may begin
    with WRONGSEQUENCE frames before the silence) re-synchronises it, on its last frame (still
    rejected); the next in-sequence frame is accepted. So one or two late frames (n-1, n-2) after a
    silence never make a repeat of n acceptable; a replay needs ``resync_backward + 1`` consecutive
    old frames in order to get one repeat through.

- delta = (counter - reference) mod 256: 0 -> REPEATED (rejected, never executed twice); 1 -> OK;
  2..max_delta -> OKSOMELOST (accepted, ``delta - 1`` frames lost); for a cyclic frame (``period_s``
  known) also any delta below 128 that the elapsed time explains, ``delta <= elapsed / period + 1.5``
  (a burst loss: the counter advanced no faster than the sender's clock, so the frame is not an old
  one); otherwise WRONGSEQUENCE (rejected, the reference is kept, so a stale frame in a live stream
  costs no fresh frame);
- a sender that restarted (counter back to 0) is re-synchronised once its old stream has been silent
  for ``max_age_s``: at once when its counter is ahead of the newest accepted one, else by the
  backward run above (``resync_backward`` consecutive frames, counted from its first frame); for
  event-driven frames (no age deadline), after ``resync_after`` consecutive in-sequence frames that
  all disagree with the reference.

Only accepted frames (and a STALE re-synchronisation) move the reference and its time, so invalid or
unrelated traffic never makes a dead stream look alive.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from enum import Enum

#: CRC-8H2F (AUTOSAR "CRC8H2F"): polynomial 0x2F, reflected: no, init 0xFF, xor-out 0xFF
CRC8H2F_POLY = 0x2F


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8H2F_TABLE: tuple[int, ...] = _make_table(CRC8H2F_POLY)


def crc8h2f(data: bytes | bytearray | memoryview, start: int = 0xFF, *, final_xor: bool = True) -> int:
    """CRC-8H2F of ``data``. ``start`` is the register's start value (chain with ``final_xor=False``)."""
    table = CRC8H2F_TABLE
    crc = start
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF if final_xor else crc


def _profile2_crc_loop(payload: bytes | bytearray, data_id: int) -> int:
    table = CRC8H2F_TABLE
    crc = 0xFF
    for i in range(1, len(payload)):
        crc = table[crc ^ payload[i]]
    return table[crc ^ data_id] ^ 0xFF


def _unrolled(n: int) -> Callable[[bytes | bytearray, int], int]:
    """The table loop of an ``n``-byte payload written out: ``t[... t[t[0xFF ^ p[1]] ^ p[2]] ... ^ id] ^ 0xFF``."""
    expr = "0xFF"
    for i in range(1, n):
        expr = f"t[{expr} ^ p[{i}]]"
    ns: dict[str, object] = {"t": CRC8H2F_TABLE}
    exec(f"def crc(p, data_id):\n    return t[{expr} ^ data_id] ^ 0xFF\n", ns)  # the table loop, unrolled
    return ns["crc"]  # type: ignore[return-value]


#: payload length -> the table loop unrolled (classic frames, and FD frames up to 64 bytes)
_CRC_BY_LENGTH: dict[int, Callable[[bytes | bytearray, int], int]] = {n: _unrolled(n) for n in range(1, 9)}


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """The CRC byte of an E2E frame: CRC-8H2F over ``payload[1:]`` then the (unsent) data-ID byte."""
    fn = _CRC_BY_LENGTH.get(len(payload))
    if fn is None:
        if len(payload) > 64:
            return _profile2_crc_loop(payload, data_id)
        fn = _CRC_BY_LENGTH[len(payload)] = _unrolled(len(payload))
    return fn(payload, data_id)


def protect(payload: bytearray, counter: int, data_ids: Sequence[int]) -> None:
    """Write ``counter`` (0..255) into byte 1 and the CRC into byte 0 of ``payload``, in place."""
    payload[1] = counter
    payload[0] = profile2_crc(payload, data_ids[counter & 0x0F])


def crc_ok(payload: bytes | bytearray, data_ids: Sequence[int]) -> bool:
    """True when byte 0 is the right CRC for this frame id's data IDs (payload of at least 2 bytes)."""
    return len(payload) >= 2 and payload[0] == profile2_crc(payload, data_ids[payload[1] & 0x0F])


class E2EStatus(Enum):
    """Result of the receive-side check of one frame (AUTOSAR names, plus STALE for the age deadline)."""

    INITIAL = "initial"  # first frame seen: accepted, becomes the reference
    OK = "ok"  # counter advanced by 1
    OKSOMELOST = "oksomelost"  # counter advanced by 2..max_delta: accepted, some frames lost
    REPEATED = "repeated"  # same counter as the reference: rejected
    WRONGSEQUENCE = "wrongsequence"  # counter jumped back or too far: rejected
    WRONGCRC = "wrongcrc"  # CRC mismatch (corruption or a frame on the wrong id): rejected
    STALE = "stale"  # arrived after more than max_age_s of silence: rejected, re-synchronises

    @property
    def accepted(self) -> bool:
        """Whether a frame with this status may be used."""
        return self in _ACCEPTED


_ACCEPTED = frozenset({E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OKSOMELOST})


class SequenceChecker:
    """Counter and age check of one E2E frame id (the CRC is checked before, by :func:`crc_ok`).

    :param max_delta: largest accepted counter increment (1 = no frame may be lost), 1..15.
    :param max_age_s: age deadline in seconds (receiver clock) since the last accepted frame, None = off
        (event-driven frames, whose silence is normal).
    :param resync_after: consecutive in-sequence frames that disagree with the reference after which the
        checker adopts their sequence (only used when ``max_age_s`` is None), >= 2.
    :param period_s: the sender's cycle time in seconds (None for event frames): lets a burst loss longer
        than ``max_delta`` frames be accepted when the elapsed time explains the counter step.
    :param resync_backward: with an age deadline: consecutive in-sequence frames, none of them ahead of
        the newest accepted counter, that re-synchronise a silent stream backwards (a restarted sender),
        >= 2; the last of them is rejected too and the next in-sequence frame is the first accepted.
    """

    __slots__ = ("_newest", "_pending", "_pending_run", "_ref", "_t_ref", "lost", "max_age_s", "max_delta",
                 "period_s", "resync_after", "resync_backward")

    def __init__(self, max_delta: int = 3, max_age_s: float | None = None, resync_after: int = 2,
                 period_s: float | None = None, resync_backward: int = 3) -> None:
        if not 1 <= max_delta <= 15:
            raise ValueError(f"SequenceChecker: max_delta must be 1..15, got {max_delta}")
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f"SequenceChecker: max_age_s must be > 0 or None, got {max_age_s}")
        if resync_after < 2:
            raise ValueError(f"SequenceChecker: resync_after must be >= 2, got {resync_after}")
        if period_s is not None and not period_s > 0:
            raise ValueError(f"SequenceChecker: period_s must be > 0 or None, got {period_s}")
        if resync_backward < 2:
            raise ValueError(f"SequenceChecker: resync_backward must be >= 2, got {resync_backward}")
        self.period_s = period_s
        self.max_delta = max_delta
        self.max_age_s = max_age_s
        self.resync_after = resync_after
        self.resync_backward = resync_backward
        self._ref: int | None = None
        self._t_ref = 0.0
        self._newest: int | None = None  # counter of the newest accepted (or backward-adopted) frame
        self._pending: int | None = None
        self._pending_run = 0
        #: frames lost according to the counter (sum of delta - 1 over accepted frames)
        self.lost = 0

    @property
    def reference(self) -> int | None:
        """Counter of the last accepted (or re-synchronising) frame, None before the first."""
        return self._ref

    @property
    def newest(self) -> int | None:
        """Counter of the newest accepted frame (or of a backward re-synchronisation), None before the first."""
        return self._newest

    def _run(self, counter: int) -> int:
        """Extend (or restart) the run of consecutive in-sequence rejected frames with ``counter``."""
        pending = self._pending
        if pending is not None and 1 <= ((counter - pending) & 0xFF) <= self.max_delta:
            self._pending_run += 1
        else:
            self._pending_run = 1
        self._pending = counter
        return self._pending_run

    def check(self, counter: int, now: float) -> E2EStatus:
        """Classify a frame whose CRC is right; ``counter`` 0..255, ``now`` receiver time in seconds."""
        ref = self._ref
        if ref is None:
            self._ref = self._newest = counter
            self._t_ref = now
            return E2EStatus.INITIAL
        if self.max_age_s is not None and now - self._t_ref > self.max_age_s:
            newest = ref if self._newest is None else self._newest
            if 1 <= ((counter - newest) & 0xFF) < 128:  # ahead of every accepted frame: re-sync forward
                self._ref, self._t_ref = counter, now
                self._pending = None
                self._pending_run = 0
            elif self._run(counter) >= self.resync_backward:  # a restarted sender, shown by a run
                self._ref = self._newest = counter
                self._t_ref = now
                self._pending = None
                self._pending_run = 0
            # else: a repeat or an older frame after a silence never moves the reference backwards
            return E2EStatus.STALE
        delta = (counter - ref) & 0xFF
        if delta == 0:
            return E2EStatus.REPEATED
        if delta <= self.max_delta or (self.period_s is not None and delta < 128
                                       and delta <= (now - self._t_ref) / self.period_s + 1.5):
            self._ref = self._newest = counter
            self._t_ref = now
            self._pending = None
            self._pending_run = 0
            self.lost += delta - 1
            return E2EStatus.OK if delta == 1 else E2EStatus.OKSOMELOST
        run = self._run(counter)
        if self.max_age_s is None and run >= self.resync_after:
            self._ref = self._newest = counter
            self._t_ref = now
            self._pending = None
            self._pending_run = 0
            return E2EStatus.OKSOMELOST
        return E2EStatus.WRONGSEQUENCE
