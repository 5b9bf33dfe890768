"""Whole-system runs with fault-injecting buses in front of chosen nodes, and the figures they yield.

``run_system(scenario, faults={"host": [...], "finger2": [...]}, actions=[...])`` starts the plant, one MCU
per finger and the host as asyncio tasks on one python-can virtual channel (wired by
:class:`hil_sim.wiring.Wiring`, like :func:`hil_sim.launcher.run_inprocess`, but without acceptance filters),
with each node's bus wrapped as ``Probe(FaultBus(virtual))``:

- ``FaultBus`` (dbc.faultbus) injects the seeded, counted faults of that node's rules; its clock is
  the simulated time (``tick / rate``, s), so ``Delay(seconds=)`` and bus-off durations are simulated s;
- ``Probe`` (outermost) records every frame the node *meant* to send (before any fault: the truth the
  receivers are judged against) and how long each send held the caller, s.

Each MCU's receiver is wrapped by a recorder that keeps every host command it accepted (so a test can
say which frames were wrongly accepted or executed twice). Scripted :class:`Action` s at SYNC ticks crash
and restart nodes, put a node bus-off, flood a node or stall a reader. Nothing here asserts: the tests
in tests/reliability/ compare these records with the truth. Time: simulated s unless named ``wall``.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
import uuid
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import can

from cangrip import dbc
from cangrip.dbc import Accepted, NodeState
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import CandumpWriter
from cangrip.dbc.faultbus import FaultBus, FaultRule, WrapperBus
from cangrip.dbc.secoc import Security
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.busfaults import Action
from cangrip.hil_sim.jsonout import to_jsonable
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.wiring import Node, NodeMaker, Wiring, node_makers

__all__ = [
    "Action",
    "Attacker",
    "CmdRecord",
    "Probe",
    "SimClock",
    "SystemRun",
    "host_command_ids",
    "run_system",
]

SYNC_ID = 0x001
#: the host's command frames to a finger (E2E-protected, executed by the MCU)
HOST_COMMANDS = ("TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite")

class SimClock:
    """The simulated time of the last SYNC the tap saw: ``tick / rate_hz``, s."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.tick = 0

    def __call__(self) -> float:
        return self.tick / self.rate_hz


class Probe(WrapperBus):
    """A pass-through bus that records what its node sends (before faults) and each send's wall duration.

    :param inner: the bus to forward to (shut down with this one).
    :param clock: simulated time source, s.
    """

    def __init__(self, inner: can.BusABC, clock: Callable[[], float], **kwargs: Any) -> None:
        self.inner = inner
        self._clock = clock
        #: (simulated s, frame as the node built it)
        self.sent: list[tuple[float, can.Message]] = []
        #: longest wall time one send held the caller, s
        self.max_send_s = 0.0
        #: sends that raised (bus-off, full queue)
        self.send_errors = 0
        #: the ``timeout`` each send was called with -> sends (0.0: the bus call never waits)
        self.send_timeouts: Counter[float | None] = Counter()
        self._can_protocol = inner.protocol
        self.channel_info = f"Probe over {inner.channel_info}"
        super().__init__(channel=self.channel_info, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Record and forward; re-raises the inner bus's error."""
        self.sent.append((self._clock(), can.Message(
            arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, dlc=msg.dlc,
            check=False)))
        self.send_timeouts[timeout] += 1
        t0 = time.perf_counter()
        try:
            self.inner.send(msg, timeout)
        except can.CanError:
            self.send_errors += 1
            raise
        finally:
            self.max_send_s = max(self.max_send_s, time.perf_counter() - t0)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False


@dataclass(frozen=True)
class CmdRecord:
    """A host command an MCU accepted: when (tick), which frame (id, data) and its base name."""

    tick: int
    arbitration_id: int
    data: bytes
    base: str
    values: dict[str, float | None]
    lost: int = 0  # frames the E2E counter says were lost just before this one


class _RecordingReceiver:
    """Wraps a node's ``dbc.Receiver``: the same results, and every accepted host command kept."""

    def __init__(self, inner: Any, clock: SimClock, out: list[CmdRecord], ids: frozenset[int] | None = None) -> None:
        self._inner = inner
        self._clock = clock
        self._out = out
        #: the host command frame ids (FD: TipTarget and ForceSetpoint travel in one Command frame); None: by base
        self._ids = ids

    def receive(self, msg: can.Message, now: float | None = None) -> Any:
        res = self._inner.receive(msg, now=now)
        if isinstance(res, Accepted) and (res.base in HOST_COMMANDS if self._ids is None
                                          else res.arbitration_id in self._ids):
            self._out.append(CmdRecord(self._clock.tick, msg.arbitration_id, bytes(msg.data), res.base,
                                       dict(res.values), res.lost))
        return res

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class Attacker(Protocol):
    """A sender on the bus that is none of the rig's nodes: its own python-can bus on the rig's channel.

    ``on_tick(tick, run, bus)`` is called at every SYNC the tap sees (``run.frames`` is what an eavesdropper
    has seen so far); ``finish()`` is awaited before the nodes stop (an attack still under way ends there).
    """

    def on_tick(self, tick: int, run: SystemRun, bus: can.BusABC) -> None: ...

    async def finish(self) -> None: ...


@dataclass
class SystemRun:
    """Everything one whole-system run left behind (simulated s / ticks unless ``wall``)."""

    scenario: Scenario
    seed: int
    #: the rig's virtual channel (``virtual:<channel>`` joins it: an attacker, a remote server)
    channel: str = ""
    wall_s: float = 0.0
    #: every frame on the bus as the tap saw it: (SYNC tick, frame)
    frames: list[tuple[int, can.Message]] = field(default_factory=list)
    #: node name -> summary (dataclass); restarted nodes: "finger2" is the last, "finger2#0" the first
    summaries: dict[str, Any] = field(default_factory=dict)
    #: node name -> its probes / fault buses (one per incarnation, in order)
    probes: dict[str, list[Probe]] = field(default_factory=dict)
    faultbuses: dict[str, list[FaultBus]] = field(default_factory=dict)
    #: finger -> the host commands its MCU(s) accepted, in order
    accepted: dict[int, list[CmdRecord]] = field(default_factory=dict)
    #: exceptions that escaped a node task or reached the loop's handler, or were logged with a traceback
    exceptions: list[str] = field(default_factory=list)
    #: tick -> plant wall time of that tick, s (lockstep loop timing)
    tick_wall_s: list[float] = field(default_factory=list)
    actions_done: list[tuple[int, str]] = field(default_factory=list)
    #: the stalled reader's bus (when a stall_reader action ran): frames it never read
    stalled_pending: int = 0
    #: frames every node had sent (over all probes) when the stalled reader joined the channel
    stalled_joined_after: int = 0

    # ---- views ------------------------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        return self.scenario.control_rate_hz

    def sent(self, node: str) -> list[tuple[float, can.Message]]:
        """Every frame ``node`` meant to send, over all its incarnations."""
        return [x for p in self.probes.get(node, []) for x in p.sent]

    def fault_counts(self, node: str) -> Counter[str]:
        """Injected faults of ``node``'s FaultBus(es) by kind."""
        c: Counter[str] = Counter()
        for fb in self.faultbuses.get(node, []):
            c.update(fb.counts)
        return c

    def fault_events(self, node: str, kind: str | None = None) -> list[Any]:
        return [e for fb in self.faultbuses.get(node, []) for e in fb.events(kind)]

    def statuses(self, finger: int, proto: dbc.Protocol) -> list[tuple[int, dict[str, float | None]]]:
        """(tick, values) of every Status frame of ``finger`` on the bus (decoded statelessly)."""
        fid = proto.info("Status", finger).frame_id
        out = []
        for tick, m in self.frames:
            if m.arbitration_id == fid:
                res = proto.decode(m)
                if isinstance(res, Accepted):
                    out.append((tick, res.values))
        return out

    def states(self, finger: int, proto: dbc.Protocol) -> list[tuple[int, NodeState]]:
        """(tick, state) reported by ``finger``'s Status frames."""
        return [(t, NodeState(int(v["State"] or 0))) for t, v in self.statuses(finger, proto)]

    def node_frames_bad(self, proto: dbc.Protocol) -> dict[str, int]:
        """Frames the nodes themselves built that a stateless decode refuses or that carry a non-finite /
        missing actuator value, by "node:reason" (the 'NaN reaching the bus' figure; should be empty)."""
        bad: Counter[str] = Counter()
        for node, probes in self.probes.items():
            for p in probes:
                for _t, m in p.sent:
                    res = proto.decode(m)
                    if not isinstance(res, Accepted):
                        bad[f"{node}:{res.reason.value}"] += 1
                        continue
                    for k, v in res.values.items():
                        if v is not None and isinstance(v, float) and not math.isfinite(v):
                            bad[f"{node}:non_finite:{k}"] += 1
                    if res.base == "ActuatorTorque" and any(v is None for v in res.values.values()):
                        bad[f"{node}:torque_novalue"] += 1
        return dict(bad)

    def peak_torque_nm(self, proto: dbc.Protocol) -> float:
        """Largest |torque| in any ActuatorTorque frame the MCUs sent, N·m."""
        peak = 0.0
        for node, probes in self.probes.items():
            if not node.startswith("finger"):
                continue
            for p in probes:
                for _t, m in p.sent:
                    res = proto.decode(m)
                    if isinstance(res, Accepted) and res.base == "ActuatorTorque":
                        peak = max(peak, *(abs(float(v or 0.0)) for v in res.values.values()))
        return peak


def host_command_ids(proto: dbc.Protocol, fingers: Sequence[int],
                     bases: Sequence[str] = HOST_COMMANDS) -> frozenset[int]:
    """Arbitration ids of the host's command frames ``bases`` to ``fingers``."""
    return frozenset(proto.info(b, f).frame_id for b in bases for f in fingers)


class _Tap:
    """Records every frame on the channel with the SYNC tick, optionally as a candump -L file."""

    def __init__(self, bus: can.BusABC, clock: SimClock, frames: list[tuple[int, can.Message]],
                 out: IO[str] | None, on_tick: Callable[[int], None]) -> None:
        self.abus = AsyncBus(bus, shutdown_bus=False)
        self.clock = clock
        self.frames = frames
        self.writer = None if out is None else CandumpWriter(out, interface="vcan0")
        self.on_tick = on_tick
        self._since = 0

    def take(self, msg: can.Message) -> None:
        if msg.arbitration_id == SYNC_ID and not msg.is_extended_id and len(msg.data) == 4 \
                and not msg.is_remote_frame and not msg.is_error_frame:
            tick = int.from_bytes(msg.data, "little")
            if tick >= self.clock.tick:
                self.clock.tick = tick
                self._since = 0
                self.on_tick(tick)
        self.frames.append((self.clock.tick, msg))
        if self.writer is not None:
            msg.timestamp = self.clock.tick / self.clock.rate_hz + self._since * 1e-6
            self.writer.write(msg)
        self._since += 1

    async def run(self) -> None:
        async for msg in self.abus:
            self.take(msg)

    def drain(self) -> None:
        while (msg := self.abus.recv_nowait()) is not None:
            self.take(msg)
        if self.writer is not None:
            self.writer.flush()

    async def aclose(self) -> None:
        await self.abus.aclose()


class _ExcCounter(logging.Handler):
    """Counts log records that carry a traceback (a node's safety net caught an exception: a defect)."""

    def __init__(self, out: list[str]) -> None:
        super().__init__(logging.ERROR)
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.out.append(f"{record.name}: {record.getMessage()}")


async def run_system(
    scenario: Scenario,
    *,
    faults: Mapping[str, Sequence[FaultRule]] | None = None,
    seed: int = 0,
    actions: Sequence[Action] = (),
    deadline_s: float = 0.5,
    log_path: Path | None = None,
    proto: dbc.Protocol | None = None,
    host_options: Mapping[str, Any] | None = None,
    security: Security | None = None,
    attacker: Attacker | None = None,
    channel: str | None = None,
) -> SystemRun:
    """Run ``scenario`` in lockstep with every node in this event loop; faults per node name.

    :param faults: node name ("host", "plant", "finger1"..) -> FaultBus rules for that node's bus.
    :param seed: FaultBus seed (node i's bus uses ``seed + i``, so nodes draw independent faults).
    :param actions: scripted crashes, restarts, bus-offs, floods, stalled readers (by SYNC tick).
    :param deadline_s: the plant's lockstep wait for a missing frame, wall s (short for runs with dead nodes).
    :param log_path: also write the tap's candump -L log there (simulated timestamps).
    :param security: authenticated commands (keys, epoch; None: the scenario's ``security``).
    :param attacker: a sender of its own on the channel, called at each SYNC (see :class:`Attacker`).
    :param channel: the virtual channel's name (default a fresh one), for a sender that joins before the run.
    """
    proto = proto or dbc.load_protocol()
    faults = dict(faults or {})
    n = scenario.fingers.count
    names = ["host", "plant", *(f"finger{i}" for i in range(1, n + 1))]
    unknown = set(faults) - set(names)
    if unknown:
        raise ValueError(f"run_system: faults for unknown node(s) {sorted(unknown)}; nodes are {names}")
    channel = channel or f"rel-{uuid.uuid4().hex[:8]}"
    clock = SimClock(scenario.control_rate_hz)
    run = SystemRun(scenario=scenario, seed=seed, channel=channel, accepted={i: [] for i in range(1, n + 1)})
    raw_buses: list[can.BusABC] = []
    incarnation: Counter[str] = Counter()

    def node_bus(name: str) -> Probe:
        inner = make_bus(f"virtual:{channel}")
        raw_buses.append(inner)
        k = names.index(name) + 1000 * incarnation[name]
        incarnation[name] += 1
        fb = FaultBus(inner, faults.get(name, ()), seed=seed + k, clock=clock, owns_inner=False)
        probe = Probe(fb, clock)
        run.faultbuses.setdefault(name, []).append(fb)
        run.probes.setdefault(name, []).append(probe)
        return probe

    makers = node_makers(scenario, proto=proto, host_options=host_options, plant_mode="lockstep",
                         deadline_s=deadline_s, security=security)
    for finger in range(1, n + 1):  # each MCU's receiver keeps the host commands it accepted
        makers[f"finger{finger}"] = functools.partial(_recording_mcu, makers[f"finger{finger}"], clock,
                                                      run.accepted[finger])

    loop = asyncio.get_running_loop()
    old_handler = loop.get_exception_handler()

    def on_loop_error(_loop: asyncio.AbstractEventLoop, ctx: dict[str, Any]) -> None:
        run.exceptions.append(f"loop: {ctx.get('message')}: {ctx.get('exception')!r}")

    loop.set_exception_handler(on_loop_error)
    exc_handler = _ExcCounter(run.exceptions)
    logging.getLogger().addHandler(exc_handler)

    pending_actions = sorted(actions, key=lambda a: a.tick)
    stalled: list[can.BusABC] = []
    background: set[asyncio.Task[Any]] = set()

    async def crash(name: str) -> None:
        key = f"{name}#{incarnation[name] - 1}"  # the incarnation that dies (a restart may count the next)
        run.summaries[key] = await wiring.crash(name)

    attack_bus: can.BusABC | None = None
    if attacker is not None:
        attack_bus = make_bus(f"virtual:{channel}")
        raw_buses.append(attack_bus)

    def on_tick(tick: int) -> None:
        if attacker is not None and attack_bus is not None:
            attacker.on_tick(tick, run, attack_bus)
        while pending_actions and pending_actions[0].tick <= tick:
            act = pending_actions.pop(0)
            run.actions_done.append((tick, f"{act.kind} {act.node}"))
            if act.kind == "crash":
                t = asyncio.ensure_future(crash(act.node))
                background.add(t)
            elif act.kind == "restart":
                async def restart(a: Action = act) -> None:
                    while a.node in wiring.tasks:  # a crash of the same tick finishes first
                        await asyncio.sleep(0)
                    wiring.start_node(a.node)
                t = asyncio.ensure_future(restart())
                background.add(t)
            elif act.kind == "bus_off":
                run.faultbuses[act.node][-1].go_bus_off(act.param, silent=act.silent)
            elif act.kind == "flood":
                run.faultbuses[act.node][-1].flood(act.count, act.flood_kind, direction="recv")
            elif act.kind == "stall_reader":
                sb = make_bus(f"virtual:{channel}", rx_queue_size=max(1, act.count))
                stalled.append(sb)
                run.stalled_joined_after = sum(len(p.sent) for ps in run.probes.values() for p in ps)

    log_file = open(log_path, "w", encoding="ascii") if log_path is not None else None  # noqa: SIM115
    tap_bus = make_bus(f"virtual:{channel}")
    raw_buses.append(tap_bus)
    tap = _Tap(tap_bus, clock, run.frames, log_file, on_tick)
    # no acceptance filters: every node's FaultBus sees (and may corrupt or flood) every frame; the plant's
    # bus joins the channel only when it starts, after the others booted
    wiring = Wiring(makers, node_bus, filters=False, recorder=tap)
    t0 = time.perf_counter()
    try:
        await wiring.start(wait_ready=False)
        await asyncio.sleep(0)
        try:
            run.summaries["plant"], _ = await wiring.run_plant()
        except Exception as exc:
            run.exceptions.append(f"plant: {type(exc).__name__}: {exc}")
        run.wall_s = time.perf_counter() - t0
        for t in list(background):
            await t
        if attacker is not None:
            await attacker.finish()
        run.summaries.update(await wiring.stop(errors=run.exceptions))
    finally:
        for t in background:
            t.cancel()
        await wiring.aclose()
        await asyncio.gather(*background, return_exceptions=True)
        for sb in stalled:
            pending = getattr(sb, "pending", None)  # ChannelBus.pending(): the frames queued, never read
            run.stalled_pending += pending() if callable(pending) else 0
            sb.shutdown()
        for probes in run.probes.values():
            for p in probes:
                p.shutdown()
        for b in raw_buses:
            b.shutdown()
        if log_file is not None:
            log_file.close()
        logging.getLogger().removeHandler(exc_handler)
        loop.set_exception_handler(old_handler)
    return run


def _recording_mcu(make: NodeMaker, clock: SimClock, out: list[CmdRecord], bus: can.BusABC) -> Node:
    """An MCU from ``make`` whose receiver also keeps every host command it accepts in ``out``."""
    node = make(bus)
    proto, finger = getattr(node, "proto", None), getattr(node, "finger", None)
    ids = host_command_ids(proto, [finger]) if proto is not None and proto.is_fd and finger is not None else None
    node.receiver = _RecordingReceiver(node.receiver, clock, out, ids)  # type: ignore[attr-defined]
    return node


def summaries_json(run: SystemRun) -> dict[str, Any]:
    """The node summaries as plain JSON values (for hil_sim.report.build_report)."""
    out: dict[str, Any] = {}
    for k, s in run.summaries.items():
        if hasattr(s, "to_json"):
            out[k] = s.to_json()
        elif hasattr(s, "to_dict"):
            out[k] = s.to_dict()
        else:
            out[k] = to_jsonable(s)
    return out


@dataclass
class CommandJudgement:
    """A finger's accepted host commands judged against what the host really sent (frames)."""

    accepted: int = 0
    #: accepted frames the host never sent as such (corrupted, masqueraded, foreign): must be 0
    wrongly_accepted: int = 0
    #: a frame the host sent once, accepted a second time (a duplicate executed): must be 0
    duplicates_executed: int = 0
    #: a frame accepted after a newer frame of the same id had been accepted (reordered / delayed): must be 0
    stale_accepted: int = 0
    #: the E2E ``lost`` counts of the accepted frames (gaps the receiver saw)
    lost_reported: int = 0
    gaps_seen: int = 0


def judge_commands(run: SystemRun, finger: int, proto: dbc.Protocol) -> CommandJudgement:
    """Compare the host commands finger ``finger``'s MCU accepted with the frames every host incarnation sent.

    The truth is the host's own sends (recorded before any fault): an accepted frame must be one of them,
    each at most once, and per id in the order the host sent them.
    """
    ids = host_command_ids(proto, [finger])
    index: dict[tuple[int, bytes], list[int]] = {}
    g = 0
    for p in run.probes.get("host", []):
        for _t, m in p.sent:
            if m.arbitration_id in ids:
                index.setdefault((m.arbitration_id, bytes(m.data)), []).append(g)
                g += 1
    j = CommandJudgement()
    last: dict[int, int] = {}
    taken: set[int] = set()
    for rec in run.accepted.get(finger, []):
        j.accepted += 1
        j.lost_reported += rec.lost
        j.gaps_seen += rec.lost > 0
        cands = index.get((rec.arbitration_id, rec.data))
        if not cands:
            j.wrongly_accepted += 1
            continue
        newer = [c for c in cands if c > last.get(rec.arbitration_id, -1)]
        if newer:
            last[rec.arbitration_id] = newer[0]
            taken.add(newer[0])
        elif all(c in taken for c in cands):
            j.duplicates_executed += 1
        else:
            j.stale_accepted += 1
    return j


#: Status.State values a finger leaves only by an explicit command
LATCHED = (NodeState.TIMEOUT, NodeState.FAULT)


def spontaneous_resumes(run: SystemRun, finger: int, proto: dbc.Protocol,
                        restarts: Sequence[int] = ()) -> list[str]:
    """State changes a finger's Status frames show without the command that allows them (should be none).

    Going operational from PREOP / STOPPED needs a START accepted since the previous Status; leaving a
    latched state (TIMEOUT, FAULT) needs a CLEAR_FAULTS or RESET accepted since the previous Status, or a
    restart of the MCU (``restarts``: ticks) in between (a CLEAR returns to where the finger was, holding
    its position: docs/mcu.md).
    """
    cmds = [(r.tick, int(r.values.get("Command") or 0)) for r in run.accepted.get(finger, [])
            if r.base == "NodeCommand"]
    out: list[str] = []
    prev: tuple[int, NodeState] | None = None
    for tick, st in run.states(finger, proto):
        if prev is not None:
            t0, was = prev
            between = [c for t, c in cmds if t0 <= t <= tick]
            restarted = any(t0 <= r <= tick for r in restarts)
            if (st == NodeState.OPERATIONAL and was != NodeState.OPERATIONAL and was not in LATCHED
                    and 1 not in between):
                out.append(f"tick {tick}: {was.name} -> OPERATIONAL without START")
            if was in LATCHED and st not in LATCHED and not (3 in between or 4 in between or restarted):
                out.append(f"tick {tick}: {was.name} -> {st.name} without CLEAR/RESET")
        prev = (tick, st)
    return out


def time_to_state_s(run: SystemRun, finger: int, proto: dbc.Protocol, state: NodeState,
                    since_tick: int) -> float | None:
    """Simulated s from ``since_tick`` to the first Status of ``finger`` reporting ``state`` (None: never)."""
    for tick, st in run.states(finger, proto):
        if tick >= since_tick and st == state:
            return (tick - since_tick) / run.rate_hz
    return None


def last_command_tick(run: SystemRun, finger: int, before_tick: int) -> int | None:
    """The tick of the last host command ``finger`` accepted before ``before_tick``."""
    ticks = [r.tick for r in run.accepted.get(finger, []) if r.tick < before_tick]
    return ticks[-1] if ticks else None
