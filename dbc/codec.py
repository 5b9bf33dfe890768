"""The fixed-point codec of gripper.dbc: SI values <-> can.Message, with E2E, validation and rejection counts.

The DBC is read once through cantools; at load every message becomes a small precomputed table (bit
position, mask, sign, scale, raw bounds, "no value" raw, enum values), so encode and decode are a few
integer operations per signal. Encode rounds to nearest and saturates at the DBC's [min|max] (never
wraps, never truncates: cantools issue #635); decode never raises: a frame is :class:`Accepted` or
:class:`Rejected` with a :class:`RejectReason`.

Values are SI floats for scaled signals and ints for enums, bitfields and plain integers; ``None`` is
"no value" (the raw the DBC's VAL_ table names ``NoValue``, e.g. ``TipTarget.Phi`` or an invalid
encoder reading). The E2E fields ``CRC`` and ``Counter`` are filled by the encoder and checked by the
receiver; they are not in ``values`` (``Accepted.counter`` holds the counter).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import math
import os
import pickle
import struct
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import cast

import can
import cantools

from cangrip.dbc.e2e import E2EStatus, SequenceChecker, crc_ok, protect
from cangrip.dbc.errors import DbcError, EncodeError, UnknownMessageError

#: the committed DBC, the single source of truth for every frame
DEFAULT_DBC = Path(__file__).with_name("gripper.dbc")
#: the split layout (scenario ``bus.layout: split``, classic): the messages on the plant I/O bus; every other
#: message is on the control bus, SYNC on both. TipForce is on the control bus: the I/O bus alone would carry
#: SYNC + 8 x (ActuatorTorque, Encoders, TipForce) = 73 % of 1 Mbit/s at 250 Hz, past the 60 % limit; so
#: both buses stay within it (docs/buses.md)
SPLIT_IO_BUS = frozenset({"SYNC", "Encoders", "ActuatorTorque"})
#: the CAN FD profile, generated from the same tables (dbc/generate.py)
FD_DBC = Path(__file__).with_name("gripper_fd.dbc")
NO_VALUE = "NoValue"
E2E_FIELDS = ("CRC", "Counter")
#: the SecOC fields an FD command frame reserves (filled by the authentication layer, 0 until then): not in
#: ``MessageInfo.signals``, never given to or returned by the codec
SECOC_FIELDS = ("Freshness", "MAC")
#: an age deadline never shorter than this, seconds (scheduling jitter of a loaded machine)
MIN_AUTO_AGE_S = 0.1


# ---------------------------------------------------------------------------------------------- enums
# the value tables' enums are generated into cangrip.dbc.enums from dbc/generate.py's tables


class RejectReason(Enum):
    """Why a received frame was not accepted (the keys of ``Receiver.rejected``)."""

    UNKNOWN_ID = "unknown_id"  # no message with this 11-bit id in the DBC
    NOT_ACCEPTED = "not_accepted"  # a known message this receiver does not listen to
    REMOTE_FRAME = "remote_frame"
    ERROR_FRAME = "error_frame"
    WRONG_FRAME_TYPE = "wrong_frame_type"  # extended id or CAN FD where the DBC says classic 11-bit
    WRONG_LENGTH = "wrong_length"  # data length differs from the DBC's (shorter or longer)
    OUT_OF_RANGE = "out_of_range"  # a value outside its signal's [min|max] or an undefined bit set
    INVALID_ENUM = "invalid_enum"  # an enum raw that is not in its VAL_ table
    NON_FINITE = "non_finite"  # a float32 signal that is NaN or infinite
    E2E_CRC = "e2e_crc"
    E2E_REPEATED = "e2e_repeated"
    E2E_WRONG_SEQUENCE = "e2e_wrong_sequence"
    E2E_STALE = "e2e_stale"
    MALFORMED = "malformed"  # not a usable can.Message at all


_OK, _OKSOMELOST, _INITIAL = E2EStatus.OK, E2EStatus.OKSOMELOST, E2EStatus.INITIAL  # E2EStatus.accepted
_E2E_REASON = {E2EStatus.REPEATED: RejectReason.E2E_REPEATED,
               E2EStatus.WRONGSEQUENCE: RejectReason.E2E_WRONG_SEQUENCE,
               E2EStatus.STALE: RejectReason.E2E_STALE, E2EStatus.WRONGCRC: RejectReason.E2E_CRC}


_new = object.__new__
_Message = can.Message


def new_message(timestamp: float, arbitration_id: int, is_extended_id: bool, is_remote_frame: bool,
                is_error_frame: bool, channel: can.typechecking.Channel | None, dlc: int, data: bytearray,
                is_fd: bool, is_rx: bool, bitrate_switch: bool, error_state_indicator: bool) -> can.Message:
    """The ``can.Message`` that ``can.Message(timestamp=..., ..., dlc=dlc, data=data)`` (``check=False``)
    makes from a ``bytearray`` ``data`` (``bytearray()`` for a remote frame) and an int ``dlc``, with its
    slots set directly: a quarter of the constructor's time (its keyword parsing), for the frames the
    project builds itself on every send (the channel's copies, the encoders' frames)."""
    m = _new(_Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = is_remote_frame
    m.is_error_frame = is_error_frame
    m.channel = channel
    m.is_fd = is_fd
    m.is_rx = is_rx
    m.bitrate_switch = bitrate_switch
    m.error_state_indicator = error_state_indicator
    m.data = data
    m.dlc = dlc
    return m


# ---------------------------------------------------------------------------------------------- results
@dataclass(slots=True)
class Accepted:
    """A frame that passed every check; ``values`` are SI (ints for enums/bitfields, None = no value)."""

    name: str  # full DBC name, e.g. "TipTarget_F2"
    base: str  # name without the finger suffix, e.g. "TipTarget"
    finger: int | None  # 1..8, None for system (node 0) messages
    values: dict[str, float | None]
    timestamp: float  # the frame's timestamp, seconds
    arbitration_id: int
    counter: int | None = None  # E2E alive counter (0..255), None for unprotected frames
    lost: int = 0  # frames lost just before this one according to the counter


@dataclass(slots=True)
class Rejected:
    """A frame that was refused, with the reason and a one-line detail."""

    reason: RejectReason
    arbitration_id: int
    timestamp: float
    name: str | None = None
    finger: int | None = None
    detail: str = ""


# ---------------------------------------------------------------------------------------------- tables
_SCALED, _INT, _ENUM, _BITS, _FLOAT = range(5)
_F32 = struct.Struct("<f")


@dataclass(frozen=True, slots=True)
class SignalInfo:
    """One signal as the codec sees it (all numbers from the DBC)."""

    name: str
    start: int  # Intel (little-endian) start bit = position of the LSB
    length: int  # bits
    signed: bool
    scale: float
    offset: float
    minimum: float  # physical range, SI
    maximum: float
    unit: str
    raw_min: int  # raws whose physical value is within [minimum, maximum]
    raw_max: int
    no_value_raw: int | None  # the reserved "no value" raw, decoded as None
    choices: Mapping[int, str]  # enum / bit names (without NoValue)
    kind: str  # "scaled", "int", "enum", "bitfield" or "float32"

    @property
    def resolution(self) -> float:
        """One LSB in SI units (0 for float32 signals)."""
        return 0.0 if self.kind == "float32" else abs(self.scale)


@dataclass(frozen=True, slots=True)
class MessageInfo:
    """One frame of the DBC as the codec sees it."""

    name: str
    base: str
    finger: int | None
    frame_id: int
    length: int  # bytes
    cycle_time_s: float | None  # None = event-driven
    sender: str
    receivers: tuple[str, ...]
    e2e_data_ids: tuple[int, ...] | None  # 16 data IDs when E2E-protected
    signals: tuple[SignalInfo, ...]  # data signals (without CRC / Counter, Freshness / MAC)
    is_fd: bool = False  # a CAN FD frame (DBC attribute VFrameFormat StandardCAN_FD)
    bitrate_switch: bool = False  # FD with bit-rate switching (DBC attribute CANFD_BRS)
    #: FD profile: the classic messages this frame bundles, each with its signal names, in frame order
    #: (DBC signal attribute CangripPart); empty for a classic frame
    parts: tuple[tuple[str, tuple[str, ...]], ...] = ()
    #: (start bit, bits) of the reserved SecOC Freshness and MAC, None when the frame has none
    freshness: tuple[int, int] | None = None
    mac: tuple[int, int] | None = None

    @property
    def e2e(self) -> bool:
        """Whether the frame carries CRC + Counter."""
        return self.e2e_data_ids is not None


_KINDS = {"scaled": _SCALED, "int": _INT, "enum": _ENUM, "bitfield": _BITS, "float32": _FLOAT}
# hot-path row: (name, shift, mask, sign_bit, scale, offset, raw_min, raw_max, no_value_raw, kind, allowed,
#                fmin, fmax)
_Row = tuple[str, int, int, int, float, float, int, int, int | None, int, int | frozenset[int], float, float]


def _rows(msg: MessageInfo) -> tuple[_Row, ...]:
    rows = []
    for s in msg.signals:
        kind = _KINDS[s.kind]
        allowed: int | frozenset[int] = 0
        if kind == _ENUM:
            allowed = frozenset(s.choices)
        elif kind == _BITS:
            allowed = functools.reduce(lambda a, b: a | b, s.choices, 0)
        rows.append((s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.signed else 0,
                     s.scale, s.offset, s.raw_min, s.raw_max, s.no_value_raw, kind, allowed,
                     s.minimum, s.maximum))
    return tuple(rows)


def _signal_info(msg_name: str, sig: cantools.database.can.Signal) -> SignalInfo:
    where = f"{msg_name}.{sig.name}"
    if sig.byte_order != "little_endian":
        raise DbcError(f"{where}: only little-endian (Intel) signals are supported")
    if sig.minimum is None or sig.maximum is None or not sig.minimum < sig.maximum:
        raise DbcError(f"{where}: needs a real range [min|max], got [{sig.minimum}|{sig.maximum}]")
    choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    no_value = [k for k, v in choices.items() if v == NO_VALUE]
    for k in no_value:
        del choices[k]
    bitfield = bool(sig.dbc and "CangripBitfield" in sig.dbc.attributes
                    and sig.dbc.attributes["CangripBitfield"].value == 1)
    scale, offset = float(sig.scale), float(sig.offset)
    if sig.is_float:
        if sig.length != 32 or scale != 1 or offset != 0:
            raise DbcError(f"{where}: float signals must be float32 without scaling")
        kind = "float32"
        raw_lo, raw_hi = 0, 0
    else:
        lo_type = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi_type = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        raw_lo = max(lo_type, math.ceil((sig.minimum - offset) / scale - 1e-6))
        raw_hi = min(hi_type, math.floor((sig.maximum - offset) / scale + 1e-6))
        if no_value and no_value[0] == raw_lo:
            raw_lo += 1
        if no_value and no_value[0] == raw_hi:
            raw_hi -= 1
        if raw_lo > raw_hi:
            raise DbcError(f"{where}: range [{sig.minimum}|{sig.maximum}] holds no raw value")
        integer = scale == 1 and offset == 0
        if bitfield:
            kind = "bitfield"
        elif choices:
            kind = "enum"
        else:
            kind = "int" if integer else "scaled"
        if kind in ("enum", "bitfield") and not integer:
            raise DbcError(f"{where}: enum / bitfield signals must be unscaled")
    return SignalInfo(sig.name, sig.start, sig.length, bool(sig.is_signed), scale, offset,
                      float(sig.minimum), float(sig.maximum), sig.unit or "", raw_lo, raw_hi,
                      no_value[0] if no_value else None, choices, kind)


def _message_info(msg: cantools.database.can.Message) -> MessageInfo:
    name = msg.name
    if msg.is_extended_frame or msg.frame_id > 0x7FF:
        raise DbcError(f"{name}: only 11-bit ids are used (id 0x{msg.frame_id:X})")
    node = msg.frame_id >> 5
    base, finger = name, None
    if node:
        base, sep, suffix = name.rpartition("_F")
        if not sep or suffix != str(node):
            raise DbcError(f"{name}: id 0x{msg.frame_id:03X} is node {node}, expected a name ending _F{node}")
        finger = node
    attrs = msg.dbc.attributes if msg.dbc else {}
    ids_text = attrs["E2EDataIDs"].value if "E2EDataIDs" in attrs else ""
    data_ids: tuple[int, ...] | None = None
    sigs = {s.name: s for s in msg.signals}
    if ids_text:
        try:
            data_ids = tuple(int(x) for x in str(ids_text).split(","))
        except ValueError as exc:
            raise DbcError(f"{name}: E2EDataIDs {ids_text!r} is not a list of integers") from exc
        if len(data_ids) != 16 or not all(0 <= d <= 255 for d in data_ids):
            raise DbcError(f"{name}: E2EDataIDs needs 16 bytes 0..255, got {ids_text!r}")
        crc, ctr = sigs.get("CRC"), sigs.get("Counter")
        if crc is None or ctr is None or (crc.start, crc.length, ctr.start, ctr.length) != (0, 8, 8, 8):
            raise DbcError(f"{name}: an E2E frame needs CRC at bits 0..7 and Counter at bits 8..15")
    cycle_ms = msg.cycle_time or 0
    # an FD command frame's reserved SecOC fields (the classic Auth_Fn frame's Freshness and MAC are its data)
    secoc = {s.name: (s.start, s.length) for s in msg.signals if msg.is_fd and s.name in SECOC_FIELDS}
    signals = tuple(_signal_info(name, s) for s in msg.signals
                    if not (data_ids is not None and s.name in E2E_FIELDS) and s.name not in secoc)
    receivers = sorted({r for s in msg.signals for r in s.receivers})
    brs = bool(msg.is_fd and (attrs["CANFD_BRS"].value in (1, "1") if "CANFD_BRS" in attrs else True))
    parts: dict[str, list[str]] = {}
    for s in msg.signals:
        sattrs = s.dbc.attributes if s.dbc else {}
        part = str(sattrs["CangripPart"].value) if "CangripPart" in sattrs else ""
        if part:
            parts.setdefault(part, []).append(s.name)
    if msg.is_fd and msg.length not in FD_SIZES:
        raise DbcError(f"{name}: {msg.length} bytes is not a CAN FD payload size ({FD_SIZES})")
    if not msg.is_fd and msg.length > 8:
        raise DbcError(f"{name}: a classic frame has 0..8 bytes, got {msg.length}")
    return MessageInfo(name, base, finger, msg.frame_id, msg.length, cycle_ms / 1000 if cycle_ms else None,
                       msg.senders[0] if msg.senders else "", tuple(receivers), data_ids, signals,
                       bool(msg.is_fd), brs, tuple((p, tuple(names)) for p, names in parts.items()),
                       secoc.get("Freshness"), secoc.get("MAC"))


#: the payload sizes of a CAN FD frame (DLC 0..15)
FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _part_info(bundle: MessageInfo, part: str, names: tuple[str, ...]) -> MessageInfo:
    """The classic message ``part`` as carried in the FD frame ``bundle``: the bundle's id, length, timing and
    E2E, with the part's signals only."""
    wanted = set(names)
    full = part if bundle.finger is None else f"{part}_F{bundle.finger}"
    return dataclasses.replace(bundle, name=full, base=part,
                               signals=tuple(s for s in bundle.signals if s.name in wanted), parts=())


# ---------------------------------------------------------------------------------------------- codec
class Protocol:
    """The loaded DBC: message tables, encoders, receivers and a stateless decoder.

    Build it with :func:`load_protocol`; it holds no per-stream state (encoders and receivers do).
    """

    def __init__(self, db: cantools.database.can.Database, path: Path) -> None:
        self.db = db
        self.path = path
        infos = [_message_info(m) for m in db.messages]
        #: every message, by full name
        self.messages: dict[str, MessageInfo] = {m.name: m for m in infos}
        self._by_id: dict[int, tuple[MessageInfo, tuple[_Row, ...]]] = {
            m.frame_id: (m, _rows(m)) for m in infos}
        if len(self._by_id) != len(infos):
            raise DbcError(f"{path}: two messages share a frame id")
        per_counter: dict[int, set[int]] = {}
        for m in infos:
            for counter, did in enumerate(m.e2e_data_ids or ()):
                seen = per_counter.setdefault(counter, set())
                if did in seen:
                    raise DbcError(f"{path}: {m.name}: data ID {did} for counter {counter} is used twice; "
                                   "a masquerading frame could pass its CRC")
                seen.add(did)
        attrs = db.dbc.attributes if db.dbc else {}
        #: plant control period, seconds (database attribute ControlPeriodMs)
        period_ms = attrs["ControlPeriodMs"].value if "ControlPeriodMs" in attrs else 4
        self.control_period_s = float(period_ms) / 1000
        #: nominal bit rate, bit/s (database attribute Baudrate)
        self.bitrate = int(attrs["Baudrate"].value) if "Baudrate" in attrs else 1_000_000
        #: number of fingers the DBC defines
        self.max_fingers = max((m.finger or 0) for m in infos)
        #: CAN FD profile: every frame is FD (the DBC's BusType "CAN FD")
        self.is_fd = any(m.is_fd for m in infos)
        #: data-phase bit rate, bit/s (database attribute BaudrateCANFD; the nominal bit rate on classic)
        self.data_bitrate = (int(attrs["BaudrateCANFD"].value) if "BaudrateCANFD" in attrs else self.bitrate)
        #: FD profile: classic full name -> (the FD frame's full name, the part's MessageInfo)
        self.parts: dict[str, tuple[str, MessageInfo]] = {}
        for m in infos:
            if len(m.parts) == 1 and m.parts[0][0] == m.base:
                continue  # a frame that carries one classic message under its own name
            for part, names in m.parts:
                pinfo = _part_info(m, part, names)
                if pinfo.name in self.messages or pinfo.name in self.parts:
                    raise DbcError(f"{path}: {m.name}: part {part} is also another frame or part")
                self.parts[pinfo.name] = (m.name, pinfo)

    # -- lookup
    def name(self, base: str, finger: int | None = None) -> str:
        """Full message name of ``base`` for ``finger`` (None for system messages); in the FD profile a
        classic message carried in a bundle is named as in the classic DBC (``Status_F1``)."""
        name = base if finger is None else f"{base}_F{finger}"
        if name not in self.messages and name not in self.parts:
            if finger is None and f"{base}_F1" in self.messages:
                raise UnknownMessageError(f"{base} is per finger: give finger 1..{self.max_fingers}")
            raise UnknownMessageError(f"no message {name!r} in {self.path.name}")
        return name

    def info(self, base: str, finger: int | None = None) -> MessageInfo:
        """The :class:`MessageInfo` of ``base`` for ``finger`` (a bundled classic message: its part of the FD
        frame, with the frame's id, length and timing)."""
        name = self.name(base, finger)
        entry = self.parts.get(name)
        return entry[1] if entry is not None else self.messages[name]

    def frame_name(self, name: str) -> str:
        """The full name of the frame that carries message ``name`` (itself, or its FD bundle)."""
        entry = self.parts.get(name)
        return entry[0] if entry is not None else name

    def split(self, acc: Accepted) -> list[Accepted]:
        """An accepted frame as the classic messages it carries: ``[acc]`` for a classic frame, one
        :class:`Accepted` per part (named as in the classic DBC, same id, counter and time) for an FD bundle."""
        info = self._by_id[acc.arbitration_id][0]
        if not info.parts or (len(info.parts) == 1 and info.parts[0][0] == info.base):
            return [acc]
        out = []
        for part, names in info.parts:
            full = part if info.finger is None else f"{part}_F{info.finger}"
            out.append(Accepted(full, part, info.finger, {k: acc.values[k] for k in names}, acc.timestamp,
                                acc.arbitration_id, acc.counter, acc.lost))
        return out

    def packer(self) -> Packer:
        """A :class:`Packer`: classic messages -> the frames of this profile (one encoder per frame id)."""
        return Packer(self)

    def by_id(self, frame_id: int) -> MessageInfo | None:
        """The message with this 11-bit id, or None."""
        entry = self._by_id.get(frame_id)
        return entry[0] if entry else None

    def names(self, bases: Iterable[str], fingers: Iterable[int | None]) -> set[str]:
        """Full names of every ``base`` for every finger that has it (an ``accept`` set for receivers)."""
        out = set()
        fingers = list(fingers)
        for base in bases:
            for finger in fingers:
                name = base if finger is None else f"{base}_F{finger}"
                if name in self.messages:
                    out.add(name)
                elif name in self.parts:
                    out.add(self.parts[name][0])
        return out

    def can_filters(self, accept: Iterable[str]) -> list[can.typechecking.CanFilter]:
        """python-can ``can_filters`` passing exactly the frames of these full message names (11-bit ids).

        For a receiving bus (SocketCAN kernel filter, python-can's software filter,
        ``cangrip.dbc.virtual.ChannelBus`` at send time): it then never sees the DBC's other frames,
        nor frames with ids outside the DBC.
        """
        return [can.typechecking.CanFilter(can_id=self.messages[name].frame_id, can_mask=0x7FF, extended=False)
                for name in sorted(accept, key=lambda n: self.messages[n].frame_id)]

    # -- building blocks
    def encoder(self, base: str, finger: int | None = None) -> Encoder:
        """An :class:`Encoder` for one frame id (it owns that id's E2E alive counter); a bundled classic
        message has no frame of its own: use :meth:`packer`, or the FD frame's name."""
        name = self.name(base, finger)
        if name in self.parts:
            raise UnknownMessageError(f"{name} travels in {self.parts[name][0]} in {self.path.name}: "
                                      "encode it with proto.packer()")
        return Encoder(self, self.messages[name])

    def receiver(self, accept: Iterable[str] | None = None, *, max_delta: int = 3,
                 max_age_s: float | Mapping[str, float | None] | None = None) -> Receiver:
        """A :class:`Receiver` (validation, E2E sequence and age state, rejection counts).

        :param accept: full message names to accept (see :meth:`names`); None = every message.
        :param max_delta: largest accepted E2E counter step (``max_delta - 1`` lost frames tolerated).
        :param max_age_s: E2E age deadline, seconds of receiver time since the last accepted frame of the
            same id. None = automatic: ``max(MIN_AUTO_AGE_S, (max_delta + 1) * cycle time)`` for cyclic
            frames, none for event frames. A float applies to every cyclic E2E frame; a mapping
            ``{base name or full name: seconds or None}`` overrides the automatic value per message.
        """
        return Receiver(self, accept, max_delta=max_delta, max_age_s=max_age_s)

    def decode(self, msg: can.Message) -> Accepted | Rejected:
        """Stateless decode for tools: every check except the E2E sequence (the CRC is checked)."""
        try:
            entry = self._by_id.get(msg.arbitration_id)
            if entry is None:
                return _reject_unknown(msg)
            info, rows = entry
            result = _decode(info, rows, msg)
            if isinstance(result, Rejected):
                return result
            counter = msg.data[1] if info.e2e_data_ids is not None else None
            return Accepted(info.name, info.base, info.finger, result, msg.timestamp, msg.arbitration_id,
                            counter)
        except Exception as exc:  # a decoder never raises into its caller
            return _malformed(msg, exc)


def _reject_unknown(msg: can.Message) -> Rejected:
    if msg.is_error_frame:
        return Rejected(RejectReason.ERROR_FRAME, msg.arbitration_id, msg.timestamp)
    return Rejected(RejectReason.UNKNOWN_ID, msg.arbitration_id, msg.timestamp,
                    detail=f"id 0x{msg.arbitration_id:X}")


def _malformed(msg: object, exc: Exception) -> Rejected:
    fid = getattr(msg, "arbitration_id", -1)
    ts = getattr(msg, "timestamp", 0.0)
    return Rejected(RejectReason.MALFORMED, fid if isinstance(fid, int) else -1,
                    ts if isinstance(ts, float) else 0.0, detail=f"{type(exc).__name__}: {exc}")


def _decode(info: MessageInfo, rows: tuple[_Row, ...], msg: can.Message
            ) -> dict[str, float | None] | Rejected:
    """Frame checks and signal decode shared by the stateless and the stateful path."""
    if msg.is_error_frame:
        return Rejected(RejectReason.ERROR_FRAME, msg.arbitration_id, msg.timestamp, info.name, info.finger)
    if msg.is_remote_frame:
        return Rejected(RejectReason.REMOTE_FRAME, msg.arbitration_id, msg.timestamp, info.name, info.finger)
    if msg.is_extended_id or msg.is_fd != info.is_fd:
        return Rejected(RejectReason.WRONG_FRAME_TYPE, msg.arbitration_id, msg.timestamp, info.name,
                        info.finger, "extended id" if msg.is_extended_id else
                        ("CAN FD" if msg.is_fd else "classic frame where the DBC says CAN FD"))
    data = msg.data
    if len(data) != info.length or msg.dlc != info.length:
        return Rejected(RejectReason.WRONG_LENGTH, msg.arbitration_id, msg.timestamp, info.name, info.finger,
                        f"{len(data)} bytes (dlc {msg.dlc}), expected {info.length}")
    ids = info.e2e_data_ids
    if ids is not None and not crc_ok(data, ids):
        return Rejected(RejectReason.E2E_CRC, msg.arbitration_id, msg.timestamp, info.name, info.finger)
    bits = int.from_bytes(data, "little")
    values: dict[str, float | None] = {}
    for name, shift, mask, sign_bit, scale, offset, lo, hi, nov, kind, allowed, fmin, fmax in rows:
        raw = (bits >> shift) & mask
        if sign_bit and raw & sign_bit:
            raw -= mask + 1
        if raw == nov:
            values[name] = None
            continue
        if kind == _FLOAT:
            v = _F32.unpack(raw.to_bytes(4, "little"))[0]
            if not math.isfinite(v):
                return Rejected(RejectReason.NON_FINITE, msg.arbitration_id, msg.timestamp, info.name,
                                info.finger, f"{name} = {v}")
            if not fmin <= v <= fmax:
                return Rejected(RejectReason.OUT_OF_RANGE, msg.arbitration_id, msg.timestamp, info.name,
                                info.finger, f"{name} = {v} outside [{fmin}, {fmax}]")
            values[name] = v
            continue
        if raw < lo or raw > hi:
            return Rejected(RejectReason.OUT_OF_RANGE, msg.arbitration_id, msg.timestamp, info.name,
                            info.finger, f"{name} raw {raw} outside [{lo}, {hi}]")
        if kind == _SCALED:
            values[name] = raw * scale + offset
        elif kind == _ENUM and raw not in allowed:  # type: ignore[operator]
            return Rejected(RejectReason.INVALID_ENUM, msg.arbitration_id, msg.timestamp, info.name,
                            info.finger, f"{name} = {raw} not in its VAL_ table")
        elif kind == _BITS and raw & ~allowed:  # type: ignore[operator]
            return Rejected(RejectReason.OUT_OF_RANGE, msg.arbitration_id, msg.timestamp, info.name,
                            info.finger, f"{name} = 0x{raw:X} has undefined bits")
        else:
            values[name] = raw
    return values


# ------------------------------------------------------------------------------- compiled fast paths
# Per signal table (the rows of one frame id), two straight-line Python functions with the table's numbers
# as constants: the decode of a payload whose every signal is valid, and the pack of values that need no
# clamping and raise nothing. Each returns None for anything else, and the caller then runs the generic
# loop (``_decode`` / ``Encoder._pack``), which gives the Rejected, the saturation counts and the errors
# exactly as before: the fast path only skips that loop's per-signal branching for the common frame.
# Compiled once per table per process (a few tens of microseconds each), on the first frame of the id.

_FastDecode = Callable[[int], "dict[str, float | None] | None"]
_FastPack = Callable[[Mapping[str, "float | None"]], "int | None"]
_FAST_DECODE: dict[tuple[_Row, ...], _FastDecode] = {}
_FAST_PACK: dict[tuple[_Row, ...], _FastPack] = {}


def _const(x: object, ns: dict[str, object], name: str) -> str:
    """Source for the constant ``x``: the literal of an int or a finite float (repr round-trips it
    exactly), else a name bound to it in ``ns``."""
    if type(x) is int or (type(x) is float and math.isfinite(x)):
        return f"({x!r})"
    ns[name] = x
    return name


def _compile(src: str, ns: dict[str, object], fn: str) -> Callable[..., object]:
    code = compile(src, f"<cangrip.dbc.codec {fn}>", "exec")
    exec(code, ns)  # the source is built above from the DBC's numbers only
    return ns[fn]  # type: ignore[return-value]


def _fast_decode(rows: tuple[_Row, ...]) -> _FastDecode:
    """The compiled decode of ``rows`` (see above): payload bits -> values, None when a check fails."""
    fn = _FAST_DECODE.get(rows)
    if fn is not None:
        return fn
    ns: dict[str, object] = {"_unpack": _F32.unpack, "_isfinite": math.isfinite}
    lines = ["def decode(bits):"]
    out = []
    for i, (name, shift, mask, sign_bit, scale, offset, lo, hi, nov, kind, allowed, fmin, fmax) in enumerate(rows):
        c = lambda x, tag, i=i: _const(x, ns, f"_{tag}{i}")  # noqa: E731
        v = f"v{i}"
        lines.append(f"    r = (bits >> {shift}) & {mask}")
        if sign_bit:
            lines.append(f"    if r & {sign_bit}:")
            lines.append(f"        r -= {mask + 1}")
        ind = "    "
        if nov is not None:
            lines.append(f"    if r == {nov}:")
            lines.append(f"        {v} = None")
            lines.append("    else:")
            ind = "        "
        if kind == _FLOAT:
            lines.append(f"{ind}{v} = _unpack(r.to_bytes(4, 'little'))[0]")
            lines.append(f"{ind}if not _isfinite({v}) or not {c(fmin, 'fmin')} <= {v} <= {c(fmax, 'fmax')}:")
            lines.append(f"{ind}    return None")
        else:
            low = -(mask + 1) // 2 if sign_bit else 0
            high = (mask + 1) // 2 - 1 if sign_bit else mask
            if lo > low or hi < high:
                lines.append(f"{ind}if r < {lo} or r > {hi}:")
                lines.append(f"{ind}    return None")
            if kind == _SCALED:
                lines.append(f"{ind}{v} = r * {c(scale, 'scale')} + {c(offset, 'offset')}")
            else:
                if kind == _ENUM:
                    ns[f"_allowed{i}"] = allowed
                    lines.append(f"{ind}if r not in _allowed{i}:")
                    lines.append(f"{ind}    return None")
                elif kind == _BITS:
                    lines.append(f"{ind}if r & {~allowed}:")  # type: ignore[operator]
                    lines.append(f"{ind}    return None")
                lines.append(f"{ind}{v} = r")
        out.append(f"{name!r}: {v}")
    lines.append(f"    return {{{', '.join(out)}}}")
    fn = cast(_FastDecode, _compile("\n".join(lines) + "\n", ns, "decode"))
    _FAST_DECODE[rows] = fn
    return fn


def _fast_pack(rows: tuple[_Row, ...]) -> _FastPack:
    """The compiled pack of ``rows`` (see above): values -> payload bits, None when a value needs the
    generic loop (no NoValue code for a None, a clamp, a bad integer)."""
    fn = _FAST_PACK.get(rows)
    if fn is not None:
        return fn
    ns: dict[str, object] = {"_f32": _F32.pack, "_isfinite": math.isfinite, "_from_bytes": int.from_bytes}
    lines = ["def pack(values):", "    bits = 0"]
    for i, (name, shift, mask, _sb, scale, offset, lo, hi, nov, kind, allowed, fmin, fmax) in enumerate(rows):
        c = lambda x, tag, i=i: _const(x, ns, f"_{tag}{i}")  # noqa: E731
        lines.append(f"    v = values[{name!r}]")
        lines.append("    if v is None:")
        lines.append("        return None" if nov is None else f"        r = {nov}")
        if kind == _SCALED:
            lines.append("    elif not _isfinite(v):")
            lines.append("        return None" if nov is None else f"        r = {nov}")
            lines.append("    else:")
            lines.append(f"        r = round((v - {c(offset, 'offset')}) / {c(scale, 'scale')})")
            lines.append(f"        if r > {hi} or r < {lo}:")
            lines.append("            return None")
        elif kind == _FLOAT:
            lines.append(f"    elif not _isfinite(v) or v > {c(fmax, 'fmax')} or v < {c(fmin, 'fmin')}:")
            lines.append("        return None")
            lines.append("    else:")
            lines.append("        r = _from_bytes(_f32(v), 'little')")
        else:
            lines.append("    else:")
            lines.append("        r = int(v)")
            lines.append("        if r != v:")
            lines.append("            return None")
            if kind == _ENUM:
                ns[f"_allowed{i}"] = allowed
                lines.append(f"        if r not in _allowed{i}:")
            elif kind == _BITS:
                lines.append(f"        if r & {~allowed}:")  # type: ignore[operator]
            else:
                lines.append(f"        if not {lo} <= r <= {hi}:")
            lines.append("            return None")
        lines.append(f"    bits |= (r & {mask}) << {shift}")
    lines.append("    return bits")
    fn = cast(_FastPack, _compile("\n".join(lines) + "\n", ns, "pack"))
    _FAST_PACK[rows] = fn
    return fn


class Encoder:
    """Builds the frames of one frame id from SI values; owns its E2E alive counter.

    :attr saturated: per signal, how many values were clamped to the DBC's [min|max].
    """

    def __init__(self, proto: Protocol, info: MessageInfo) -> None:
        self.info = info
        self._rows = proto._by_id[info.frame_id][1]
        self._names = frozenset(r[0] for r in self._rows)
        self._ids = info.e2e_data_ids
        self._fast = _fast_pack(self._rows)
        #: next E2E counter value (0..255)
        self.counter = 0
        self.saturated: Counter[str] = Counter()
        # python-can's checks of every frame this encoder builds (id, length, dlc, flags), made once on a frame
        # of its shape: each frame has the id, the flags and a payload of exactly ``info.length`` bytes
        if info.is_fd:
            can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytearray(info.length),
                        dlc=info.length, is_fd=True, bitrate_switch=info.bitrate_switch, check=True)
        else:
            can.Message(arbitration_id=info.frame_id, is_extended_id=False, data=bytearray(info.length),
                        dlc=info.length, check=True)

    def pack(self, values: Mapping[str, float | None]) -> bytearray:
        """The payload for ``values`` (E2E bytes left 0); raises :class:`EncodeError` on bad input."""
        if len(values) != len(self._rows) or not self._names.issuperset(values):
            self._bad_keys(values)
        try:
            bits = self._fast(values)
            if bits is None:  # a None without a NoValue code, a clamp, a bad integer: the loop says which
                bits = self._pack(values)
        except TypeError as exc:
            raise EncodeError(f"{self.info.name}: a value is not a number ({exc})") from exc
        return bytearray(bits.to_bytes(self.info.length, "little"))

    def _pack(self, values: Mapping[str, float | None]) -> int:
        bits = 0
        for name, shift, mask, _sb, scale, offset, lo, hi, nov, kind, allowed, fmin, fmax in self._rows:
            v = values[name]
            if v is None:
                if nov is None:
                    raise EncodeError(f"{self.info.name}.{name}: None given, the signal has no NoValue code")
                raw = nov
            elif kind == _SCALED:
                if not math.isfinite(v):
                    if nov is None:
                        raise EncodeError(f"{self.info.name}.{name}: {v} is not finite")
                    raw = nov
                else:
                    raw = round((v - offset) / scale)
                    if raw > hi:
                        raw = hi
                        self.saturated[name] += 1
                    elif raw < lo:
                        raw = lo
                        self.saturated[name] += 1
            elif kind == _FLOAT:
                if not math.isfinite(v):
                    raise EncodeError(f"{self.info.name}.{name}: {v} is not finite")
                if v > fmax or v < fmin:
                    v = fmax if v > fmax else fmin
                    self.saturated[name] += 1
                raw = int.from_bytes(_F32.pack(v), "little")
            else:
                raw = int(v)
                if raw != v:
                    raise EncodeError(f"{self.info.name}.{name}: {v!r} is not an integer")
                if kind == _ENUM:
                    if raw not in allowed:  # type: ignore[operator]
                        raise EncodeError(f"{self.info.name}.{name}: {raw} is not in its VAL_ table")
                elif kind == _BITS:
                    if raw & ~allowed:  # type: ignore[operator]
                        raise EncodeError(f"{self.info.name}.{name}: 0x{raw:X} has undefined bits")
                elif not lo <= raw <= hi:
                    raise EncodeError(f"{self.info.name}.{name}: {raw} outside [{lo}, {hi}]")
            bits |= (raw & mask) << shift
        return bits

    def encode(self, values: Mapping[str, float | None], *, timestamp: float | None = None) -> can.Message:
        """A checked classic 11-bit ``can.Message``; fills CRC and Counter (advancing it) for E2E frames."""
        data = self.pack(values)
        ids = self._ids
        if ids is not None:
            counter = self.counter
            protect(data, counter, ids)
            self.counter = (counter + 1) & 0xFF
        info = self.info
        # can.Message(arbitration_id=..., is_extended_id=False, data=data, dlc=..., timestamp=..., [is_fd=True,
        # bitrate_switch=...,] check=True): checked once, in __init__
        return new_message(0.0 if timestamp is None else timestamp, info.frame_id, False, False, False, None,
                           info.length, data, info.is_fd, True, info.bitrate_switch if info.is_fd else False,
                           False)

    def _bad_keys(self, values: Mapping[str, float | None]) -> None:
        missing = sorted(self._names - set(values))
        unknown = sorted(set(values) - self._names)
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown {', '.join(unknown)}")
        raise EncodeError(f"{self.info.name}: {'; '.join(parts)} (signals: {', '.join(sorted(self._names))})")


class Packer:
    """Turns the classic messages a node sends into the frames of its profile, one message at a time.

    ``put(base, values, finger=..., timestamp=...)`` gives the frames to send now, ``[(frame base,
    can.Message)]``: on the classic profile always one, exactly ``proto.encoder(base, finger).encode(values)``
    (one encoder per frame id, so each keeps its E2E counter); on the FD profile a message that travels in a
    bundle is held until every part of its frame was put (a node puts them together, in any order), then the
    frame goes out at once. ``frames(outs)`` puts a whole step and fills a part the step did not give with
    its values of the last step that gave it (an :class:`EncodeError` when it was never given).
    """

    def __init__(self, proto: Protocol) -> None:
        self.proto = proto
        self._encoders: dict[str, Encoder] = {}
        self._pending: dict[str, dict[str, Mapping[str, float | None]]] = {}
        self._last: dict[str, Mapping[str, float | None]] = {}
        #: (base, finger) -> the encoder of a message that has a frame of its own (no name to format per put)
        self._own: dict[tuple[str, int | None], Encoder] = {}

    def encoder(self, frame: str) -> Encoder:
        """The encoder of the frame with this full name (one per frame id, made on first use)."""
        enc = self._encoders.get(frame)
        if enc is None:
            enc = self._encoders[frame] = Encoder(self.proto, self.proto.messages[frame])
        return enc

    @property
    def encoders(self) -> list[Encoder]:
        """The encoders made so far (for their ``saturated`` counts), in the order first used."""
        return list(self._encoders.values())

    def put(self, base: str, values: Mapping[str, float | None], *, finger: int | None = None,
            timestamp: float | None = None) -> list[tuple[str, can.Message]]:
        """The frames that message ``base`` (of ``finger``) with ``values`` completes: one, or none while its
        FD bundle waits for its other parts; raises :class:`EncodeError` on bad values."""
        plain = finger is None or type(finger) is int  # (a True, 1.0 or numpy int is named as before)
        enc = self._own.get((base, finger)) if plain else None
        if enc is not None:
            return [(base, enc.encode(values, timestamp=timestamp))]
        name = base if finger is None else f"{base}_F{finger}"
        entry = self.proto.parts.get(name)
        if entry is None:
            enc = self._encoders.get(name) or self.encoder(self.proto.name(base, finger))
            if plain:
                self._own[(base, finger)] = enc
            return [(base, enc.encode(values, timestamp=timestamp))]
        frame = entry[0]
        pending = self._pending.setdefault(frame, {})
        pending[name] = values
        self._last[name] = values
        info = self.proto.messages[frame]
        if len(pending) < len(info.parts):
            return []
        merged: dict[str, float | None] = {}
        for part_values in pending.values():
            merged.update(part_values)
        del self._pending[frame]
        return [(info.base, self.encoder(frame).encode(merged, timestamp=timestamp))]

    def frames(self, outs: Iterable[tuple[str, Mapping[str, float | None]]], *, finger: int | None = None,
               timestamp: float | None = None) -> list[tuple[str, can.Message]]:
        """The frames of a whole step ``outs`` (classic base names and SI values) for ``finger``."""
        out: list[tuple[str, can.Message]] = []
        for base, values in outs:
            out += self.put(base, values, finger=finger, timestamp=timestamp)
        for frame in list(self._pending):
            info = self.proto.messages[frame]
            for part, _names in info.parts:
                full = part if info.finger is None else f"{part}_F{info.finger}"
                if full not in self._pending.get(frame, {}):
                    last = self._last.get(full)
                    if last is None:
                        self._pending.pop(frame, None)
                        raise EncodeError(f"{frame}: part {full} not given and never sent before")
                    out += self.put(part, last, finger=info.finger, timestamp=timestamp)
        return out


class Receiver:
    """Validates received frames: id, type, length, E2E CRC / sequence / age, ranges; counts rejections.

    :attr rejected: Counter of :class:`RejectReason` -> frames.
    :attr accepted: Counter of message name -> frames accepted.
    """

    def __init__(self, proto: Protocol, accept: Iterable[str] | None, *, max_delta: int = 3,
                 max_age_s: float | Mapping[str, float | None] | None = None) -> None:
        self._proto = proto
        self._accept = None if accept is None else frozenset(accept)
        if self._accept is not None:
            unknown = sorted(self._accept - set(proto.messages))
            if unknown:
                raise UnknownMessageError(f"receiver: no message {', '.join(unknown)} in {proto.path.name}")
        self.max_delta = max_delta
        self.rejected: Counter[RejectReason] = Counter()
        self.accepted: Counter[str] = Counter()
        self._checkers: dict[int, SequenceChecker] = {}
        #: frame id -> the compiled decode of its signals (made on the id's first frame)
        self._fast: dict[int, _FastDecode] = {}
        for info in proto.messages.values():
            if info.e2e_data_ids is None:
                continue
            age = self._age(info, max_age_s)
            self._checkers[info.frame_id] = SequenceChecker(max_delta, age, period_s=info.cycle_time_s)

    def _age(self, info: MessageInfo, max_age_s: float | Mapping[str, float | None] | None) -> float | None:
        cycle = info.cycle_time_s
        auto = None if cycle is None else max(MIN_AUTO_AGE_S, (self.max_delta + 1) * cycle)
        if max_age_s is None:
            return auto
        if isinstance(max_age_s, Mapping):
            for key in (info.name, info.base):
                if key in max_age_s:
                    return max_age_s[key]
            return auto
        return None if info.cycle_time_s is None else float(max_age_s)

    def checker(self, frame_id: int) -> SequenceChecker | None:
        """The E2E sequence checker of an id (for inspection: ``.lost``, ``.reference``)."""
        return self._checkers.get(frame_id)

    def receive(self, msg: can.Message, now: float | None = None) -> Accepted | Rejected:
        """Accept or reject one frame; ``now`` = receiver time in seconds (default ``msg.timestamp``)."""
        try:
            result = self._receive(msg, msg.timestamp if now is None else now)
        except Exception as exc:  # never raises into the receive loop
            result = _malformed(msg, exc)
        if isinstance(result, Rejected):
            self.rejected[result.reason] += 1
        else:
            self.accepted[result.name] += 1
        return result

    def _receive(self, msg: can.Message, now: float) -> Accepted | Rejected:
        entry = self._proto._by_id.get(msg.arbitration_id)
        if entry is None:
            return _reject_unknown(msg)
        info, rows = entry
        if self._accept is not None and info.name not in self._accept:
            return Rejected(RejectReason.NOT_ACCEPTED, msg.arbitration_id, msg.timestamp, info.name,
                            info.finger)
        # _decode's checks in its order; any frame that fails one goes through _decode for its Rejected
        data = msg.data
        values: dict[str, float | None] | None = None
        if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd != info.is_fd
                or len(data) != info.length or msg.dlc != info.length):
            ids = info.e2e_data_ids
            if ids is not None and not crc_ok(data, ids):  # _decode's next check, its Rejected
                return Rejected(RejectReason.E2E_CRC, msg.arbitration_id, msg.timestamp, info.name, info.finger)
            fast = self._fast.get(info.frame_id)
            if fast is None:
                fast = self._fast[info.frame_id] = _fast_decode(rows)
            values = fast(int.from_bytes(data, "little"))
        if values is None:
            generic = _decode(info, rows, msg)
            if isinstance(generic, Rejected):
                return generic
            values = generic
        checker = self._checkers.get(info.frame_id)
        if checker is None:
            return Accepted(info.name, info.base, info.finger, values, msg.timestamp, msg.arbitration_id)
        counter = data[1]
        lost_before = checker.lost
        status = checker.check(counter, now)
        if status is not _OK and status is not _OKSOMELOST and status is not _INITIAL:  # not status.accepted
            return Rejected(_E2E_REASON[status], msg.arbitration_id, msg.timestamp, info.name, info.finger,
                            f"counter {counter}, reference {checker.reference}")
        return Accepted(info.name, info.base, info.finger, values, msg.timestamp, msg.arbitration_id, counter,
                        checker.lost - lost_before)


#: the folder of the parsed-DBC cache (see :func:`_load`); unset: ``$XDG_CACHE_HOME/cangrip`` or
#: ``~/.cache/cangrip``; set but empty: no cache
CACHE_DIR_ENV = "CANGRIP_CACHE_DIR"


def _cache_file(path: str, text: bytes) -> Path | None:
    """Where the parsed DBC of ``text`` (read from ``path``) is cached, or None (the cache is off).

    The name is keyed on everything the pickled :class:`Protocol` depends on: the DBC's bytes and path,
    this module's source (the tables and the classes pickled), cantools' and Python's versions.
    """
    folder = os.environ.get(CACHE_DIR_ENV)
    if folder is None:
        folder = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "cangrip")
    if not folder:
        return None
    key = hashlib.sha256()
    for part in (text, path.encode(), Path(__file__).read_bytes(), cantools.__version__.encode(),
                 sys.version.encode(), str(pickle.HIGHEST_PROTOCOL).encode()):
        key.update(len(part).to_bytes(8, "little") + part)
    where = hashlib.sha256(path.encode()).hexdigest()[:16]
    return Path(folder) / "dbc" / f"{Path(path).stem}-{where}-{key.hexdigest()[:32]}.pickle"


#: the most parsed DBCs the cache folder keeps (the least recently written go first)
_CACHE_KEEP = 16


def _read_cached(entry: Path) -> Protocol | None:
    """The Protocol pickled at ``entry``, or None: no entry, or one that cannot be read (rewritten then)."""
    try:
        with open(entry, "rb") as f:
            proto = pickle.load(f)
    except FileNotFoundError:
        return None
    except Exception:  # a truncated or foreign file: a miss, never an error
        return None
    return proto if isinstance(proto, Protocol) else None


def _write_cached(entry: Path, proto: Protocol) -> None:
    """Pickle ``proto`` to ``entry`` atomically (a temporary file renamed into place), remove the entries of
    older versions of the same DBC and all but the newest ``_CACHE_KEEP``; a folder that cannot be written
    only means no cache."""
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=entry.parent, prefix=".tmp-", suffix=".pickle")
        try:
            with os.fdopen(fd, "wb") as f:
                pickle.dump(proto, f, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, entry)
        except BaseException:
            os.unlink(tmp)
            raise
        prefix = entry.name.rsplit("-", 1)[0] + "-"
        for old in entry.parent.glob(f"{prefix}*.pickle"):
            if old != entry:
                old.unlink(missing_ok=True)
        others = sorted((f for f in entry.parent.glob("*.pickle") if f != entry), key=lambda f: f.stat().st_mtime)
        for old in others[:max(0, len(others) - _CACHE_KEEP + 1)]:  # DBCs at many paths (tests' temp copies)
            old.unlink(missing_ok=True)
    except (OSError, pickle.PicklingError):
        pass


#: DBC keywords whose statement ends with ';' (a file whose last line starts with one and has none is cut short)
_TERMINATED = ("CM_", "BA_", "BA_DEF_", "BA_DEF_DEF_", "BA_DEF_REL_", "BA_REL_", "VAL_", "VAL_TABLE_",
               "SIG_VALTYPE_", "BO_TX_BU_", "SIG_GROUP_", "EV_", "SIG_TYPE_REF_", "SGTYPE_")


def _unterminated_last_statement(text: bytes) -> tuple[int, str] | None:
    """(line number, line) of the DBC's last line when it starts a ';'-terminated statement without its ';'."""
    lines = text.decode("cp1252", errors="replace").rstrip().splitlines()
    if not lines:
        return None
    line = lines[-1].strip()
    if line.split(" ", 1)[0] in _TERMINATED and not line.endswith(";"):
        return len(lines), line
    return None


@functools.lru_cache(maxsize=8)
def _load(path: str) -> Protocol:
    """The DBC at ``path`` parsed into a :class:`Protocol`, once per process and once per machine: the
    parsed Protocol is pickled in the user's cache folder (``$CANGRIP_CACHE_DIR``) under a key of the DBC's
    bytes (:func:`_cache_file`), so an edited DBC is parsed again; the cache never changes what is loaded,
    and a cache that cannot be read or written only costs the parse."""
    try:
        text = Path(path).read_bytes()
    except OSError as exc:
        raise DbcError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    entry = _cache_file(path, text)
    if entry is not None and (cached := _read_cached(entry)) is not None:
        return cached
    try:  # what cantools.database.load_file does with the file: cp1252, undecodable bytes replaced
        db = cantools.database.load(io.TextIOWrapper(io.BytesIO(text), encoding="cp1252", errors="replace"),
                                    database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises its own parse errors
        raise DbcError(f"{path}: not a valid DBC: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise DbcError(f"{path}: not a CAN database")
    last = _unterminated_last_statement(text)
    if last is not None:  # cantools takes e.g. a file cut right after "CM_ SG_": every attribute after it lost
        raise DbcError(f"{path}: truncated: its last statement (line {last[0]}: {last[1][:40]!r}) has no ';'")
    proto = Protocol(db, Path(path))
    if entry is not None:
        _write_cached(entry, proto)
    return proto


def load_protocol(path: str | Path | None = None) -> Protocol:
    """The :class:`Protocol` of ``path`` (default: the package's gripper.dbc), loaded once per path."""
    return _load(str(Path(path if path is not None else DEFAULT_DBC).resolve()))


def load_profile(protocol: str = "classic") -> Protocol:
    """The :class:`Protocol` of a bus profile: ``"classic"`` (gripper.dbc) or ``"fd"`` (gripper_fd.dbc)."""
    if protocol == "classic":
        return load_protocol()
    if protocol == "fd":
        return load_protocol(FD_DBC)
    raise ValueError(f"bus protocol must be 'classic' or 'fd', got {protocol!r}")
