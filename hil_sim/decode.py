"""`cangrip decode LOG`: every frame of a CAN log decoded through gripper.dbc, bad lines named.

The log is read with ``dbc.logs.open_log``: candump -L, classic candump output, Vector ASC and BLF, PEAK
TRC, python-can CSV and SQLite, MF4 (python-can's ``CanutilsLogReader`` stops at the first malformed line;
``open_log`` yields a ``LogError`` with the line (or record) number and reason instead). A line that does
not parse is reported and skipped; a frame goes through :meth:`dbc.Protocol.decode` (or a stateful
receiver with ``--sequence``) and is printed accepted or rejected with its reason. Exit status 0; 1 with a
one-line error when the file cannot be opened or holds no CAN frame; 2 when it is no log at all (a binary
file where text is expected, a ``.blf`` that is not BLF).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections import Counter
from collections.abc import Iterable, Iterator

import can

from cangrip import dbc
from cangrip.dbc.candump import LogError, LogFrame
from cangrip.dbc.logs import LogReadError, open_log

HELP = ("decode a CAN log (candump, ASC, BLF, TRC, CSV, ...) through gripper.dbc; bad lines and rejected frames "
        "are named, never fatal")

def _fmt_value(value: float | None, sig: dbc.SignalInfo | None) -> str:
    if value is None:
        return "none"
    if sig is None:
        return f"{value}"
    if sig.kind == "enum":
        return sig.choices.get(int(value), str(value))
    if sig.kind == "bitfield":
        names = [n for bit, n in sorted(sig.choices.items()) if int(value) & bit]
        return "|".join(names) if names else "0"
    if sig.kind == "scaled":
        digits = max(0, -int(f"{sig.scale:e}".split("e")[1]))
        return f"{value:.{digits}f}{' ' + sig.unit if sig.unit else ''}"
    if sig.kind == "float32":
        return f"{value:.7g}"
    return f"{int(value)}"


def _fmt_id(msg: can.Message) -> str:
    return f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"


def decode_stream(proto: dbc.Protocol, lines: Iterable[str] | Iterable[LogFrame | LogError], *, as_json: bool,
                  sequence: bool, out: list[str] | None = None) -> Counter[str]:
    """Decode every line (candump text) or item of :func:`open_log`, print (or append to ``out``) one result
    per line, return the counts."""
    counts: Counter[str] = Counter()
    receiver = proto.receiver() if sequence else None

    def emit(text: str) -> None:
        if out is None:
            print(text)
        else:
            out.append(text)

    for item in _items(lines):
        if isinstance(item, LogError):
            counts["malformed_line"] += 1
            if as_json:
                emit(json.dumps({item.unit: item.line_no, "malformed": item.reason, "text": item.line[:200]}))
            else:
                shown = "".join(c if c.isprintable() else "?" for c in item.line[:120])
                what = "LINE" if item.unit == "line" else item.unit.upper()
                emit(f"{item.unit} {item.line_no}: MALFORMED {what} ({item.reason}){': ' + shown if shown else ''}")
            continue
        msg, line_no, channel, unit = item.msg, item.line_no, item.interface, item.unit
        counts["frames"] += 1
        result = receiver.receive(msg) if receiver is not None else proto.decode(msg)
        data_hex = bytes(msg.data).hex().upper()
        if isinstance(result, dbc.Rejected):
            counts["rejected"] += 1
            counts[f"rejected.{result.reason.value}"] += 1
            if as_json:
                emit(json.dumps({unit: line_no, "t": msg.timestamp, "channel": channel,
                                 "id": msg.arbitration_id, "name": result.name,
                                 "rejected": result.reason.value, "detail": result.detail,
                                 "data": data_hex}))
            else:
                what = f" {result.name}" if result.name else ""
                detail = f" ({result.detail})" if result.detail else ""
                emit(f"{unit} {line_no}: {msg.timestamp:.6f} {channel} {_fmt_id(msg)}{what} "
                     f"REJECTED {result.reason.value}{detail} data={data_hex or '-'}")
            continue
        counts["accepted"] += 1
        info = proto.messages[result.name]
        sigs = {s.name: s for s in info.signals}
        if as_json:
            obj: dict[str, object] = {unit: line_no, "t": msg.timestamp, "channel": channel,
                                      "id": msg.arbitration_id, "name": result.name, "base": result.base,
                                      "finger": result.finger, "values": result.values}
            if result.counter is not None:
                obj["counter"] = result.counter
            emit(json.dumps(obj))
        else:
            body = " ".join(f"{k}={_fmt_value(v, sigs.get(k))}" for k, v in result.values.items())
            ctr = f" [ctr {result.counter}]" if result.counter is not None else ""
            emit(f"{unit} {line_no}: {msg.timestamp:.6f} {channel} {_fmt_id(msg)} {result.name}{ctr} "
                 f"{body}")
    return counts


def _items(source: Iterable[str] | Iterable[LogFrame | LogError]) -> Iterator[LogFrame | LogError]:
    """The items of an ``open_log`` stream as they are; lines of text read as candump (-L or classic)."""
    it = iter(source)
    first = next(it, None)
    if first is None:
        return
    if isinstance(first, LogFrame | LogError):
        yield first
        yield from (x for x in it if not isinstance(x, str))
    else:
        yield from open_log(itertools.chain([first], (x for x in it if isinstance(x, str))))


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip decode``."""
    parser.add_argument("log", help="log file: .log/.txt (candump -L or classic), .asc, .blf, .trc, .csv, .db, "
                                    ".mf4 ('-' = standard input, a text format)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line, then a summary object")
    parser.add_argument("--sequence", action="store_true",
                        help="also check E2E counters and age per frame id, as a receiving node does")
    parser.add_argument("--dbc", default=None, help="DBC file (default: the package's gripper.dbc)")


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip decode``; 0, or 1 when the log (or the DBC) cannot be read or holds no frame the DBC
    decodes, 2 when it is not a log."""
    try:
        proto = dbc.load_protocol(args.dbc)
    except dbc.ProtocolError as exc:
        print(f"cangrip decode: {exc}", file=sys.stderr)
        return 1
    reader = open_log(args.log)
    try:
        counts = decode_stream(proto, reader, as_json=args.json, sequence=args.sequence)
    except LogReadError as exc:
        print(f"cangrip decode: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of standard output left (`| head`): not a fault of the log
        raise
    except OSError as exc:
        print(f"cangrip decode: cannot read {args.log}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except UnicodeDecodeError as exc:  # standard input that is not UTF-8
        print(f"cangrip decode: cannot read {args.log}: not UTF-8 text ({exc.reason})", file=sys.stderr)
        return 2
    if counts["frames"] == 0:  # nothing decoded is an error, never "0 frames" with exit 0
        fmt = reader.format.title if reader.format else "a log"
        hint = ("; expected candump -L lines like '(1.000000) vcan0 123#DEADBEEF' or classic candump lines"
                if reader.format is None or reader.format.name in ("candump", "classic") else "")
        print(f"cangrip decode: {args.log}: no CAN frame in it (read as {fmt}; {counts['malformed_line']} "
              f"malformed lines{hint})", file=sys.stderr)
        return 1
    by_reason = {k.split(".", 1)[1]: v for k, v in sorted(counts.items()) if k.startswith("rejected.")}
    if counts["accepted"] == 0:  # frames, but none of this DBC's: nothing was decoded, an error
        why = ", ".join(f"{reason} {n}" for reason, n in by_reason.items())
        print(f"cangrip decode: {args.log}: no frame of the DBC in it ({counts['frames']} frames, all rejected: "
              f"{why})", file=sys.stderr)
        return 1
    if args.json:
        summary = {"frames": counts["frames"], "accepted": counts["accepted"], "rejected": counts["rejected"],
                   "malformed_lines": counts["malformed_line"], "rejected_by_reason": by_reason}
        print(json.dumps({"summary": summary}))
    else:
        reasons = ", ".join(f"{k} {v}" for k, v in by_reason.items())
        print(f"-- {counts['frames']} frames: {counts['accepted']} accepted, {counts['rejected']} rejected"
              f"{' (' + reasons + ')' if reasons else ''}; {counts['malformed_line']} malformed lines")
    return 0
