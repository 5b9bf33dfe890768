"""Every CAN log format python-can has, read as one stream of ``LogFrame | LogError`` and written from frames.

:func:`open_log` picks the reader by the file's extension, and by its content where the extension does not
say (``.log``, ``.txt``, any other name, standard input): candump -L and classic candump output (this
project's readers, :mod:`cangrip.dbc.candump`), Vector ASC, PEAK TRC and python-can CSV are told apart by
their first lines. Vector BLF, ASAM MF4 (needs ``asammdf``: ``pip install cangrip[mf4]``) and python-can's
SQLite ``.db`` are binary and go by their extension. Every reader streams (memory does not grow with the
log) and never raises for a bad line or record: it yields a :class:`LogError` naming it and goes on
(a text log after the bad line; a binary log cannot be resynchronised, so its last error says where the
rest was lost). A file that cannot be read as a log at all (a binary file where text is expected, a
``.blf`` that is not BLF, an unknown extension to write) raises :class:`LogReadError`, one line naming
the file. :func:`write_log` writes frames in any of these formats (through ``can.Logger`` for python-can's).

python-can's text readers stop at the first line they cannot parse; here each one reads the lines through a
counting iterator (so every frame and error has its line number) and is started again after a bad line
with the header it needs (ASC: the number base; TRC: the ``;$`` header lines; CSV: the column line).
"""

from __future__ import annotations

import importlib.util
import itertools
import struct
import sys
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
from can.io.generic import MessageReader

from cangrip.dbc.candump import (
    CandumpLineError,
    CandumpWriter,
    LogError,
    LogFrame,
    format_classic_line,
    read_any_candump,
)

__all__ = [
    "FORMATS",
    "LogFormat",
    "LogReadError",
    "LogReader",
    "WriteResult",
    "format_for_write",
    "open_log",
    "write_log",
]


class LogReadError(ValueError):
    """A file that cannot be read (or written) as a CAN log at all; the message names it and says why."""


@dataclass(frozen=True)
class LogFormat:
    """One log format: its name, the extension that selects it, what it keeps, its timestamp resolution."""

    name: str
    ext: str
    title: str
    binary: bool
    resolution: str
    keeps: str
    needs: str = ""
    """a module that must be importable to read or write it ("" = none)"""

    def available(self) -> bool:
        """True when its reader and writer can run here (``needs`` importable)."""
        return not self.needs or importlib.util.find_spec(self.needs) is not None


#: every format, by name (the docs table in docs/replay.md says the same)
FORMATS: dict[str, LogFormat] = {f.name: f for f in (
    LogFormat("candump", ".log", "candump -L (can-utils log file)", False, "1 us",
              "everything: id, flags, DLC, data, FD flags, interface name"),
    LogFormat("classic", ".txt", "classic candump output (candump -ta)", False, "1 us",
              "id, data, remote DLC, error frames, FD length, interface name; not BRS/ESI nor the direction"),
    LogFormat("asc", ".asc", "Vector ASC", False, "1 us, relative to the first frame",
              "id, flags, DLC, data, FD flags, direction, channel number; error frames lose id and data"),
    LogFormat("blf", ".blf", "Vector BLF (binary)", True,
              "1 ns (before 1990: relative to the first frame, truncated to 1 ms)",
              "id, flags, DLC, data, FD flags, direction, channel number"),
    LogFormat("trc", ".trc", "PEAK TRC 2.1", False, "1 us",
              "id, DLC, data, direction, channel number; error, remote and CAN FD frames are not written"),
    LogFormat("csv", ".csv", "python-can CSV", False, "exact (repr of the float)",
              "id, extended/remote/error flags, DLC, data; not FD flags, direction nor channel"),
    LogFormat("db", ".db", "python-can SQLite (binary)", True, "exact (a REAL)",
              "id, flags, DLC, data; not FD flags, direction nor channel"),
    LogFormat("mf4", ".mf4", "ASAM MDF 4 (binary; needs asammdf)", True,
              "float64 offset from the time of writing: 1 ns for stamps near it, 0.25 us for a run's sim time",
              "id, flags, DLC, data, FD flags, direction, channel number", needs="asammdf"),
)}
_BY_EXT = {f.ext: f for f in FORMATS.values()}

#: bytes read to tell a text file from a binary one and to find a text log's format
SNIFF_BYTES = 64 * 1024
_MAGIC = {b"LOGG": "blf", b"MDF     ": "mf4", b"SQLite format 3\0": "db"}


@dataclass
class WriteResult:
    """What :func:`write_log` wrote: frames written, frames the format cannot hold (by reason)."""

    path: Path
    format: LogFormat
    written: int = 0
    dropped: Counter[str] = field(default_factory=Counter)


# ---------------------------------------------------------------------------------------------- reading


class _Lines:
    """An iterator over a text log's lines that counts them; lines pushed back in front are not counted."""

    def __init__(self, lines: Iterable[str]) -> None:
        self._it = iter(lines)
        self._front: list[str] = []
        self._again: str | None = None
        self.line_no = 0
        self.last = ""
        self.meta: list[str] = []  # TRC: the ";$" header lines seen

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._front:
            return self._front.pop(0)
        if self._again is not None:
            line, self._again = self._again, None
            self.line_no += 1
            return line
        line = next(self._it)
        self.line_no += 1
        self.last = line
        if line.startswith(";$"):
            self.meta.append(line)
        return line

    def push(self, lines: list[str]) -> None:
        """Lines to give before the file's next one (a header for a reader started again)."""
        self._front[:0] = lines

    def unread(self, line: str) -> None:
        """Give the file's last line again (counted again when it is read)."""
        self._again = line
        self.line_no -= 1

    def close(self) -> None:
        """python-can's readers close their file when done; the file is ours to close."""


#: exceptions a python-can reader raises on a bad line or record
_RECORD_ERRORS = (ValueError, IndexError, KeyError, TypeError, OverflowError, struct.error, zlib.error,
                  AttributeError, can.CanError, EOFError, OSError)


def _iface(msg: can.Message) -> str:
    ch = msg.channel
    if ch is None:
        return "-"
    if isinstance(ch, int):
        return f"can{ch}"
    return str(ch)


def _asc_header(lines: _Lines) -> list[str]:
    """Read an ASC file's header lines (date, base, comments, internal events) and return the header to give
    each python-can ASCReader (it would drop the first frame of a header without 'internal events logged')."""
    base, stamps = "hex", "absolute"
    for line in lines:
        text = line.strip().lower()
        if text.startswith("base "):
            words = text.split()
            base = words[1] if len(words) > 1 and words[1] in ("hex", "dec") else base
            if len(words) > 3 and words[2] == "timestamps" and words[3] in ("absolute", "relative"):
                stamps = words[3]
        elif not (text == "" or text.startswith(("date ", "//")) or text.endswith("internal events logged")):
            lines.unread(line)
            break
    return [f"base {base}  timestamps {stamps}\n", "internal events logged\n"]


def _text_reader(fmt: LogFormat, lines: _Lines) -> Iterator[LogFrame | LogError]:
    """A python-can text reader over counted lines, started again after each bad line."""
    make: Callable[[Any], MessageReader]
    if fmt.name == "asc":
        header = _asc_header(lines)
        first: list[str] = header

        def make(f: Any) -> MessageReader:
            return can.ASCReader(f)
    elif fmt.name == "trc":
        first, header = [], []

        def make(f: Any) -> MessageReader:
            return can.TRCReader(f)
    else:  # csv
        first, header = [], ["timestamp,arbitration_id,extended,remote,error,dlc,data\n"]

        def make(f: Any) -> MessageReader:
            return can.CSVReader(f)
    push = first
    last_error_at = -1
    while True:
        lines.push(push)
        try:
            for msg in make(lines):
                yield LogFrame(lines.line_no, _iface(msg), msg)
            return
        except NotImplementedError as exc:  # e.g. a TRC file version python-can cannot read
            raise LogReadError(f"{fmt.title}: {exc}") from None
        except _RECORD_ERRORS as exc:
            if lines.line_no == last_error_at:  # nothing more read since the last error: the end
                return
            last_error_at = lines.line_no
            yield LogError(lines.line_no, lines.last.strip(), f"{fmt.title}: {type(exc).__name__}: {exc}")
        push = header if fmt.name != "trc" else list(lines.meta)


def _binary_reader(fmt: LogFormat, path: Path) -> Iterator[LogFrame | LogError]:
    opener: dict[str, Callable[[str], MessageReader]] = {
        "blf": can.BLFReader, "db": can.SqliteReader, "mf4": can.MF4Reader}
    try:
        reader = opener[fmt.name](str(path))
    except OSError:
        raise
    except Exception as exc:  # python-can raises what the format's parser raises
        raise LogReadError(f"{path}: not a {fmt.title} file ({type(exc).__name__}: {exc})") from None
    n = 0
    try:
        try:
            for msg in reader:
                n += 1
                yield LogFrame(n, _iface(msg), msg, unit="record")
        except Exception as exc:  # a corrupt record: nothing after it can be found again
            yield LogError(n + 1, "", f"{fmt.title}: {type(exc).__name__}: {exc} (the rest of the file is not read)",
                           unit="record")
            return
        if fmt.name == "blf":
            claimed, actual = getattr(reader, "file_size", 0), path.stat().st_size
            if claimed > actual:
                yield LogError(n + 1, "", f"Vector BLF: truncated: the header says {claimed} bytes, the file has "
                                          f"{actual}; the frames after record {n} are lost", unit="record")
    finally:
        reader.stop()


def _sniff_line(line: str) -> str | None:
    """The format one line of a text log shows (asc, trc, csv, candump -L or classic), or None if it shows none."""
    text = line.strip()
    if not text or text.startswith("//"):
        return None  # blank, or an ASC comment before the header, or anything
    low = text.lower()
    if low.startswith(("date ", "base ", "begin triggerblock", "internal events logged",
                       "no internal events logged")):
        return "asc"
    if text.startswith(";"):
        return "trc"
    if low.startswith("timestamp,arbitration_id"):
        return "csv"
    return "candump" if "#" in text else "classic"  # (either is read by read_any_candump)


#: how many lines may pass before a text log's format is decided (then: candump)
SNIFF_LINES = 50


def _sniff_text(head: str) -> str:
    """The format of a text log from its first lines: asc, trc, csv, or candump (-L or classic)."""
    for line in head.splitlines()[:SNIFF_LINES]:
        fmt = _sniff_line(line)
        if fmt is not None:
            return fmt
    return "candump"


#: the bytes of text: printable, UTF-8 lead and continuation bytes, tab, newlines, form feed, ESC (colours)
_TEXT_BYTES = bytes(range(32, 256)) + b"\t\n\r\f\v\x1b"


def _check_text(path: Path, head: bytes) -> None:
    """LogReadError when the head of a file given as text is binary: a known binary magic, or more than
    1 in 20 of its bytes NUL / control characters / not UTF-8 (a few, e.g. a corrupt line, are a bad line)."""
    magic = next((name for m, name in _MAGIC.items() if head.startswith(m)), None)
    hint = f" (it is {FORMATS[magic].title}: name it *{FORMATS[magic].ext})" if magic else ""
    bad = len(head.translate(None, delete=_TEXT_BYTES))
    bad += head.decode("utf-8", errors="replace").count("\ufffd")
    if magic or bad > len(head) // 20:
        why = hint or f" ({bad} of its first {len(head)} bytes are not text)"
        raise LogReadError(f"{path}: a binary file, not a text log{why}")


class LogReader:
    """The frames of one log (see :func:`open_log`): iterate it once; ``format`` is known once iteration started."""

    def __init__(self, source: str | Path | Iterable[str], *, fmt: str | None = None, name: str | None = None
                 ) -> None:
        if fmt is not None and fmt not in FORMATS:
            raise LogReadError(f"unknown log format {fmt!r}: one of {', '.join(FORMATS)}")
        self.source = source
        self.format: LogFormat | None = FORMATS[fmt] if fmt else None
        self.name = name or ("<stdin>" if source == "-" else str(source) if isinstance(source, str | Path)
                             else "<lines>")
        self._fmt = fmt

    def __iter__(self) -> Iterator[LogFrame | LogError]:
        src = self.source
        if isinstance(src, str | Path) and str(src) != "-":
            yield from self._read_path(Path(src))
            return
        lines: Iterable[str] = sys.stdin if src == "-" else src  # type: ignore[assignment]
        it = iter(lines)
        head_lines: list[str] = []
        sniffed = None
        for line in it:  # line by line, so that a live pipe (candump | cangrip decode -) streams from its first frame
            head_lines.append(line)
            sniffed = _sniff_line(line)
            if sniffed is not None or len(head_lines) >= SNIFF_LINES:
                break
        fmt = self.format or FORMATS[sniffed or "candump"]
        if fmt.binary:
            raise LogReadError(f"{self.name}: {fmt.title} cannot be read from a stream; give the file")
        self.format = fmt
        yield from self._read_text(fmt, itertools.chain(head_lines, it))

    def _read_path(self, path: Path) -> Iterator[LogFrame | LogError]:
        fmt = self.format or _BY_EXT.get(path.suffix.lower())
        if fmt is not None and fmt.binary:
            if not fmt.available():
                raise LogReadError(f"{path}: reading {fmt.title} needs the {fmt.needs} package "
                                   "(pip install 'cangrip[mf4]')")
            self.format = fmt
            yield from _binary_reader(fmt, path)
            return
        with path.open("rb") as fb:
            head = fb.read(SNIFF_BYTES)
        _check_text(path, head)
        if fmt is None or fmt.name in ("candump", "classic"):  # .log, .txt, anything else: by content
            fmt = FORMATS[_sniff_text(head.decode("utf-8", errors="replace"))]
        self.format = fmt
        # past the head a bad byte only spoils its line (shown as U+FFFD, a bad line), as decode always did
        with path.open(encoding="utf-8", errors="replace", newline=None) as fh:
            yield from self._read_text(fmt, fh)

    @staticmethod
    def _read_text(fmt: LogFormat, lines: Iterable[str]) -> Iterator[LogFrame | LogError]:
        if fmt.name in ("candump", "classic"):
            yield from read_any_candump(lines)
        else:
            yield from _text_reader(fmt, _Lines(lines))


def open_log(source: str | Path | Iterable[str], *, fmt: str | None = None, name: str | None = None) -> LogReader:
    """The frames of a CAN log in any format of :data:`FORMATS`, as ``LogFrame | LogError`` (streamed).

    :param source: a path, ``"-"`` (standard input: a text format, found from its first lines), or an
        iterable of lines (an open text file).
    :param fmt: a name of :data:`FORMATS` to use instead of the extension / content.
    :raises LogReadError: (while iterating) not readable as a log at all, one line naming the file.
    :raises OSError: the file cannot be opened.
    """
    return LogReader(source, fmt=fmt, name=name)


# ---------------------------------------------------------------------------------------------- writing


def format_for_write(name: str | Path) -> LogFormat:
    """The format a file name asks for (by its extension), or LogReadError naming the choices."""
    ext = Path(name).suffix.lower()
    fmt = _BY_EXT.get(ext)
    if fmt is None:
        choices = ", ".join(f.ext for f in FORMATS.values())
        raise LogReadError(f"{name}: unknown log extension {ext or '(none)'!r}: one of {choices}")
    if not fmt.available():
        raise LogReadError(f"{name}: writing {fmt.title} needs the {fmt.needs} package (pip install 'cangrip[mf4]')")
    return fmt


class _ClassicWriter(can.Listener):
    def __init__(self, path: Path) -> None:
        self._fh: IO[str] = open(path, "w", encoding="ascii", newline="\n")  # noqa: SIM115

    def on_message_received(self, msg: can.Message) -> None:
        ch = msg.channel
        iface = f"can{ch}" if isinstance(ch, int) else str(ch) if ch else "vcan0"
        self._fh.write(format_classic_line(msg, iface) + "\n")

    def stop(self) -> None:
        self._fh.close()


def _cannot_hold(fmt: LogFormat, msg: can.Message) -> str | None:
    """Why ``fmt`` cannot hold ``msg`` (python-can's writer would drop or mangle it), or None."""
    if fmt.name == "trc":
        if msg.is_error_frame:
            return "error frame"
        if msg.is_remote_frame:
            return "remote frame"
        if msg.is_fd:
            return "CAN FD frame"
    if fmt.name in ("csv", "db") and msg.is_fd:
        return "CAN FD frame"
    return None


def write_log(frames: Iterable[can.Message], path: str | Path, *, fmt: str | None = None) -> WriteResult:
    """Write frames to ``path`` in the format its extension names (or ``fmt``); frames the format cannot
    hold are counted in ``dropped``, never written half.

    candump -L (``.log``) and classic candump (``.txt``) are written by this project's writers, the
    others by python-can's (``can.Logger``). :raises LogReadError: unknown extension or format.
    """
    p = Path(path)
    f = FORMATS[fmt] if fmt in FORMATS else format_for_write(p) if fmt is None else None
    if f is None:
        raise LogReadError(f"unknown log format {fmt!r}: one of {', '.join(FORMATS)}")
    result = WriteResult(p, f)
    writer: can.Listener
    if f.name == "candump":
        writer = CandumpWriter(p, interface=None)
        put: Callable[[can.Message], None] = writer.write
    elif f.name == "classic":
        writer = _ClassicWriter(p)
        put = writer.on_message_received
    else:
        if f.name == "db":
            p.unlink(missing_ok=True)  # python-can's SqliteWriter would add to the table of an existing file
        writer = can.Logger(p)
        put = writer.on_message_received
    try:
        for msg in frames:
            why = _cannot_hold(f, msg)
            if why is None:
                try:
                    put(msg)
                except CandumpLineError as exc:
                    why = str(exc)
            if why is None:
                result.written += 1
                if result.written % 10_000 == 0:
                    _drain(writer)
            else:
                result.dropped[why] += 1
    finally:
        _drain(writer)
        writer.stop()
    return result


def _drain(writer: can.Listener) -> None:
    """python-can's SqliteWriter writes from a thread in batches of 501 and, once stopped, writes only the
    batch it holds (the rest of its queue is lost): wait until the thread has taken every frame queued."""
    if isinstance(writer, can.SqliteWriter):
        while not writer.buffer.empty() and writer._writer_thread.is_alive():
            time.sleep(0.005)
