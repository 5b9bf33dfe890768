"""Closed-loop replay: a recorded host's frames fed tick by tick to fresh MCUs and a fresh plant in lockstep.

A recorded run log holds every frame of the run. :func:`host_script` keeps only the frames whose DBC
sender is ``Host`` (TipTarget, ForceSetpoint, NodeCommand, ConfigWrite, FaultInject, HostTick) and files
each under the SYNC tick it followed in the recording (frames before the first SYNC under tick -1). In
:func:`drive` a :class:`HostFeeder` stands in for the host node: in tick k it sends the recorded frames
of tick k, byte for byte and in their recorded order (E2E counters and CRCs are in the bytes, so the
MCUs accept them as they did), each after the responses it followed in the recording, ``HostTick(k)``
last, so the plant's lockstep wait is closed as the host closed it. The MCUs and the plant are the real
nodes, on one python-can virtual channel, with a tap writing the new ``run.log`` in simulated time, as
:func:`hil_sim.launcher.run_inprocess` does. With the firmware unchanged the new log equals the recorded
one line for line; a change in the firmware or in a recorded command shows up in ``cangrip diff``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import sys
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import LogError, LogFrame
from cangrip.dbc.logs import LogReadError, open_log
from cangrip.firmware_py.node import NodeConfig
from cangrip.hil_sim.jsonout import to_jsonable
from cangrip.hil_sim.launcher import SimTimeTap, VirtualRig, write_outputs
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.wiring import Wiring, node_makers

#: the DBC node name of the host coordinator (BU_ and message senders)
HOST_SENDER = "Host"


@dataclass
class HostScript:
    """The host's frames of a recorded run, filed by the SYNC tick they followed (-1 = before the first SYNC)."""

    by_tick: dict[int, list[can.Message]] = field(default_factory=dict)
    after: dict[int, list[dict[int, int]]] = field(default_factory=dict)
    """per host frame of ``by_tick``: how many frames of each other id had come since that tick's SYNC
    when the host sent it in the recording (the feeder waits for as many before re-sending it)"""
    last_tick: int = -1
    """the last SYNC tick of the recording (the run had ``last_tick + 1`` ticks)"""
    frames: int = 0
    """host frames kept"""
    per_message: Counter[str] = field(default_factory=Counter)
    """host frames kept, by DBC message name"""
    bad_lines: list[str] = field(default_factory=list)
    """``LINE: reason`` of every unreadable log line (skipped)"""
    has_host_tick: bool = False
    """the recording has HostTick frames (the plant then waits for them)"""


def host_script(entries: Iterable[LogFrame | LogError], proto: dbc.Protocol | None = None) -> HostScript:
    """The host's frames of a log (``dbc.logs.open_log`` output), by SYNC tick. Pure; never raises on a line.

    A frame is the host's when its id is a DBC message whose sender is ``Host`` (kept even if its CRC is
    bad: the point is to resend what the host sent). A SYNC is a frame the DBC decodes as SYNC. Each host
    frame also records the frames of other ids that preceded it in its tick (``after``), so the feeder can
    put it back at the same place in the tick.
    """
    p = proto or dbc.load_protocol()
    host_ids = {m.frame_id for m in p.messages.values() if m.sender == HOST_SENDER}
    sync_id = p.info("SYNC").frame_id
    hosttick_id = p.info("HostTick").frame_id
    script = HostScript()
    tick = -1
    since_sync: Counter[int] = Counter()
    for e in entries:
        if isinstance(e, LogError):
            script.bad_lines.append(f"{e.where('')[1:]}: {e.reason}")  # "LINE: why" or " record N: why"
            continue
        m = e.msg
        if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
            continue
        if m.arbitration_id == sync_id:
            res = p.decode(m)
            if isinstance(res, dbc.Accepted) and res.values["Tick"] is not None:
                tick = int(res.values["Tick"])
                script.last_tick = max(script.last_tick, tick)
                since_sync.clear()
            continue
        if m.arbitration_id not in host_ids:
            since_sync[m.arbitration_id] += 1
        else:
            script.by_tick.setdefault(tick, []).append(m)
            script.after.setdefault(tick, []).append(dict(since_sync))
            script.frames += 1
            info = p.by_id(m.arbitration_id)
            script.per_message[info.name if info else f"0x{m.arbitration_id:03X}"] += 1
            script.has_host_tick |= m.arbitration_id == hosttick_id
    return script


def load_host_script(path: str | Path, proto: dbc.Protocol | None = None) -> HostScript:
    """:func:`host_script` of a log file (any format of ``dbc.logs``).

    :raises OSError: the file cannot be read. :raises LogReadError: it is no log at all."""
    return host_script(open_log(path), proto)


@dataclass
class FeederSummary:
    """What the feeder did (frames)."""

    syncs: int = 0
    sent: int = 0
    send_failed: int = 0
    ticks_fed: int = 0
    """SYNC ticks for which recorded frames were sent"""
    forced: int = 0
    """frames sent after ``grace_s`` without all their recorded predecessors (0 when the firmware behaves
    as recorded)"""
    unseen_ticks: list[int] = field(default_factory=list)
    """ticks of the script whose SYNC never came (the new run ended earlier)"""


class HostFeeder:
    """Stands in for the host: in each tick k it re-sends the script's frames of tick k, in recorded order.

    A host frame goes out once the frames that preceded it in its tick of the recording have come again
    (as many of each id since SYNC(k): the host answered the statuses of tick k, so its batch follows
    them), which puts every frame back at its recorded place in the tick, so the new log can equal the old
    one line for line. Should they not all come (a changed firmware sends other frames), the rest of the
    tick's batch goes out after ``grace_s`` of wall-clock silence (counted in ``summary.forced``): the
    plant waits for HostTick(k), so the run never stalls.

    :param bus: the bus to listen and send on (handed in, never shut down here).
    :param script: the recorded host frames.
    :param grace_s: wall-clock wait for missing predecessors before the batch is sent anyway, s.
    """

    def __init__(self, bus: can.BusABC, script: HostScript, *, proto: dbc.Protocol | None = None,
                 grace_s: float = 0.05) -> None:
        self.bus = bus
        self.script = script
        self.proto = proto or dbc.load_protocol()
        self.grace_s = grace_s
        self._sync_id = self.proto.info("SYNC").frame_id
        self._host_ids = {m.frame_id for m in self.proto.messages.values() if m.sender == HOST_SENDER}
        self._stop = asyncio.Event()
        self.summary = FeederSummary()
        self.ready = asyncio.Event()
        self._pending: list[tuple[can.Message, dict[int, int]]] = []
        self._seen: Counter[int] = Counter()
        self._fed: set[int] = set()

    def stop(self) -> None:
        """End :meth:`run` (safe to call before it started)."""
        self._stop.set()

    async def run(self) -> FeederSummary:
        """Feed until :meth:`stop`; the frames recorded before the first SYNC (tick -1) count from the start."""
        abus = AsyncBus(self.bus, shutdown_bus=False)
        try:
            self._start_tick(-1)
            await self._release(abus)
            self.ready.set()
            while not self._stop.is_set():
                # one wake-up per frame, like a node; the timeout bounds the wait for stop() and for
                # predecessors that do not come
                msg = await abus.recv(self.grace_s)
                if msg is None:
                    if self._pending:  # silence with frames still held back: send the rest of the batch
                        self.summary.forced += len(self._pending)
                        await self._release(abus, force=True)
                    continue
                if msg.is_extended_id or msg.arbitration_id in self._host_ids:
                    continue
                if msg.arbitration_id == self._sync_id:
                    res = self.proto.decode(msg)
                    if isinstance(res, dbc.Accepted) and res.values["Tick"] is not None:
                        self.summary.syncs += 1
                        if self._pending:  # the last tick's batch was still held back: send it first
                            self.summary.forced += len(self._pending)
                            await self._release(abus, force=True)
                        self._start_tick(int(res.values["Tick"]))
                else:
                    self._seen[msg.arbitration_id] += 1
                await self._release(abus)
        finally:
            await abus.aclose()
        self.summary.unseen_ticks = sorted(k for k in self.script.by_tick if k not in self._fed)
        return self.summary

    def _start_tick(self, tick: int) -> None:
        self._seen.clear()
        self._pending = []
        frames = self.script.by_tick.get(tick)
        if not frames or tick in self._fed:
            return
        self._fed.add(tick)
        self.summary.ticks_fed += 1
        after = self.script.after.get(tick) or [{}] * len(frames)
        self._pending = list(zip(frames, after, strict=True))

    async def _release(self, abus: AsyncBus, *, force: bool = False) -> None:
        seen = self._seen
        while self._pending:
            m, need = self._pending[0]
            if not force and any(seen[i] < n for i, n in need.items()):
                return
            self._pending.pop(0)
            out = can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=bytes(m.data),
                              dlc=m.dlc, timestamp=0.0, check=False)
            if await abus.send(out):
                self.summary.sent += 1
            else:
                self.summary.send_failed += 1


def scenario_for(log_path: str | Path, scenario: str | Path | None, script: HostScript) -> Scenario:
    """The plant's scenario for a drive: the ``scenario.yaml`` a run writes beside its log (what ran, seed
    included), or ``scenario`` (file or built-in name) for a log without one; both given, they must agree.
    Its duration is set to the recording's ticks, faults after that dropped. Never a silent default.

    :raises hil_sim.yamlschema.SchemaError: the scenario file is bad.
    :raises ValueError: no scenario for the log, or one that is not the log's.
    """
    from cangrip.hil_sim.scenario import load_scenario

    beside = Path(log_path).parent / "scenario.yaml"
    recorded = load_scenario(beside) if beside.exists() else None
    if scenario is None:
        if recorded is None:
            raise ValueError(f"{log_path}: no scenario.yaml beside it: give --scenario FILE|NAME, the scenario "
                             "it was recorded with")
        sc = recorded
    else:
        sc = load_scenario(scenario)
        if recorded is not None:
            differ = [f.name for f in dataclasses.fields(sc) if f.name not in ("name", "description")
                      and getattr(sc, f.name) != getattr(recorded, f.name)]
            if differ:
                raise ValueError(f"--scenario {scenario} is not what {log_path} was recorded with ({beside}): "
                                 f"{', '.join(differ)} differ")
    if script.last_tick >= 0:
        duration = (script.last_tick + 1) / sc.control_rate_hz
        faults = [f for f in sc.faults if f.at_s <= duration]
        sc = dataclasses.replace(sc, duration_s=duration, faults=faults)
    return sc


@dataclass
class DriveResult:
    """A closed-loop replay: node summaries (JSON-able), wall time (s), the new log."""

    summaries: dict[str, Any]
    wall_s: float
    log_path: Path


async def drive(script: HostScript, scenario: Scenario, out_dir: Path, *, proto: dbc.Protocol | None = None,
                mcu_config: NodeConfig | None = None, progress: bool = False) -> DriveResult:
    """Run fresh MCUs and a fresh plant in lockstep, fed by ``script`` instead of a host; writes out_dir/run.log.

    :param mcu_config: a ``firmware_py.node.NodeConfig`` for every MCU (None = the default firmware).
    """
    proto = proto or dbc.load_protocol()
    if scenario.security.keys:
        # a drive replays the host's frames, their Auth frames included: to MCUs with keys they are a replay of
        # an earlier epoch (refused: docs/security.md), so the fresh MCUs take the commands on E2E alone, as the
        # recorded MCUs did once each verified (the recorded Auth frames are logged, not listened to)
        from cangrip.hil_sim.scenario import SecurityConfig

        scenario = dataclasses.replace(scenario, security=SecurityConfig())
    rig = VirtualRig("cangrip-drive", scenario, desc=f"drive {scenario.name}", progress=progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "run.log"
    # the feeder goes first, where the host's task was; the MCUs and the plant get their acceptance filters
    # as in run_inprocess (the feeder has none: it takes every frame)
    makers = {"feeder": lambda bus: HostFeeder(bus, script, proto=proto),
              **node_makers(scenario, proto=proto, host=False, mcu_config=mcu_config, plant_mode="lockstep",
                            expect_host=script.has_host_tick)}
    with open(log_path, "w", encoding="ascii") as log_file:
        try:
            tap = SimTimeTap(rig.bus(), log_file, rate_hz=scenario.control_rate_hz, sim_time=True,
                             on_tick=rig.on_tick)
            wiring = Wiring(makers, lambda _name: rig.bus(), recorder=tap)
            wiring.build_all()
            summaries, wall = await wiring.run_to_end()
        finally:
            rig.close()
    return DriveResult({name: to_jsonable(s) for name, s in summaries.items()}, wall, log_path)


def drive_main(log: str, *, out: str | None, scenario: str | None, proto: dbc.Protocol | None = None) -> int:
    """``cangrip replay LOG --drive``: 0 when the drive ran with every recorded tick fed, 1 otherwise, 2 bad input.

    Writes OUT/run.log, OUT/scenario.yaml (the plant's scenario as run) and OUT/report.json (no plot).
    """
    import json

    from cangrip.hil_sim.yamlschema import SchemaError

    if not out:
        print("cangrip replay --drive: --out DIR is needed", file=sys.stderr)
        return 2
    try:
        script = load_host_script(log, proto)
    except LogReadError as exc:
        print(f"cangrip replay --drive: {exc}", file=sys.stderr)
        return 2
    except (OSError, UnicodeDecodeError) as exc:
        print(f"cangrip replay --drive: cannot read {log}: {exc}", file=sys.stderr)
        return 2
    for line in script.bad_lines:
        print(f"cangrip replay --drive: skipped {log}:{line}", file=sys.stderr)
    if script.last_tick < 0:
        print(f"cangrip replay --drive: {log}: no SYNC frame, nothing to drive", file=sys.stderr)
        return 2
    try:
        sc = scenario_for(log, scenario, script)
    except (SchemaError, ValueError, OSError) as exc:
        print(f"cangrip replay --drive: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(out)
    if out_dir.resolve() == Path(log).resolve().parent:
        print(f"cangrip replay --drive: --out {out} would overwrite the log being replayed", file=sys.stderr)
        return 2
    result = asyncio.run(drive(script, sc, out_dir, proto=proto, progress=sys.stderr.isatty()))
    from cangrip.hil_sim.scenario import write_scenario

    write_scenario(sc, out_dir / "scenario.yaml")  # so that a drive of this log finds its plant
    try:  # the run report of the new log, as `cangrip run` writes it (no plot)
        write_outputs(sc, out_dir, result.summaries, result.wall_s, mode="closed-loop replay", plot=False)
    except Exception as exc:  # the log is the product; a report that cannot be built must not hide it
        print(f"cangrip replay --drive: no report.json: {type(exc).__name__}: {exc}", file=sys.stderr)
    feeder = result.summaries.get("feeder", {})
    plant = result.summaries.get("plant", {})
    summary = {"log": str(result.log_path), "scenario": sc.name, "ticks": plant.get("ticks"),
               "host_frames": script.frames, "fed": feeder.get("sent"), "send_failed": feeder.get("send_failed"),
               "unseen_ticks": len(feeder.get("unseen_ticks", [])), "forced": feeder.get("forced"),
               "bad_lines": len(script.bad_lines),
               "deadline_waits": plant.get("deadline_waits"), "wall_s": round(result.wall_s, 3)}
    print(json.dumps({"summary": summary}))
    ok = not feeder.get("send_failed") and not feeder.get("unseen_ticks")
    return 0 if ok else 1


def reencode(msg: can.Message, changes: dict[str, float | None], proto: dbc.Protocol | None = None) -> can.Message:
    """A recorded frame with some signal values changed, re-encoded by the codec with the same E2E counter
    (and so a valid CRC for that counter): a what-if edit of a log (e.g. another gain in a ConfigWrite).

    :raises ValueError: the frame does not decode through the DBC, or ``changes`` names an unknown signal.
    """
    p = proto or dbc.load_protocol()
    res = p.decode(msg)
    if not isinstance(res, dbc.Accepted):
        raise ValueError(f"reencode: frame 0x{msg.arbitration_id:03X} does not decode: {res.reason.value} {res.detail}")
    unknown = sorted(set(changes) - set(res.values))
    if unknown:
        raise ValueError(f"reencode: {res.name} has no signal {', '.join(unknown)}")
    enc = p.encoder(res.base, res.finger)
    if res.counter is not None:
        enc.counter = res.counter
    out = enc.encode({**res.values, **changes}, timestamp=msg.timestamp)
    out.channel = msg.channel
    return out
