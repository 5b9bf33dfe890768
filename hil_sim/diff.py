"""`cangrip diff A.log B.log`: two run logs compared signal by signal through the DBC, within tolerances.

Both logs are decoded with :meth:`dbc.Protocol.decode` and their frames aligned by the SYNC tick they
follow (-1 before the first SYNC) and the message name: the n-th ``Status_F2`` of tick k in A is compared
with the n-th ``Status_F2`` of tick k in B, so the order of frames inside a tick (which differs between a
run and its closed-loop replay) does not matter. Only responses are compared by default: frames whose DBC
sender is not the host (``--all`` compares the host's frames too).

Default tolerances, per signal kind (``--tol`` overrides):

- scaled signals (angles rad, positions m, torques N m, forces N): 1 LSB of the signal, the DBC's scale
  (1e-4 rad, 1e-5 m, 2e-5 N m, 1e-3 N);
- enums, bitfields and plain integers (states, fault bits, ticks, counters): 0 (exact);
- float32 signals (ConfigAck.Value, FaultInject.Param): 0 (the wire carries the same 32 bits or not);
- "no value" (NoValue, decoded as None) equals only "no value".

A frame the DBC rejects (a bad CRC, a foreign id) is compared by its raw bytes, as the pseudo-signal
``<raw>`` of its message (or of its hex id). A frame in one log without a partner in the other is counted
per message as ``only in A`` / ``only in B``, and fails the verdict.

Exit status: 0 when nothing is out of tolerance, 1 otherwise, 2 when a log cannot be read or an argument
is bad.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cangrip import dbc
from cangrip.dbc.candump import LogError, LogFrame
from cangrip.dbc.logs import LogReadError, open_log

HELP = "compare two run logs signal by signal (aligned by SYNC tick), within per-signal tolerances"

RAW = "<raw>"
HOST_SENDER = "Host"


class DiffError(ValueError):
    """A bad diff argument (the message names it)."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame of a log: where it was, its values (SI; None = no value), or raw bytes if rejected."""

    line_no: int
    tick: int
    values: dict[str, float | None] | None
    raw: bytes


#: one SYNC tick of a log: (tick, {(message name, n-th in the tick): Frame})
TickGroup = tuple[int, dict[tuple[str, int], Frame]]


@dataclass
class LogCounts:
    """What reading one log found (filled while its frames stream through the comparison)."""

    bad_lines: list[str] = field(default_factory=list)
    total: int = 0
    """frames read"""
    kept: int = 0
    """frames compared or unmatched (the host's left out without ``--all``)"""
    skipped_host: int = 0
    """host frames left out (without ``--all``)"""


#: bad lines kept per log for the report (the rest are only counted)
MAX_BAD_LINES_KEPT = 100


def tick_groups(entries: Iterable[LogFrame | LogError], proto: dbc.Protocol, counts: LogCounts, *,
                include_host: bool = False, name: str = "log") -> Iterator[TickGroup]:
    """Decode a log (``dbc.logs.open_log`` output) and yield its frames one SYNC tick at a time, as
    ``(tick, {(message name, n-th in the tick): Frame})``, so that memory holds one tick, not the log.
    Pure; never raises on a line or frame. A log's ticks are taken in log order (they only grow in a run)."""
    host_ids = {m.frame_id for m in proto.messages.values() if m.sender == HOST_SENDER}
    tick = -1
    group: dict[tuple[str, int], Frame] = {}
    seen: Counter[str] = Counter()
    for e in entries:
        if isinstance(e, LogError):
            if len(counts.bad_lines) < MAX_BAD_LINES_KEPT:
                counts.bad_lines.append(f"{e.where(name)}: {e.reason}")
            continue
        m = e.msg
        counts.total += 1
        res = proto.decode(m)
        if isinstance(res, dbc.Accepted):
            if res.base == "SYNC" and res.values["Tick"] is not None and int(res.values["Tick"]) != tick:
                if group:
                    yield tick, group
                tick, group, seen = int(res.values["Tick"]), {}, Counter()
            msg_name, values = res.name, dict(res.values)
        else:
            info = proto.by_id(m.arbitration_id) if not m.is_extended_id else None
            ident = f"0x{m.arbitration_id:08X}" if m.is_extended_id else f"0x{m.arbitration_id:03X}"
            kind = "error" if m.is_error_frame else "remote" if m.is_remote_frame else ""
            msg_name = (info.name if info else ident) + (f"[{kind}]" if kind else "")
            values = None
        if not include_host and not m.is_extended_id and m.arbitration_id in host_ids:
            counts.skipped_host += 1
            continue
        n = seen[msg_name]
        seen[msg_name] += 1
        group[(msg_name, n)] = Frame(e.line_no, tick, values, bytes(m.data))
        counts.kept += 1
    if group:
        yield tick, group


def default_tolerance(sig: dbc.SignalInfo) -> float:
    """The default tolerance of a signal in its SI unit: 1 LSB for scaled signals, 0 for everything else."""
    return abs(sig.scale) if sig.kind == "scaled" else 0.0


def parse_tolerances(specs: Sequence[str], proto: dbc.Protocol) -> dict[str, float]:
    """``--tol`` items ``SIGNAL=VALUE`` -> {key: tolerance in SI}.

    SIGNAL is ``Signal`` (that signal in every message), ``Base.Signal`` (every finger's message, e.g.
    ``Encoders.Q1``), ``Message_Fn.Signal`` (one message) or ``unit:UNIT`` (every signal in that DBC unit,
    e.g. ``unit:rad``). :raises DiffError: naming the bad item.
    """
    names: set[str] = set()
    for info in proto.messages.values():
        for s in info.signals:
            names |= {s.name, f"{info.base}.{s.name}", f"{info.name}.{s.name}"}
            if s.unit:
                names.add(f"unit:{s.unit}")
        names |= {f"{info.base}.{RAW}", f"{info.name}.{RAW}"}
    out: dict[str, float] = {}
    for spec in specs:
        key, eq, text = spec.partition("=")
        key = key.strip()
        if not eq or not key:
            raise DiffError(f"--tol {spec!r}: expected SIGNAL=VALUE")
        if key not in names:
            raise DiffError(f"--tol {spec!r}: no signal {key!r} in the DBC (use Signal, Message.Signal, "
                            "Message_Fn.Signal or unit:UNIT)")
        try:
            value = float(text)
        except ValueError:
            raise DiffError(f"--tol {spec!r}: {text!r} is not a number") from None
        if not (math.isfinite(value) and value >= 0):
            raise DiffError(f"--tol {spec!r}: the tolerance must be a finite number >= 0")
        out[key] = value
    return out


@dataclass
class SignalDiff:
    """The comparison of one signal of one message (``Status_F2.State``) over both logs."""

    key: str
    unit: str
    tolerance: float
    compared: int = 0
    """frame pairs compared"""
    out_of_tolerance: int = 0
    max_diff: float = 0.0
    """largest |A - B| (inf when one side has no value or the raw bytes differ)"""
    first_tick: int | None = None
    """the first tick out of tolerance"""
    first_values: tuple[float | str | None, float | str | None] | None = None
    """A's and B's value at ``first_tick``"""

    @property
    def ok(self) -> bool:
        """True when every pair was within tolerance."""
        return self.out_of_tolerance == 0

    def verdict(self) -> str:
        """One line: the signal, what was compared, and whether it holds."""
        tol = f"tol {self.tolerance:g}{' ' + self.unit if self.unit else ''}"
        if self.ok:
            return f"{self.key}: ok, {self.compared} frames, max diff {self.max_diff:g} ({tol})"
        a, b = self.first_values or (None, None)
        return (f"{self.key}: OUT OF TOLERANCE in {self.out_of_tolerance} of {self.compared} frames, "
                f"max diff {self.max_diff:g} ({tol}), first at tick {self.first_tick}: A={a} B={b}")

    def to_json(self) -> dict[str, object]:
        """A JSON-able dict (an infinite max_diff as the string "inf")."""
        return {"signal": self.key, "unit": self.unit, "tolerance": self.tolerance, "compared": self.compared,
                "out_of_tolerance": self.out_of_tolerance,
                "max_diff": self.max_diff if math.isfinite(self.max_diff) else "inf",
                "first_tick": self.first_tick, "first_values": self.first_values, "ok": self.ok,
                "verdict": self.verdict()}


@dataclass
class MessageCount:
    """Frames of one message that have no partner in the other log."""

    name: str
    only_in_a: int = 0
    only_in_b: int = 0
    first_tick: int | None = None

    def verdict(self) -> str:
        """One line."""
        return (f"{self.name}: frames without a partner: {self.only_in_a} only in A, {self.only_in_b} only in B, "
                f"first at tick {self.first_tick}")


@dataclass
class DiffResult:
    """Everything ``cangrip diff`` found."""

    signals: dict[str, SignalDiff]
    unmatched: dict[str, MessageCount]
    frames_a: int
    frames_b: int
    pairs: int

    @property
    def ok(self) -> bool:
        """True when no signal is out of tolerance and every frame has a partner."""
        return all(s.ok for s in self.signals.values()) and not self.unmatched

    def failing(self) -> list[str]:
        """Keys of the signals out of tolerance, then the messages with unmatched frames."""
        return [k for k, s in self.signals.items() if not s.ok] + list(self.unmatched)


def _tolerance_for(msg: str, base: str, sig: str, unit: str, default: float, tols: dict[str, float]) -> float:
    for key in (f"{msg}.{sig}", f"{base}.{sig}", sig, f"unit:{unit}"):
        if key in tols:
            return tols[key]
    return default


def compare(a: Iterable[TickGroup], b: Iterable[TickGroup],
            proto: dbc.Protocol, tolerances: dict[str, float] | None = None) -> DiffResult:
    """Compare two logs given as tick groups (:func:`tick_groups`), merged by tick as they stream. Pure."""
    tols = tolerances or {}
    signals: dict[str, SignalDiff] = {}
    unmatched: dict[str, MessageCount] = {}
    sig_info: dict[str, tuple[str, dict[str, dbc.SignalInfo]]] = {
        info.name: (info.base, {s.name: s for s in info.signals}) for info in proto.messages.values()}
    pairs = 0

    def note_unmatched(key: tuple[int, str, int], side: str) -> None:
        mc = unmatched.setdefault(key[1], MessageCount(key[1]))
        if side == "a":
            mc.only_in_a += 1
        else:
            mc.only_in_b += 1
        mc.first_tick = key[0] if mc.first_tick is None else min(mc.first_tick, key[0])

    def entry(key: str, unit: str, tol: float) -> SignalDiff:
        sd = signals.get(key)
        if sd is None:
            sd = signals[key] = SignalDiff(key, unit, tol)
        return sd

    def record(sd: SignalDiff, tick: int, diff: float, va: float | str | None, vb: float | str | None) -> None:
        sd.compared += 1
        if diff > sd.max_diff:
            sd.max_diff = diff
        # a relative slack of 1e-9 absorbs the float error of SI values decoded from equal raws +- 1 LSB
        if diff > sd.tolerance * (1 + 1e-9) + 1e-15:
            sd.out_of_tolerance += 1
            if sd.first_tick is None or tick < sd.first_tick:
                sd.first_tick, sd.first_values = tick, (_short(va), _short(vb))

    frames_a = frames_b = 0
    for tick, ga, gb in _merge_ticks(iter(a), iter(b)):
        frames_a += len(ga)
        frames_b += len(gb)
        for key2 in sorted(ga.keys() | gb.keys()):
            key = (tick, key2[0], key2[1])
            fa, fb = ga.get(key2), gb.get(key2)
            if fa is None:
                note_unmatched(key, "b")
                continue
            if fb is None:
                note_unmatched(key, "a")
                continue
            pairs += 1
            tick, msg = key[0], key[1]
            base, sigs = sig_info.get(msg, (msg, {}))
            if fa.values is None or fb.values is None or set(fa.values) != set(fb.values):
                tol = _tolerance_for(msg, base, RAW, "", 0.0, tols)
                same = fa.raw == fb.raw
                record(entry(f"{msg}.{RAW}", "", tol), tick, 0.0 if same else math.inf, fa.raw.hex().upper(),
                       fb.raw.hex().upper())
                continue
            for name, va in fa.values.items():
                vb = fb.values[name]
                info = sigs.get(name)
                unit = info.unit if info else ""
                tol = _tolerance_for(msg, base, name, unit, default_tolerance(info) if info else 0.0, tols)
                if va is None or vb is None:
                    diff = 0.0 if va is vb else math.inf
                else:
                    diff = abs(float(va) - float(vb))
                    if math.isnan(diff):
                        diff = math.inf
                record(entry(f"{msg}.{name}", unit, tol), tick, diff, va, vb)
    return DiffResult(dict(sorted(signals.items())), dict(sorted(unmatched.items())), frames_a, frames_b, pairs)


def _merge_ticks(a: Iterator[TickGroup], b: Iterator[TickGroup]
                 ) -> Iterator[tuple[int, dict[tuple[str, int], Frame], dict[tuple[str, int], Frame]]]:
    """(tick, A's frames of that tick, B's) in tick order, a tick missing on one side as an empty group."""
    ca, cb = next(a, None), next(b, None)
    while ca is not None or cb is not None:
        if cb is None or (ca is not None and ca[0] < cb[0]):
            assert ca is not None
            yield ca[0], ca[1], {}
            ca = next(a, None)
        elif ca is None or cb[0] < ca[0]:
            yield cb[0], {}, cb[1]
            cb = next(b, None)
        else:
            yield ca[0], ca[1], cb[1]
            ca, cb = next(a, None), next(b, None)


def _short(v: float | str | None) -> float | str | None:
    # 10 significant digits: 0.00886, not 0.008860000000000002 (SI values decoded from raws)
    return float(f"{v:.10g}") if isinstance(v, float) else v


def diff_logs(path_a: str | Path, path_b: str | Path, *, tolerances: Sequence[str] = (), include_host: bool = False,
              proto: dbc.Protocol | None = None) -> tuple[DiffResult, list[str]]:
    """Read, index and compare two log files; returns the result and the bad lines of both.

    Each log is any format ``dbc.logs.open_log`` reads (candump, ASC, BLF, TRC, CSV, ...).

    :raises OSError, UnicodeDecodeError: a log cannot be read. :raises LogReadError: a file is no log at all.
    :raises DiffError: a bad ``--tol`` item.
    """
    p = proto or dbc.load_protocol()
    tols = parse_tolerances(tolerances, p)
    ca, cb = LogCounts(), LogCounts()
    result = compare(tick_groups(open_log(path_a), p, ca, include_host=include_host, name=str(path_a)),
                     tick_groups(open_log(path_b), p, cb, include_host=include_host, name=str(path_b)), p, tols)
    return result, ca.bad_lines + cb.bad_lines


# ---------------------------------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip diff``."""
    parser.add_argument("a", metavar="A.log", help="the reference log (e.g. the recorded run; any format "
                                                   "decode reads: .log, .txt, .asc, .blf, .trc, .csv, .db, .mf4)")
    parser.add_argument("b", metavar="B.log", help="the log to check (e.g. its closed-loop replay)")
    parser.add_argument("--tol", action="append", default=[], metavar="SIGNAL=VALUE",
                        help="tolerance in SI units for Signal, Message.Signal, Message_Fn.Signal or unit:UNIT "
                             "(e.g. unit:rad; repeatable; the most specific wins)")
    parser.add_argument("--all", action="store_true", help="also compare the host's frames")
    parser.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    parser.add_argument("--brief", action="store_true", help="print only what is out of tolerance")


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip diff``: 0 = same within tolerance, 1 = differences, 2 = unreadable input or bad argument."""
    try:
        result, bad = diff_logs(args.a, args.b, tolerances=args.tol, include_host=args.all)
    except (DiffError, LogReadError) as exc:
        print(f"cangrip diff: {exc}", file=sys.stderr)
        return 2
    except (OSError, UnicodeDecodeError) as exc:
        print(f"cangrip diff: cannot read a log: {exc}", file=sys.stderr)
        return 2
    for line in bad:
        print(f"cangrip diff: skipped bad line {line}", file=sys.stderr)
    if result.frames_a == 0 and result.frames_b == 0:
        print(f"cangrip diff: no frame to compare in {args.a} nor {args.b}", file=sys.stderr)
        return 2
    failing = result.failing()
    if args.json:
        print(json.dumps({"ok": result.ok, "frames_a": result.frames_a, "frames_b": result.frames_b,
                          "pairs": result.pairs, "bad_lines": len(bad), "failing": failing,
                          "signals": [s.to_json() for s in result.signals.values()],
                          "unmatched": [vars(m) for m in result.unmatched.values()]}))
    else:
        _print_table(result, brief=args.brief)
        verdict = "no signal out of tolerance" if result.ok else \
            f"{len(failing)} out of tolerance: {', '.join(failing[:12])}{' ...' if len(failing) > 12 else ''}"
        print(f"-- {result.pairs} frame pairs ({result.frames_a} frames in A, {result.frames_b} in B), "
              f"{len(result.signals)} signals, {len(bad)} bad lines: {verdict}")
    return 0 if result.ok else 1


def _print_table(result: DiffResult, *, brief: bool) -> None:
    rows = [s for s in result.signals.values() if not (brief and s.ok)]
    if rows:
        width = max(len(s.key) for s in rows)
        print(f"{'signal':<{width}}  {'frames':>7}  {'max diff':>10}  {'tolerance':>10}  {'first tick':>10}  verdict")
        for s in rows:
            first = "-" if s.first_tick is None else str(s.first_tick)
            maxd = "inf" if not math.isfinite(s.max_diff) else f"{s.max_diff:.6g}"
            print(f"{s.key:<{width}}  {s.compared:>7}  {maxd:>10}  {s.tolerance:>10.3g}  {first:>10}  "
                  f"{'ok' if s.ok else 'OUT'}")
    for s in result.signals.values():
        if not s.ok:
            print(s.verdict())
    for m in result.unmatched.values():
        print(m.verdict())
