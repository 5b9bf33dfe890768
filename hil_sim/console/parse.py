"""The console's command language (pure): ``parse_line(text, lineno, n_fingers) -> Command | None``, the
argument parsers with their units, the help text. A bad line raises ``ConsoleError`` naming the line,
the command and the argument.
"""

from __future__ import annotations

import difflib
import math
import re
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from cangrip import dbc

HELP = ("host console on the bus: status, why, watch, move, force, object, traj, start/stop, config, inject, log, "
        "wait, send, dump; on its own lockstep rig it owns the clock: pause, step, run, speed")

#: frames a finger sends that the console shows
FINGER_FRAMES = ("Status", "JointAngles", "JointMeasured", "Elbows", "TipReport", "ConfigAck", "Heartbeat",
                 "Encoders", "TipForce")
#: how long ``config`` waits for its ConfigAck, simulated s (wall s without a plant)
ACK_TIMEOUT_S = 0.5
#: how long ``arm`` waits for each finger's ConfigAcks (25 per finger), s: on a real-time rig whose nodes share
#: loaded cores the acks of a 2 s window were seen to come late, and a slow arm is not a failed one
ARM_ACK_TIMEOUT_S = 5.0
#: default timeout of ``wait blocked|unblocked|state|done|tip``, simulated s
UNTIL_TIMEOUT_S = 5.0
#: default timeout of ``run until ...``, simulated s
RUN_UNTIL_TIMEOUT_S = 60.0
#: the fastest pace ``speed`` takes, real-time multiple
MAX_SPEED = 1000.0
#: the most ticks one ``step`` runs
MAX_STEP = 10_000_000
#: default ``object`` move duration, s
OBJECT_DURATION_S = 1.0
#: ``wait`` without a plant polls its condition this often, wall s
POLL_S = 0.01
#: the longest console line taken, characters
MAX_LINE_CHARS = 4096
#: the largest console script taken, bytes
MAX_SCRIPT_BYTES = 1024 * 1024

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LENGTH_UNITS = {"": 1e-3, "mm": 1e-3, "m": 1.0}
_ANGLE_UNITS = {"": 1.0, "rad": 1.0, "deg": math.pi / 180.0}
_FORCE_UNITS = {"": 1.0, "n": 1.0}
_TIME_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3}


class ConsoleError(ValueError):
    """A console line that cannot be parsed or executed; the message is one line."""

@dataclass(frozen=True)
class Command:
    """One parsed console line: the command name, its arguments (SI units) and where it came from."""

    name: str
    args: dict[str, Any]
    lineno: int
    text: str


@dataclass(frozen=True)
class Spec:
    """A console command: usage line, one-line help, and its argument parser."""

    usage: str
    help: str
    parse: Callable[[list[str], int], dict[str, Any]]


def _number(tok: str, what: str, units: dict[str, float], unit_names: str) -> float:
    m = re.fullmatch(f"({_NUM})([A-Za-z]*)", tok)
    if m is None or m.group(2).lower() not in units:
        raise ConsoleError(f"{what}: expected a number ({unit_names}), got {tok!r}")
    value = float(m.group(1)) * units[m.group(2).lower()]
    if not math.isfinite(value):
        raise ConsoleError(f"{what}: {tok!r} is not finite")
    return value


def _length(tok: str, what: str) -> float:
    return _number(tok, what, _LENGTH_UNITS, "mm, or with a unit mm/m")


def _angle(tok: str, what: str) -> float:
    return _number(tok, what, _ANGLE_UNITS, "rad, or with a unit rad/deg")


def _force(tok: str, what: str) -> float:
    return _number(tok, what, _FORCE_UNITS, "N")


def _seconds(tok: str, what: str) -> float:
    v = _number(tok, what, _TIME_UNITS, "s, or with a unit s/ms")
    if v < 0:
        raise ConsoleError(f"{what}: must be >= 0 s, got {tok!r}")
    return v


def _int(tok: str, what: str, lo: int, hi: int) -> int:
    if not re.fullmatch(r"\d+", tok) or not lo <= int(tok) <= hi:
        raise ConsoleError(f"{what}: expected an integer {lo}..{hi}, got {tok!r}")
    return int(tok)


def _finger(tok: str, n: int, *, allow_all: bool = False) -> int:
    """1..n, or 0 for ``all`` when allowed."""
    if allow_all and tok.lower() == "all":
        return 0
    return _int(tok, "FINGER" + (" (or all)" if allow_all else ""), 1, n)


def _joint(tok: str, *, allow_all: bool = False) -> int:
    if allow_all and tok.lower() == "all":
        return 0
    return _int(tok, "JOINT" + (" (or all)" if allow_all else ""), 1, 3)


def _nargs(toks: list[str], lo: int, hi: int) -> None:
    if not lo <= len(toks) <= hi:
        want = f"{lo}" if lo == hi else f"{lo}..{hi}"
        raise ConsoleError(f"expected {want} argument(s), got {len(toks)}")


def _choices(signal_base: str, signal: str, finger: int | None = None) -> dict[str, int]:
    """name -> raw of an enum signal, from the DBC."""
    p = dbc.load_protocol()
    sig = next(s for s in p.info(signal_base, finger).signals if s.name == signal)
    return {name: raw for raw, name in sig.choices.items()}


def fault_kinds() -> dict[str, int]:
    """FaultInject.Kind names -> raw values (from the DBC)."""
    return _choices("FaultInject", "Kind")


def param_ids() -> dict[str, int]:
    """ConfigWrite.ParamId names -> raw values (from the DBC)."""
    return _choices("ConfigWrite", "ParamId", 1)


def node_states() -> dict[str, int]:
    """Status.State names -> raw values (from the DBC)."""
    return _choices("Status", "State", 1)


def plant_events() -> dict[str, int]:
    """PlantEvent.Event names -> raw values (from the DBC)."""
    return _choices("PlantEvent", "Event")


def unknown_command(word: str) -> ConsoleError:
    """The error for a word that is no command, with the closest commands (difflib) when some are close."""
    close = difflib.get_close_matches(word.lower(), list(SPECS), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    return ConsoleError(f"unknown command {word!r}{hint} (try: help)")


def _p_help(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 1)
    if toks and toks[0].lower() not in SPECS:
        raise unknown_command(toks[0])
    return {"topic": toks[0].lower() if toks else None}


def _p_status(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 1)
    return {"finger": _finger(toks[0], n) if toks else None}


def _p_watch(toks: list[str], n: int) -> dict[str, Any]:
    """``watch [N] [COUNT]`` (status) or ``watch MESSAGE.SIGNAL ... [N] [COUNT]`` (those signals)."""
    nums: list[str] = []
    while toks and re.fullmatch(r"\d+", toks[-1]) and len(nums) < 2:
        nums.insert(0, toks.pop())
    signals = toks
    for spec in signals:
        if re.fullmatch(r"[-+]?[\d.]+", spec):
            raise ConsoleError(f"N (host periods): expected an integer 1..100000, got {spec!r}")
        if "." not in spec:
            raise ConsoleError(f"{spec!r}: expected MESSAGE.SIGNAL (e.g. JointMeasured_F2.Q2)")
    every = _int(nums[0], "N (host periods)", 1, 100000) if nums else (1 if signals else 5)
    count = _int(nums[1], "COUNT", 1, 100000) if len(nums) > 1 else (20 if signals else 10)
    return {"every": every, "count": count, "signals": signals}


def _p_why(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 1, 2)
    return {"finger": _finger(toks[0], n), "last": _int(toks[1], "N (details)", 1, 50) if len(toks) > 1 else 5}


def _p_move(toks: list[str], n: int) -> dict[str, Any]:
    forced = bool(toks) and toks[-1].lower() == "force"  # send a target the checks refuse
    toks = toks[:-1] if forced else toks
    unit = ""
    if len(toks) > 3 and toks[3].lower() in ("mm", "m"):  # a unit word for bare X and Y
        unit, toks = toks[3].lower(), toks[:3] + toks[4:]
    _nargs(toks, 3, 4)

    def coord(tok: str, what: str) -> float:
        bare = re.fullmatch(_NUM, tok) is not None
        return _length(tok + unit if bare else tok, what)

    return {"finger": _finger(toks[0], n), "x_m": coord(toks[1], "X"), "y_m": coord(toks[2], "Y"),
            "phi_rad": _angle(toks[3], "PHI") if len(toks) > 3 else None, "force": forced}


def _p_force(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 3, 3)
    return {"finger": _finger(toks[0], n), "fx_n": _force(toks[1], "FX"), "fy_n": _force(toks[2], "FY")}


def _p_object(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 2, 4)
    dur = _seconds(toks[3], "DURATION") if len(toks) > 3 else OBJECT_DURATION_S
    if dur <= 0:
        raise ConsoleError("DURATION: must be > 0 s")
    return {"dx_m": _length(toks[0], "DX"), "dy_m": _length(toks[1], "DY"),
            "dtheta_rad": _angle(toks[2], "DTHETA") if len(toks) > 2 else 0.0, "duration_s": dur}


def _p_traj(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 1, 1)
    return {"path": toks[0]}


def _p_node(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 1, 1)
    return {"finger": _finger(toks[0], n, allow_all=True)}


def _p_config(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 3, 4)
    ids = param_ids()
    if toks[1].lower() not in ids:
        raise ConsoleError(f"PARAM: unknown {toks[1]!r} (one of {', '.join(sorted(ids))})")
    value = _number(toks[2], "VALUE", {"": 1.0}, "SI units")
    return {"finger": _finger(toks[0], n), "param": toks[1].lower(), "value": value,
            "index": _joint(toks[3]) if len(toks) > 3 else 0}


def _p_inject(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 2, 4)
    kinds = fault_kinds()
    if toks[0].lower() not in kinds:
        raise ConsoleError(f"KIND: unknown {toks[0]!r} (one of {', '.join(sorted(kinds))})")
    return {"kind": toks[0].lower(), "finger": _finger(toks[1], n, allow_all=True),
            "joint": _joint(toks[2], allow_all=True) if len(toks) > 2 else 0,
            "param": _number(toks[3], "PARAM", {"": 1.0}, "SI units") if len(toks) > 3 else 0.0}


def _p_log(toks: list[str], n: int) -> dict[str, Any]:
    if not toks or toks[0] not in ("start", "stop"):
        raise ConsoleError("expected 'log start FILE' or 'log stop'")
    if toks[0] == "start":
        _nargs(toks, 2, 2)
        return {"action": "start", "path": toks[1]}
    _nargs(toks, 1, 1)
    return {"action": "stop"}


UNTIL_FORMS = ("blocked FINGER JOINT", "unblocked FINGER JOINT", "state FINGER STATE", "tip FINGER TOL", "done",
               "fault FINGER|all", "event KIND|any")


def _until(what: str, rest: list[str], n: int, timeout_s: float) -> dict[str, Any] | None:
    """A condition (``blocked 1 2``, ``fault all``, ...) and its TIMEOUT; None when ``what`` names none."""
    def timeout(i: int) -> float:
        return _seconds(rest[i], "TIMEOUT") if len(rest) > i else timeout_s

    if what in ("blocked", "unblocked"):
        _nargs(rest, 2, 3)
        return {"until": what, "finger": _finger(rest[0], n), "joint": _joint(rest[1]), "timeout_s": timeout(2)}
    if what == "state":
        _nargs(rest, 2, 3)
        states = node_states()
        if rest[1].lower() not in states:
            raise ConsoleError(f"STATE: unknown {rest[1]!r} (one of {', '.join(sorted(states))})")
        return {"until": what, "finger": _finger(rest[0], n), "state": rest[1].lower(), "timeout_s": timeout(2)}
    if what == "tip":
        _nargs(rest, 2, 3)
        tol = _length(rest[1], "TOL")
        if tol <= 0:
            raise ConsoleError("TOL: must be > 0")
        return {"until": what, "finger": _finger(rest[0], n), "tol_m": tol, "timeout_s": timeout(2)}
    if what == "done":
        _nargs(rest, 0, 1)
        return {"until": what, "timeout_s": timeout(0)}
    if what == "fault":
        _nargs(rest, 1, 2)
        return {"until": what, "finger": _finger(rest[0], n, allow_all=True), "timeout_s": timeout(1)}
    if what == "event":
        _nargs(rest, 1, 2)
        kinds = plant_events()
        if rest[0].lower() != "any" and rest[0].lower() not in kinds:
            raise ConsoleError(f"KIND: unknown {rest[0]!r} (any, or one of {', '.join(sorted(kinds))})")
        return {"until": what, "event": rest[0].lower(), "timeout_s": timeout(1)}
    return None


def _p_wait(toks: list[str], n: int) -> dict[str, Any]:
    if not toks:
        raise ConsoleError("expected 'wait SECONDS' or 'wait blocked|unblocked|state|tip|done|fault|event ...'")
    cond = _until(toks[0].lower(), toks[1:], n, UNTIL_TIMEOUT_S)
    if cond is not None:
        return cond
    _nargs(toks, 1, 1)
    return {"until": None, "seconds": _seconds(toks[0], "SECONDS")}


def _p_step(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 1)
    return {"ticks": _int(toks[0], "N (ticks)", 1, MAX_STEP) if toks else 1}


def _p_run(toks: list[str], n: int) -> dict[str, Any]:
    if not toks:
        return {"mode": "free"}
    how = toks[0].lower()
    if how == "for":
        _nargs(toks, 2, 2)
        return {"mode": "for", "seconds": _seconds(toks[1], "SECONDS")}
    if how == "until":
        if len(toks) < 2:
            raise ConsoleError(f"until: expected a condition: {' | '.join(UNTIL_FORMS)} [TIMEOUT]")
        cond = _until(toks[1].lower(), toks[2:], n, RUN_UNTIL_TIMEOUT_S)
        if cond is None:
            raise ConsoleError(f"until: unknown condition {toks[1]!r} (one of {' | '.join(UNTIL_FORMS)})")
        return {"mode": "until", **cond}
    raise ConsoleError(f"expected 'run', 'run for SECONDS' or 'run until CONDITION', got {toks[0]!r}")


def _p_speed(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 1, 1)
    if toks[0].lower() == "max":
        return {"speed": None}
    v = _number(toks[0].rstrip("xX"), "X (real-time multiple)", {"": 1.0}, "a real-time multiple, or max")
    if not 0 < v <= MAX_SPEED:
        raise ConsoleError(f"X (real-time multiple): must be in (0, {MAX_SPEED:g}], or max, got {toks[0]!r}")
    return {"speed": v}


def _p_echo(toks: list[str], n: int) -> dict[str, Any]:
    return {"text": " ".join(toks)}


#: valid CAN FD payload lengths (a length between two is padded with zeros to the next, as cansend does)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_HEX = "0123456789abcdefABCDEF"


def _hexval(text: str, what: str) -> int:
    bad = next((c for c in text if c not in _HEX), None)
    if bad is not None:
        raise ConsoleError(f"{what}: {bad!r} is not a hex digit")
    return int(text, 16)


def parse_canframe(text: str) -> can.Message:
    """A frame in can-utils' cansend syntax (lib.c ``parse_canframe``) -> the can.Message cansend would send.

    ``123#DEADBEEF`` standard id (3 hex digits), ``12345678#..`` extended id (8 digits), ``123#R`` / ``123#R4``
    remote frame (optional DLC 0..8), ``123##<flags><data>`` CAN FD (flags nibble: 1 = BRS, 2 = ESI; the
    length padded with zeros to a valid FD length); data bytes are 2 hex digits each, optionally separated by
    ``.``. Stricter than cansend where cansend would silently send something else: data past 8 (FD: 64) bytes,
    anything after a remote frame's DLC, a standard id above 0x7FF, an extended id above 29 bits (cansend
    takes its top bits as flags: error frame), CAN XL (5-digit id) and raw DLCs (``_9``..``_F``) are refused.

    :raises ConsoleError: one line naming what is wrong.
    """
    if "#" not in text:
        raise ConsoleError(f"{text!r}: expected ID#DATA (no '#')")
    sep = text.index("#")
    if sep == 5:
        raise ConsoleError(f"{text!r}: a 5-digit id is CAN XL, not supported")
    if sep not in (3, 8):
        raise ConsoleError(f"{text!r}: the id must be 3 hex digits (standard) or 8 (extended), got {sep}")
    extended = sep == 8
    can_id = _hexval(text[:sep], "ID")
    if not extended and can_id > 0x7FF:
        raise ConsoleError(f"ID: standard id {can_id:#05x} is above 0x7FF")
    if extended and can_id > 0x1FFFFFFF:
        raise ConsoleError(f"ID: extended id {can_id:#010x} is above 29 bits (cansend: an error frame / flags)")
    rest = text[sep + 1:]
    if rest[:1] in ("R", "r"):
        dlc_text = rest[1:]
        if len(dlc_text) > 1 or (dlc_text and dlc_text not in "012345678"):
            raise ConsoleError(f"{text!r}: a remote frame takes an optional DLC 0..8 after R, got {dlc_text!r}")
        return can.Message(arbitration_id=can_id, is_extended_id=extended, is_remote_frame=True,
                           dlc=int(dlc_text or 0))
    fd, flags = rest[:1] == "#", 0
    if fd:
        if len(rest) < 2:
            raise ConsoleError(f"{text!r}: an FD frame needs its flags nibble after '##'")
        flags = _hexval(rest[1], "FD flags")
        rest = rest[2:]
    maxlen = 64 if fd else 8
    data = bytearray()
    i = 0
    while len(data) < maxlen:
        if rest[i:i + 1] == ".":  # one optional separator before each byte
            i += 1
        if i >= len(rest):
            break
        pair = rest[i:i + 2]
        if len(pair) < 2:
            raise ConsoleError(f"DATA: odd number of hex digits ({rest[i:]!r} at the end)")
        data.append(_hexval(pair, "DATA"))
        i += 2
    tail = rest[i:]
    if tail.startswith("_"):
        raise ConsoleError(f"DATA: raw DLC {tail!r} is not supported")
    if tail:
        raise ConsoleError(f"DATA: more than {maxlen} bytes ({tail!r} left over)")
    if fd:
        data += bytes(next(n for n in FD_LENGTHS if n >= len(data)) - len(data))
        return can.Message(arbitration_id=can_id, is_extended_id=extended, is_fd=True, data=bytes(data),
                           bitrate_switch=bool(flags & 0x1), error_state_indicator=bool(flags & 0x2))
    return can.Message(arbitration_id=can_id, is_extended_id=extended, data=bytes(data))


def _signal_value(text: str, what: str) -> Any:
    """A by-name signal value: a number, or a choice name (``a|b`` for several bits of a bit field)."""
    try:
        v = float(text)
    except ValueError:
        if not re.fullmatch(r"[A-Za-z_][\w|]*", text):
            raise ConsoleError(f"{what}: expected a number or a choice name, got {text!r}") from None
        return text.split("|") if "|" in text else text
    if not math.isfinite(v):
        raise ConsoleError(f"{what}: {text!r} is not finite")
    return v


def _p_send(toks: list[str], n: int) -> dict[str, Any]:
    if not toks:
        raise ConsoleError("expected ID#DATA (cansend syntax) or NAME SIG=VALUE ...")
    if "#" in toks[0]:
        if len(toks) > 1:
            raise ConsoleError(f"a raw frame is one ID#DATA word, got {len(toks)} (data bytes take no spaces)")
        return {"raw": parse_canframe(toks[0])}
    signals: dict[str, Any] = {}
    for tok in toks[1:]:
        sig, eq, val = tok.partition("=")
        if not eq or not sig or not val:
            raise ConsoleError(f"expected SIG=VALUE, got {tok!r}")
        if sig in signals:
            raise ConsoleError(f"{sig}: given twice")
        signals[sig] = _signal_value(val, sig)
    return {"name": toks[0], "signals": signals}


def _p_dump(toks: list[str], n: int) -> dict[str, Any]:
    if toks and toks[0].lower() == "off":
        _nargs(toks, 1, 1)
        return {"off": True}
    count = None
    if toks and toks[0].isdigit():
        count = _int(toks[0], "N (frames)", 1, 10_000_000)
        toks = toks[1:]
    return {"off": False, "count": count, "filters": toks}


def _p_none(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 0)
    return {}


SPECS: dict[str, Spec] = {
    "help": Spec("help [COMMAND]", "list the commands, or show one", _p_help),
    "status": Spec("status [FINGER]", "every finger's decoded state (or one), the object pose, bus counts",
                   _p_status),
    "why": Spec("why FINGER [N]", "which check latched which fault, with its values and tick: the last N (5) "
                "FaultDetail frames the MCU sent, by the DBC's names and units", _p_why),
    "watch": Spec("watch [MESSAGE.SIGNAL ...] [N] [COUNT]",
                  "live view of these signals (DBC names, e.g. JointMeasured_F2.Q2) every N host periods (1), "
                  "COUNT samples (20), with a sparkline on a terminal; without signals: status every N (5), "
                  "COUNT times (10)", _p_watch),
    "move": Spec("move FINGER X Y [mm|m] [PHI] [force]",
                 "stream a TipTarget in the finger's base frame (mm unless m; PHI rad); refused when the IK "
                 "cannot reach it or it lies inside the object, unless 'force' [--host]", _p_move),
    "force": Spec("force FINGER FX FY", "stream a ForceSetpoint in the finger's base frame, N [--host]",
                  _p_force),
    "object": Spec("object DX DY [DTHETA] [DURATION]",
                   "move the object by (DX, DY) mm and DTHETA rad in DURATION s (1): every finger's tip "
                   "target from the scenario's grasp [--host]", _p_object),
    "traj": Spec("traj FILE", "stream an object trajectory file (t,x,y,theta CSV or JSON lines; poses in m, rad"
                 " from the initial pose) through the grasp [--host]", _p_traj),
    "start": Spec("start FINGER|all", "NodeCommand start (a finger without a target holds its tip)", _p_node),
    "stop": Spec("stop FINGER|all", "NodeCommand stop (its target is dropped)", _p_node),
    "clear": Spec("clear FINGER|all", "NodeCommand clear_faults", _p_node),
    "reset": Spec("reset FINGER|all", "NodeCommand reset (the MCU reboots to preop; its target is dropped)",
                  _p_node),
    "preop": Spec("preop FINGER|all", "NodeCommand enter_preop", _p_node),
    "calibrate": Spec("calibrate FINGER|all", "NodeCommand calibrate: an operational finger runs its "
                      "identification excitation (12 s) and writes the estimates into its model", _p_node),
    "arm": Spec("arm FINGER|all", "what the host does at boot: stop, clear, stop, the scenario's ConfigWrites "
                "(acks checked), start", _p_node),
    "config": Spec("config FINGER PARAM VALUE [JOINT]", "ConfigWrite (SI units) and show its ConfigAck",
                   _p_config),
    "inject": Spec("inject KIND FINGER|all [JOINT|all] [PARAM]",
                   "FaultInject to the plant (seize, release, transducer_stuck, ..., clear)", _p_inject),
    "log": Spec("log start FILE | log stop", "candump -L of every frame the console hears and sends", _p_log),
    "wait": Spec("wait SECONDS | wait blocked|unblocked FINGER JOINT [TIMEOUT] | wait state FINGER STATE "
                 "[TIMEOUT] | wait tip FINGER TOL [TIMEOUT] | wait done [TIMEOUT] | wait fault FINGER|all "
                 "[TIMEOUT] | wait event KIND|any [TIMEOUT]",
                 "simulated s (SYNC ticks) with a plant, else wall s; 'until' waits fail after TIMEOUT (5 s)",
                 _p_wait),
    "pause": Spec("pause", "stop the simulated time (own lockstep rig: --rig)", _p_none),
    "step": Spec("step [N]", "run N control ticks (1), then pause (--rig)", _p_step),
    "run": Spec("run | run for SECONDS | run until CONDITION [TIMEOUT]",
                "run freely until 'pause', or SECONDS, or until a condition as 'wait' takes (60 s), at 'speed' "
                "(--rig)", _p_run),
    "speed": Spec("speed X|max", "pace of 'run': X times real time (1), max = as fast as the nodes answer (--rig)",
                  _p_speed),
    "send": Spec("send ID#DATA | send NAME [SIG=VALUE ...]",
                 "send a raw frame (cansend syntax: 123#11.22, 12345678#, 123#R, 123##1AABB) or a DBC message "
                 "by name (E2E counter and CRC filled in; enums by name)", _p_send),
    "dump": Spec("dump [N] [GLOB ...] | dump off",
                 "print every frame heard whose DBC name matches a glob (all), decoded, until 'dump off' "
                 "or N frames", _p_dump),
    "echo": Spec("echo TEXT", "print TEXT", _p_echo),
    "quit": Spec("quit", "end the session (also: exit, end of script, Ctrl-D)", _p_none),
    "exit": Spec("exit", "end the session", _p_none),
}

#: commands that stream set-points: the console must be the host
HOST_ONLY = frozenset({"move", "force", "object", "traj"})
#: commands that move the simulated time of the console's own rig
CLOCK_ONLY = frozenset({"pause", "step", "run", "speed"})


def parse_line(text: str, lineno: int = 0, n_fingers: int = 3) -> Command | None:
    """One console line -> a Command (None for a blank or comment line). ``#`` starts a comment.

    :raises ConsoleError: one line, ``CMD: ARG: reason``.
    """
    if len(text) > MAX_LINE_CHARS:  # refused before shlex sees it (a 2 MB line held the event loop 79 s)
        raise ConsoleError(f"line of {len(text)} characters: at most {MAX_LINE_CHARS}")
    words = text.split()
    try:
        if words and words[0].lower() == "send":  # '#' is the frame's, not a comment: a comment is ' #...'
            toks = words[:next((i for i, w in enumerate(words) if w.startswith("#")), len(words))]
        else:
            toks = shlex.split(text, comments=True)
    except ValueError as exc:
        raise ConsoleError(f"cannot split the line: {exc}") from exc
    if not toks:
        return None
    name = toks[0].lower()
    spec = SPECS.get(name)
    if spec is None:
        raise unknown_command(toks[0])
    try:
        args = spec.parse(toks[1:], n_fingers)
    except ConsoleError as exc:
        raise ConsoleError(f"{name}: {exc} (usage: {spec.usage})") from exc
    return Command(name, args, lineno, text.strip())


def help_text(topic: str | None = None) -> str:
    """The help of one command, or the list of every command."""
    if topic is not None:
        s = SPECS[topic]
        return f"{s.usage}\n  {s.help}"
    width = max(len(s.usage) for s in SPECS.values() if len(s.usage) < 44)
    lines = ["commands (lengths mm unless suffixed m, angles rad unless deg, forces N, times s):"]
    for s in SPECS.values():
        u = s.usage if len(s.usage) < 44 else s.usage.split(" | ")[0] + " | ..."
        lines.append(f"  {u:<{width}}  {s.help}")
    return "\n".join(lines)


