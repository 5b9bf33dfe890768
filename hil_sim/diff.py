"""`cangrip diff A.log B.log`: two run logs compared signal by signal through the DBC, within tolerances,
leading with the first divergence.

Both logs are decoded with :meth:`dbc.Protocol.decode` and their frames aligned by the SYNC tick they
follow (-1 before the first SYNC) and the message name. Cyclic messages (a DBC cycle time) are paired by
their order inside the tick: the n-th ``Status_F2`` of tick k in A is compared with the n-th ``Status_F2``
of tick k in B, so the order of frames inside a tick (which differs between a run and its closed-loop
replay) does not matter. Event messages (no cycle time: PlantEvent, ConfigAck, ...) are compared as
multisets: an event of A matches an equal event of B (every signal within tolerance) of the same message
at most ``--event-window`` ticks away (default 0: the same tick; a signal in the unit ``tick`` may differ by
the window too), so the same events in another order are no difference. The events left without an equal
partner in the same tick on both sides are then paired in order and compared signal by signal (a changed
value, e.g. ``ConfigAck_F1.Value``); the rest are ``only in A`` / ``only in B``. Only responses are
compared by default: frames whose DBC sender is not the host (``--all`` compares the host's frames too).

Default tolerances, per signal kind (``--tol`` overrides):

- scaled signals (angles rad, positions m, torques N m, forces N): 1 LSB of the signal, the DBC's scale
  (1e-4 rad, 1e-5 m, 2e-5 N m, 1e-3 N);
- enums, bitfields and plain integers (states, fault bits, ticks, counters): 0 (exact);
- float32 signals (ConfigAck.Value, FaultInject.Param): 0 (the wire carries the same 32 bits or not);
- "no value" (NoValue, decoded as None) equals only "no value".

A frame the DBC rejects (a bad CRC, a foreign id) is compared by its raw bytes, as the pseudo-signal
``<raw>`` of its message (or of its hex id). A frame in one log without a partner in the other is counted
per message as ``only in A`` / ``only in B``, and fails the verdict.

The report leads with the first divergence (the earliest tick, and inside it the earliest frame): its
tick and time on the simulated clock (tick / control rate; the rate of the ``scenario.yaml`` beside log A,
else beside log B, else the DBC's ``ControlPeriodMs``), the message and signal, A's and B's value and the
tolerance; then every signal or message out of tolerance, earliest first divergence first.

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
from cangrip.hil_sim.scenario import load_scenario

HELP = ("compare two run logs signal by signal (aligned by SYNC tick), within per-signal tolerances; "
        "the first divergence first")

RAW = "<raw>"
HOST_SENDER = "Host"
#: the DBC unit of tick-valued signals (PlantEvent.Tick, ...): they may differ by the event window
TICK_UNIT = "tick"


class DiffError(ValueError):
    """A bad diff argument (the message names it)."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame of a log: where it was, its values (SI; None = no value), or raw bytes if rejected."""

    line_no: int
    tick: int
    values: dict[str, float | None] | None
    raw: bytes
    pos: int = 0
    """its place among the compared frames of its tick (0 = the first after the SYNC)"""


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
        group[(msg_name, n)] = Frame(e.line_no, tick, values, bytes(m.data), len(group))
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


# ---------------------------------------------------------------------------------------------- the clock


@dataclass(frozen=True, slots=True)
class Clock:
    """The simulated clock of the ticks: a tick is ``1 / rate_hz`` seconds; ``source`` says where the rate
    came from (the scenario.yaml beside a log, or the DBC)."""

    rate_hz: float
    source: str

    def seconds(self, tick: int | None) -> float | None:
        """The simulated time of a tick (None before the first SYNC, tick -1)."""
        return None if tick is None or tick < 0 else round(tick / self.rate_hz, 9)

    def describe(self, tick: int | None) -> str:
        """``tick 75 (0.3 s)``, or ``before the first SYNC``."""
        s = self.seconds(tick)
        return "before the first SYNC" if s is None else f"tick {tick} ({s:.10g} s)"

    def to_json(self) -> dict[str, object]:
        """A JSON-able dict."""
        return {"rate_hz": self.rate_hz, "source": self.source}


def dbc_clock(proto: dbc.Protocol) -> Clock:
    """The DBC's clock: its ``ControlPeriodMs``."""
    return Clock(round(1.0 / proto.control_period_s, 9),
                 f"the DBC's ControlPeriodMs ({proto.control_period_s * 1000:g} ms)")


def clock_for(path_a: str | Path, path_b: str | Path, proto: dbc.Protocol) -> tuple[Clock, list[str]]:
    """The clock of two logs: the control rate of the ``scenario.yaml`` beside log A (what ran), else beside
    log B, else the DBC's. Returns it and warnings (a scenario.yaml that cannot be read, rates that differ)."""
    warnings: list[str] = []
    found: list[tuple[str, Path, float]] = []
    for side, path in (("A", path_a), ("B", path_b)):
        if str(path) == "-":
            continue
        sc_path = Path(path).parent / "scenario.yaml"
        if not sc_path.is_file():
            continue
        try:
            found.append((side, sc_path, float(load_scenario(sc_path).control_rate_hz)))
        except (OSError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            warnings.append(f"{sc_path} (beside {side}) not used for the clock: {first}")
    if not found:
        return dbc_clock(proto), warnings
    side, sc_path, rate = found[0]
    if len(found) == 2 and found[1][2] != rate:
        warnings.append(f"the scenarios beside A and B run at {rate:g} Hz and {found[1][2]:g} Hz: "
                        f"times are on A's clock ({sc_path})")
    return Clock(rate, f"{sc_path} (beside {side})"), warnings


# ---------------------------------------------------------------------------------------------- results


def _short(v: float | str | None) -> float | str | None:
    # 10 significant digits: 0.00886, not 0.008860000000000002 (SI values decoded from raws)
    return float(f"{v:.10g}") if isinstance(v, float) else v


def _json_value(v: object) -> object:
    """Strict JSON: a non-finite float as the string "inf", "-inf" or "nan"."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, tuple | list):
        return [_json_value(x) for x in v]
    return v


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
    first_pos: int = 0
    """the place of that frame in its tick (orders divergences inside one tick)"""

    @property
    def ok(self) -> bool:
        """True when every pair was within tolerance."""
        return self.out_of_tolerance == 0

    def tolerance_text(self) -> str:
        """``tol 0.001 N``."""
        return f"tol {self.tolerance:g}{' ' + self.unit if self.unit else ''}"

    def verdict(self, clock: Clock | None = None) -> str:
        """One line: the signal, what was compared, and whether it holds."""
        if self.ok:
            return f"{self.key}: ok, {self.compared} frames, max diff {self.max_diff:g} ({self.tolerance_text()})"
        a, b = self.first_values or (None, None)
        at = clock.describe(self.first_tick) if clock else f"tick {self.first_tick}"
        return (f"{self.key}: OUT OF TOLERANCE in {self.out_of_tolerance} of {self.compared} frames, "
                f"max diff {self.max_diff:g} ({self.tolerance_text()}), first at {at}: A={a} B={b}")

    def to_json(self, clock: Clock | None = None) -> dict[str, object]:
        """A JSON-able dict (an infinite max_diff as the string "inf")."""
        return {"signal": self.key, "unit": self.unit, "tolerance": self.tolerance, "compared": self.compared,
                "out_of_tolerance": self.out_of_tolerance, "max_diff": _json_value(self.max_diff),
                "first_tick": self.first_tick,
                "first_s": clock.seconds(self.first_tick) if clock and self.first_tick is not None else None,
                "first_values": _json_value(self.first_values), "ok": self.ok, "verdict": self.verdict(clock)}


@dataclass
class MessageCount:
    """Frames of one message that have no partner in the other log."""

    name: str
    only_in_a: int = 0
    only_in_b: int = 0
    first_tick: int | None = None
    first_pos: int = 0
    first_side: str = ""
    """"A" or "B": the log that holds the first frame without a partner"""
    first_frame: str = ""
    """that frame's values (``Event=fault_applied Finger=2 ...``) or raw bytes"""
    event: bool = False
    """an event message (no cycle time), matched as a multiset within the event window"""

    def verdict(self, clock: Clock | None = None) -> str:
        """One line."""
        at = clock.describe(self.first_tick) if clock else f"tick {self.first_tick}"
        return (f"{self.name}: frames without a partner: {self.only_in_a} only in A, {self.only_in_b} only in B, "
                f"first at {at}: only in {self.first_side}: {self.first_frame}")

    def to_json(self, clock: Clock | None = None) -> dict[str, object]:
        """A JSON-able dict."""
        return {"name": self.name, "only_in_a": self.only_in_a, "only_in_b": self.only_in_b,
                "first_tick": self.first_tick,
                "first_s": clock.seconds(self.first_tick) if clock and self.first_tick is not None else None,
                "first_side": self.first_side, "first_frame": self.first_frame, "event": self.event}


@dataclass(frozen=True)
class Divergence:
    """One signal or message that diverges, at its first divergence: the rows of the report."""

    key: str
    """``TipForce_F1.Fx`` (a signal) or ``PlantEvent`` (a message with frames without a partner)"""
    kind: str
    """"signal" or "unmatched\""""
    tick: int
    pos: int
    seconds: float | None
    a: float | str | None
    """A's value at the first divergence (for "unmatched": A's frame, or None when it is only in B)"""
    b: float | str | None
    tolerance: str
    """``tol 0.001 N``, or the event window for events"""
    count: str
    """``144 of 250 frames``, ``11 only in A, 11 only in B``"""

    def headline(self, clock: Clock) -> str:
        """The one line the report starts with."""
        what = (f"{self.key} A={self.a} B={self.b}" if self.kind == "signal"
                else f"{self.key} only in {'A' if self.b is None else 'B'}: {self.a if self.b is None else self.b}")
        return (f"first divergence: {clock.describe(self.tick)} at {clock.rate_hz:g} Hz from {clock.source}: "
                f"{what} ({self.tolerance})")

    def to_json(self) -> dict[str, object]:
        """A JSON-able dict."""
        return {"key": self.key, "kind": self.kind, "tick": self.tick, "seconds": self.seconds,
                "a": _json_value(self.a), "b": _json_value(self.b), "tolerance": self.tolerance,
                "count": self.count}


@dataclass
class DiffResult:
    """Everything ``cangrip diff`` found."""

    signals: dict[str, SignalDiff]
    unmatched: dict[str, MessageCount]
    frames_a: int
    frames_b: int
    pairs: int
    clock: Clock
    event_window: int = 0
    events_matched: int = 0
    """event pairs found equal as multisets (within the window)"""

    @property
    def ok(self) -> bool:
        """True when no signal is out of tolerance and every frame has a partner."""
        return all(s.ok for s in self.signals.values()) and not self.unmatched

    def divergences(self) -> list[Divergence]:
        """Every signal out of tolerance and every message with frames without a partner, at its first
        divergence, earliest first (tick, then the frame's place in the tick, then the name)."""
        rows: list[Divergence] = []
        for s in self.signals.values():
            if not s.ok and s.first_tick is not None:
                a, b = s.first_values or (None, None)
                rows.append(Divergence(s.key, "signal", s.first_tick, s.first_pos, self.clock.seconds(s.first_tick),
                                       a, b, s.tolerance_text(),
                                       f"{s.out_of_tolerance} of {s.compared} frames, max diff {s.max_diff:g}"))
        for m in self.unmatched.values():
            assert m.first_tick is not None
            a = m.first_frame if m.first_side == "A" else None
            b = m.first_frame if m.first_side == "B" else None
            tol = f"event window {self.event_window} ticks" if m.event else "paired by order in the tick"
            rows.append(Divergence(m.name, "unmatched", m.first_tick, m.first_pos, self.clock.seconds(m.first_tick),
                                   a, b, tol, f"{m.only_in_a} only in A, {m.only_in_b} only in B"))
        return sorted(rows, key=lambda r: (r.tick, r.pos, r.key))

    def first_divergence(self) -> Divergence | None:
        """The earliest divergence, or None when the logs agree."""
        rows = self.divergences()
        return rows[0] if rows else None

    def failing(self) -> list[str]:
        """Keys of the signals out of tolerance and the messages with unmatched frames, earliest first."""
        return [r.key for r in self.divergences()]


def _tolerance_for(msg: str, base: str, sig: str, unit: str, default: float, tols: dict[str, float]) -> float:
    for key in (f"{msg}.{sig}", f"{base}.{sig}", sig, f"unit:{unit}"):
        if key in tols:
            return tols[key]
    return default


#: a relative slack of 1e-9 absorbs the float error of SI values decoded from equal raws +- 1 LSB
def _beyond(diff: float, tol: float) -> bool:
    return diff > tol * (1 + 1e-9) + 1e-15


#: one signal of a frame pair: (key, unit, tolerance, |A - B|, A's value, B's value)
SignalPair = tuple[str, str, float, float, float | str | None, float | str | None]


def _describe(values: dict[str, float | None] | None, raw: bytes, sigs: dict[str, dbc.SignalInfo]) -> str:
    """A frame in one line: ``Event=fault_applied Finger=2 Tick=75`` (enum names), or its raw bytes."""
    if values is None:
        return f"raw {raw.hex().upper() or '(no data)'}"
    parts = []
    for name, v in values.items():
        info = sigs.get(name)
        if v is not None and info is not None and info.kind == "enum" and int(v) in info.choices:
            parts.append(f"{name}={info.choices[int(v)]}")
        else:
            parts.append(f"{name}={_short(v)}")
    return " ".join(parts) or "(no signal)"


def compare(a: Iterable[TickGroup], b: Iterable[TickGroup], proto: dbc.Protocol,
            tolerances: dict[str, float] | None = None, *, event_window: int = 0,
            clock: Clock | None = None) -> DiffResult:
    """Compare two logs given as tick groups (:func:`tick_groups`), merged by tick as they stream. Pure.

    Cyclic messages are paired by (tick, message, n-th in the tick); event messages (no DBC cycle time) as
    multisets within ``event_window`` ticks (memory: the events of that many ticks)."""
    tols = tolerances or {}
    signals: dict[str, SignalDiff] = {}
    unmatched: dict[str, MessageCount] = {}
    sig_info: dict[str, tuple[str, dict[str, dbc.SignalInfo]]] = {
        info.name: (info.base, {s.name: s for s in info.signals}) for info in proto.messages.values()}
    event_msgs = {info.name for info in proto.messages.values() if info.cycle_time_s is None}
    pairs = events_matched = 0

    def note_unmatched(msg: str, fr: Frame, side: str) -> None:
        mc = unmatched.get(msg)
        if mc is None:
            mc = unmatched[msg] = MessageCount(msg, event=msg in event_msgs)
        if side == "A":
            mc.only_in_a += 1
        else:
            mc.only_in_b += 1
        if mc.first_tick is None or (fr.tick, fr.pos) < (mc.first_tick, mc.first_pos):
            mc.first_tick, mc.first_pos, mc.first_side = fr.tick, fr.pos, side
            mc.first_frame = _describe(fr.values, fr.raw, sig_info.get(msg, (msg, {}))[1])

    def pair_signals(msg: str, fa: Frame, fb: Frame) -> list[SignalPair]:
        base, sigs = sig_info.get(msg, (msg, {}))
        if fa.values is None or fb.values is None or set(fa.values) != set(fb.values):
            tol = _tolerance_for(msg, base, RAW, "", 0.0, tols)
            return [(f"{msg}.{RAW}", "", tol, 0.0 if fa.raw == fb.raw else math.inf, fa.raw.hex().upper(),
                     fb.raw.hex().upper())]
        out: list[SignalPair] = []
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
            out.append((f"{msg}.{name}", unit, tol, diff, va, vb))
        return out

    def record(msg: str, fa: Frame, fb: Frame, window: int = 0) -> None:
        """Compare a pair signal by signal; tick signals of events matched ``window`` ticks apart may differ
        by that much."""
        nonlocal pairs
        pairs += 1
        tick, pos = fa.tick, min(fa.pos, fb.pos)
        for key, unit, tol, diff, va, vb in pair_signals(msg, fa, fb):
            sd = signals.get(key)
            if sd is None:
                sd = signals[key] = SignalDiff(key, unit, tol)
            sd.compared += 1
            if diff > sd.max_diff:
                sd.max_diff = diff
            if _beyond(diff, max(sd.tolerance, window) if unit == TICK_UNIT else sd.tolerance):
                sd.out_of_tolerance += 1
                if sd.first_tick is None or (tick, pos) < (sd.first_tick, sd.first_pos):
                    sd.first_tick, sd.first_values, sd.first_pos = tick, (_short(va), _short(vb)), pos

    def equal_events(msg: str, fa: Frame, fb: Frame) -> bool:
        # within the window an event's own tick signals may differ by the distance allowed
        return not any(_beyond(diff, max(tol, event_window) if unit == TICK_UNIT else tol)
                       for _, unit, tol, diff, _, _ in pair_signals(msg, fa, fb))

    # events not yet matched, per message, in arrival order
    pend: dict[str, dict[str, list[Frame]]] = {"A": {}, "B": {}}

    def match(msg: str, fr: Frame, side: str, candidates: list[Frame]) -> bool:
        """Match ``fr`` (of ``side``) with the nearest equal candidate within the window; True if found."""
        best: Frame | None = None
        for c in candidates:
            near = abs(c.tick - fr.tick)
            if near <= event_window and (best is None or near < abs(best.tick - fr.tick)) and (
                    equal_events(msg, fr, c) if side == "A" else equal_events(msg, c, fr)):
                best = c
        if best is None:
            return False
        candidates.remove(best)
        nonlocal events_matched
        events_matched += 1
        record(msg, *((fr, best) if side == "A" else (best, fr)), window=event_window)
        return True

    def expire(before: float) -> None:
        """Settle the pending events of ticks < ``before``: the ones of one tick on both sides are paired in
        order and compared signal by signal (a changed value); the others have no partner."""
        for msg in sorted(pend["A"].keys() | pend["B"].keys()):
            pa, pb = pend["A"].get(msg, []), pend["B"].get(msg, [])
            old_a = [f for f in pa if f.tick < before]
            old_b = [f for f in pb if f.tick < before]
            if not old_a and not old_b:
                continue
            pend["A"][msg] = [f for f in pa if f.tick >= before]
            pend["B"][msg] = [f for f in pb if f.tick >= before]
            for tick in sorted({f.tick for f in old_a} | {f.tick for f in old_b}):
                ta = [f for f in old_a if f.tick == tick]
                tb = [f for f in old_b if f.tick == tick]
                for fa, fb in zip(ta, tb, strict=False):
                    record(msg, fa, fb)
                for fa in ta[len(tb):]:
                    note_unmatched(msg, fa, "A")
                for fb in tb[len(ta):]:
                    note_unmatched(msg, fb, "B")

    frames_a = frames_b = 0
    for tick, ga, gb in _merge_ticks(iter(a), iter(b)):
        frames_a += len(ga)
        frames_b += len(gb)
        expire(tick - event_window)
        new_a = [(k[0], f) for k, f in ga.items() if k[0] in event_msgs]
        new_b = [(k[0], f) for k, f in gb.items() if k[0] in event_msgs]
        # the same tick first, then the older events still in the window
        left_b: dict[str, list[Frame]] = {}
        for msg, fb in new_b:
            left_b.setdefault(msg, []).append(fb)
        left_a: list[tuple[str, Frame]] = [(msg, fa) for msg, fa in new_a if not match(msg, fa, "A",
                                                                                       left_b.get(msg, []))]
        for msg, fa in left_a:
            if not match(msg, fa, "A", pend["B"].get(msg, [])):
                pend["A"].setdefault(msg, []).append(fa)
        for msg, fbs in left_b.items():
            for fb in fbs:
                # this tick's A events left in pending already failed to equal it: only older ones can match
                if not match(msg, fb, "B", pend["A"].get(msg, [])):
                    pend["B"].setdefault(msg, []).append(fb)
        for key2 in sorted(ga.keys() | gb.keys()):
            if key2[0] in event_msgs:
                continue
            in_a, in_b = ga.get(key2), gb.get(key2)
            if in_a is None:
                assert in_b is not None
                note_unmatched(key2[0], in_b, "B")
            elif in_b is None:
                note_unmatched(key2[0], in_a, "A")
            else:
                record(key2[0], in_a, in_b)
    expire(math.inf)
    return DiffResult(dict(sorted(signals.items())), dict(sorted(unmatched.items())), frames_a, frames_b, pairs,
                      clock or dbc_clock(proto), event_window, events_matched)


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


def parse_event_window(text: str | int) -> int:
    """``--event-window TICKS`` -> a whole number of ticks >= 0. :raises DiffError: naming the bad value."""
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise DiffError(f"--event-window {text!r}: expected a whole number of ticks >= 0") from None
    if value < 0:
        raise DiffError(f"--event-window {text!r}: the window must be >= 0 ticks")
    return value


def diff_logs(path_a: str | Path, path_b: str | Path, *, tolerances: Sequence[str] = (), include_host: bool = False,
              event_window: int = 0, proto: dbc.Protocol | None = None,
              warnings: list[str] | None = None) -> tuple[DiffResult, list[str]]:
    """Read, index and compare two log files; returns the result and the bad lines of both.

    Each log is any format ``dbc.logs.open_log`` reads (candump, ASC, BLF, TRC, CSV, ...). The clock of the
    ticks comes from :func:`clock_for`; its warnings are appended to ``warnings`` when given.

    :raises OSError, UnicodeDecodeError: a log cannot be read. :raises LogReadError: a file is no log at all.
    :raises DiffError: a bad ``--tol`` item or event window.
    """
    p = proto or dbc.load_protocol()
    tols = parse_tolerances(tolerances, p)
    window = parse_event_window(event_window)
    clock, notes = clock_for(path_a, path_b, p)
    if warnings is not None:
        warnings.extend(notes)
    ca, cb = LogCounts(), LogCounts()
    result = compare(tick_groups(open_log(path_a), p, ca, include_host=include_host, name=str(path_a)),
                     tick_groups(open_log(path_b), p, cb, include_host=include_host, name=str(path_b)), p, tols,
                     event_window=window, clock=clock)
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
    parser.add_argument("--event-window", default="0", metavar="TICKS",
                        help="events (messages without a cycle time, e.g. PlantEvent) match an equal event of "
                             "the other log at most TICKS ticks away (default 0: the same tick)")
    parser.add_argument("--all", action="store_true", help="also compare the host's frames")
    parser.add_argument("--json", action="store_true",
                        help="one JSON document (first divergence, every row) instead of the table")
    parser.add_argument("--brief", action="store_true", help="print only what is out of tolerance")


def report_json(result: DiffResult, bad_lines: int, warnings: Sequence[str] = ()) -> dict[str, object]:
    """The ``--json`` document (strict JSON: non-finite numbers as strings)."""
    first = result.first_divergence()
    return {"ok": result.ok, "clock": result.clock.to_json(), "event_window": result.event_window,
            "first_divergence": first.to_json() if first else None,
            "divergences": [r.to_json() for r in result.divergences()],
            "frames_a": result.frames_a, "frames_b": result.frames_b, "pairs": result.pairs,
            "events_matched": result.events_matched, "bad_lines": bad_lines, "warnings": list(warnings),
            "failing": result.failing(),
            "signals": [s.to_json(result.clock) for s in result.signals.values()],
            "unmatched": [m.to_json(result.clock) for m in result.unmatched.values()]}


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip diff``: 0 = same within tolerance, 1 = differences, 2 = unreadable input or bad argument."""
    warnings: list[str] = []
    try:
        result, bad = diff_logs(args.a, args.b, tolerances=args.tol, include_host=args.all,
                                event_window=args.event_window, warnings=warnings)
    except (DiffError, LogReadError) as exc:
        print(f"cangrip diff: {exc}", file=sys.stderr)
        return 2
    except (OSError, UnicodeDecodeError) as exc:
        print(f"cangrip diff: cannot read a log: {exc}", file=sys.stderr)
        return 2
    for line in bad:
        print(f"cangrip diff: skipped bad line {line}", file=sys.stderr)
    for line in warnings:
        print(f"cangrip diff: {line}", file=sys.stderr)
    if result.frames_a == 0 and result.frames_b == 0:
        print(f"cangrip diff: no frame to compare in {args.a} nor {args.b}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report_json(result, len(bad), warnings), allow_nan=False))
    else:
        _print_report(result, len(bad), brief=args.brief)
    return 0 if result.ok else 1


def _print_report(result: DiffResult, bad_lines: int, *, brief: bool) -> None:
    clock = result.clock
    rows = result.divergences()
    if rows:
        print(rows[0].headline(clock))
        width = max(len("signal / message"), *(len(r.key) for r in rows))
        print(f"{'tick':>7}  {'time s':>9}  {'signal / message':<{width}}  first A -> B  "
              "(tolerance; out of tolerance)")
        for r in rows:
            secs = "-" if r.seconds is None else f"{r.seconds:.10g}"
            a = "(none)" if r.kind == "unmatched" and r.a is None else r.a
            b = "(none)" if r.kind == "unmatched" and r.b is None else r.b
            print(f"{r.tick:>7}  {secs:>9}  {r.key:<{width}}  {a} -> {b}  ({r.tolerance}; {r.count})")
    else:
        print(f"first divergence: none (ticks at {clock.rate_hz:g} Hz from {clock.source})")
    ok_rows = [s for s in result.signals.values() if s.ok]
    if ok_rows and not brief:
        width = max(len(s.key) for s in ok_rows)
        print(f"{'within tolerance':<{width}}  {'frames':>7}  {'max diff':>10}  {'tolerance':>10}")
        for s in ok_rows:
            print(f"{s.key:<{width}}  {s.compared:>7}  {s.max_diff:>10.6g}  {s.tolerance:>10.3g}")
    failing = [r.key for r in rows]
    verdict = "no signal out of tolerance" if result.ok else \
        f"{len(failing)} out of tolerance: {', '.join(failing[:12])}{' ...' if len(failing) > 12 else ''}"
    print(f"-- {result.pairs} frame pairs ({result.frames_a} frames in A, {result.frames_b} in B; "
          f"{result.events_matched} events matched within {result.event_window} ticks), "
          f"{len(result.signals)} signals, {bad_lines} bad lines: {verdict}")
