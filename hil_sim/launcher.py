"""The launcher: run the host, the finger MCUs and the plant in this process on one bus, record every frame, report.

Every node is an asyncio task on its own python-can ``virtual`` bus of one channel (wired by
:class:`cangrip.hil_sim.wiring.Wiring`), and a tap on a further bus writes the candump -L log. In lockstep
mode the log's timestamps are the simulated time (the plant's SYNC tick), so the same scenario and seed give
the same log.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import multiprocessing
import os
import uuid
from collections import Counter
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import IO, Any

import can

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.candump import CandumpLineError, CandumpWriter
from cangrip.dbc.codec import load_profile, new_message
from cangrip.dbc.transport import make_bus
from cangrip.dbc.virtual import FilteringVirtualBus
from cangrip.hil_sim.busfaults import bus_fault_plan, describe
from cangrip.hil_sim.jsonout import dumps_strict, to_jsonable
from cangrip.hil_sim.reliability import run_system, summaries_json
from cangrip.hil_sim.scenario import Scenario, Trajectory
from cangrip.hil_sim.wiring import Wiring, node_makers
from cangrip.host.decisions import DecisionRequest

SYNC_ID = 0x001
#: real time in this process: simulated seconds of the lockstep warm-up run first (boot and the first set-points)
WARM_UP_S = 0.3


class SimTimeTap:
    """Writes every frame seen on its bus to a candump -L file, stamped with the SYNC clock in lockstep.

    A frame's stamp is ``tick / rate`` of the last SYNC seen, plus 1 µs per frame since that SYNC, so
    the log keeps the bus order and replays at the simulated timing.

    On a :class:`~cangrip.dbc.virtual.FilteringVirtualBus` (what ``make_bus("virtual:...")`` opens) the tap is
    the channel's recorder: each frame is written as it is sent, in the channel's send order, and no copy
    is queued for the tap. On any other bus it is a receiver like the nodes (an ``AsyncBus``).

    ``keep``: a list that also gets a copy of every frame written, in the log's order (for the report,
    which then need not read the log again).
    """

    def __init__(self, bus: can.BusABC, out: IO[str], *, rate_hz: float, sim_time: bool = True,
                 on_tick: Callable[[int], None] | None = None, keep: list[can.Message] | None = None,
                 interface: str = "vcan0") -> None:
        self.writer = CandumpWriter(out, interface=interface)
        self.keep = keep
        self.rate_hz = rate_hz
        self.sim_time = sim_time
        self.on_tick = on_tick
        self.frames = 0
        #: frames that could not be written (a bad timestamp, a closed file), and the last reason
        self.errors = 0
        self.last_error = ""
        self.tick = -1
        self._since_sync = 0
        self._recording: FilteringVirtualBus | None = None
        self.abus: AsyncBus | None = None
        if isinstance(bus, FilteringVirtualBus):
            self._recording = bus
            bus.start_recording(self._record)
        else:
            self.abus = AsyncBus(bus, shutdown_bus=False)
        self._done = asyncio.Event()

    def _stamp(self, msg: can.Message, timestamp: float) -> float:
        """The frame's stamp in the log (``timestamp``: its bus time, kept when not on simulated time)."""
        if msg.arbitration_id == SYNC_ID and not msg.is_extended_id and len(msg.data) == 4:
            self.tick = int.from_bytes(msg.data, "little")
            self._since_sync = 0
            if self.on_tick is not None:
                self.on_tick(self.tick)
        if self.sim_time:
            timestamp = max(self.tick, 0) / self.rate_hz + self._since_sync * 1e-6
        self._since_sync += 1
        return timestamp

    def _record(self, msg: can.Message, timestamp: float) -> None:
        try:
            self.writer.write(msg, self._stamp(msg, timestamp))
        except (CandumpLineError, ValueError, OSError) as exc:  # in a sender's send: count, never raise there
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return
        self.frames += 1
        if self.keep is not None:  # a copy: a sender may reuse its Message
            rtr, data, dlc = msg.is_remote_frame, msg.data, msg.dlc
            copy = bytearray() if rtr or data is None else bytearray(data)
            self.keep.append(new_message(  # can.Message(timestamp=0.0, ..., data=bytes(msg.data), check=False)
                0.0, msg.arbitration_id, msg.is_extended_id, rtr, msg.is_error_frame, None,
                len(copy) if dlc is None else dlc, copy, msg.is_fd, True, msg.bitrate_switch,
                msg.error_state_indicator))

    async def run(self) -> int:
        if self.abus is None:
            await self._done.wait()  # the frames are written as they are sent
            return self.frames
        async for msg in self.abus:
            self._record(msg, msg.timestamp)
        return self.frames

    def drain(self) -> None:
        """Write the frames still queued and stop recording (call after the nodes have stopped)."""
        if self._recording is not None:
            self._recording.stop_recording()
        elif self.abus is not None:
            while (msg := self.abus.recv_nowait()) is not None:
                self._record(msg, msg.timestamp)
        self.writer.flush()

    async def aclose(self) -> None:
        """Stop recording or receiving (idempotent); ``run`` returns."""
        if self._recording is not None:
            self._recording.stop_recording()
        if self.abus is not None:
            await self.abus.aclose()
        self._done.set()


class VirtualRig:
    """The buses of one in-process run, all on a fresh python-can virtual channel, and its progress bar.

    ``bus()`` opens one more bus on the channel; ``on_tick`` advances the bar (a SYNC tick); ``close()``
    shuts every bus down and closes the bar.
    """

    def __init__(self, prefix: str, scenario: Scenario, *, desc: str, progress: bool) -> None:
        self.channel = f"{prefix}-{uuid.uuid4().hex[:8]}"
        self.buses: list[can.BusABC] = []
        self.bar: Any = None
        if progress:
            from tqdm import tqdm

            total = round(scenario.duration_s * scenario.control_rate_hz)
            self.bar = tqdm(total=total, unit="tick", desc=desc, leave=False, mininterval=0.25)

    def bus(self) -> can.BusABC:
        b = make_bus(f"virtual:{self.channel}")
        self.buses.append(b)
        return b

    def on_tick(self, tick: int) -> None:
        if self.bar is not None and tick + 1 > self.bar.n:
            self.bar.update(tick + 1 - self.bar.n)

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()
        if self.bar is not None:
            self.bar.close()


async def warm_up(scenario: Scenario, *, proto: dbc.Protocol, duration_s: float = WARM_UP_S) -> float:
    """Real time in this process: run the scenario's nodes first for ``duration_s`` simulated s in lockstep
    (no faults, the log to nowhere), so that the real-time run's first ticks do not pay what this process
    does once: the nodes' first calls of each code path (boot, configuration, the first set-points), lazy
    imports and caches. Returns the warm-up's wall time, s. The nodes are built afresh for the run."""
    d = min(duration_s, scenario.duration_s)
    tr = scenario.trajectory  # the same kind of move, small and inside the warm-up (a file's or way-points' is not)
    dx, dy, dth = tr.delta
    move = dataclasses.replace(tr, start_s=d / 3, end_s=d, delta=(0.1 * dx, 0.1 * dy, 0.1 * dth),
                               radius_m=0.1 * tr.radius_m) if tr.kind in ("line", "circle") else \
        Trajectory(kind="line", delta=(0.001, 0.0, 0.0), start_s=d / 3, end_s=d)
    sc = dataclasses.replace(scenario, mode="lockstep", duration_s=d, trajectory=move, faults=[], bus_faults=[])
    rig = VirtualRig("cangrip-warm", sc, desc="warm-up", progress=False)
    io_rig = VirtualRig("cangrip-warm-io", sc, desc="warm-up", progress=False)  # the split layout's I/O bus
    split = sc.bus.layout == "split"
    with open(os.devnull, "w", encoding="ascii") as sink:
        try:
            tap = SimTimeTap(rig.bus(), sink, rate_hz=sc.control_rate_hz, sim_time=True)
            makers = node_makers(sc, proto=proto, io_bus_factory=(lambda _name: io_rig.bus()) if split else None)
            wiring = Wiring(makers, lambda _name: rig.bus(), recorder=tap)
            wiring.build_all()
            _, wall = await wiring.run_to_end()
        finally:
            rig.close()
            io_rig.close()
    return wall


class DecisionOffload(concurrent.futures.ThreadPoolExecutor):
    """Real time in one process: the event loop's default executor, which sends the host's decisions
    (``DecisionRequest.run``, frozen inputs built to run anywhere) to one worker process, and anything else
    to threads, as the default executor does.

    In real time the host runs a decision in the loop's executor while it streams the last plan; in a
    thread that decision (tens of ms of Python) shares the interpreter with every node's tick and slows the
    ticks around it past their deadlines. In a worker process it runs on another core. The worker is
    forked when this is built (before the run, not mid-tick); where fork is not available decisions stay
    in threads. ``offloaded``: decisions sent to the worker."""

    def __init__(self) -> None:
        super().__init__(thread_name_prefix="asyncio")
        self.offloaded = 0
        self.procs: concurrent.futures.ProcessPoolExecutor | None = None
        if "fork" in multiprocessing.get_all_start_methods():
            self.procs = concurrent.futures.ProcessPoolExecutor(max_workers=1,
                                                                mp_context=multiprocessing.get_context("fork"))
            self.procs.submit(int).result()  # the worker is forked now

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[Any]:
        if (self.procs is not None and isinstance(getattr(fn, "__self__", None), DecisionRequest)
                and getattr(fn, "__name__", "") == "run" and not args and not kwargs):
            self.offloaded += 1
            return self.procs.submit(fn)
        return super().submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self.procs is not None:
            self.procs.shutdown(wait=wait, cancel_futures=cancel_futures)
        super().shutdown(wait=wait, cancel_futures=cancel_futures)


@contextlib.asynccontextmanager
async def decisions_offloaded() -> AsyncIterator[DecisionOffload]:
    """The running loop's default executor is a :class:`DecisionOffload` inside; the one before after."""
    loop = asyncio.get_running_loop()
    before = getattr(loop, "_default_executor", None)  # asyncio has no getter for it
    ex = DecisionOffload()
    loop.set_default_executor(ex)
    try:
        yield ex
    finally:
        if before is not None:
            loop.set_default_executor(before)
        else:
            loop._default_executor = None  # type: ignore[attr-defined]
        ex.shutdown(wait=True, cancel_futures=True)


async def run_inprocess(scenario: Scenario, out_dir: Path, *, progress: bool = True,
                        proto: dbc.Protocol | None = None, deadline_s: float = 0.5,
                        frames: list[can.Message] | None = None,
                        warm_up_s: float | None = None) -> tuple[dict[str, Any], float]:
    """Run every node as a task of this process on a python-can virtual channel.

    Returns the node summaries (as JSON-able dicts) and the wall time of the run, s. Writes run.log;
    ``frames``, if given, also gets every frame of run.log, in its order, as it is written (so also what an
    interrupted run wrote): ``write_outputs(frames=...)`` then reports without reading run.log again. A
    scenario with bus faults has its log written by :func:`hil_sim.reliability.run_system`: no ``frames``.
    ``warm_up_s``: a real-time scenario is preceded by a lockstep :func:`warm_up` of this many simulated s
    (default :data:`WARM_UP_S`; 0: none); a lockstep one never is. A real-time run has the host's decisions
    computed in a worker process (:class:`DecisionOffload`).
    """
    proto = proto or load_profile(scenario.bus.protocol)
    if scenario.mode == "realtime":
        w = WARM_UP_S if warm_up_s is None else warm_up_s
        if w > 0:
            await warm_up(scenario, proto=proto, duration_s=w)
        async with decisions_offloaded():
            return await _run_inprocess(scenario, out_dir, progress=progress, proto=proto, deadline_s=deadline_s,
                                        frames=frames)
    return await _run_inprocess(scenario, out_dir, progress=progress, proto=proto, deadline_s=deadline_s,
                                frames=frames)


async def _run_inprocess(scenario: Scenario, out_dir: Path, *, progress: bool, proto: dbc.Protocol,
                         deadline_s: float, frames: list[can.Message] | None) -> tuple[dict[str, Any], float]:
    if scenario.bus_faults:
        if frames is not None:
            raise ValueError("run_inprocess: frames= is not kept for a scenario with bus faults; read run.log")
        return await _run_with_bus_faults(scenario, out_dir, proto=proto, deadline_s=deadline_s)
    if scenario.bus.layout == "split":
        return await _run_split(scenario, out_dir, progress=progress, proto=proto, deadline_s=deadline_s,
                                frames=frames)
    rig = VirtualRig("cangrip", scenario, desc=scenario.name, progress=progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "run.log", "w", encoding="ascii") as log_file:
        try:
            tap = SimTimeTap(rig.bus(), log_file, rate_hz=scenario.control_rate_hz,
                             sim_time=scenario.mode == "lockstep", on_tick=rig.on_tick, keep=frames)
            # every bus on the channel (tap, host, MCUs, plant) before any node sends; each with its node's
            # acceptance filters, as the nodes' CAN controllers would have them
            wiring = Wiring(node_makers(scenario, proto=proto, deadline_s=deadline_s), lambda _name: rig.bus(),
                            recorder=tap)
            wiring.build_all()
            summaries, wall = await wiring.run_to_end()
        finally:
            rig.close()
    return {name: to_jsonable(s) for name, s in summaries.items()}, wall


#: the split layout's second log: the plant I/O bus (run.log is the control bus)
IO_LOG = "run-io.log"


def merge_split(ctl: list[can.Message], io: list[can.Message]) -> list[can.Message]:
    """The frames of the split layout's two logs as one stream, for the report: tick by tick (each log's
    SYNC starts a tick), the control bus's frames of the tick, then the plant I/O bus's (its SYNC, a copy of
    the control bus's, left out). Deterministic: it depends on the logs' orders only."""

    def by_tick(frames: list[can.Message]) -> dict[int, list[can.Message]]:
        out: dict[int, list[can.Message]] = {}
        tick = -1
        for m in frames:
            if m.arbitration_id == SYNC_ID and not m.is_extended_id and len(m.data) == 4:
                tick = int.from_bytes(m.data, "little")
            out.setdefault(tick, []).append(m)
        return out

    a, b = by_tick(ctl), by_tick(io)
    merged: list[can.Message] = []
    for tick in sorted(set(a) | set(b)):
        merged += a.get(tick, [])
        merged += [m for m in b.get(tick, []) if m.arbitration_id != SYNC_ID or tick not in a]
    return merged


async def _run_split(scenario: Scenario, out_dir: Path, *, progress: bool, proto: dbc.Protocol,
                     deadline_s: float, frames: list[can.Message] | None) -> tuple[dict[str, Any], float]:
    """The split layout in this process: a control channel (host <-> MCUs, run.log) and a plant I/O channel
    (SYNC, sensors, torques: run-io.log, interface vcan1); each MCU and the plant on both."""
    ctl_rig = VirtualRig("cangrip", scenario, desc=scenario.name, progress=progress)
    io_rig = VirtualRig("cangrip-io", scenario, desc=scenario.name, progress=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    kept_ctl: list[can.Message] = []
    kept_io: list[can.Message] = []
    lockstep = scenario.mode == "lockstep"
    with open(out_dir / "run.log", "w", encoding="ascii") as ctl_file, \
            open(out_dir / IO_LOG, "w", encoding="ascii") as io_file:
        try:
            ctl_tap = SimTimeTap(ctl_rig.bus(), ctl_file, rate_hz=scenario.control_rate_hz, sim_time=lockstep,
                                 on_tick=ctl_rig.on_tick, keep=kept_ctl)
            io_tap = SimTimeTap(io_rig.bus(), io_file, rate_hz=scenario.control_rate_hz, sim_time=lockstep,
                                keep=kept_io, interface="vcan1")
            makers = node_makers(scenario, proto=proto, deadline_s=deadline_s,
                                 io_bus_factory=lambda _name: io_rig.bus())
            wiring = Wiring(makers, lambda _name: ctl_rig.bus(), recorder=_Taps(ctl_tap, io_tap))
            wiring.build_all()
            summaries, wall = await wiring.run_to_end()
        finally:
            ctl_rig.close()
            io_rig.close()
    out = {name: to_jsonable(s) for name, s in summaries.items()}
    out["buses"] = {"control": _bus_figures(kept_ctl, scenario), "io": _bus_figures(kept_io, scenario)}
    if frames is not None:
        frames += merge_split(kept_ctl, kept_io)
    return out, wall


def _bus_figures(frames: list[can.Message], scenario: Scenario) -> dict[str, Any]:
    """One bus's frames and worst-case load over the run (simulated time: its SYNC count / the rate)."""
    from cangrip.hil_sim.busload import message_s

    ticks = sum(1 for m in frames if m.arbitration_id == SYNC_ID)
    busy = sum(message_s(m, scenario.bus.bitrate, scenario.bus.data_bitrate) for m in frames)
    seconds = ticks / scenario.control_rate_hz
    return {"frames": len(frames), "load_percent": 100.0 * busy / seconds if seconds else 0.0}


class _Taps:
    """Two log taps as one recorder (the split layout's two channels)."""

    def __init__(self, *taps: SimTimeTap) -> None:
        self.taps = taps

    async def run(self) -> int:
        return sum(await asyncio.gather(*(t.run() for t in self.taps)))

    def drain(self) -> None:
        for t in self.taps:
            t.drain()

    async def aclose(self) -> None:
        for t in self.taps:
            await t.aclose()


async def _run_with_bus_faults(scenario: Scenario, out_dir: Path, *, proto: dbc.Protocol,
                               deadline_s: float) -> tuple[dict[str, Any], float]:
    """A run whose scenario has bus faults: every node's bus wrapped in a seeded FaultBus (simulated clock),
    crashes, restarts, bus-offs and floods scripted by tick (hil_sim.reliability.run_system)."""
    faults, actions = bus_fault_plan(scenario)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = await run_system(scenario, faults=faults, actions=actions, seed=scenario.seed,
                           log_path=out_dir / "run.log", proto=proto, deadline_s=deadline_s)
    summaries = summaries_json(run)
    summaries["bus_faults"] = {
        "planned": describe(faults, actions),
        "injected": {node: dict(sum((fb.counts for fb in fbs), start=Counter()))
                     for node, fbs in run.faultbuses.items() if any(fb.counts for fb in fbs)},
        "actions_done": [{"tick": t, "t_s": t / scenario.control_rate_hz, "action": what}
                         for t, what in run.actions_done],
        "exceptions": list(run.exceptions),
    }
    return summaries, run.wall_s


def write_outputs(scenario: Scenario, out_dir: Path, summaries: dict[str, Any], wall_s: float,
                  *, mode: str, plot: bool | Callable[..., None] = True, extra: dict[str, Any] | None = None,
                  frames: list[can.Message] | None = None) -> dict[str, Any]:
    """Decode run.log (or ``frames``, its frames as ``run_inprocess`` kept them: the same figures without
    reading the file again), write report.json (the summary, with ``extra``'s keys first, e.g. ``complete``),
    series.csv (the per-tick series: the plant's truth, the host's plan in force) and run.png; returns the
    report (its ``nodes`` with the series, as handed in)."""
    from cangrip.hil_sim.report import (
        SERIES_FILE,
        build_report,
        log_from_frames,
        read_run_log,
        series_columns,
        without_series,
        write_series,
    )

    if frames is None and scenario.bus.layout == "split":  # both buses' logs, merged tick by tick
        from cangrip.dbc.candump import LogFrame, read_log

        ctl = [i.msg for i in read_log(out_dir / "run.log") if isinstance(i, LogFrame)]
        io = [i.msg for i in read_log(out_dir / IO_LOG) if isinstance(i, LogFrame)] \
            if (out_dir / IO_LOG).exists() else []
        frames = merge_split(ctl, io)
    log = read_run_log(out_dir / "run.log", scenario) if frames is None else log_from_frames(frames, scenario)
    report = dict(extra or {}) | build_report(scenario, log, wall_s=wall_s, summaries=summaries, mode=mode)
    plan = (summaries.get("host") or {}).get("plan_in_force")
    if callable(plot):  # cangrip run's drawing process: sent the figure's data now, it draws while we write
        plot(scenario, log, report, out_dir / "run.png", plan=plan)
    rows = write_series(out_dir / SERIES_FILE, scenario, summaries)
    series = {"file": SERIES_FILE, "rows": rows, "columns": series_columns(scenario.fingers.count)}
    summary = report | {"nodes": without_series(summaries), "series": series}
    (out_dir / "report.json").write_text(dumps_strict(summary, indent=2) + "\n")  # strict JSON: no Infinity
    if plot and not callable(plot):  # hil_sim.plot.plot_run here, after the files (a figure that fails leaves them)
        from cangrip.hil_sim.plot import plot_run

        plot_run(scenario, log, report, out_dir / "run.png", plan=plan)
    return report
