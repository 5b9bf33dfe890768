"""candump -L log files: write them byte-exactly as can-utils does, read them without dying on a bad line.

Line format (can-utils ``candump -L``, ``lib.c:snprintf_canframe``)::

    (1436509052.249713) vcan0 123#DEADBEEF      standard id: 3 hex digits
    (1436509052.249713) vcan0 12345678#00       extended id: 8 hex digits
    (1436509052.249713) vcan0 123#R             remote frame, DLC 0 (``123#R5``: DLC 5)
    (1436509052.249713) vcan0 123##1112233      CAN FD: ``##`` then one hex digit of flags (BRS=1, ESI=2)
    (1436509052.249713) vcan0 20000080#0000000000000000   error frame (CAN_ERR_FLAG 0x20000000 in the id)

The timestamp is ``(%010lu.%06lu)`` (seconds zero-padded to 10 digits, microseconds), then the interface name,
then the frame, no trailing space. python-can's ``CanutilsLogWriter`` differs from that (it appends `` R`` /
`` T``, does not zero-pad the seconds and drops the DLC of remote frames), and ``CanutilsLogReader`` stops
at the first bad line with an exception, so both are wrapped here: ``format_line`` / ``CandumpWriter``
write can-utils' bytes; ``read_log`` yields a ``LogFrame`` per good line and a ``LogError`` (line number and
reason) per bad one. ``CandumpWriter`` is also a python-can ``Listener`` (for ``can.Notifier``) and
``cangrip.dbc.transport.record`` is the asyncio task that taps an ``AsyncBus`` into such a log.

Classic candump output (``candump vcan0``, without ``-L``; ``lib.c:snprintf_long_canframe``), which
python-can has no reader for, is read by ``parse_classic_line`` / ``read_classic_log`` and written by
``format_classic_line``::

     (1436509052.249713)  vcan0  123   [4]  DE AD BE EF          -ta (or -tz / -td: "(000.000100)")
      vcan0  12345678   [2]  11 22                               no -t: no timestamp (read as 0.0)
      vcan0  123   [5]  remote request                           remote frame, DLC 5
      vcan0  123  [16]  11 22 ... 10                             CAN FD: two-digit length
      vcan0  RX B -  123  [02]  11 22                            -x: direction, BRS, ESI
      vcan0  20000080   [8]  00 00 00 00 00 00 00 00   ERRORFRAME  error frame (-e adds indented lines)
     (2015-07-10 08:17:32.249713)  vcan0  123   [1]  11          -tA: local date and time

A ``'...'`` ASCII column (``-a``) after the data is ignored; binary data (``-b``) is not read.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import IO, Self

import can

__all__ = [
    "CandumpLineError",
    "CandumpWriter",
    "LogError",
    "LogFrame",
    "format_classic_line",
    "format_line",
    "parse_classic_line",
    "parse_line",
    "read_any_candump",
    "read_classic_log",
    "read_log",
]

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080
CANFD_BRS = 0x01
CANFD_ESI = 0x02
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

# candump pads interface names to the longest one ("%*s") when it logs several: accept any blank run
_LINE_RE = re.compile(r"^\(([0-9]+)\.([0-9]{6})\)\s+(\S+)\s+([0-9A-Fa-f]+)#(\S*)$")
_IFACE_RE = re.compile(r"^\S+$")
_GOOD_IFACES: set[str] = set()  # interface names already checked against _IFACE_RE


class CandumpLineError(ValueError):
    """A candump line that cannot be read (the message says why)."""


@dataclass(frozen=True)
class LogFrame:
    """A frame read from a log: 1-based line number, interface name, the message (timestamp in s).

    ``unit`` says what ``line_no`` counts: ``"line"`` in a text log, ``"record"`` (the n-th frame) in a
    binary one (BLF, MF4, SQLite)."""

    line_no: int
    interface: str
    msg: can.Message
    unit: str = "line"

    def where(self, name: str) -> str:
        """``NAME:LINE`` (a text log) or ``NAME: record N`` (a binary one)."""
        return f"{name}:{self.line_no}" if self.unit == "line" else f"{name}: {self.unit} {self.line_no}"


@dataclass(frozen=True)
class LogError:
    """A line that could not be read: 1-based line number, the line (stripped), the reason.

    ``unit`` as in :class:`LogFrame` (``"record"``: the record of a binary log where reading failed)."""

    line_no: int
    line: str
    reason: str
    unit: str = "line"

    def where(self, name: str) -> str:
        """``NAME:LINE`` (a text log) or ``NAME: record N`` (a binary one)."""
        return f"{name}:{self.line_no}" if self.unit == "line" else f"{name}: {self.unit} {self.line_no}"


def _timestamp(ts_s: float) -> str:
    if not ts_s >= 0:  # also catches NaN
        raise CandumpLineError(f"timestamp {ts_s!r} is negative or NaN")
    total_us = round(ts_s * 1_000_000)
    sec, usec = divmod(total_us, 1_000_000)
    return f"({sec:010d}.{usec:06d})"


def format_line(msg: can.Message, interface: str = "vcan0", timestamp: float | None = None) -> str:
    """One candump -L line for msg, without the newline, exactly as can-utils writes it.

    :param timestamp: the stamp to write, s (None: ``msg.timestamp``).
    :raises CandumpLineError: the interface name contains blanks, or the timestamp is negative.
    """
    if interface not in _GOOD_IFACES:
        if not _IFACE_RE.match(interface):
            raise CandumpLineError(f"interface name {interface!r} must be non-empty without blanks")
        if len(_GOOD_IFACES) < 64:
            _GOOD_IFACES.add(interface)
    ts = (msg.timestamp if timestamp is None else timestamp) or 0.0
    if not ts >= 0:  # also catches NaN (as _timestamp)
        raise CandumpLineError(f"timestamp {ts!r} is negative or NaN")
    sec, usec = divmod(round(ts * 1_000_000), 1_000_000)
    data: bytes | bytearray = msg.data
    if type(data) is not bytes and type(data) is not bytearray:
        data = bytes(data or b"")
    if not (msg.is_error_frame or msg.is_extended_id or msg.is_fd or msg.is_remote_frame):  # most frames
        return f"({sec:010d}.{usec:06d}) {interface} {msg.arbitration_id:03X}#{data.hex().upper()}"
    head = f"({sec:010d}.{usec:06d}) {interface} "
    if msg.is_error_frame:
        return f"{head}{(CAN_ERR_FLAG | (msg.arbitration_id & 0x1FFFFFFF)):08X}#{data.hex().upper()}"
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_fd:
        flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return f"{head}{ident}##{flags:X}{data.hex().upper()}"
    if msg.is_remote_frame:
        dlc = msg.dlc if 0 < msg.dlc <= 8 else 0
        return f"{head}{ident}#R{dlc:X}" if dlc else f"{head}{ident}#R"
    return f"{head}{ident}#{data.hex().upper()}"


def parse_line(line: str) -> tuple[str, can.Message]:
    """(interface, message) from one candump -L line (newline and surrounding blanks ignored).

    Also accepts the `` R`` / `` T`` direction suffix python-can writes and the ``_<dlc>`` suffix
    can-utils writes for a classic DLC above 8 (the raw DLC is then not kept).

    :raises CandumpLineError: with the reason.
    """
    text = line.strip()
    is_rx = True
    if text.endswith((" R", " T")):
        is_rx = text.endswith(" R")
        text = text[:-2]
    m = _LINE_RE.match(text)
    if m is None:
        raise CandumpLineError("not '(<sec>.<usec>) <iface> <id>#<data>'")
    sec, usec, iface, ident, body = m.groups()
    timestamp = int(sec) + int(usec) / 1_000_000
    if len(ident) == 3:
        extended = False
        can_id = int(ident, 16)
        if can_id > 0x7FF:
            raise CandumpLineError(f"standard id {ident} above 7FF")
    elif len(ident) == 8:
        extended = True
        can_id = int(ident, 16)
    else:
        raise CandumpLineError(f"id {ident!r} must have 3 (standard) or 8 (extended) hex digits")
    if extended and can_id & CAN_ERR_FLAG:
        data = _hex_bytes(body, 8)
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id & 0x1FFFFFFF,
                                  is_error_frame=True, dlc=len(data), data=data, channel=iface, is_rx=is_rx,
                                  check=False)
    if extended and can_id > 0x1FFFFFFF:
        raise CandumpLineError(f"extended id {ident} has flag bits other than CAN_ERR_FLAG")
    if body.startswith("#"):
        if len(body) < 2 or body[1] not in "0123456789ABCDEFabcdef":
            raise CandumpLineError("CAN FD frame needs a flags digit after '##'")
        flags = int(body[1], 16)
        data = _hex_bytes(body[2:], 64)
        if len(data) not in _FD_LENGTHS:
            raise CandumpLineError(f"CAN FD data length {len(data)} is not a valid FD length")
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended,
                                  is_fd=True, bitrate_switch=bool(flags & CANFD_BRS),
                                  error_state_indicator=bool(flags & CANFD_ESI), data=data, channel=iface,
                                  is_rx=is_rx)
    if body[:1] in ("R", "r"):
        rest = body[1:]
        if rest == "":
            dlc = 0
        elif len(rest) == 1 and rest in "012345678":
            dlc = int(rest)
        elif len(rest) == 3 and rest[:2] == "8_" and rest[2] in "9ABCDEFabcdef":
            dlc = 8  # raw DLC 9-F (len8_dlc) on a remote frame: not kept
        else:
            raise CandumpLineError(f"remote frame DLC {rest!r} must be one digit 0-8 (or 8_<9-F>)")
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended,
                                  is_remote_frame=True, dlc=dlc, channel=iface, is_rx=is_rx)
    hexpart, us, raw_dlc = body.partition("_")
    data = _hex_bytes(hexpart, 8)
    if us and (len(data) != 8 or len(raw_dlc) != 1 or raw_dlc not in "9ABCDEFabcdef"):
        raise CandumpLineError(f"raw DLC suffix '_{raw_dlc}' only allowed on 8 bytes, digit 9-F")
    return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended, data=data,
                              channel=iface, is_rx=is_rx)

# classic candump: [(stamp)] iface [RX|TX B|- E|-] id [len] data|remote request [ERRORFRAME] ['ascii']
_CLASSIC_RE = re.compile(
    r"^(?:\((?P<ts>[^)]*)\)\s+)?(?P<iface>\S+)\s+(?:(?P<dir>RX|TX)\s+(?P<brs>[B-])\s+(?P<esi>[E-])\s+)?"
    r"(?P<id>[0-9A-Fa-f]+)\s+\[(?P<len>[0-9]{1,2})\]\s*(?P<rest>.*)$")
_CLASSIC_DATA_RE = re.compile(r"^((?:[0-9A-Fa-f]{2}(?: |$))*)\s*(?P<tail>.*)$")
_STAMP_RE = re.compile(r"^[0-9]+\.[0-9]{6}$")
_DATE_STAMP_RE = re.compile(r"^[0-9]{4}-[0-9]{2}-[0-9]{2} [0-9]{2}:[0-9]{2}:[0-9]{2}\.[0-9]{6}$")


def _classic_stamp(text: str | None) -> float:
    if text is None:
        return 0.0
    if _STAMP_RE.match(text):
        sec, usec = text.split(".")
        return int(sec) + int(usec) / 1_000_000
    if _DATE_STAMP_RE.match(text):  # -tA: local time, as candump prints it (localtime_r)
        return datetime.strptime(text, "%Y-%m-%d %H:%M:%S.%f").timestamp()
    raise CandumpLineError(f"timestamp ({text}) is neither (<sec>.<usec>) nor (YYYY-MM-DD hh:mm:ss.<usec>)")


def parse_classic_line(line: str) -> tuple[str, can.Message]:
    """(interface, message) from one line of classic candump output (see the module docstring).

    Without a timestamp the message is stamped 0.0. A ``-td`` (delta) stamp is read as it is written.

    :raises CandumpLineError: with the reason.
    """
    text = line.strip()
    m = _CLASSIC_RE.match(text)
    if m is None:
        raise CandumpLineError("not '[(<stamp>)] <iface> <id> [<len>] <data>' (classic candump)")
    timestamp = _classic_stamp(m["ts"])
    iface, ident, length_text, rest = m["iface"], m["id"], m["len"], m["rest"].strip()
    is_rx = m["dir"] != "TX"
    if len(ident) == 3:
        extended, can_id = False, int(ident, 16)
        if can_id > 0x7FF:
            raise CandumpLineError(f"standard id {ident} above 7FF")
    elif len(ident) == 8:
        extended, can_id = True, int(ident, 16)
    else:
        raise CandumpLineError(f"id {ident!r} must have 3 (standard) or 8 (extended) hex digits")
    fd = len(length_text) == 2  # candump prints " [%d] " for classic CAN, "[%02d] " for CAN FD
    length = int(length_text)
    if rest.startswith("remote request"):
        if fd or length > 8:
            raise CandumpLineError("a remote frame is classic CAN with a length of at most 8")
        if extended and can_id & CAN_ERR_FLAG:
            raise CandumpLineError("an error frame cannot be a remote frame")
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended,
                                  is_remote_frame=True, dlc=length, channel=iface, is_rx=is_rx)
    dm = _CLASSIC_DATA_RE.match(rest)
    assert dm is not None  # every string matches: the data group may be empty
    data = _hex_bytes(dm[1].replace(" ", ""), 64 if fd else 8)
    tail = dm["tail"]
    if len(data) != length:
        raise CandumpLineError(f"[{length_text}] but {len(data)} data bytes"
                               + (f" (then {tail[:20]!r})" if tail else ""))
    if extended and can_id & CAN_ERR_FLAG:
        if tail and not tail.startswith("ERRORFRAME"):
            raise CandumpLineError(f"unexpected {tail[:20]!r} after the data of an error frame")
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id & 0x1FFFFFFF, is_error_frame=True,
                                  dlc=len(data), data=data, channel=iface, is_rx=is_rx, check=False)
    if extended and can_id > 0x1FFFFFFF:
        raise CandumpLineError(f"extended id {ident} has flag bits other than CAN_ERR_FLAG")
    if tail and not (tail.startswith("'") and tail.endswith("'")):
        raise CandumpLineError(f"unexpected {tail[:20]!r} after the data")
    if fd:
        if len(data) not in _FD_LENGTHS:
            raise CandumpLineError(f"CAN FD data length {len(data)} is not a valid FD length")
        return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended, is_fd=True,
                                  bitrate_switch=m["brs"] == "B", error_state_indicator=m["esi"] == "E",
                                  data=data, channel=iface, is_rx=is_rx)
    return iface, can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended, data=data,
                              channel=iface, is_rx=is_rx)


def format_classic_line(msg: can.Message, interface: str = "vcan0", timestamp: float | None = None) -> str:
    """One line of classic candump output for msg (``candump -ta``: the stamp, then the frame), no newline.

    Written as can-utils' ``candump -ta`` prints it (without ``-x``: the direction and the FD flags BRS /
    ESI are not written, so they do not survive a round trip).

    :raises CandumpLineError: the interface name contains blanks, or the timestamp is negative.
    """
    if not _IFACE_RE.match(interface):
        raise CandumpLineError(f"interface name {interface!r} must be non-empty without blanks")
    head = f" {_timestamp((msg.timestamp if timestamp is None else timestamp) or 0.0)}  {interface}  "
    data = bytes(msg.data or b"")
    if msg.is_error_frame:
        ident = f"{(CAN_ERR_FLAG | (msg.arbitration_id & 0x1FFFFFFF)):08X}"
    else:
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_fd:
        return f"{head}{ident}  [{len(data):02d}] " + "".join(f" {b:02X}" for b in data)
    if msg.is_remote_frame:
        dlc = msg.dlc if 0 <= msg.dlc <= 8 else 0
        return f"{head}{ident}   [{dlc}]  remote request"
    body = f"{head}{ident}   [{len(data)}] " + "".join(f" {b:02X}" for b in data)
    if msg.is_error_frame:
        body += f"{'ERRORFRAME':>{3 * (8 - len(data)) + 13}}"
    return body


def read_classic_log(source: str | Path | Iterable[str]) -> Iterator[LogFrame | LogError]:
    """Every line of classic candump output as a LogFrame or a LogError (as :func:`read_log`).

    Blank lines are skipped, and so are the indented lines ``candump -e`` prints under an error frame.
    """
    if isinstance(source, str | Path):
        path = Path(source)
        with path.open(encoding="utf-8", errors="strict") as fh:
            try:
                yield from _read_lines(fh, parse_classic_line)
            except UnicodeDecodeError as exc:
                raise UnicodeDecodeError(exc.encoding, exc.object, exc.start, exc.end,
                                         f"{path}: {exc.reason}") from exc
    else:
        yield from _read_lines(source, parse_classic_line)


def _hex_bytes(text: str, max_len: int) -> bytes:
    if len(text) % 2:
        raise CandumpLineError(f"odd number of hex digits in data {text!r}")
    try:
        data = bytes.fromhex(text)
    except ValueError:
        raise CandumpLineError(f"data {text!r} is not hex") from None
    if len(data) > max_len:
        raise CandumpLineError(f"{len(data)} data bytes, at most {max_len}")
    return data


def read_log(source: str | Path | Iterable[str]) -> Iterator[LogFrame | LogError]:
    """Every line of a candump -L log as a LogFrame or a LogError; blank lines are skipped.

    source is a path or an iterable of lines (an open text file, a list). Never raises for a bad line;
    an unreadable file (missing, not UTF-8) raises ``OSError`` / ``UnicodeDecodeError`` naming the path.
    """
    if isinstance(source, str | Path):
        path = Path(source)
        with path.open(encoding="utf-8", errors="strict") as fh:
            try:
                yield from _read_lines(fh)
            except UnicodeDecodeError as exc:
                raise UnicodeDecodeError(exc.encoding, exc.object, exc.start, exc.end,
                                         f"{path}: {exc.reason}") from exc
    else:
        yield from _read_lines(source)


def read_any_candump(source: Iterable[str]) -> Iterator[LogFrame | LogError]:
    """Lines of candump -L or of classic candump output, told apart by the first line that reads as either
    (then every line is read as that one; a line before it that reads as neither is a LogError)."""
    yield from _read_lines(source, None)


def _read_lines(lines: Iterable[str], parse: Callable[[str], tuple[str, can.Message]] | None = parse_line
                ) -> Iterator[LogFrame | LogError]:
    """parse None: candump -L or classic, whichever the first readable line is."""
    after_error_frame = False
    for no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if after_error_frame and line.startswith("\t"):
            continue  # candump -e: the error frame explained on indented lines below it
        after_error_frame = False
        try:
            if parse is None:
                try:
                    iface, msg = parse_line(line)
                    parse = parse_line
                except CandumpLineError as exc_l:
                    try:
                        iface, msg = parse_classic_line(line)
                        parse = parse_classic_line
                    except CandumpLineError as exc_c:
                        raise CandumpLineError(f"neither candump -L ({exc_l}) nor classic candump ({exc_c})"
                                               ) from None
            else:
                iface, msg = parse(line)
        except CandumpLineError as exc:
            yield LogError(no, line.strip(), str(exc))
        except ValueError as exc:  # can.Message's own checks
            yield LogError(no, line.strip(), f"invalid frame: {exc}")
        else:
            after_error_frame = msg.is_error_frame and parse is parse_classic_line
            yield LogFrame(no, iface, msg)


class CandumpWriter(can.Listener):
    """Write frames to a candump -L log (a path, opened for writing, or an open text file).

    Also a python-can ``Listener``: ``can.Notifier(bus, [CandumpWriter(path)])`` records a bus. Frames
    that cannot be written (e.g. a negative timestamp) are counted in ``skipped``, never raised from
    ``on_message_received``.

    :param interface: the name written on every line; None writes each frame's ``channel`` instead
        (``int`` n as ``can<n>``, like python-can).
    """

    def __init__(self, file: str | Path | IO[str], interface: str | None = "vcan0", *,
                 append: bool = False) -> None:
        if isinstance(file, str | Path):
            self._fh: IO[str] = open(file, "a" if append else "w", encoding="ascii", newline="\n")  # noqa: SIM115
            self._owns = True
        else:
            self._fh = file
            self._owns = False
        if interface is not None and not _IFACE_RE.match(interface):
            raise ValueError(f"CandumpWriter: interface name {interface!r} must be non-empty without blanks")
        self.interface = interface
        #: frames written
        self.written = 0
        #: frames that could not be written (bad timestamp or channel name)
        self.skipped = 0
        self._closed = False

    def _iface(self, msg: can.Message) -> str:
        if self.interface is not None:
            return self.interface
        ch = msg.channel
        if isinstance(ch, int) or (isinstance(ch, str) and ch.isdigit()):
            return f"can{ch}"
        return str(ch) if ch else "vcan0"

    def write(self, msg: can.Message, timestamp: float | None = None) -> None:
        """Write one line (stamped ``timestamp`` s, None: ``msg.timestamp``).

        :raises CandumpLineError: the frame cannot be written.
        """
        if self._closed:
            raise ValueError("CandumpWriter: write after stop()")
        self._fh.write(format_line(msg, self._iface(msg), timestamp) + "\n")
        self.written += 1

    def on_message_received(self, msg: can.Message) -> None:
        """Listener hook: write the frame, count it in ``skipped`` if it cannot be written."""
        try:
            self.write(msg)
        except (CandumpLineError, ValueError):
            self.skipped += 1

    def flush(self) -> None:
        """Flush the file."""
        self._fh.flush()

    def stop(self) -> None:
        """Flush and close the file if this writer opened it (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._fh.flush()
        if self._owns:
            self._fh.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
