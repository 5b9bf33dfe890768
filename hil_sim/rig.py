"""The Rig: the plant, the finger MCUs and the host on one bus, in lockstep, advanced in simulated time by a test.

``with Rig(scenario) as rig`` builds every node of the scenario (wired by :class:`cangrip.hil_sim.wiring.Wiring`,
as ``cangrip run`` does) on a fresh in-process python-can ``virtual`` channel, starts them, and holds the
plant before its first SYNC. Nothing moves until the test says so: :meth:`Rig.step` runs one control tick,
:meth:`Rig.run_for` some simulated seconds, :meth:`Rig.expect` until a frame with the given signal values
comes. Between those calls the plant waits at the start of its next tick (before that tick's SYNC), every
other node has answered the last one, and no clock runs: a test may take as long as it likes.

The rig records every frame on the bus (a candump log, stamped with the SYNC clock as ``cangrip run``'s
run.log is) and decodes the ones asked for by DBC name: :meth:`Rig.last`, :meth:`Rig.history`. It sends
frames by DBC name with the E2E CRC and alive counter filled in (:meth:`Rig.send`). When it closes it
stops the nodes and builds the run's :class:`~cangrip.hil_sim.report.Report` (:attr:`Rig.report`; written
to ``out`` when given: run.log, report.json, series.csv, scenario.yaml).

The device under test can be swapped: ``programs={2: MyProgram}`` runs finger 2's MCU node with a program
of the user's (a :class:`~cangrip.firmware_py.node.McuProgram` subclass, or anything with its interface);
``nodes={"finger2": maker}`` puts a node of the user's in its place (:class:`~cangrip.hil_sim.wiring.Node`);
``external={"finger2"}`` leaves it out, for a node that joins the bus from elsewhere (another task on
:meth:`Rig.open_bus`, or another process on a socketcan or remote bus given as ``bus``).

Simulated time: ``t = tick / control_rate_hz``, s. A frame is stamped with the tick of the last SYNC before
it. A frame the rig sends at time t = k / rate (the plant waiting at the start of tick k) is in the log
before SYNC(k) and is taken as it would be in a run without the rig: the plant applies a FaultInject at
the start of tick k, an MCU a host command at SYNC(k).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import difflib
import io
import math
import tempfile
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self

import can

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.codec import MessageInfo, SignalInfo
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode, McuProgram
from cangrip.hil_sim.api import check_scenario, load_scenario
from cangrip.hil_sim.jsonout import to_jsonable
from cangrip.hil_sim.launcher import SimTimeTap, write_outputs
from cangrip.hil_sim.plant_node import PlantNode
from cangrip.hil_sim.report import Report
from cangrip.hil_sim.scenario import Scenario, write_scenario
from cangrip.hil_sim.wiring import PLANT, Node, NodeMaker, Wiring, node_makers

__all__ = [
    "Frame",
    "McuProgramFactory",
    "Rig",
    "RigError",
]

#: on a bus whose frames reach the rig's tap through another transport (remote, socketcan), the rig waits
#: after each advance until the tap has seen no new frame for this long, wall s
SETTLE_S = 0.005
#: a python-can filter no DBC frame passes (the rig's sending bus receives nothing)
_NOTHING = [can.typechecking.CanFilter(can_id=0x7FF, can_mask=0x7FF, extended=False)]


class RigError(RuntimeError):
    """The rig was used wrongly: closed, past its scenario's end, or its plant stopped."""


class McuProgramFactory(Protocol):
    """Builds a finger's MCU program: ``factory(proto, finger)``; a :class:`~cangrip.firmware_py.node.McuProgram`
    subclass is one. The rig runs it in the firmware's own asyncio shell (``McuNode``), which calls
    ``boot()``, ``on_accepted(frame)``, ``on_rejected(frame)``, reads ``now_s`` and ``summary`` and
    calls ``finish()`` (see McuProgram); subclassing McuProgram and overriding ``on_accepted`` is the
    short way to a faulty MCU."""

    def __call__(self, proto: dbc.Protocol, finger: int, /) -> McuProgram: ...


@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame on the rig's bus, decoded by its DBC message.

    ``values`` holds each data signal (the E2E CRC and Counter are left out): an enum signal as its DBC
    choice name (``"operational"``), a bit field as the frozenset of its set bits' names
    (``frozenset({"JOINT_BLOCKED"})``), a number in SI units, None for the signal's "no value" code.
    ``raw`` holds the codec's numbers. ``frame["State"]`` is ``frame.values["State"]``.
    """

    #: the full DBC name, e.g. "Status_F2"
    name: str
    #: the SYNC tick it was sent in
    tick: int
    #: simulated time, s: tick / control rate
    t_s: float
    values: dict[str, Any]
    raw: dict[str, float | None]
    #: the E2E alive counter (None for frames without E2E protection)
    counter: int | None = None

    def __getitem__(self, signal: str) -> Any:
        return self.values[signal]


def _message(frame_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, check=False)


def _named(sig: SignalInfo, v: float | None) -> Any:
    """A signal's value as :class:`Frame` holds it."""
    if v is None:
        return None
    if sig.kind == "enum":
        return sig.choices.get(int(v), int(v))
    if sig.kind == "bitfield":
        return frozenset(name for bit, name in sig.choices.items() if int(v) & bit)
    if sig.kind == "int":
        return int(v)
    return float(v)


class Gate:
    """Holds the plant at the start of tick ``limit`` (before its SYNC) until the rig allows more ticks."""

    def __init__(self) -> None:
        #: the plant may start ticks k < limit
        self.limit = 0
        #: the tick the plant waits at (None: it runs)
        self.at: int | None = None
        self.closed = False
        self._open = asyncio.Event()
        self._parked = asyncio.Event()

    async def wait(self, k: int) -> None:
        while k >= self.limit and not self.closed:
            self.at = k
            self._open.clear()
            self._parked.set()
            await self._open.wait()
        self.at = None

    async def before_tick(self, k: int) -> bool:
        """The plant's hook (``PlantNode(before_tick=...)``): wait at tick ``k`` until it is allowed; False once
        the gate closed (the plant's run ends there). The tick's faults are applied after it, just before its
        SYNC, so a frame sent while the plant waits at tick k is in the log before SYNC(k) and taken at tick k,
        as in a run without a gate."""
        await self.wait(k)
        return not self.closed

    def allow(self, limit: int) -> None:
        self.limit = limit
        self._open.set()

    def close(self) -> None:
        self.closed = True
        self._open.set()

    async def parked(self, plant: asyncio.Task[Any]) -> None:
        """Until the plant waits at ``limit`` or its run has ended."""
        while not (self.at is not None and self.at >= self.limit) and not plant.done():
            self._parked.clear()
            waiter = asyncio.ensure_future(self._parked.wait())
            await asyncio.wait({waiter, plant}, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()


class _RigTap(SimTimeTap):
    """run.log's tap, also handing each frame to the rig as it is recorded."""

    def __init__(self, bus: can.BusABC, out: io.StringIO, *, rate_hz: float, observe: Callable[[can.Message, int], None]
                 ) -> None:
        super().__init__(bus, out, rate_hz=rate_hz, sim_time=True)
        self._observe = observe

    def _record(self, msg: can.Message, timestamp: float) -> None:
        super()._record(msg, timestamp)
        self._observe(msg, max(self.tick, 0))


class _Watch:
    """An expect() in progress: the frame id it waits for and its predicate."""

    def __init__(self, frame_id: int, match: Callable[[can.Message, int], bool]) -> None:
        self.frame_id = frame_id
        self.match = match
        self.hit: tuple[int, bytes] | None = None


BusOption = str | Callable[[], can.BusABC]


class Rig:
    """The plant, the finger MCUs and the host of a scenario on one bus, in lockstep, driven by a test.

    Use it as a context manager, ``with Rig(scenario) as rig:`` (it runs its own event loop) or
    ``async with Rig(scenario) as rig:`` (in the caller's loop; then use the ``a``-methods:
    :meth:`astep`, :meth:`arun_for`, :meth:`aexpect`).

    :param scenario: a :class:`~cangrip.hil_sim.scenario.Scenario`, a scenario file or a built-in name
        (None: the built-in default). The rig runs it in lockstep whatever its ``mode``; its duration is
        the longest the rig can run. Scenarios with ``bus_faults`` or ``bus.layout: split`` are not
        supported (use ``cangrip run``). :raises ScenarioError: it cannot run (as :func:`cangrip.load_scenario`).
    :param bus: ``"virtual"`` (default: a fresh in-process channel), a bus spec (``"socketcan:vcan0"``,
        ``"remote:ws://127.0.0.1:PORT"``), or a callable returning a new python-can bus on the rig's
        channel (one per node and one for the rig: each needs its own receive queue).
    :param external: node names ("host", "finger1".."fingerN") the rig leaves out: something else on the
        bus plays them (the plant still waits for their frames each tick, up to ``deadline_s`` wall s).
    :param programs: finger -> :class:`McuProgramFactory`: that finger's MCU node runs this program.
    :param nodes: node name -> a maker ``maker(bus) -> node`` (:class:`~cangrip.hil_sim.wiring.Node`)
        put in place of the rig's own ("host" or "fingerN"; not the plant).
    :param deadline_s: the plant's longest wall-clock wait for one tick's frames, s.
    :param out: a folder to write run.log, report.json, series.csv and scenario.yaml into when the rig
        closes (None: nothing is written; :attr:`report` is still built, on first use).
    :param proto: the DBC (default: the shipped gripper.dbc).
    """

    def __init__(self, scenario: Scenario | str | Path | None = None, *, bus: BusOption = "virtual",
                 external: Iterable[str] = (), programs: Mapping[int, McuProgramFactory] | None = None,
                 nodes: Mapping[str, NodeMaker] | None = None, deadline_s: float = 0.5,
                 out: str | Path | None = None, proto: dbc.Protocol | None = None) -> None:
        sc = check_scenario(scenario) if isinstance(scenario, Scenario) else load_scenario(scenario)
        if sc.bus_faults:
            raise ValueError(f"Rig: scenario {sc.name!r} has bus_faults; the rig does not inject them "
                             "(use cangrip.run)")
        if sc.bus.layout != "single":
            raise ValueError(f"Rig: scenario {sc.name!r}: bus.layout {sc.bus.layout!r} is not supported (single only)")
        if sc.bus.protocol != "classic":
            raise ValueError(f"Rig: scenario {sc.name!r}: bus.protocol {sc.bus.protocol!r} is not supported "
                             "(classic only; cangrip.run runs the FD profile)")
        self.scenario: Scenario = dataclasses.replace(sc, mode="lockstep") if sc.mode != "lockstep" else sc
        self.proto = proto or dbc.load_protocol()
        self.rate_hz = self.scenario.control_rate_hz
        #: the tick the plant ends before (the scenario's duration)
        self.end_tick = round(self.scenario.duration_s * self.rate_hz)
        self.out = Path(out) if out is not None else None
        self.deadline_s = deadline_s
        names = ["host", *(f"finger{i}" for i in range(1, self.scenario.fingers.count + 1))]
        self.external = frozenset(external)
        programs = dict(programs or {})
        nodes = dict(nodes or {})
        for what, given in (("external", self.external), ("nodes", set(nodes)),
                            ("programs", {f"finger{f}" for f in programs})):
            unknown = sorted(set(given) - set(names))
            if unknown:
                raise ValueError(f"Rig: {what}: no node {', '.join(map(repr, unknown))} in scenario "
                                 f"{self.scenario.name!r} (nodes: {', '.join(names)})")
        if self.external & (set(nodes) | {f"finger{f}" for f in programs}):
            raise ValueError("Rig: a node cannot be both external and swapped (nodes= / programs=)")
        self._programs = programs
        self._node_makers = nodes
        if isinstance(bus, str):
            spec = bus.strip()
            if spec == "virtual":
                spec = f"virtual:cangrip-rig-{uuid.uuid4().hex[:8]}"
            #: the bus spec the rig's nodes are on (join it with :meth:`open_bus` or another process)
            self.bus_spec: str | None = spec
            self._factory: Callable[[], can.BusABC] = lambda: make_bus(spec)
        elif callable(bus):
            self.bus_spec = None
            self._factory = bus
        else:
            raise TypeError(f"Rig: bus must be a bus spec string or a callable returning a python-can bus, got {bus!r}")
        self._buses: list[can.BusABC] = []
        self._log = io.StringIO()
        self._gate: Gate | None = None
        self._wiring: Wiring | None = None
        self._tap: _RigTap | None = None
        self._plant_task: asyncio.Task[Any] | None = None
        self._sender: AsyncBus | None = None
        self._encoders: dict[str, dbc.Encoder] = {}
        self._runner: asyncio.Runner | None = None
        #: the tick of the last SYNC the tap saw
        self._sync_tick = 0
        #: frame id -> (tick, payload) of every standard frame recorded, in order (kept for the whole run)
        self._frames: dict[int, list[tuple[int, bytes]]] = {}
        self._watch: _Watch | None = None
        self._state = "new"  # new -> open -> closed
        self._summaries: dict[str, Any] | None = None
        self._report: Report | None = None
        self.errors: list[str] = []

    # ------------------------------------------------------------------ life cycle

    def __enter__(self) -> Self:
        if self._state != "new":
            raise RigError("Rig: a rig starts once")
        self._runner = asyncio.Runner()
        try:
            self._runner.run(self.astart())
        except BaseException:
            self._runner.run(self.aclose())
            self._runner.close()
            self._runner = None
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        runner = self._runner
        if runner is None:
            return
        try:
            runner.run(self.aclose())
        finally:
            runner.close()
            self._runner = None

    async def __aenter__(self) -> Self:
        try:
            await self.astart()
        except BaseException:
            await self.aclose()
            raise
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    def _new_bus(self, _name: str = "") -> can.BusABC:
        b = self._factory()
        self._buses.append(b)
        return b

    def _makers(self) -> dict[str, NodeMaker]:
        gate = self._gate
        assert gate is not None
        makers = node_makers(self.scenario, proto=self.proto, host="host" not in self.external,
                             deadline_s=self.deadline_s)
        for name in self.external:
            makers.pop(name, None)
        proto = self.proto

        def program(finger: int, factory: McuProgramFactory) -> NodeMaker:
            def make(bus: can.BusABC) -> Node:
                node = McuNode(bus, finger, proto=proto)
                node.program = factory(proto, finger)  # the firmware's shell around the user's program
                return node
            return make

        for finger, factory in self._programs.items():
            makers[f"finger{finger}"] = program(finger, factory)
        makers.update(self._node_makers)
        sc, deadline = self.scenario, self.deadline_s
        makers[PLANT] = lambda bus: PlantNode(bus, sc, proto=proto, mode="lockstep", deadline_s=deadline,
                                              before_tick=gate.before_tick)
        order = [n for n in makers if n != PLANT]
        return {n: makers[n] for n in [*order, PLANT]}

    async def astart(self) -> None:
        """Start the nodes (the async form of entering the ``with`` block); the plant waits before tick 0."""
        if self._state != "new":
            raise RigError("Rig: a rig starts once")
        self._state = "open"
        self._gate = Gate()
        self._tap = _RigTap(self._new_bus(), self._log, rate_hz=self.rate_hz, observe=self._observe)
        self._wiring = Wiring(self._makers(), self._new_bus, recorder=self._tap)
        self._wiring.build_all()
        sender = self._new_bus()
        with contextlib.suppress(NotImplementedError, can.CanError):
            sender.set_filters(_NOTHING)
        self._sender = AsyncBus(sender, shutdown_bus=False)
        await self._wiring.start()
        await asyncio.sleep(0)  # one loop turn for the listening nodes before the plant's first SYNC
        self._plant_task = self._wiring.start_node(PLANT)
        await self._parked()

    async def aclose(self) -> None:
        """Stop every node and collect their summaries (the async form of leaving the ``with`` block)."""
        if self._state == "closed":
            return
        self._state = "closed"
        try:
            if self._gate is not None:
                self._gate.close()
            if self._wiring is not None:
                try:
                    summaries = await self._wiring.stop(errors=self.errors)
                finally:
                    await self._wiring.aclose()
                self._summaries = {name: to_jsonable(s) for name, s in summaries.items()}
            if self._sender is not None:
                await self._sender.aclose()
        finally:
            for b in self._buses:
                b.shutdown()
        if self.out is not None and self._summaries is not None:
            self._write(self.out)

    def close(self) -> Report:
        """Leave the ``with`` block early (sync rigs): stop every node; returns :attr:`report`."""
        self.__exit__(None, None, None)
        return self.report

    # ------------------------------------------------------------------ state

    @property
    def tick(self) -> int:
        """The ticks run so far: the plant waits at the start of this tick."""
        return self._gate.limit if self._gate is not None else 0

    @property
    def t_s(self) -> float:
        """Simulated time now, s (``tick / control_rate_hz``)."""
        return self.tick / self.rate_hz

    @property
    def done(self) -> bool:
        """True once the plant's run has ended (the scenario's duration, or the rig closed)."""
        return self._plant_task is not None and self._plant_task.done()

    def open_bus(self) -> can.BusABC:
        """A new bus on the rig's channel, e.g. for an external node in this process (shut down by the rig)."""
        if self._state != "open":
            raise RigError("Rig.open_bus: the rig is not running")
        return self._new_bus()

    @property
    def summaries(self) -> dict[str, Any]:
        """The nodes' summaries (JSON-able dicts), once the rig has closed."""
        if self._summaries is None:
            raise RigError("Rig.summaries: the nodes' summaries are collected when the rig closes")
        return self._summaries

    @property
    def report(self) -> Report:
        """The run's report, once the rig has closed (built from its log and the nodes' summaries)."""
        if self._report is None:
            if self._summaries is None:
                raise RigError("Rig.report: the report is built when the rig closes (leave the with block)")
            if self.out is not None:
                self._report = Report.load(self.out / "report.json")
            else:
                with tempfile.TemporaryDirectory(prefix="cangrip-rig-") as tmp:
                    self._report = Report.load(self._write(Path(tmp)) / "report.json")
        return self._report

    def _write(self, folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "run.log").write_text(self._log.getvalue(), encoding="ascii")
        write_scenario(self.scenario, folder / "scenario.yaml")
        wall = float((self._summaries or {}).get(PLANT, {}).get("wall_s") or 0.0)
        mode = "rig on " + (self.bus_spec.split(":")[0] + " bus" if self.bus_spec else "a user's bus")
        write_outputs(self.scenario, folder, self._summaries or {}, wall, mode=mode, plot=False,
                      extra={"complete": self.tick >= self.end_tick})
        return folder

    # ------------------------------------------------------------------ the frames

    def _observe(self, msg: can.Message, tick: int) -> None:
        if msg.is_extended_id:  # no DBC frame is: not the rig's to decode (run.log has it)
            return
        fid = msg.arbitration_id
        if fid == 0x001 and len(msg.data) == 4:
            self._sync_tick = tick
        data = bytes(msg.data)
        self._frames.setdefault(fid, []).append((tick, data))
        w = self._watch
        if w is not None and w.hit is None and fid == w.frame_id and w.match(_message(fid, data), tick):
            w.hit = (tick, data)
            if self._gate is not None:  # stop at the end of this tick
                self._gate.limit = min(self._gate.limit, tick + 1)

    def info(self, name: str) -> MessageInfo:
        """The DBC message ``name`` (full name, e.g. "Status_F2"). :raises KeyError: no such message."""
        try:
            return self.proto.messages[name]
        except KeyError:
            close = difflib.get_close_matches(name, list(self.proto.messages), n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise KeyError(f"no message {name!r} in {self.proto.path.name}{hint}") from None

    def _frame(self, frame_id: int, tick: int, data: bytes) -> Frame:
        msg = _message(frame_id, data)
        res = self.proto.decode(msg)
        info = self.proto.by_id(frame_id)
        assert info is not None
        if not isinstance(res, dbc.Accepted):
            return Frame(info.name, tick, tick / self.rate_hz, {}, {}, None)
        named = {s.name: _named(s, res.values.get(s.name)) for s in info.signals}
        return Frame(res.name, tick, tick / self.rate_hz, named, dict(res.values), res.counter)

    def last(self, name: str) -> Frame | None:
        """The last ``name`` frame on the bus, decoded (None if none came yet)."""
        fid = self.info(name).frame_id
        frames = self._frames.get(fid)
        return self._frame(fid, *frames[-1]) if frames else None

    def history(self, name: str, *, since_s: float = 0.0) -> list[Frame]:
        """Every ``name`` frame on the bus from simulated time ``since_s`` on, decoded, in order."""
        fid = self.info(name).frame_id
        first = math.ceil(since_s * self.rate_hz - 1e-9)
        return [self._frame(fid, k, d) for k, d in self._frames.get(fid, []) if k >= first]

    # ------------------------------------------------------------------ sending

    def send(self, name: str, /, **signals: Any) -> Frame:
        """Send frame ``name`` (a full DBC name) with these signal values; its E2E CRC and alive counter are
        filled in (the rig's own counter per frame id, from 0). An enum signal takes its choice name
        (``Kind="seize"``), a bit field a name or a list of names; a signal not given is its "no value"
        code if it has one, else 0 (or its minimum when 0 is out of range). The nodes take it in the next
        tick. Returns the frame as sent.

        :raises KeyError: no such message. :raises ValueError: an unknown signal or a bad value (the
            message names the signal).
        """
        if self._state != "open" or self._sender is None:
            raise RigError("Rig.send: the rig is not running")
        info = self.info(name)
        by_name = {s.name: s for s in info.signals}
        unknown = sorted(set(signals) - set(by_name))
        if unknown:
            raise ValueError(f"{name}: no signal {', '.join(unknown)} (signals: {', '.join(by_name)})")
        values: dict[str, float | None] = {}
        for s in info.signals:
            values[s.name] = signal_raw(name, s, signals[s.name]) if s.name in signals else signal_default(s)
        enc = self._encoders.get(name) or self._encoders.setdefault(name, self.proto.encoder(info.base, info.finger))
        try:
            msg = enc.encode(values, timestamp=self.t_s)
        except dbc.EncodeError as exc:
            raise ValueError(str(exc)) from None
        if not self._sender.send_nowait(msg):
            raise RigError(f"Rig.send {name}: the bus did not take it ({self._sender.stats.last_error})")
        return self._frame(info.frame_id, self._sync_tick, bytes(msg.data))

    # ------------------------------------------------------------------ advancing time

    def _check_open(self, what: str) -> None:
        if self._state != "open":
            raise RigError(f"Rig.{what}: the rig is not running")

    def _check_plant(self) -> None:
        task = self._plant_task
        if task is not None and task.done() and not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            raise RigError(f"Rig: the plant stopped: {type(exc).__name__}: {exc}") from exc

    def _ticks(self, seconds: float, what: str) -> int:
        if not (isinstance(seconds, int | float) and math.isfinite(seconds) and seconds >= 0):
            raise ValueError(f"Rig.{what}: expected a finite number of seconds >= 0, got {seconds!r}")
        return math.ceil(seconds * self.rate_hz - 1e-9)

    async def _advance(self, limit: int) -> None:
        assert self._gate is not None and self._plant_task is not None
        self._gate.allow(limit)
        await self._parked()

    async def _parked(self) -> None:
        """Until the plant waits at the gate (or has ended), then until the tap has the frames sent so far."""
        gate, task = self._gate, self._plant_task
        assert gate is not None and task is not None
        await gate.parked(task)
        if gate.at is not None:  # an expect() that lowered the limit late (a tap behind the nodes)
            gate.limit = gate.at
        tap = self._tap
        if tap is not None and tap.abus is not None:  # a tap receiving from another transport: let it catch up
            seen = -1
            while tap.frames != seen:
                seen = tap.frames
                await asyncio.sleep(SETTLE_S)
        self._check_plant()

    async def astep(self, ticks: int = 1) -> None:
        """Run ``ticks`` control ticks (the async form of :meth:`step`)."""
        self._check_open("step")
        if not (isinstance(ticks, int) and ticks >= 0):
            raise ValueError(f"Rig.step: ticks must be an int >= 0, got {ticks!r}")
        target = self.tick + ticks
        if target > self.end_tick:
            raise RigError(f"Rig.step: the scenario ends at {self.scenario.duration_s:g} s (tick {self.end_tick}); "
                           f"asked to run to tick {target}")
        await self._advance(target)

    async def arun_for(self, seconds: float) -> None:
        """Run ``seconds`` of simulated time (the async form of :meth:`run_for`)."""
        self._check_open("run_for")
        n = self._ticks(seconds, "run_for")
        if self.tick + n > self.end_tick:
            raise RigError(f"Rig.run_for({seconds:g}): the scenario ends at {self.scenario.duration_s:g} s; "
                           f"it is {self.t_s:g} s now")
        await self._advance(self.tick + n)

    async def aexpect(self, name: str, /, *, within_s: float = 1.0, tolerance: float | None = None,
                      **signals: Any) -> Frame:
        """Run until a ``name`` frame with these signal values comes (the async form of :meth:`expect`)."""
        self._check_open("expect")
        info = self.info(name)
        match, wanted = _matcher(self.proto, info, signals, tolerance)
        n = self._ticks(within_s, "expect")
        start = self.tick
        limit = min(start + max(n, 1), self.end_tick)
        watch = _Watch(info.frame_id, match)
        self._watch = watch
        try:
            if limit > start:
                await self._advance(limit)
        finally:
            self._watch = None
        if watch.hit is not None:
            return self._frame(info.frame_id, *watch.hit)
        seen = [self._frame(info.frame_id, k, d) for k, d in self._frames.get(info.frame_id, []) if k >= start]
        raise AssertionError(_not_seen(name, wanted, within_s, start / self.rate_hz, self.t_s, seen,
                                       ended=limit >= self.end_tick and start + n > self.end_tick))

    def _run(self, coro: Any) -> Any:
        if self._runner is None:
            coro.close()
            raise RigError("Rig: not entered with `with` (an `async with` rig takes the a-methods: await "
                           "rig.arun_for(...))")
        return self._runner.run(coro)

    def step(self, ticks: int = 1) -> None:
        """Run ``ticks`` control ticks (one tick: 1 / control_rate_hz s).

        :raises RigError: past the scenario's end, or the plant stopped.
        """
        self._run(self.astep(ticks))

    def run_for(self, seconds: float) -> None:
        """Run ``seconds`` of simulated time (rounded up to whole ticks).

        :raises RigError: past the scenario's end, or the plant stopped.
        """
        self._run(self.arun_for(seconds))

    def expect(self, name: str, /, *, within_s: float = 1.0, tolerance: float | None = None,
               **signals: Any) -> Frame:
        """Run until a ``name`` frame whose signals have these values comes, at most ``within_s`` simulated
        s; returns it (the rig stops at the end of that frame's tick; on a bus between processes, where a tick's
        frames may still come after the next SYNC, at most one tick later).

        Only frames sent from now on count (:meth:`last` and :meth:`history` look back). A value is an
        enum's choice name (``State="fault"``), for a bit field a name or a list of names that must be set
        (``Faults="JOINT_BLOCKED"``), a number (within ``tolerance``, default half the signal's
        resolution), None for "no value", or a callable taking the decoded value and returning a bool.

        :raises AssertionError: no such frame came in time; the message says what came instead.
        :raises ValueError: an unknown signal or choice name (before anything runs).
        """
        __tracebackhide__ = True  # pytest: a failed expect points at the test's line, not into the rig
        try:
            result: Frame = self._run(self.aexpect(name, within_s=within_s, tolerance=tolerance, **signals))
        except AssertionError as exc:  # the same message without the event loop's frames under it
            raise AssertionError(str(exc)) from None
        return result


# ---------------------------------------------------------------------------------------------------------------
# signal values


def _choice(msg: str, sig: SignalInfo, name: str) -> int:
    for raw, choice in sig.choices.items():
        if choice.lower() == name.lower():
            return raw
    raise ValueError(f"{msg}.{sig.name}: {name!r} is not one of {', '.join(sig.choices.values())}")


def signal_raw(msg: str, sig: SignalInfo, value: Any) -> float | None:
    """A value given by the user for ``sig`` as the codec takes it."""
    if value is None or isinstance(value, bool):
        return None if value is None else float(value)
    if isinstance(value, str):
        if sig.kind not in ("enum", "bitfield"):
            raise ValueError(f"{msg}.{sig.name}: a number is expected, got {value!r}")
        return float(_choice(msg, sig, value))
    if sig.kind == "bitfield" and isinstance(value, Iterable):
        bits = 0
        for v in value:
            bits |= _choice(msg, sig, v) if isinstance(v, str) else int(v)
        return float(bits)
    if isinstance(value, int | float):
        return float(value)
    raise ValueError(f"{msg}.{sig.name}: cannot send {value!r}")


def signal_default(sig: SignalInfo) -> float | None:
    if sig.no_value_raw is not None:
        return None
    if sig.kind == "enum":
        return 0.0 if 0 in sig.choices or not sig.choices else float(min(sig.choices))
    return 0.0 if sig.minimum <= 0.0 <= sig.maximum else float(sig.minimum)


def _matcher(proto: dbc.Protocol, info: MessageInfo, signals: Mapping[str, Any], tolerance: float | None
             ) -> tuple[Callable[[can.Message, int], bool], str]:
    """A predicate on raw frames for these wanted signal values, and the values as text (for messages)."""
    by_name = {s.name: s for s in info.signals}
    unknown = sorted(set(signals) - set(by_name))
    if unknown:
        raise ValueError(f"{info.name}: no signal {', '.join(unknown)} (signals: {', '.join(by_name)})")
    if tolerance is not None and not (math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"expect: tolerance must be a finite number >= 0, got {tolerance!r}")
    checks: list[Callable[[dict[str, float | None]], bool]] = []
    for name, want in signals.items():
        sig = by_name[name]
        checks.append(_check(info.name, sig, want, tolerance))
    def match(msg: can.Message, _tick: int) -> bool:
        res = proto.decode(msg)
        return isinstance(res, dbc.Accepted) and all(c(res.values) for c in checks)

    text = ", ".join(f"{k}={v!r}" for k, v in signals.items()) or "any values"
    return match, text


def _check(msg: str, sig: SignalInfo, want: Any, tolerance: float | None) -> Callable[[dict[str, float | None]], bool]:
    name = sig.name
    if callable(want):
        return lambda v: bool(want(_named(sig, v[name])))
    if want is None:
        return lambda v: v[name] is None
    if sig.kind == "bitfield" and (isinstance(want, str) or (isinstance(want, Iterable) and not isinstance(want, int))):
        names = [want] if isinstance(want, str) else list(want)
        mask = 0
        for n in names:
            mask |= _choice(msg, sig, n)
        return lambda v: v[name] is not None and int(v[name] or 0) & mask == mask
    if isinstance(want, str):
        if sig.kind != "enum":
            raise ValueError(f"{msg}.{sig.name}: a number is expected, got {want!r}")
        raw = _choice(msg, sig, want)
        return lambda v: v[name] is not None and int(v[name] or 0) == raw
    if not isinstance(want, int | float) or isinstance(want, bool):
        raise ValueError(f"{msg}.{sig.name}: cannot compare with {want!r}")
    if sig.kind in ("enum", "bitfield", "int"):
        return lambda v: v[name] is not None and v[name] == want
    default = sig.scale / 2 if sig.kind == "scaled" else 1e-6 * max(1.0, abs(want))
    tol = tolerance if tolerance is not None else default
    return lambda v: v[name] is not None and abs(float(v[name] or 0.0) - float(want)) <= tol


def _fmt(values: Mapping[str, Any]) -> str:
    def one(v: Any) -> str:
        if isinstance(v, frozenset):
            return "{" + ",".join(sorted(v)) + "}"
        if isinstance(v, float):
            return f"{v:.6g}"
        return str(v)
    return " ".join(f"{k}={one(v)}" for k, v in values.items())


def _not_seen(name: str, wanted: str, within_s: float, t0: float, t1: float, seen: list[Frame], *, ended: bool
              ) -> str:
    head = f"expected {name} with {wanted} within {within_s:g} s (t={t0:.3f}..{t1:.3f} s)"
    if ended:
        head += ", but the scenario ended"
    if not seen:
        return f"{head}: no {name} frame came"
    distinct: list[str] = []
    for f in seen:
        text = _fmt(f.values)
        if not distinct or distinct[-1].split(": ", 1)[1] != text:
            distinct.append(f"t={f.t_s:.3f} s: {text}")
    shown = distinct[-5:]
    more = f" ({len(distinct) - len(shown)} earlier changes not shown)" if len(distinct) > len(shown) else ""
    return (f"{head}: {len(seen)} {name} frame(s) came, none matching; what they said{more}:\n  "
            + "\n  ".join(shown))
