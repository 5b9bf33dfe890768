"""`cangrip decode LOG`: every frame of a candump -L log decoded through gripper.dbc, bad lines named.

The log is read line by line here (python-can's ``CanutilsLogReader`` stops at the first malformed
line); each line is parsed the way python-can writes and reads the format: ``(t) channel id#data``
with an optional `` R``/`` T`` direction, ``id#R[dlc]`` for remote frames, ``id##<flags><data>`` for
CAN FD, a 3-digit id for 11-bit and an 8-digit id for 29-bit frames, ``CAN_ERR_FLAG`` (0x20000000) in
an 8-digit id for error frames. A line that does not parse is reported (line number and why) and
skipped; a frame that parses goes through :meth:`dbc.Protocol.decode` (or a stateful receiver with
``--sequence``) and is printed accepted or rejected with its reason. Exit status 0, or 1 with a
one-line error when the file cannot be read at all.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import can

import dbc

HELP = "decode a candump -L log through gripper.dbc; bad lines and rejected frames are named, never fatal"

CAN_ERR_FLAG = 0x20000000
_LINE = re.compile(r"^\((?P<t>[0-9]+(?:\.[0-9]*)?)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]+)#(?P<rest>\S*)"
                   r"(?:\s+(?P<dir>[RrTt]))?$")
_HEX = re.compile(r"^(?:[0-9A-Fa-f]{2})*$")


@dataclass(slots=True)
class LogFrame:
    """One parsed log line: the frame, its channel and its 1-based line number."""

    line: int
    channel: str
    msg: can.Message


@dataclass(slots=True)
class BadLine:
    """A line that is not a candump -L frame, with the reason."""

    line: int
    text: str
    reason: str


def parse_line(text: str, line_no: int = 0) -> LogFrame | BadLine | None:
    """Parse one candump -L line; None for a blank line. Never raises."""
    stripped = text.strip()
    if not stripped:
        return None
    m = _LINE.match(stripped)
    if m is None:
        return BadLine(line_no, stripped, "not '(time) channel id#data'")
    id_text, rest = m["id"], m["rest"]
    if len(id_text) not in (3, 8):
        return BadLine(line_no, stripped, f"id {id_text!r} must have 3 (11-bit) or 8 (29-bit) hex digits")
    can_id = int(id_text, 16)
    extended = len(id_text) == 8
    if not extended and can_id > 0x7FF:
        return BadLine(line_no, stripped, f"id {id_text} is over 0x7FF for a 3-digit (11-bit) id")
    timestamp = float(m["t"])
    is_rx = (m["dir"] or "R").upper() == "R"
    if extended and can_id & CAN_ERR_FLAG:
        if not _HEX.match(rest):
            return BadLine(line_no, stripped, "error frame data is not hex bytes")
        data = bytes.fromhex(rest)
        return LogFrame(line_no, m["ch"], can.Message(timestamp=timestamp, is_error_frame=True,
                                                      arbitration_id=can_id & 0x1FFFFFFF,
                                                      is_extended_id=True, data=data, dlc=len(data),
                                                      check=False))
    if can_id > 0x1FFFFFFF:
        return BadLine(line_no, stripped, f"id {id_text} is over 29 bits")
    is_fd = rest.startswith("#")
    if is_fd:
        if len(rest) < 2 or rest[1] not in "0123456789ABCDEFabcdef":
            return BadLine(line_no, stripped, "CAN FD frame without its flags digit")
        rest = rest[2:]
    if rest[:1] in ("R", "r") and not is_fd:
        dlc_text = rest[1:]
        if dlc_text and not (dlc_text.isdigit() and int(dlc_text) <= 8):
            return BadLine(line_no, stripped, f"remote frame length {dlc_text!r} is not 0..8")
        return LogFrame(line_no, m["ch"], can.Message(timestamp=timestamp, arbitration_id=can_id,
                                                      is_extended_id=extended, is_remote_frame=True,
                                                      dlc=int(dlc_text or 0), is_rx=is_rx, check=False))
    if not _HEX.match(rest):
        return BadLine(line_no, stripped, "data is not an even number of hex digits")
    data = bytes.fromhex(rest)
    if len(data) > 64:
        return BadLine(line_no, stripped, f"{len(data)} data bytes (more than CAN FD's 64)")
    return LogFrame(line_no, m["ch"], can.Message(timestamp=timestamp, arbitration_id=can_id,
                                                  is_extended_id=extended, is_fd=is_fd, data=data,
                                                  dlc=len(data), is_rx=is_rx, check=False))


def read_lines(lines: Iterable[str]) -> Iterator[LogFrame | BadLine]:
    """Parse every non-blank line of a candump -L log."""
    for number, text in enumerate(lines, start=1):
        item = parse_line(text, number)
        if item is not None:
            yield item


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


def decode_stream(proto: dbc.Protocol, lines: Iterable[str], *, as_json: bool, sequence: bool,
                  out: list[str] | None = None) -> Counter[str]:
    """Decode every line, print (or append to ``out``) one result per line, return the counts."""
    counts: Counter[str] = Counter()
    receiver = proto.receiver() if sequence else None

    def emit(text: str) -> None:
        if out is None:
            print(text)
        else:
            out.append(text)

    for item in read_lines(lines):
        if isinstance(item, BadLine):
            counts["malformed_line"] += 1
            if as_json:
                emit(json.dumps({"line": item.line, "malformed": item.reason, "text": item.text[:200]}))
            else:
                shown = "".join(c if c.isprintable() else "?" for c in item.text[:120])
                emit(f"line {item.line}: MALFORMED LINE ({item.reason}): {shown}")
            continue
        msg = item.msg
        counts["frames"] += 1
        result = receiver.receive(msg) if receiver is not None else proto.decode(msg)
        data_hex = bytes(msg.data).hex().upper()
        if isinstance(result, dbc.Rejected):
            counts["rejected"] += 1
            counts[f"rejected.{result.reason.value}"] += 1
            if as_json:
                emit(json.dumps({"line": item.line, "t": msg.timestamp, "channel": item.channel,
                                 "id": msg.arbitration_id, "name": result.name,
                                 "rejected": result.reason.value, "detail": result.detail,
                                 "data": data_hex}))
            else:
                what = f" {result.name}" if result.name else ""
                detail = f" ({result.detail})" if result.detail else ""
                emit(f"line {item.line}: {msg.timestamp:.6f} {item.channel} {_fmt_id(msg)}{what} "
                     f"REJECTED {result.reason.value}{detail} data={data_hex or '-'}")
            continue
        counts["accepted"] += 1
        info = proto.messages[result.name]
        sigs = {s.name: s for s in info.signals}
        if as_json:
            obj: dict[str, object] = {"line": item.line, "t": msg.timestamp, "channel": item.channel,
                                      "id": msg.arbitration_id, "name": result.name, "base": result.base,
                                      "finger": result.finger, "values": result.values}
            if result.counter is not None:
                obj["counter"] = result.counter
            emit(json.dumps(obj))
        else:
            body = " ".join(f"{k}={_fmt_value(v, sigs.get(k))}" for k, v in result.values.items())
            ctr = f" [ctr {result.counter}]" if result.counter is not None else ""
            emit(f"line {item.line}: {msg.timestamp:.6f} {item.channel} {_fmt_id(msg)} {result.name}{ctr} "
                 f"{body}")
    return counts


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip decode``."""
    parser.add_argument("log", help="candump -L log file ('-' = standard input)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line, then a summary object")
    parser.add_argument("--sequence", action="store_true",
                        help="also check E2E counters and age per frame id, as a receiving node does")
    parser.add_argument("--dbc", default=None, help="DBC file (default: the package's gripper.dbc)")


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip decode``; 0 unless the log (or the DBC) cannot be read."""
    try:
        proto = dbc.load_protocol(args.dbc)
    except dbc.ProtocolError as exc:
        print(f"cangrip decode: {exc}", file=sys.stderr)
        return 1
    try:
        if args.log == "-":
            counts = decode_stream(proto, sys.stdin, as_json=args.json, sequence=args.sequence)
        else:
            with open(args.log, encoding="utf-8", errors="replace") as fh:
                counts = decode_stream(proto, fh, as_json=args.json, sequence=args.sequence)
    except OSError as exc:
        print(f"cangrip decode: cannot read {args.log}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    by_reason = {k.split(".", 1)[1]: v for k, v in sorted(counts.items()) if k.startswith("rejected.")}
    if args.json:
        summary = {"frames": counts["frames"], "accepted": counts["accepted"], "rejected": counts["rejected"],
                   "malformed_lines": counts["malformed_line"], "rejected_by_reason": by_reason}
        print(json.dumps({"summary": summary}))
    else:
        reasons = ", ".join(f"{k} {v}" for k, v in by_reason.items())
        print(f"-- {counts['frames']} frames: {counts['accepted']} accepted, {counts['rejected']} rejected"
              f"{' (' + reasons + ')' if reasons else ''}; {counts['malformed_line']} malformed lines")
    return 0
