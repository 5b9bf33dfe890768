"""`cangrip console`: a host console on the bus — live decoded status, moves, node commands, faults, logs, waits.

Three layers, as every node of the project:

- the parser (pure): ``parse_line(text, lineno, n_fingers) -> Command | None``; a bad line raises
  ``ConsoleError`` with one line naming the line, the command and the argument;
- ``ConsoleCore`` (pure, no I/O, no asyncio): decodes every frame it is given through the DBC (what each finger
  and the plant last said), holds the console's own encoders (one E2E counter per frame id), the targets it
  streams and the commands it has queued, and builds the batch of each host tick (``batch(tick)``);
- ``Console`` (the asyncio shell): handed its bus; a reader task feeds the core and sends each host tick's
  batch; a runner executes script lines or interactive input (readline: tab completion and history).

Time: when a plant is on the bus its SYNC is the clock (``t = tick / control_rate_hz``, simulated s) and
``wait`` counts SYNC ticks, resolved at host ticks (every 20 ms simulated); without SYNC (no plant, or none for
``sync_timeout_s``) ``wait`` is wall time. With ``--host`` the console acts as the host: after its batch of
each host tick it sends ``HostTick(k)`` (docs/runtime.md), so a plant in lockstep waits for it, and the runner's
commands between two waits all go into one host tick's batch (a script is deterministic in lockstep: the
simulation only advances while the runner waits). Use ``--host`` with a rig without a host node
(``hil_sim.bench_rig``, or ``--rig``); without ``--host`` the console only monitors, logs and injects faults
beside a running host node (its ``move`` / ``force`` / ``object`` / ``traj`` are refused: they would fight the
host's stream and its E2E counters).

Units on the command line: lengths in millimetres unless suffixed ``m`` (``12.5``, ``12.5mm``, ``0.0125m``),
angles in rad unless suffixed ``deg``, forces in N, times in s. In code everything is SI.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import re
import shlex
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc import Accepted, NodeCommand, Rejected

HELP = "host console on the bus: status, watch, move, force, object, traj, start/stop, config, inject, log, wait"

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
#: default ``object`` move duration, s
OBJECT_DURATION_S = 1.0
#: ``wait`` without a plant polls its condition this often, wall s
POLL_S = 0.01

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LENGTH_UNITS = {"": 1e-3, "mm": 1e-3, "m": 1.0}
_ANGLE_UNITS = {"": 1.0, "rad": 1.0, "deg": math.pi / 180.0}
_FORCE_UNITS = {"": 1.0, "n": 1.0}
_TIME_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3}


class ConsoleError(ValueError):
    """A console line that cannot be parsed or executed; the message is one line."""


# ------------------------------------------------------------------------------------------------ parsing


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


def _p_help(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 1)
    if toks and toks[0] not in SPECS:
        raise ConsoleError(f"unknown command {toks[0]!r} (try: help)")
    return {"topic": toks[0] if toks else None}


def _p_status(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 1)
    return {"finger": _finger(toks[0], n) if toks else None}


def _p_watch(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 2)
    every = _int(toks[0], "N (host periods)", 1, 100000) if toks else 5
    count = _int(toks[1], "COUNT", 1, 100000) if len(toks) > 1 else 10
    return {"every": every, "count": count}


def _p_move(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 3, 4)
    return {"finger": _finger(toks[0], n), "x_m": _length(toks[1], "X"), "y_m": _length(toks[2], "Y"),
            "phi_rad": _angle(toks[3], "PHI") if len(toks) > 3 else None}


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


def _p_wait(toks: list[str], n: int) -> dict[str, Any]:
    if not toks:
        raise ConsoleError("expected 'wait SECONDS' or 'wait blocked|unblocked|state|tip|done ...'")
    what = toks[0].lower()
    rest = toks[1:]
    if what in ("blocked", "unblocked"):
        _nargs(rest, 2, 3)
        return {"until": what, "finger": _finger(rest[0], n), "joint": _joint(rest[1]),
                "timeout_s": _seconds(rest[2], "TIMEOUT") if len(rest) > 2 else UNTIL_TIMEOUT_S}
    if what == "state":
        _nargs(rest, 2, 3)
        states = node_states()
        if rest[1].lower() not in states:
            raise ConsoleError(f"STATE: unknown {rest[1]!r} (one of {', '.join(sorted(states))})")
        return {"until": what, "finger": _finger(rest[0], n), "state": rest[1].lower(),
                "timeout_s": _seconds(rest[2], "TIMEOUT") if len(rest) > 2 else UNTIL_TIMEOUT_S}
    if what == "tip":
        _nargs(rest, 2, 3)
        tol = _length(rest[1], "TOL")
        if tol <= 0:
            raise ConsoleError("TOL: must be > 0")
        return {"until": what, "finger": _finger(rest[0], n), "tol_m": tol,
                "timeout_s": _seconds(rest[2], "TIMEOUT") if len(rest) > 2 else UNTIL_TIMEOUT_S}
    if what == "done":
        _nargs(rest, 0, 1)
        return {"until": what, "timeout_s": _seconds(rest[0], "TIMEOUT") if rest else UNTIL_TIMEOUT_S}
    _nargs(toks, 1, 1)
    return {"until": None, "seconds": _seconds(toks[0], "SECONDS")}


def _p_echo(toks: list[str], n: int) -> dict[str, Any]:
    return {"text": " ".join(toks)}


def _p_none(toks: list[str], n: int) -> dict[str, Any]:
    _nargs(toks, 0, 0)
    return {}


SPECS: dict[str, Spec] = {
    "help": Spec("help [COMMAND]", "list the commands, or show one", _p_help),
    "status": Spec("status [FINGER]", "every finger's decoded state (or one), the object pose, bus counts",
                   _p_status),
    "watch": Spec("watch [N] [COUNT]", "print status every N host periods (default 5), COUNT times (10)",
                  _p_watch),
    "move": Spec("move FINGER X Y [PHI]", "stream a TipTarget in the finger's base frame (mm; PHI rad)"
                 " [--host]", _p_move),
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
    "arm": Spec("arm FINGER|all", "what the host does at boot: stop, clear, stop, the scenario's ConfigWrites "
                "(acks checked), start", _p_node),
    "config": Spec("config FINGER PARAM VALUE [JOINT]", "ConfigWrite (SI units) and show its ConfigAck",
                   _p_config),
    "inject": Spec("inject KIND FINGER|all [JOINT|all] [PARAM]",
                   "FaultInject to the plant (seize, release, transducer_stuck, ..., clear)", _p_inject),
    "log": Spec("log start FILE | log stop", "candump -L of every frame the console hears and sends", _p_log),
    "wait": Spec("wait SECONDS | wait blocked|unblocked FINGER JOINT [TIMEOUT] | wait state FINGER STATE "
                 "[TIMEOUT] | wait tip FINGER TOL [TIMEOUT] | wait done [TIMEOUT]",
                 "simulated s (SYNC ticks) with a plant, else wall s; 'until' waits fail after TIMEOUT (5 s)",
                 _p_wait),
    "echo": Spec("echo TEXT", "print TEXT", _p_echo),
    "quit": Spec("quit", "end the session (also: exit, end of script, Ctrl-D)", _p_none),
    "exit": Spec("exit", "end the session", _p_none),
}

#: commands that stream set-points: the console must be the host
HOST_ONLY = frozenset({"move", "force", "object", "traj"})


def parse_line(text: str, lineno: int = 0, n_fingers: int = 3) -> Command | None:
    """One console line -> a Command (None for a blank or comment line). ``#`` starts a comment.

    :raises ConsoleError: one line, ``CMD: ARG: reason``.
    """
    try:
        toks = shlex.split(text, comments=True)
    except ValueError as exc:
        raise ConsoleError(f"cannot split the line: {exc}") from exc
    if not toks:
        return None
    name = toks[0].lower()
    spec = SPECS.get(name)
    if spec is None:
        raise ConsoleError(f"unknown command {toks[0]!r} (try: help)")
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


# ------------------------------------------------------------------------------------------------ core


@dataclass
class FingerView:
    """What one finger last said (decoded SI values, None = not heard yet) and what the console streams."""

    frames: dict[str, dict[str, float | None]] = field(default_factory=dict)
    """Latest accepted values by base name (Status, JointAngles, ..., Encoders, TipForce)."""
    ticks: dict[str, int] = field(default_factory=dict)
    """SYNC tick when each base was last heard (-1 before any SYNC)."""
    acks: list[dict[str, float | None]] = field(default_factory=list)
    """Every ConfigAck, in order."""
    target: tuple[float, float, float | None] | None = None
    """The TipTarget the console streams: x m, y m, phi rad (None = no θ*), base frame."""
    force: tuple[float, float] | None = None
    """The ForceSetpoint the console streams, N, base frame."""
    hold: bool = False
    """Started without a target: the next batch takes the measured tip (FK of Encoders) as its target."""


class ConsoleCore:
    """The console's state and frame logic (pure: no I/O, no asyncio, no clock).

    :param proto: the loaded DBC.
    :param n_fingers: fingers on the bus (1..8).
    :param link_m: link length for FK of the measured angles, m.
    :param rate_hz: control rate (SYNC ticks per simulated s).
    :param host: act as the host: stream targets every host tick and close each batch with HostTick.
    :param grasp: the host's grasp geometry (``host.grasp.Grasp``) for ``object`` / ``traj`` (None: refused).
    """

    def __init__(self, proto: dbc.Protocol, *, n_fingers: int = 3, link_m: float = 0.04, rate_hz: float = 250.0,
                 host: bool = False, grasp: Any = None) -> None:
        self.proto = proto
        self.n = n_fingers
        self.link_m = link_m
        self.rate_hz = rate_hz
        self.host = host
        self.grasp = grasp
        sync_s = proto.info("SYNC").cycle_time_s
        host_s = proto.info("HostTick").cycle_time_s
        if sync_s is None or host_s is None:
            raise ConsoleError(f"{proto.path.name}: SYNC and HostTick need a cycle time")
        self.host_every = max(1, round(host_s / sync_s))
        self.fingers = {f: FingerView() for f in range(1, n_fingers + 1)}
        self.tick: int | None = None
        self.object_pose: dict[str, float | None] | None = None
        self.plant_events: list[dict[str, float | None]] = []
        self.frames = 0
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.encode_errors = 0
        self._encoders: dict[tuple[str, int | None], dbc.Encoder] = {}
        self._queue: list[can.Message] = []
        self.plan: Any = None  # host.trajectory.Trajectory being streamed
        self.plan_t0_s = 0.0
        self.pose_cmd = np.zeros(3)
        """The object pose the console last commanded (x m, y m, theta rad), from the initial pose."""
        self.lead_s = host_s
        """A host tick at t streams the plan's pose at t + lead_s (one host period, as the host node)."""

    # ---- time -----------------------------------------------------------------------------------

    @property
    def now_s(self) -> float:
        """Simulated time of the last SYNC, s (0 before any)."""
        return 0.0 if self.tick is None else self.tick / self.rate_hz

    def is_host_tick(self, tick: int) -> bool:
        return tick % self.host_every == 0

    # ---- receiving ------------------------------------------------------------------------------

    def on_frame(self, msg: can.Message) -> Accepted | Rejected:
        """Decode one frame (every check but the sequence) and remember what it says; never raises."""
        self.frames += 1
        try:
            res = self.proto.decode(msg)
        except Exception as exc:  # the codec never raises; if it did, count it, never crash the loop
            self.rejected["malformed"] += 1
            return Rejected(dbc.RejectReason.MALFORMED, msg.arbitration_id, msg.timestamp, detail=str(exc))
        if isinstance(res, Rejected):
            self.rejected[res.reason.value] += 1
            return res
        self.accepted[res.base] += 1
        v = res.values
        if res.base == "SYNC":
            self.tick = int(v["Tick"] or 0)
        elif res.base == "ObjectPose":
            self.object_pose = dict(v)
        elif res.base == "PlantEvent":
            self.plant_events.append(dict(v))
            del self.plant_events[:-200]
        elif res.finger is not None and res.finger in self.fingers and res.base in FINGER_FRAMES:
            fv = self.fingers[res.finger]
            fv.frames[res.base] = dict(v)
            fv.ticks[res.base] = -1 if self.tick is None else self.tick
            if res.base == "ConfigAck":
                fv.acks.append(dict(v))
                del fv.acks[:-500]
        return res

    # ---- sending --------------------------------------------------------------------------------

    def encode(self, base: str, finger: int | None, values: dict[str, Any]) -> can.Message:
        """A frame from the console's own encoder of that frame id (its E2E counter advances)."""
        key = (base, finger)
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoders[key] = self.proto.encoder(base, finger)
        try:
            msg = enc.encode(values, timestamp=self.now_s)
        except dbc.EncodeError as exc:
            self.encode_errors += 1
            raise ConsoleError(f"cannot encode {base}: {exc}") from exc
        self.sent[base] += 1
        return msg

    def _targets(self, finger: int) -> list[int]:
        return list(self.fingers) if finger == 0 else [finger]

    def node_command(self, finger: int, command: NodeCommand) -> None:
        """Queue a NodeCommand to one finger (0 = every finger). stop/reset drop the streamed set-points;
        start without a target makes the finger hold its measured tip."""
        for f in self._targets(finger):
            self._queue.append(self.encode("NodeCommand", f, {"Command": int(command)}))
            fv = self.fingers[f]
            if command in (NodeCommand.STOP, NodeCommand.RESET, NodeCommand.ENTER_PREOP):
                fv.target, fv.force, fv.hold = None, None, False
            elif command == NodeCommand.START and fv.target is None:
                fv.hold = True

    def config_write(self, finger: int, param: int, index: int, value: float) -> None:
        """Queue a ConfigWrite (value SI)."""
        self._queue.append(self.encode("ConfigWrite", finger, {"ParamId": param, "Index": index, "Value": value}))

    def fault_inject(self, kind: int, finger: int, joint: int, param: float) -> None:
        """Queue a FaultInject to the plant (finger 0 = every finger, joint 0 = every joint / n.a.)."""
        self._queue.append(self.encode("FaultInject", None, {"Finger": finger, "Joint": joint, "Kind": kind,
                                                             "Param": param}))

    def set_target(self, finger: int, x_m: float, y_m: float, phi_rad: float | None = None) -> None:
        """Stream this TipTarget (base frame) from the next host tick on; cancels an object plan."""
        self._check_frame("TipTarget", finger, {"X": x_m, "Y": y_m})
        self.plan = None
        fv = self.fingers[finger]
        fv.target, fv.hold = (x_m, y_m, phi_rad), False

    def set_force(self, finger: int, fx_n: float, fy_n: float) -> None:
        """Stream this ForceSetpoint (base frame, N) from the next host tick on."""
        self._check_frame("ForceSetpoint", finger, {"Fx": fx_n, "Fy": fy_n})
        self.fingers[finger].force = (fx_n, fy_n)

    def _check_frame(self, base: str, finger: int, values: dict[str, float]) -> None:
        for sig in self.proto.info(base, finger).signals:
            if sig.name in values and not sig.minimum <= values[sig.name] <= sig.maximum:
                raise ConsoleError(f"{base}.{sig.name} = {values[sig.name]:g} {sig.unit} outside the DBC's "
                                   f"[{sig.minimum:g}, {sig.maximum:g}]")

    def start_plan(self, trajectory: Any) -> None:
        """Stream the object trajectory (poses from the initial pose) through the grasp from now on."""
        if self.grasp is None:
            raise ConsoleError("no grasp geometry (give --scenario)")
        self.plan, self.plan_t0_s = trajectory, self.now_s
        for fv in self.fingers.values():
            fv.hold = False

    def move_object(self, delta: Sequence[float], duration_s: float) -> None:
        """Move the commanded object pose by delta (dx m, dy m, dtheta rad) in ``duration_s`` (min-jerk)."""
        from cangrip.host.trajectory import Line

        start = tuple(float(a) for a in self.pose_cmd)
        end = tuple(float(a) + float(d) for a, d in zip(start, delta, strict=True))
        self.start_plan(Line(start, end, duration_s))  # type: ignore[arg-type]

    def _plan_step(self, tick: int) -> None:
        if self.plan is None:
            return
        t = tick / self.rate_hz - self.plan_t0_s + self.lead_s
        pose = np.asarray(self.plan.sample(min(t, self.plan.duration_s)).pose, dtype=float)
        tips = self.grasp.tip_targets(pose)
        for f, fv in self.fingers.items():
            fv.target = (float(tips[f - 1][0]), float(tips[f - 1][1]), None)
        self.pose_cmd = pose
        if t >= self.plan.duration_s:
            self.plan = None

    def measured_tip(self, finger: int) -> tuple[float, float] | None:
        """The tip from the plant's Encoders through FK, base frame, m (None: no valid reading yet)."""
        from cangrip.firmware_py.kinematics import fk

        enc = self.fingers[finger].frames.get("Encoders")
        if enc is None or any(enc.get(k) is None for k in ("Q1", "Q2", "Q3")):
            return None
        q = [float(enc[k] or 0.0) for k in ("Q1", "Q2", "Q3")]
        return fk(q, self.link_m)[2]

    def batch(self, tick: int) -> list[can.Message]:
        """The frames of host tick ``tick``: the queued commands in order, then (host mode) every streamed
        TipTarget and ForceSetpoint, then HostTick(tick)."""
        out, self._queue = self._queue, []
        if self.host:
            self._plan_step(tick)
            for f, fv in self.fingers.items():
                if fv.target is None and fv.hold:
                    tip = self.measured_tip(f)
                    if tip is not None:
                        fv.target, fv.hold = (tip[0], tip[1], None), False
                if fv.target is not None:
                    x, y, phi = fv.target
                    out.append(self.encode("TipTarget", f, {"X": x, "Y": y, "Phi": phi}))
                if fv.force is not None:
                    out.append(self.encode("ForceSetpoint", f, {"Fx": fv.force[0], "Fy": fv.force[1]}))
            out.append(self.encode("HostTick", None, {"Tick": tick}))
        return out

    def flush(self) -> list[can.Message]:
        """The queued commands, to send now (no plant clock: there is no host tick to wait for)."""
        out, self._queue = self._queue, []
        return out

    # ---- conditions (for wait) ------------------------------------------------------------------

    def status_value(self, finger: int, signal: str) -> float | None:
        st = self.fingers[finger].frames.get("Status")
        return None if st is None else st.get(signal)

    def blocked(self, finger: int, joint: int) -> bool | None:
        """Status.BlockedMask bit joint-1 of the finger's last Status (None: no Status yet)."""
        m = self.status_value(finger, "BlockedMask")
        return None if m is None else bool(int(m) & (1 << (joint - 1)))

    def tip_error_m(self, finger: int) -> float | None:
        """|measured tip - streamed target|, m (None without both)."""
        tip, tgt = self.measured_tip(finger), self.fingers[finger].target
        if tip is None or tgt is None:
            return None
        return math.hypot(tip[0] - tgt[0], tip[1] - tgt[1])

    # ---- display --------------------------------------------------------------------------------

    def _name(self, base: str, signal: str, value: float | None, finger: int | None = 1) -> str:
        if value is None:
            return "none"
        sig = next(s for s in self.proto.info(base, finger).signals if s.name == signal)
        if sig.kind == "enum":
            return sig.choices.get(int(value), str(int(value)))
        if sig.kind == "bitfield":
            names = [nm for bit, nm in sorted(sig.choices.items()) if int(value) & bit]
            return "|".join(names) if names else "-"
        return f"{value:g}"

    @staticmethod
    def _q(values: dict[str, float | None] | None, keys: Sequence[str]) -> str:
        if values is None:
            return "-"
        return " ".join("none" if values.get(k) is None else f"{float(values[k] or 0.0):+.4f}" for k in keys) + " rad"

    @staticmethod
    def _mm(p: Sequence[float | None] | None) -> str:
        if p is None or any(c is None for c in p):
            return "-"
        return f"({float(p[0] or 0.0) * 1e3:+.2f}, {float(p[1] or 0.0) * 1e3:+.2f}) mm"

    def status_text(self, finger: int | None = None) -> str:
        """The decoded status of every finger (or one), the object pose and the bus counts."""
        lines = []
        if self.tick is None:
            lines.append("clock: no SYNC seen (no plant on the bus?)")
        else:
            lines.append(f"tick {self.tick} = {self.now_s:.3f} s simulated")
        if self.object_pose is not None:
            p = self.object_pose
            lines.append(f"object: x {float(p['X'] or 0) * 1e3:+.3f} mm, y {float(p['Y'] or 0) * 1e3:+.3f} mm, "
                         f"theta {float(p['Theta'] or 0):+.4f} rad (ObjectPose)")
        for f in [finger] if finger else list(self.fingers):
            fv = self.fingers[f]
            st = fv.frames.get("Status")
            if st is None:
                hb = fv.frames.get("Heartbeat")
                state = self._name("Heartbeat", "State", hb.get("State"), f) if hb else "not heard"
                lines.append(f"F{f} {state} (no Status yet)")
            else:
                lines.append(
                    f"F{f} {self._name('Status', 'State', st['State'], f)}  "
                    f"ik={self._name('Status', 'IkStatus', st['IkStatus'], f)}  "
                    f"faults={self._name('Status', 'Faults', st['Faults'], f)}  "
                    f"limits={self._name('Status', 'Limits', st['Limits'], f)}  "
                    f"blocked={self._name('Status', 'BlockedMask', st['BlockedMask'], f)}  "
                    f"moved={self._name('Status', 'MovedPattern', st['MovedPattern'], f)}  "
                    f"seq={int(st['TargetSeq'] or 0)}  dist={float(st['Distance'] or 0) * 1e3:.3f} mm")
            lines.append(f"   planned  {self._q(fv.frames.get('JointAngles'), ('Theta1', 'Theta2', 'Theta3'))}"
                         f"   measured {self._q(fv.frames.get('JointMeasured'), ('Q1', 'Q2', 'Q3'))}"
                         f"   encoders {self._q(fv.frames.get('Encoders'), ('Q1', 'Q2', 'Q3'))}")
            rep = fv.frames.get("TipReport")
            lines.append(f"   tip: measured {self._mm(self.measured_tip(f))}   "
                         f"reported {self._mm(None if rep is None else (rep['X'], rep['Y']))}   "
                         f"target {self._mm(None if fv.target is None else fv.target[:2])}")
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        lines.append(f"bus: {self.frames} frames heard, rejected: {rej}")
        return "\n".join(lines)

    def ack_text(self, finger: int, ack: dict[str, float | None]) -> str:
        pid = self._name("ConfigAck", "ParamId", ack["ParamId"], finger)
        idx = int(ack["Index"] or 0)
        res = self._name("ConfigAck", "Result", ack["Result"], finger)
        return f"F{finger} ConfigAck {pid}{f'[{idx}]' if idx else ''}: {res}, value in effect {ack['Value']:g}"


# ------------------------------------------------------------------------------------------------ shell


@dataclass
class _Waiter:
    pred: Callable[[], bool]
    deadline_tick: int | None
    fut: asyncio.Future[bool]


class Console:
    """The console on a bus: ``async with Console(bus, ...) as c: status = await c.run_lines(lines)``.

    :param bus: the python-can bus (handed in; never created or shut down here).
    :param proto: the loaded DBC (default ``dbc.load_protocol()``).
    :param scenario: fingers, link length, rate and the grasp geometry (default: the built-in default).
    :param host: act as the host (HostTick after each host tick's batch; set-points streamed).
    :param out: where output goes (default stdout); errors go to ``err`` (default stderr).
    :param strict: a script stops at its first bad line.
    :param sync_timeout_s: without a SYNC for this long (wall s) there is no plant clock: waits are wall time.
    """

    def __init__(self, bus: can.BusABC, *, proto: dbc.Protocol | None = None, scenario: Any = None,
                 host: bool = False, out: IO[str] | None = None, err: IO[str] | None = None,
                 strict: bool = False, sync_timeout_s: float = 1.0) -> None:
        from cangrip.hil_sim.scenario import load_scenario

        self.bus = bus
        self.proto = proto or dbc.load_protocol()
        self.scenario = scenario if scenario is not None else load_scenario("default")
        grasp = None
        with contextlib.suppress(ValueError):
            from cangrip.hil_sim.geometry import grasp_from_scenario

            grasp = grasp_from_scenario(self.scenario)
        self.core = ConsoleCore(self.proto, n_fingers=self.scenario.fingers.count,
                                link_m=self.scenario.fingers.link_length_m,
                                rate_hz=self.scenario.control_rate_hz, host=host, grasp=grasp)
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self.strict = strict
        self.sync_timeout_s = sync_timeout_s
        self.errors = 0
        self._abus: Any = None
        self._reader_task: asyncio.Task[None] | None = None
        self._parked = asyncio.Event()
        self._waiters: list[_Waiter] = []
        self._last_sync_wall: float | None = None
        self._first_sync: asyncio.Future[None] | None = None
        self._log: Any = None  # CandumpWriter
        self._log_since_sync = 0
        self.handler_errors = 0
        self.send_failed = 0

    # ---- life cycle -----------------------------------------------------------------------------

    async def __aenter__(self) -> Console:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def open(self) -> None:
        """Start listening (the reader task)."""
        from cangrip.dbc.transport import AsyncBus

        self._abus = AsyncBus(self.bus, shutdown_bus=False)
        self._first_sync = asyncio.get_running_loop().create_future()
        self._reader_task = asyncio.create_task(self._reader(), name="console-reader")

    async def aclose(self) -> None:
        """Stop the reader, close the log; the bus itself is the caller's."""
        self._parked.set()
        if self._reader_task is not None:
            self._reader_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader_task
            self._reader_task = None
        if self._abus is not None:
            await self._abus.aclose()
        self._stop_log()

    @property
    def sim_clock(self) -> bool:
        """True while a plant's SYNC is the clock (one seen within ``sync_timeout_s`` wall s)."""
        t = self._last_sync_wall
        return t is not None and asyncio.get_running_loop().time() - t < self.sync_timeout_s

    # ---- the reader -----------------------------------------------------------------------------

    async def _reader(self) -> None:
        loop = asyncio.get_running_loop()
        async for msg in self._abus:
            try:
                res = self.core.on_frame(msg)
                self._write_log(msg, is_sync=isinstance(res, Accepted) and res.base == "SYNC")
                if isinstance(res, Accepted) and res.base == "SYNC":
                    self._last_sync_wall = loop.time()
                    tick = int(res.values["Tick"] or 0)
                    first = self._first_sync is not None and not self._first_sync.done()
                    if first:
                        self._first_sync.set_result(None)  # type: ignore[union-attr]
                    if self.core.is_host_tick(tick):
                        await self._host_tick(tick, woke=first)
            except ConsoleError as exc:  # an encode error of a streamed set-point: say it, go on
                self.handler_errors += 1
                print(f"console: {exc}", file=self.err)
            except Exception as exc:  # a bad frame never kills the loop: count it
                self.handler_errors += 1
                print(f"console: internal error on frame {msg.arbitration_id:#x}: {exc!r}", file=self.err)

    async def _host_tick(self, tick: int, *, woke: bool = False) -> None:
        for w in list(self._waiters):
            hit = w.pred()
            if hit or (w.deadline_tick is not None and tick >= w.deadline_tick):
                self._waiters.remove(w)
                if not w.fut.done():
                    w.fut.set_result(hit)
                    woke = True
        if woke:
            self._parked.clear()  # the runner goes on: its next commands belong to this tick's batch
        await self._parked.wait()
        for msg in self.core.batch(tick):
            await self._send(msg)

    async def _send(self, msg: can.Message) -> None:
        ok = await self._abus.send(msg)
        if not ok:
            self.send_failed += 1
        self._write_log(msg, is_sync=False)

    async def _send_now(self) -> None:
        """Without a plant clock, send the queued commands at once."""
        if not self.sim_clock:
            for msg in self.core.flush():
                await self._send(msg)

    # ---- the log --------------------------------------------------------------------------------

    def _write_log(self, msg: can.Message, *, is_sync: bool) -> None:
        if self._log is None:
            return
        if self.core.tick is not None:  # simulated stamps: the SYNC tick, +1 us per frame since that SYNC
            if is_sync:
                self._log_since_sync = 0
            msg = can.Message(timestamp=self.core.now_s + self._log_since_sync * 1e-6,
                              arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                              is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                              dlc=msg.dlc, data=msg.data, is_fd=msg.is_fd, check=False)
            self._log_since_sync += 1
        self._log.on_message_received(msg)

    def _stop_log(self) -> int:
        if self._log is None:
            return 0
        n = int(self._log.written)
        self._log.stop()
        self._log = None
        return n

    # ---- waiting ----------------------------------------------------------------------------------

    async def _park(self, aw: Any) -> Any:
        """Await while parked: the reader may close host ticks meanwhile."""
        self._parked.set()
        try:
            return await aw
        finally:
            self._parked.clear()

    async def wait_until(self, pred: Callable[[], bool], timeout_s: float | None) -> bool:
        """Until ``pred()`` holds at a host tick, or ``timeout_s`` passes (simulated s with a plant, wall s
        without); True if it held. Raises ConsoleError when the plant's SYNC stops during the wait."""
        loop = asyncio.get_running_loop()
        if not self.sim_clock:
            end = None if timeout_s is None else loop.time() + timeout_s
            while not pred():
                if end is not None and loop.time() >= end:
                    return False
                await self._park(asyncio.sleep(POLL_S))
            return True
        now = self.core.tick or 0
        deadline = None if timeout_s is None else now + max(1, math.ceil(timeout_s * self.core.rate_hz - 1e-9))
        w = _Waiter(pred, deadline, loop.create_future())
        self._waiters.append(w)
        try:
            while not w.fut.done():
                await self._park(asyncio.wait({w.fut}, timeout=self.sync_timeout_s))
                if not w.fut.done() and not self.sim_clock:
                    raise ConsoleError(f"no SYNC for {self.sync_timeout_s:g} s: the plant stopped")
        finally:
            if w in self._waiters:
                self._waiters.remove(w)
        return w.fut.result()

    async def wait_seconds(self, seconds: float) -> None:
        """Wait ``seconds``: SYNC ticks (rounded up to a host tick) with a plant, else wall time."""
        if not self.sim_clock:
            await self._park(asyncio.sleep(seconds))
            return
        end = (self.core.tick or 0) + math.ceil(seconds * self.core.rate_hz - 1e-9)
        await self.wait_until(lambda: (self.core.tick or 0) >= end, None)

    async def wait_clock(self) -> bool:
        """Wait up to ``sync_timeout_s`` wall s for a first SYNC; True if a plant is on the bus. When the
        first SYNC is a host tick the runner's first commands go into its batch (a lockstep run repeats)."""
        if self._first_sync is not None and not self._first_sync.done():
            await self._park(asyncio.wait({self._first_sync}, timeout=self.sync_timeout_s))
        return self.sim_clock

    # ---- running lines ----------------------------------------------------------------------------

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    async def _run_line(self, text: str, lineno: int) -> bool:
        """Parse and execute one line; False on quit/exit. :raises ConsoleError: a bad or failed command."""
        cmd = parse_line(text, lineno, self.core.n)
        if cmd is not None:
            if cmd.name in ("quit", "exit"):
                return False
            await self.execute(cmd)
        return True

    async def run_lines(self, lines: Iterable[str], source: str = "<script>") -> int:
        """Run script lines (one command each, ``#`` comments); returns the exit status: 0, or 1 if a line
        failed (a bad line is reported as ``SOURCE:LINE: message`` and the script goes on unless strict)."""
        clock = await self.wait_clock()
        self.say(f"clock: {'simulated (SYNC ticks)' if clock else 'wall (no SYNC seen)'}"
                 f"{'; acting as the host (HostTick)' if self.core.host else ''}")
        status = 0
        try:
            for lineno, text in enumerate(lines, 1):
                try:
                    if not await self._run_line(text, lineno):
                        break
                except ConsoleError as exc:
                    self.errors += 1
                    status = 1
                    print(f"{source}:{lineno}: {exc}", file=self.err, flush=True)
                    if self.strict:
                        break
        finally:
            self._parked.set()
        return status

    async def interactive(self) -> int:
        """Read commands with readline (tab completion, history) until quit / Ctrl-D; returns 0."""
        import readline

        readline.set_completer(_completer(self.core.n))
        readline.set_completer_delims(" \t")
        readline.parse_and_bind("tab: complete")
        hist = Path.home() / ".cangrip_console_history"
        with contextlib.suppress(OSError):
            readline.read_history_file(hist)
        clock = await self.wait_clock()
        self.say(f"cangrip console ({'simulated clock' if clock else 'wall clock'}"
                 f"{', acting as the host' if self.core.host else ', monitoring'}); 'help' lists the commands")
        loop = asyncio.get_running_loop()
        lineno = 0
        try:
            while True:
                try:
                    text = await self._park(_read_line(loop, "cangrip> "))
                except (EOFError, KeyboardInterrupt):
                    break
                lineno += 1
                try:
                    if not await self._run_line(text, lineno):
                        break
                except ConsoleError as exc:
                    print(f"error: {exc}", file=self.err, flush=True)
        finally:
            self._parked.set()
            with contextlib.suppress(OSError):
                readline.write_history_file(hist)
        return 0

    async def execute(self, cmd: Command) -> None:
        """Execute one parsed command; raises ConsoleError (one line) when it fails."""
        a, core = cmd.args, self.core
        try:
            await self._execute(cmd.name, a, core)
        except ConsoleError as exc:
            raise ConsoleError(f"{cmd.name}: {exc}") from exc

    async def _execute(self, name: str, a: dict[str, Any], core: ConsoleCore) -> None:
        if name in HOST_ONLY and not core.host:
            raise ConsoleError("needs --host (without it the console only monitors and injects; a host node "
                               "streams the set-points)")
        if name == "help":
            self.say(help_text(a["topic"]))
        elif name == "echo":
            self.say(a["text"])
        elif name == "status":
            self.say(core.status_text(a["finger"]))
        elif name == "watch":
            for _ in range(a["count"]):
                await self.wait_seconds(a["every"] * core.host_every / core.rate_hz)
                self.say(core.status_text())
        elif name == "move":
            core.set_target(a["finger"], a["x_m"], a["y_m"], a["phi_rad"])
        elif name == "force":
            core.set_force(a["finger"], a["fx_n"], a["fy_n"])
        elif name == "object":
            core.move_object((a["dx_m"], a["dy_m"], a["dtheta_rad"]), a["duration_s"])
        elif name == "traj":
            from cangrip.host.trajectory import TrajectoryError, load_trajectory

            try:
                traj = load_trajectory(a["path"])
            except (OSError, TrajectoryError, ValueError) as exc:
                raise ConsoleError(str(exc)) from exc
            core.start_plan(traj)
            self.say(f"streaming {a['path']}: {traj.duration_s:g} s")
        elif name in ("start", "stop", "clear", "reset", "preop"):
            command = {"start": NodeCommand.START, "stop": NodeCommand.STOP, "clear": NodeCommand.CLEAR_FAULTS,
                       "reset": NodeCommand.RESET, "preop": NodeCommand.ENTER_PREOP}[name]
            core.node_command(a["finger"], command)
            await self._send_now()
        elif name == "arm":
            await self._arm(a["finger"])
        elif name == "config":
            await self._config(a["finger"], a["param"], a["index"], a["value"])
        elif name == "inject":
            core.fault_inject(fault_kinds()[a["kind"]], a["finger"], a["joint"], a["param"])
            await self._send_now()
        elif name == "log":
            self._log_cmd(a)
        elif name == "wait":
            await self._wait(a)
        else:  # pragma: no cover - every spec has a branch
            raise ConsoleError(f"no handler for {name!r}")

    def _log_cmd(self, a: dict[str, Any]) -> None:
        from cangrip.dbc.candump import CandumpWriter

        if a["action"] == "start":
            if self._log is not None:
                raise ConsoleError("a log is already being written (log stop first)")
            try:
                self._log = CandumpWriter(a["path"], interface="vcan0")
            except OSError as exc:
                raise ConsoleError(f"cannot write {a['path']}: {exc.strerror or exc}") from exc
            self._log_since_sync = 0
            self.say(f"logging to {a['path']}")
        else:
            if self._log is None:
                raise ConsoleError("no log is being written")
            n = self._stop_log()
            self.say(f"log stopped: {n} frames")

    async def _acks(self, finger: int, start: int, expect: list[tuple[int, int]],
                    timeout_s: float) -> list[dict[str, Any]]:
        """The finger's ConfigAcks (from ``fv.acks[start]`` on) matching ``expect`` (ParamId, Index), waiting
        up to ``timeout_s`` for all of them."""
        fv = self.core.fingers[finger]

        def got() -> list[dict[str, Any]]:
            want = list(expect)
            found = []
            for ack in fv.acks[start:]:
                key = (int(ack["ParamId"] or 0), int(ack["Index"] or 0))
                if key in want:
                    want.remove(key)
                    found.append(ack)
            return found

        await self._send_now()
        await self.wait_until(lambda: len(got()) == len(expect), timeout_s)
        return got()

    async def _config(self, finger: int, param: str, index: int, value: float) -> None:
        pid = param_ids()[param]
        start = len(self.core.fingers[finger].acks)
        self.core.config_write(finger, pid, index, value)
        acks = await self._acks(finger, start, [(pid, index)], ACK_TIMEOUT_S)
        if not acks:
            raise ConsoleError(f"F{finger}: no ConfigAck for {param} within {ACK_TIMEOUT_S:g} s")
        self.say(self.core.ack_text(finger, acks[0]))

    async def _arm(self, finger: int) -> None:
        from cangrip.host.scenario_map import mcu_config_items

        fingers = self.core._targets(finger)
        per = {f: mcu_config_items(self.scenario, finger=f) for f in fingers}  # with its gravity when vertical
        items = per[fingers[0]] if fingers else mcu_config_items(self.scenario)
        starts = {f: len(self.core.fingers[f].acks) for f in fingers}
        for f in fingers:
            # stop, clear, stop as the host node: a finger latched in TIMEOUT refuses the first stop, and the
            # clear returns it to operational, where ConfigWrites would be refused_state
            self.core.node_command(f, NodeCommand.STOP)
            self.core.node_command(f, NodeCommand.CLEAR_FAULTS)
            self.core.node_command(f, NodeCommand.STOP)
            for it in per[f]:
                self.core.config_write(f, int(it.param), it.index, it.value)
        bad = []
        for f in fingers:  # the acks of every finger come in the same tick; wait for each in turn
            items = per[f]
            expect = [(int(it.param), it.index) for it in items]
            acks = await self._acks(f, starts[f], expect, ARM_ACK_TIMEOUT_S)
            refused = [self.core.ack_text(f, x) for x in acks if int(x["Result"] or 0) != 0]
            if len(acks) < len(items) or refused:
                bad.append(f"F{f}: {len(acks)}/{len(items)} acks" + (f", refused: {'; '.join(refused)}"
                                                                        if refused else ""))
            else:
                self.core.node_command(f, NodeCommand.START)
        await self._send_now()
        if bad:
            raise ConsoleError(" | ".join(bad))
        self.say(f"armed {', '.join(f'F{f}' for f in fingers)}: {len(items)} ConfigWrites acked ok, start sent")

    async def _wait(self, a: dict[str, Any]) -> None:
        core = self.core
        until = a["until"]
        if until is None:
            await self.wait_seconds(a["seconds"])
            return
        if until == "blocked":
            def pred() -> bool:
                return core.blocked(a["finger"], a["joint"]) is True
            what = f"finger {a['finger']} joint {a['joint']} blocked"
        elif until == "unblocked":
            def pred() -> bool:
                return core.blocked(a["finger"], a["joint"]) is False
            what = f"finger {a['finger']} joint {a['joint']} not blocked"
        elif until == "state":
            raw = node_states()[a["state"]]

            def pred() -> bool:
                return core.status_value(a["finger"], "State") == raw
            what = f"finger {a['finger']} in state {a['state']}"
        elif until == "tip":
            def pred() -> bool:
                e = core.tip_error_m(a["finger"])
                return e is not None and e <= a["tol_m"]
            what = f"finger {a['finger']} tip within {a['tol_m'] * 1e3:g} mm of its target"
        else:  # done
            def pred() -> bool:
                return core.plan is None
            what = "the object plan done"
        if not await self.wait_until(pred, a["timeout_s"]):
            raise ConsoleError(f"{what}: not reached within {a['timeout_s']:g} s "
                               f"({'simulated' if self.sim_clock else 'wall'})")
        self.say(f"{what} at {core.now_s:.3f} s" if self.sim_clock else f"{what}")


def _read_line(loop: asyncio.AbstractEventLoop, prompt: str) -> asyncio.Future[str]:
    """``input(prompt)`` in a daemon thread (readline editing works there); a pending prompt never keeps the
    process alive at exit, as a thread of the loop's default executor would after Ctrl-C."""
    import threading

    fut: asyncio.Future[str] = loop.create_future()

    def done(text: str | None, exc: BaseException | None) -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(text or "")

    def work() -> None:
        try:
            text = input(prompt)
        except BaseException as exc:  # EOFError / KeyboardInterrupt end the session
            loop.call_soon_threadsafe(done, None, EOFError() if not isinstance(exc, EOFError) else exc)
            return
        loop.call_soon_threadsafe(done, text, None)

    threading.Thread(target=work, name="console-input", daemon=True).start()
    return fut


def _completer(n_fingers: int) -> Callable[[str, int], str | None]:
    """A readline completer: command names first, then the words each command takes."""
    import readline

    fingers = [str(i) for i in range(1, n_fingers + 1)]
    words: dict[str, list[str]] = {
        "help": list(SPECS), "status": fingers, "move": fingers, "force": fingers,
        "start": [*fingers, "all"], "stop": [*fingers, "all"], "clear": [*fingers, "all"],
        "reset": [*fingers, "all"], "preop": [*fingers, "all"], "arm": [*fingers, "all"],
        "config": [*fingers, *param_ids()], "inject": [*fault_kinds(), *fingers, "all"],
        "log": ["start", "stop"], "wait": ["blocked", "unblocked", "state", "tip", "done", *node_states()],
    }

    def complete(text: str, state: int) -> str | None:
        buf = readline.get_line_buffer().lstrip()
        toks = buf.split()
        first = not toks or (len(toks) == 1 and not buf.endswith(" "))
        pool = list(SPECS) if first else words.get(toks[0].lower(), [])
        hits = [w + " " for w in pool if w.startswith(text)]
        return hits[state] if state < len(hits) else None

    return complete


# ------------------------------------------------------------------------------------------------ CLI


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bus", metavar="SPEC", help="virtual[:CH] (in-process), socketcan:vcan0, "
                        "remote:ws://127.0.0.1:PORT (required unless --rig)")
    parser.add_argument("--script", metavar="FILE", help="run the commands of FILE ('-': standard input); "
                        "default: interactive on a terminal, else standard input")
    parser.add_argument("--host", action="store_true", help="act as the host: stream set-points, send HostTick "
                        "(for a rig without a host node)")
    parser.add_argument("--rig", action="store_true", help="start a bench rig (plant + MCUs, no host) in this "
                        "process on a fresh virtual channel; implies --host")
    parser.add_argument("--scenario", default="default", metavar="FILE|NAME",
                        help="fingers, rate and grasp geometry (and the rig's plant), default: default")
    parser.add_argument("--strict", action="store_true", help="stop a script at its first bad line")
    parser.add_argument("--sync-timeout", type=float, default=1.0, metavar="S",
                        help="no SYNC for this long (wall s) = no plant: waits in wall time (default 1)")


async def _amain(args: argparse.Namespace) -> int:
    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.script in (None, "-") and not (args.script is None and sys.stdin.isatty()):
        lines: list[str] | None = sys.stdin.read().splitlines()
        source = "<stdin>"
    elif args.script is not None:
        try:
            lines = Path(args.script).read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            print(f"cangrip console: cannot read {args.script}: {exc}", file=sys.stderr)
            return 1
        source = args.script
    else:
        lines, source = None, ""
    rig = None
    buses: list[can.BusABC] = []
    try:
        if args.rig:
            from cangrip.hil_sim.bench_rig import BenchRig, virtual_factory

            name, factory = virtual_factory()
            rig = BenchRig(factory, scenario)
            buses += rig.buses
            bus = make_bus(f"virtual:{name}")
        else:
            bus = make_bus(args.bus)
        buses.append(bus)
        async with Console(bus, scenario=scenario, host=args.host or args.rig, strict=args.strict,
                           sync_timeout_s=args.sync_timeout) as console:
            if rig is not None:
                await rig.start()
            if lines is None:
                return await console.interactive()
            return await console.run_lines(lines, source)
    finally:
        if rig is not None:
            await rig.stop()
        for b in buses:
            b.shutdown()


def main(args: argparse.Namespace) -> int:
    """`cangrip console`: exit 0, 1 when a script line failed, 2 for a bad argument."""
    from cangrip.hil_sim.scenario import SchemaError

    if not args.rig and not args.bus:
        print("cangrip console: --bus SPEC is required (or --rig)", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_amain(args))
    except SchemaError as exc:
        print(f"cangrip console: {exc}", file=sys.stderr)
        return 2
    except (ValueError, can.CanError, OSError) as exc:
        print(f"cangrip console: {exc}", file=sys.stderr)
        return 2


__all__ = ["Command", "Console", "ConsoleCore", "ConsoleError", "FingerView", "help_text", "parse_line"]
