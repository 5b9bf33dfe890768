"""Authenticated commands in the spirit of AUTOSAR SecOC: freshness values and truncated AES-CMAC.

The authenticator of a protected frame is AES-CMAC (RFC 4493, NIST SP 800-38B; the ``cryptography``
package) keyed with the receiving node's 128-bit key, over

    data ID (2 bytes, big endian: the frame's 11-bit CAN id) || payload (the frame's bytes as sent,
    E2E CRC and counter included) || full freshness value (8 bytes, big endian)

truncated to its leftmost ``mac_bits`` (SecOC truncates from the most significant end). The functions
take the payload bytes, so the same code serves a classic frame whose MAC travels in a companion frame
(:data:`CLASSIC`) and a CAN FD frame that carries ``Freshness`` and ``MAC`` signals itself.

Freshness value (FV), 64 bits, kept in full by both ends and never sent in full::

    epoch (bits 63..32) | sender slot (bits 31..28) | message counter (bits 27..0)

- the **epoch** is provisioned by the rig at start-up, like the keys (a trip counter: it must never repeat
  for the same keys; the rig takes the wall clock in seconds), so frames of an earlier run, replayed
  onto a new one, carry an older FV whatever their truncated bits say;
- the **sender slot** (0 = the host, 1 = the console) gives each legitimate key holder its own counter,
  so the console can send a command beside a running host without either one's frames looking stale;
- the **message counter** advances by one per authenticated frame to that node (all its command frames
  share it: a per-node counter, not per id).

On the wire only the slot and the low ``fv_bits`` of the counter travel (truncated freshness). The
receiver rebuilds the full FV from the newest FV it accepted from that slot (AUTOSAR's rule): when the
received bits are greater than the low bits of the newest, the high bits are the newest's, else the high
bits plus one (a wrap); the MAC is checked with that FV, which is therefore always newer than every
accepted one. A repeat or an old frame can never verify (its MAC was computed with an FV the receiver
no longer rebuilds); the receiver tells a replay from a forgery by also trying the older FV the bits would
stand for (a second CMAC, only on failures): ``stale_freshness`` when that one verifies, ``bad_mac`` else.
"""

from __future__ import annotations

import json
import os
import secrets
from collections import Counter, deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

__all__ = [
    "CLASSIC",
    "FD",
    "SENDER_CONSOLE",
    "SENDER_HOST",
    "AuthProfile",
    "AuthReason",
    "KeyFileError",
    "KeyStore",
    "Security",
    "Signer",
    "Verifier",
    "aes_cmac",
    "authenticator",
    "fv_base",
    "mac_input",
    "open_fd",
    "pack_auth",
    "reconstruct",
    "seal_fd",
    "unpack_auth",
]

#: sender slots of the freshness value
SENDER_HOST = 0
SENDER_CONSOLE = 1
#: bits of the message counter in the FV; the slot sits above it, the epoch above bit 31
COUNTER_BITS = 28
KEY_BYTES = 16


class KeyFileError(ValueError):
    """A key file that cannot be used (the message names the file and the entry)."""


def aes_cmac(key: bytes, data: bytes) -> bytes:
    """AES-CMAC (RFC 4493) of ``data`` under the 16-byte ``key``: 16 bytes."""
    c = CMAC(algorithms.AES(key))
    c.update(data)
    return c.finalize()


def mac_input(data_id: int, payload: bytes | bytearray, freshness: int) -> bytes:
    """What the MAC is computed over: data ID (2 bytes BE) || payload || full freshness (8 bytes BE)."""
    return data_id.to_bytes(2, "big") + bytes(payload) + freshness.to_bytes(8, "big")


def authenticator(key: bytes, data_id: int, payload: bytes | bytearray, freshness: int, mac_bits: int) -> int:
    """The truncated MAC (its leftmost ``mac_bits`` bits, 1..128) as an unsigned integer."""
    if not 1 <= mac_bits <= 128:
        raise ValueError(f"authenticator: mac_bits must be 1..128, got {mac_bits}")
    full = int.from_bytes(aes_cmac(key, mac_input(data_id, payload, freshness)), "big")
    return full >> (128 - mac_bits)


def reconstruct(newest: int, truncated: int, bits: int) -> int:
    """The full FV a receiver checks for ``truncated`` (the low ``bits`` of the counter) given the newest
    FV it accepted: AUTOSAR SecOC's rule (same high part when the low bits moved forward, else + 1)."""
    mask = (1 << bits) - 1
    high = newest & ~mask
    if truncated > newest & mask:
        return high | truncated
    return (high + (1 << bits)) | truncated


def fv_base(epoch: int, slot: int) -> int:
    """The FV before the first frame of ``slot`` in ``epoch`` (counter 0)."""
    if not 0 <= epoch < 1 << 32:
        raise ValueError(f"secoc: epoch must be 0..2^32-1, got {epoch}")
    if not 0 <= slot < 16:
        raise ValueError(f"secoc: sender slot must be 0..15, got {slot}")
    return (epoch << 32) | (slot << COUNTER_BITS)


@dataclass(frozen=True)
class AuthProfile:
    """Where the authenticator travels and how wide it is.

    :param mac_bits: truncated MAC width.
    :param fv_bits: truncated freshness width (low bits of the message counter).
    :param companion: the classic profile: the MAC travels in a companion ``Auth_Fn`` frame (the command
        frames are full), sent right after the command it authenticates.
    """

    mac_bits: int
    fv_bits: int
    companion: bool


#: classic CAN: a companion 8-byte ``Auth_Fn`` frame per command: Cmd 5 bits, Sender 3, Freshness 16, MAC 40
CLASSIC = AuthProfile(mac_bits=40, fv_bits=16, companion=True)
#: CAN FD: the fd profile's command frames reserve a 32-bit ``Freshness`` and a 64-bit ``MAC`` at their end
#: (dbc/generate.py of the fd branch); :func:`seal_fd` / :func:`open_fd` fill and check them
FD = AuthProfile(mac_bits=64, fv_bits=32, companion=False)


# ---------------------------------------------------------------------------------------------- keys
@dataclass(frozen=True)
class KeyStore:
    """Per-node keys (node name "finger1".. -> 16 bytes) and where they came from (never the key itself)."""

    keys: Mapping[str, bytes]
    source: str

    def key(self, node: str) -> bytes:
        try:
            return self.keys[node]
        except KeyError:
            raise KeyFileError(f"{self.source}: no key for {node!r} (keys for {', '.join(sorted(self.keys))})") \
                from None

    def only(self, nodes: Iterable[str]) -> KeyStore:
        """The keys of ``nodes`` only (what one MCU is provisioned with: its own)."""
        return KeyStore({n: self.key(n) for n in nodes}, self.source)

    def __repr__(self) -> str:  # never print a key
        return f"KeyStore({sorted(self.keys)}, source={self.source!r})"

    @classmethod
    def load(cls, path: str | Path) -> KeyStore:
        """A key file: JSON ``{"finger1": "<32 hex digits>", ...}``; a one-line error naming what is wrong."""
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise KeyFileError(f"{p}: cannot read key file: {exc.strerror or exc}") from None
        except json.JSONDecodeError as exc:
            raise KeyFileError(f"{p}: not JSON: line {exc.lineno}: {exc.msg}") from None
        if not isinstance(data, dict) or not data:
            raise KeyFileError(f"{p}: a key file is a JSON object {{\"finger1\": \"<32 hex digits>\", ...}}")
        keys: dict[str, bytes] = {}
        for name, value in data.items():
            if not isinstance(value, str):
                raise KeyFileError(f"{p}: {name}: a key is a string of 32 hex digits")
            try:
                raw = bytes.fromhex(value)
            except ValueError:
                raise KeyFileError(f"{p}: {name}: not hex digits") from None
            if len(raw) != KEY_BYTES:
                raise KeyFileError(f"{p}: {name}: {len(raw)} bytes, an AES-128 key is {KEY_BYTES}")
            keys[str(name)] = raw
        return cls(keys, str(p))

    @staticmethod
    def generate(path: str | Path, fingers: int = 8) -> Path:
        """Write a new key file with random keys for finger1..finger``fingers`` (mode 0600); never overwrites."""
        p = Path(path)
        data = {f"finger{i}": secrets.token_hex(KEY_BYTES) for i in range(1, fingers + 1)}
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            json.dump(data, f, indent=1)
            f.write("\n")
        return p


# ---------------------------------------------------------------------------------------------- sender
#: a node's non-volatile freshness state: ("tx", finger, slot) -> the sender's FV, ("rx", finger, slot) -> the
#: receiver's newest accepted FV
Nvm = dict[tuple[str, int, int], int]


@dataclass
class Security:
    """What the rig provisions a node with: the keys it holds, the epoch, its sender slot, and the node's
    non-volatile freshness state (``nvm``: the rig keeps it across a node's crash and restart, as an MCU keeps
    its freshness in flash; a restarted receiver that forgot it would take a replay of its earlier life)."""

    keys: KeyStore
    epoch: int
    slot: int = SENDER_HOST
    profile: AuthProfile = CLASSIC
    nvm: Nvm = field(default_factory=dict)

    def __repr__(self) -> str:
        return f"Security({self.keys!r}, epoch={self.epoch}, slot={self.slot})"

    def for_sender(self, slot: int) -> Security:
        """The same keys and epoch for another sender slot (its own freshness state)."""
        return Security(self.keys, self.epoch, slot, self.profile, self.nvm)


class Signer:
    """The sender side (host, console): one FV counter and key per finger; the companion frames' bytes.

    :param security: keys (of every finger it commands), epoch, sender slot.
    """

    def __init__(self, security: Security, profile: AuthProfile | None = None) -> None:
        self.security = security
        #: where the authenticator travels (default: the security's; the FD packer's senders pass :data:`FD`)
        self.profile = security.profile if profile is None else profile
        self._keys: dict[int, bytes] = {}
        self._base = fv_base(security.epoch, security.slot)
        #: frames authenticated, by finger
        self.signed: Counter[int] = Counter()

    def _key(self, finger: int) -> bytes:
        key = self._keys.get(finger)
        if key is None:
            key = self._keys[finger] = self.security.keys.key(f"finger{finger}")
        return key

    def freshness(self, finger: int) -> int:
        """The full FV of the last frame authenticated for ``finger`` (the base before the first)."""
        return self.security.nvm.get(("tx", finger, self.security.slot), self._base)

    def _next(self, finger: int) -> int:
        """Advance ``finger``'s FV by one and return it (kept in the sender's non-volatile state)."""
        value = self.freshness(finger) + 1
        if value & ((1 << COUNTER_BITS) - 1) == 0:
            raise OverflowError("secoc: message counter exhausted for this epoch (start a new one)")
        self.security.nvm[("tx", finger, self.security.slot)] = value
        self.signed[finger] += 1
        return value

    def sign(self, finger: int, data_id: int, payload: bytes | bytearray) -> tuple[int, int]:
        """(truncated freshness, truncated MAC) for a frame of ``data_id`` to ``finger``; advances its FV."""
        key = self._key(finger)
        value = self._next(finger)
        mac = authenticator(key, data_id, payload, value, self.profile.mac_bits)
        return value & ((1 << self.profile.fv_bits) - 1), mac

    def seal(self, finger: int, data_id: int, payload: bytearray, fv_byte: int) -> None:
        """FD profile: write this sender's next FV (truncated) and the MAC into the reserved ``Freshness`` /
        ``MAC`` fields of a command frame to ``finger``, in place (:func:`seal_fd`); advances its FV. The
        caller writes the E2E CRC afterwards (it covers the MAC)."""
        seal_fd(payload, key=self._key(finger), data_id=data_id, freshness=self._next(finger), fv_byte=fv_byte,
                profile=self.profile)

    def auth_payload(self, finger: int, cmd: int, data_id: int, payload: bytes | bytearray) -> bytes:
        """The 8 bytes of the classic companion ``Auth_Fn`` frame of one command frame (see :func:`pack_auth`)."""
        fresh, mac = self.sign(finger, data_id, payload)
        return pack_auth(cmd, self.security.slot, fresh, mac)


def pack_auth(cmd: int, slot: int, fresh: int, mac: int) -> bytes:
    """Auth_Fn (little endian, as every signal of gripper.dbc): Cmd bits 0-4, Sender 5-7, Freshness 8-23,
    MAC 24-63."""
    raw = (cmd & 0x1F) | (slot & 0x7) << 5 | (fresh & 0xFFFF) << 8 | (mac & ((1 << 40) - 1)) << 24
    return raw.to_bytes(8, "little")


def unpack_auth(data: bytes | bytearray) -> tuple[int, int, int, int]:
    """(cmd, slot, truncated freshness, truncated MAC) of an Auth_Fn payload (8 bytes)."""
    raw = int.from_bytes(bytes(data), "little")
    return raw & 0x1F, (raw >> 5) & 0x7, (raw >> 8) & 0xFFFF, raw >> 24


# ---------------------------------------------------------------------------------------------- FD hook
def _fd_fields(payload: bytes | bytearray, fv_byte: int, profile: AuthProfile) -> tuple[int, int]:
    fv_len, mac_len = profile.fv_bits // 8, profile.mac_bits // 8
    if fv_byte < 2 or fv_byte + fv_len + mac_len > len(payload):
        raise ValueError(f"secoc: Freshness at byte {fv_byte} + MAC do not fit a {len(payload)}-byte payload")
    return fv_len, mac_len


def seal_fd(payload: bytearray, *, key: bytes, data_id: int, freshness: int, fv_byte: int,
            profile: AuthProfile = FD) -> None:
    """Write the truncated freshness and MAC into the reserved fields of an FD command frame, in place.

    The fields are little endian (as every signal of the DBCs): ``Freshness`` at byte ``fv_byte``, ``MAC``
    right after it. The MAC covers data ID || ``payload[1:fv_byte]`` (the E2E counter and the data, not the
    CRC byte) || full freshness; the E2E CRC is written **after** sealing (``e2e.protect`` with the same
    counter), over everything, MAC included, so a receiver checks the MAC first and E2E after.
    """
    fv_len, mac_len = _fd_fields(payload, fv_byte, profile)
    mac = authenticator(key, data_id, bytes(payload[1:fv_byte]), freshness, profile.mac_bits)
    trunc = freshness & ((1 << profile.fv_bits) - 1)
    payload[fv_byte:fv_byte + fv_len] = trunc.to_bytes(fv_len, "little")
    payload[fv_byte + fv_len:fv_byte + fv_len + mac_len] = mac.to_bytes(mac_len, "little")


def open_fd(payload: bytes | bytearray, *, key: bytes, data_id: int, newest: int, fv_byte: int,
            profile: AuthProfile = FD) -> int | None:
    """The full freshness of an FD command frame sealed by :func:`seal_fd` when its MAC verifies with the
    value the truncated freshness stands for after ``newest`` (SecOC's rule); None otherwise (then nothing of
    the frame may be used: not its E2E counter either)."""
    fv_len, mac_len = _fd_fields(payload, fv_byte, profile)
    trunc = int.from_bytes(bytes(payload[fv_byte:fv_byte + fv_len]), "little")
    mac = int.from_bytes(bytes(payload[fv_byte + fv_len:fv_byte + fv_len + mac_len]), "little")
    fv = reconstruct(newest, trunc, profile.fv_bits)
    if authenticator(key, data_id, bytes(payload[1:fv_byte]), fv, profile.mac_bits) == mac:
        return fv
    return None


# ---------------------------------------------------------------------------------------------- receiver
class AuthReason(Enum):
    """Why the verifier refused an authenticated frame (keys of ``Verifier.rejected``)."""

    BAD_MAC = "secoc_bad_mac"  # no held command of that id verifies: a forgery (or a corrupted frame)
    STALE_FRESHNESS = "secoc_stale_freshness"  # verifies only with an FV older than the newest: a replay
    NO_COMMAND = "secoc_no_command"  # an Auth frame with no held command of its id
    UNKNOWN_CMD = "secoc_unknown_cmd"  # Cmd is not a protected command of this node
    UNKNOWN_SENDER = "secoc_unknown_sender"  # Sender slot no key holder uses
    WRONG_LENGTH = "secoc_wrong_length"  # an Auth frame that is not 8 bytes; FD: a command frame not of its length
    UNAUTHENTICATED = "secoc_unauthenticated"  # a held command no Auth frame verified (dropped)


#: sender slots a verifier accepts
SLOTS = (SENDER_HOST, SENDER_CONSOLE)
#: held command frames per id (an interleaved attacker frame does not push the host's out)
HOLD = 4


@dataclass
class VerifierStats:
    verified: Counter[str] = field(default_factory=Counter)  # by command base name
    rejected: Counter[str] = field(default_factory=Counter)  # by AuthReason value


class Verifier:
    """The MCU side for one finger: holds each protected command frame until the Auth frame that verifies
    it; nothing of a frame reaches the E2E check (so nothing of it can move a counter reference or latch
    E2E_ERRORS) before its MAC verified.

    :param key: this node's key (the only one it holds).
    :param epoch: the FV epoch the rig provisioned.
    :param protected: frame id -> (cmd number, base name) of the command frames that need a MAC.
    """

    def __init__(self, key: bytes, epoch: int, protected: Mapping[int, tuple[int, str]],
                 profile: AuthProfile = CLASSIC, finger: int = 0, nvm: Nvm | None = None) -> None:
        self._key = key
        self.profile = profile
        self.finger = finger
        self.protected = dict(protected)
        self._by_cmd = {cmd: (fid, base) for fid, (cmd, base) in self.protected.items()}
        self._nvm: Nvm = {} if nvm is None else nvm
        self._newest = {slot: self._nvm.get(("rx", finger, slot), fv_base(epoch, slot)) for slot in SLOTS}
        self._held: dict[int, deque[bytes]] = {fid: deque() for fid in self.protected}
        self.stats = VerifierStats()

    def newest(self, slot: int) -> int:
        """The newest FV accepted from ``slot``."""
        return self._newest[slot]

    def hold(self, frame_id: int, data: bytes) -> bool:
        """Keep a protected command frame until its Auth frame; beyond :data:`HOLD` frames of that id the
        oldest is dropped (counted, and True returned)."""
        q = self._held[frame_id]
        q.append(bytes(data))
        if len(q) > HOLD:
            q.popleft()
            self.stats.rejected[AuthReason.UNAUTHENTICATED.value] += 1
            return True
        return False

    def _reject(self, reason: AuthReason) -> AuthReason:
        self.stats.rejected[reason.value] += 1
        return reason

    def verify(self, auth: bytes | bytearray) -> tuple[int, bytes] | AuthReason:
        """Check an Auth frame against the held commands: (frame id, the verified command's bytes) or why not."""
        if len(auth) != 8:
            return self._reject(AuthReason.WRONG_LENGTH)
        cmd, slot, fresh, mac = unpack_auth(auth)
        entry = self._by_cmd.get(cmd)
        if entry is None:
            return self._reject(AuthReason.UNKNOWN_CMD)
        if slot not in self._newest:
            return self._reject(AuthReason.UNKNOWN_SENDER)
        fid, base = entry
        held = self._held[fid]
        if not held:
            return self._reject(AuthReason.NO_COMMAND)
        bits, mac_bits = self.profile.fv_bits, self.profile.mac_bits
        newest = self._newest[slot]
        fv = reconstruct(newest, fresh, bits)
        for i in range(len(held) - 1, -1, -1):
            payload = held[i]
            if authenticator(self._key, fid, payload, fv, mac_bits) == mac:
                del held[i]
                self._newest[slot] = self._nvm[("rx", self.finger, slot)] = fv
                self.stats.verified[base] += 1
                return fid, payload
        # a replay? the same bits as an FV not newer than the newest (only tried on a failure)
        old = fv - (1 << bits)
        if old >= 0 and any(authenticator(self._key, fid, p, old, mac_bits) == mac for p in held):
            return self._reject(AuthReason.STALE_FRESHNESS)
        return self._reject(AuthReason.BAD_MAC)

    def open(self, frame_id: int, data: bytes | bytearray, length: int, fv_byte: int) -> bool | AuthReason:
        """FD profile: check the in-frame ``Freshness`` and ``MAC`` of a protected command frame (before any
        E2E check): True when it verifies (the newest FV of its sender slot then moves to it), else why not.

        The 32 bits of freshness on the wire are the FV's low half, ``slot (4) | counter (28)``: the sender
        slot travels in them and the receiver rebuilds the FV from that slot's newest (:func:`reconstruct`).
        On a failure, the value the same bits stood for one wrap earlier (the previous epoch's half, i.e. the
        FV the frame had when it was sent in this epoch) is tried too: a replay is ``stale_freshness``.
        """
        entry = self.protected.get(frame_id)
        if entry is None:
            return self._reject(AuthReason.UNKNOWN_CMD)
        if len(data) != length:
            return self._reject(AuthReason.WRONG_LENGTH)
        bits, mac_bits = self.profile.fv_bits, self.profile.mac_bits
        fv_len = bits // 8
        trunc = int.from_bytes(bytes(data[fv_byte:fv_byte + fv_len]), "little")
        slot = trunc >> COUNTER_BITS if bits > COUNTER_BITS else SENDER_HOST
        if slot not in self._newest:
            return self._reject(AuthReason.UNKNOWN_SENDER)
        newest = self._newest[slot]
        fv = open_fd(data, key=self._key, data_id=frame_id, newest=newest, fv_byte=fv_byte, profile=self.profile)
        if fv is not None:
            self._newest[slot] = self._nvm[("rx", self.finger, slot)] = fv
            self.stats.verified[entry[1]] += 1
            return True
        old = reconstruct(newest, trunc, bits) - (1 << bits)
        mac = int.from_bytes(bytes(data[fv_byte + fv_len:fv_byte + fv_len + mac_bits // 8]), "little")
        if old >= 0 and authenticator(self._key, frame_id, bytes(data[1:fv_byte]), old, mac_bits) == mac:
            return self._reject(AuthReason.STALE_FRESHNESS)
        return self._reject(AuthReason.BAD_MAC)


def main(argv: list[str] | None = None) -> int:
    """``python -m cangrip.dbc.secoc FILE [--fingers N]``: write a new key file (random keys, mode 0600)."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m cangrip.dbc.secoc",
                                 description="write a new key file of random per-finger AES-128 keys (mode 0600)")
    ap.add_argument("file", help="the key file to create (never overwritten)")
    ap.add_argument("--fingers", type=int, default=8, help="keys for finger1..fingerN (default 8)")
    a = ap.parse_args(argv)
    if not 1 <= a.fingers <= 8:
        print(f"{ap.prog}: --fingers must be 1..8, got {a.fingers}", file=sys.stderr)
        return 2
    try:
        path = KeyStore.generate(a.file, a.fingers)
    except OSError as exc:
        print(f"{ap.prog}: {a.file}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({a.fingers} keys; keep it out of the repository)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
