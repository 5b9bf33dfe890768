"""``Console``, the asyncio shell: handed its bus, a reader task feeds the core and sends each host tick's
batch; a runner executes script lines or interactive input (readline: tab completion and history).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import can

from cangrip import dbc
from cangrip.dbc import Accepted, NodeCommand
from cangrip.dbc.secoc import Security
from cangrip.hil_sim.console.clock import RigClock
from cangrip.hil_sim.console.core import ConsoleCore
from cangrip.hil_sim.console.parse import (
    ACK_TIMEOUT_S,
    ARM_ACK_TIMEOUT_S,
    CLOCK_ONLY,
    HOST_ONLY,
    POLL_S,
    SPECS,
    Command,
    ConsoleError,
    fault_kinds,
    help_text,
    node_states,
    param_ids,
    parse_line,
    plant_events,
)

#: samples a ``watch`` sparkline shows
SPARK_WIDTH = 40
_SPARKS = "▁▂▃▄▅▆▇█"


def sparkline(values: Sequence[float | None]) -> str:
    """One character per value, scaled from the smallest to the largest (a blank for None; a flat line when
    every value is the same)."""
    nums = [v for v in values if v is not None]
    if not nums:
        return " " * len(values)
    lo, hi = min(nums), max(nums)
    top = len(_SPARKS) - 1
    return "".join(" " if v is None else _SPARKS[0 if hi == lo else round((v - lo) / (hi - lo) * top)]
                   for v in values)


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
    :param security: sign every command to a finger (dbc/secoc.py; the console's own freshness slot); None: E2E only.
    :param sync_timeout_s: without a SYNC for this long (wall s) there is no plant clock: waits are wall time.
    :param clock: the gate of the console's own lockstep rig (``--rig``): the console owns the simulated time
        (``pause``, ``step``, ``run``, ``speed``; ``wait`` runs the ticks it waits; paused at the prompt).
    """

    def __init__(self, bus: can.BusABC, *, proto: dbc.Protocol | None = None, scenario: Any = None,
                 host: bool = False, out: IO[str] | None = None, err: IO[str] | None = None,
                 strict: bool = False, sync_timeout_s: float = 1.0, clock: RigClock | None = None,
                 security: Security | None = None) -> None:
        from cangrip.hil_sim.scenario import load_scenario

        self.bus = bus
        self.proto = proto or dbc.load_protocol()
        self.scenario = scenario if scenario is not None else load_scenario("default")
        from cangrip.hil_sim.geometry import grasp_from_scenario, initial_configurations, stops_from_scenario

        grasp, q0 = None, None
        with contextlib.suppress(ValueError):
            grasp = grasp_from_scenario(self.scenario)
            q0 = initial_configurations(self.scenario, grasp)
        self.core = ConsoleCore(self.proto, n_fingers=self.scenario.fingers.count,
                                link_m=self.scenario.fingers.link_length_m,
                                rate_hz=self.scenario.control_rate_hz, host=host, grasp=grasp,
                                stops=stops_from_scenario(self.scenario), q0=q0, security=security)
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self.strict = strict
        self.sync_timeout_s = sync_timeout_s
        self.clock = clock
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
        self._pending_tick: int | None = None  # a host tick whose batch waits for the runner
        self._dump: set[str] | None = None  # the message names 'dump' prints (None: off)
        self._dump_left: int | None = None  # frames 'dump N' still prints (None: until 'dump off')

    # ---- life cycle -----------------------------------------------------------------------------

    async def __aenter__(self) -> Console:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def open(self) -> None:
        """Start listening (the reader task)."""
        from cangrip.dbc.asyncbus import AsyncBus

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
        """True while a plant's SYNC is the clock (one seen within ``sync_timeout_s`` wall s, or the console's
        own rig: its plant waits at the console's gate)."""
        if self.clock is not None:
            return True
        t = self._last_sync_wall
        return t is not None and asyncio.get_running_loop().time() - t < self.sync_timeout_s

    # ---- the reader -----------------------------------------------------------------------------

    async def _reader(self) -> None:
        loop = asyncio.get_running_loop()
        async for msg in self._abus:
            try:
                res = self.core.on_frame(msg)
                self._write_log(msg, is_sync=isinstance(res, Accepted) and res.base == "SYNC")
                if self._dump is not None and isinstance(res, Accepted) and res.name in self._dump:
                    self._dump_frame(res)
                if isinstance(res, Accepted) and res.base == "SYNC":
                    self._last_sync_wall = loop.time()
                    tick = int(res.values["Tick"] or 0)
                    first = self._first_sync is not None and not self._first_sync.done()
                    if first:
                        self._first_sync.set_result(None)  # type: ignore[union-attr]
                    if self.core.is_host_tick(tick):  # the console's own rig: the first SYNC wakes nobody
                        await self._host_tick(tick, woke=first and self.clock is None)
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
                    if self.clock is not None:  # nothing runs past this tick: the plant waits at the next
                        self.clock.stop_at(tick + 1)
        if woke:
            self._parked.clear()  # the runner goes on: its next commands belong to this tick's batch
        self._pending_tick = tick
        try:
            await self._parked.wait()
        finally:
            self._pending_tick = None
        for msg in self.core.batch(tick):
            await self._send(msg)

    def _dump_frame(self, res: Accepted) -> None:
        self.say(self.core.frame_text(res))
        if self._dump_left is not None:
            self._dump_left -= 1
            if self._dump_left <= 0:
                self._dump, self._dump_left = None, None
                self.say("dump: off (its frames printed)")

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
        if self.clock is not None:
            return await self._clock_until(pred, timeout_s, paced=False)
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

    async def _clock_until(self, pred: Callable[[], bool], timeout_s: float | None, *, paced: bool) -> bool:
        """The console's own rig: run until ``pred()`` holds at a host tick (the plant then stops at the end
        of that tick) or ``timeout_s`` simulated s have run; True if it held."""
        clock = self.clock
        assert clock is not None and clock.plant is not None
        await self._stop_free()
        start, he = clock.tick, self.core.host_every
        n = clock.end_tick if timeout_s is None else max(1, math.ceil(timeout_s * self.core.rate_hz - 1e-9))
        w = _Waiter(pred, start + n, asyncio.get_running_loop().create_future())
        self._waiters.append(w)
        clock.allow(math.ceil((start + n) / he) * he + 1, paced=paced)  # the first host tick from the deadline on
        try:
            await self._park(asyncio.wait({w.fut, clock.plant}, return_when=asyncio.FIRST_COMPLETED))
        finally:
            if w in self._waiters:
                self._waiters.remove(w)
        if not w.fut.done():
            w.fut.cancel()
            raise ConsoleError(f"the rig's run ended at {clock.t_s:g} s (tick {clock.tick})")
        return w.fut.result()

    async def _advance(self, ticks: int, *, paced: bool = False) -> None:
        """The console's own rig: run ``ticks`` ticks, then wait until the plant waits again."""
        clock = self.clock
        assert clock is not None
        await self._stop_free()
        if clock.tick + ticks > clock.end_tick:
            raise ConsoleError(f"the rig runs {clock.end_tick / clock.rate_hz:g} s (tick {clock.end_tick}); it is "
                               f"at tick {clock.tick}, {ticks} more would pass its end")
        await self._park(clock.advance(ticks, paced=paced))
        await self._settle()
        if clock.ended:
            raise ConsoleError(f"the rig's run ended at {clock.t_s:g} s (tick {clock.tick})")

    async def _stop_free(self) -> None:
        if self.clock is not None and self.clock.free:
            await self._park(self.clock.pause())

    async def _settle(self) -> None:
        """The console's own rig: until its plant waits at the gate and the reader has every frame sent so far."""
        if self.clock is None or self.clock.free:
            return
        await self._park(self.clock.parked())
        for _ in range(10_000):  # the in-process channel hands frames over without a thread: a few loop turns
            await asyncio.sleep(0)
            if self._abus is None or not self._abus._rxq:
                break
        await asyncio.sleep(0)

    def when(self) -> str:
        """Simulated time now, as the console shows it: ``t=0.200 s (tick 100)``."""
        if self.clock is not None:
            return f"t={self.clock.t_s:.3f} s (tick {self.clock.tick})"
        if self.core.tick is None:
            return "no plant clock"
        return f"t={self.core.now_s:.3f} s (tick {self.core.tick})"

    def batch_note(self) -> str:
        """Where a queued command goes: the batch of which host tick (or at once, without a plant clock)."""
        if not self.sim_clock:
            return "sent at once (no plant clock)"
        he = self.core.host_every
        k = self._pending_tick
        if k is None:
            if self.clock is not None and not self.clock.free:
                k = math.ceil(self.clock.tick / he) * he
            else:
                k = ((self.core.tick or 0) // he + 1) * he
        return f"in the batch of host tick {k} (t={k / self.core.rate_hz:.3f} s)"

    def prompt(self) -> str:
        """The interactive prompt: the simulated time, running or paused, and each finger's state (DBC names)."""
        fingers = " ".join(f"F{f} {self.core.state_name(f)}" for f in self.core.fingers)
        if self.clock is not None:
            head = f"{self.clock.t_s:.3f} s {'running' if self.clock.free else 'paused'}"
        elif self.sim_clock:
            head = f"{self.core.now_s:.3f} s"
        else:
            head = "wall clock"
        return f"[{head} | {fingers}] cangrip> "

    async def wait_seconds(self, seconds: float) -> None:
        """Wait ``seconds``: SYNC ticks (rounded up to a host tick) with a plant, else wall time; on the
        console's own rig exactly that many ticks run."""
        if self.clock is not None:
            await self._advance(math.ceil(seconds * self.core.rate_hz - 1e-9))
            return
        if not self.sim_clock:
            await self._park(asyncio.sleep(seconds))
            return
        end = (self.core.tick or 0) + math.ceil(seconds * self.core.rate_hz - 1e-9)
        await self.wait_until(lambda: (self.core.tick or 0) >= end, None)

    async def wait_clock(self) -> bool:
        """Wait up to ``sync_timeout_s`` wall s for a first SYNC; True if a plant is on the bus. When the
        first SYNC is a host tick the runner's first commands go into its batch (a lockstep run repeats)."""
        if self.clock is not None:
            return True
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

    def _clock_name(self, clock: bool) -> str:
        if self.clock is not None:
            return f"simulated, owned by the console (paused at {self.when()}: step, run and wait advance it)"
        return "simulated (SYNC ticks)" if clock else "wall (no SYNC seen)"

    async def run_lines(self, lines: Iterable[str], source: str = "<script>") -> int:
        """Run script lines (one command each, ``#`` comments); returns the exit status: 0, or 1 if a line
        failed (a bad line is reported as ``SOURCE:LINE: message`` and the script goes on unless strict)."""
        clock = await self.wait_clock()
        self.say(f"clock: {self._clock_name(clock)}{'; acting as the host (HostTick)' if self.core.host else ''}")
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

        readline.set_completer(_completer(self.core.n, self.proto))
        readline.set_completer_delims(" \t")
        readline.parse_and_bind("tab: complete")
        hist = Path.home() / ".cangrip_console_history"
        with contextlib.suppress(OSError):
            readline.read_history_file(hist)
        clock = await self.wait_clock()
        self.say(f"cangrip console (clock: {self._clock_name(clock)}"
                 f"{'; acting as the host' if self.core.host else '; monitoring'}); 'help' lists the commands")
        loop = asyncio.get_running_loop()
        lineno = 0
        try:
            while True:
                try:
                    await self._settle()  # paused: the prompt shows where the plant waits
                    text = await self._park(_read_line(loop, self.prompt()))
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
        if name in CLOCK_ONLY:
            await self._clock_cmd(name, a)
            return
        if name == "help":
            self.say(help_text(a["topic"]))
        elif name == "echo":
            self.say(a["text"])
        elif name == "status":
            text = core.status_text(a["finger"])
            if self.clock is not None:  # the console's own clock: where it stands, not "no SYNC seen"
                head = f"clock: {'running' if self.clock.free else 'paused'} at {self.when()}, owned by the console"
                text = head + "\n" + (text.split("\n", 1)[1] if core.tick is None else text)
            self.say(text)
        elif name == "why":
            self.say(core.why_text(a["finger"], a["last"]))
        elif name == "watch":
            if a["signals"]:
                await self._watch(a)
                return
            for _ in range(a["count"]):
                await self.wait_seconds(a["every"] * core.host_every / core.rate_hz)
                self.say(core.status_text())
        elif name == "move":
            problem = core.check_target(a["finger"], a["x_m"], a["y_m"], a["phi_rad"])
            if problem is not None and not a["force"]:
                raise ConsoleError(f"{problem}; not sent (add 'force' to send it anyway)")
            core.set_target(a["finger"], a["x_m"], a["y_m"], a["phi_rad"])
            if problem is not None:
                self.say(f"warning: {problem}; sent anyway (force)")
            phi = "" if a["phi_rad"] is None else f", phi {a['phi_rad']:+.4f} rad"
            self.say(f"F{a['finger']} target ({a['x_m'] * 1e3:+.2f}, {a['y_m'] * 1e3:+.2f}) mm = ({a['x_m']:+.5f}, "
                     f"{a['y_m']:+.5f}) m{phi}: streamed every host tick from the batch of {self._next_batch()}")
        elif name == "force":
            core.set_force(a["finger"], a["fx_n"], a["fy_n"])
            self.say(f"F{a['finger']} force set-point ({a['fx_n']:+g}, {a['fy_n']:+g}) N: streamed every host "
                     f"tick from the batch of {self._next_batch()}")
        elif name == "object":
            core.move_object((a["dx_m"], a["dy_m"], a["dtheta_rad"]), a["duration_s"])
            self.say(f"object move by ({a['dx_m'] * 1e3:+g}, {a['dy_m'] * 1e3:+g}) mm, {a['dtheta_rad']:+g} rad in "
                     f"{a['duration_s']:g} s: every finger's target from the grasp, from the batch of "
                     f"{self._next_batch()}")
        elif name == "traj":
            from cangrip.host.trajectory import TrajectoryError, load_trajectory

            try:
                traj = load_trajectory(a["path"])
            except (OSError, TrajectoryError, ValueError) as exc:
                raise ConsoleError(str(exc)) from exc
            core.start_plan(traj)
            self.say(f"streaming {a['path']}: {traj.duration_s:g} s")
        elif name in ("start", "stop", "clear", "reset", "preop", "calibrate"):
            command = {"start": NodeCommand.START, "stop": NodeCommand.STOP, "clear": NodeCommand.CLEAR_FAULTS,
                       "reset": NodeCommand.RESET, "preop": NodeCommand.ENTER_PREOP,
                       "calibrate": NodeCommand.CALIBRATE}[name]
            core.node_command(a["finger"], command)
            note = self.batch_note()
            await self._send_now()
            self.say(f"NodeCommand {command.name.lower()} to {self._fingers(a['finger'])}: {note}")
        elif name == "arm":
            await self._arm(a["finger"])
        elif name == "config":
            await self._config(a["finger"], a["param"], a["index"], a["value"])
        elif name == "inject":
            core.fault_inject(fault_kinds()[a["kind"]], a["finger"], a["joint"], a["param"])
            note = self.batch_note()
            await self._send_now()
            param = f", param {a['param']:g}" if a["param"] else ""
            self.say(f"FaultInject {a['kind']} to {self._fingers(a['finger'])}, "
                     f"{'every joint' if a['joint'] == 0 else 'joint ' + str(a['joint'])}{param}: {note}")
        elif name == "send":
            await self._send_cmd(a)
        elif name == "dump":
            self._dump_cmd(a)
        elif name == "log":
            self._log_cmd(a)
        elif name == "wait":
            await self._wait(a)
        else:  # pragma: no cover - every spec has a branch
            raise ConsoleError(f"no handler for {name!r}")

    def _tty(self) -> bool:
        isatty = getattr(self.out, "isatty", None)
        return bool(isatty is not None and isatty())

    async def _watch(self, a: dict[str, Any]) -> None:
        """Sample the signals every N host periods, COUNT times, while the clock runs (on the console's own
        rig: paced at 'speed'): on a terminal lines redrawn in place with a sparkline each, else one line per
        sample."""
        core = self.core
        sigs = [core.watch_signal(spec) for spec in a["signals"]]
        period_s = a["every"] * core.host_every / core.rate_hz
        hist: dict[tuple[str, str], deque[float | None]] = {k: deque(maxlen=SPARK_WIDTH) for k in sigs}
        live = self._tty()
        width = max(len(f"{m}.{sg}") for m, sg in sigs)
        self.say(f"watch: {', '.join(f'{m}.{sg}' for m, sg in sigs)} every {period_s * 1e3:g} ms simulated, "
                 f"{a['count']} samples, from {self.when()}")
        for i in range(a["count"]):
            if self.clock is not None:
                await self._advance(max(1, round(period_s * core.rate_hz)), paced=True)
            else:
                await self.wait_seconds(period_s)
            for k in sigs:
                v = core.signal_now(*k)
                hist[k].append(None if v is None else float(v))
            if live:
                up = f"\x1b[{len(sigs)}A" if i else ""
                rows = [f"\x1b[2K{m + '.' + sg:<{width}} {sparkline(list(hist[(m, sg)])):<{SPARK_WIDTH}} "
                        f"{core.signal_text(m, sg)}" for m, sg in sigs]
                print(up + "\n".join(rows), file=self.out, flush=True)
            else:
                self.say(f"{core.now_s:.3f} s  " + "  ".join(f"{m}.{sg}={core.signal_text(m, sg)}" for m, sg in sigs))
        self.say(f"watch: {a['count']} samples, done at {self.when()}")

    async def _send_cmd(self, a: dict[str, Any]) -> None:
        core = self.core
        if "raw" in a:
            msg: can.Message = a["raw"]
            if msg.is_fd and getattr(self.bus, "protocol", can.CanProtocol.CAN_20) != can.CanProtocol.CAN_FD:
                raise ConsoleError("an FD frame (ID##...) on a classic CAN bus: not sent")
            core.queue_raw(msg)
            info = self.proto.by_id(msg.arbitration_id) if not msg.is_extended_id else None
            what = f"raw {msg.arbitration_id:0{8 if msg.is_extended_id else 3}X}" + (
                "#R" if msg.is_remote_frame else f"{'##' if msg.is_fd else '#'}{bytes(msg.data).hex().upper()}")
            what += f" ({info.name}, as given: no E2E)" if info is not None else ""
        else:
            msg = core.send_named(a["name"], a["signals"])
            info = self.proto.by_id(msg.arbitration_id)
            width = 8 if msg.is_extended_id else 3
            what = f"{info.name if info else a['name']} {msg.arbitration_id:0{width}X}#{bytes(msg.data).hex().upper()}"
        note = self.batch_note()
        await self._send_now()
        self.say(f"{what}: {note}")

    def _dump_cmd(self, a: dict[str, Any]) -> None:
        if a["off"]:
            was = self._dump is not None
            self._dump, self._dump_left = None, None
            self.say("dump: off" if was else "dump: was off")
            return
        names = self.core.matching(a["filters"])
        self._dump, self._dump_left = set(names), a["count"]
        shown = " ".join(a["filters"]) or "every message"
        upto = f"the next {a['count']} frames" if a["count"] else "until 'dump off'"
        self.say(f"dump: {shown} ({len(names)} message(s) of the DBC), {upto}")

    def _fingers(self, finger: int) -> str:
        return ", ".join(f"F{f}" for f in self.core._targets(finger))

    def _next_batch(self) -> str:
        note = self.batch_note()
        return note.removeprefix("in the batch of ") if note.startswith("in the batch of ") else "the next host tick"

    async def _clock_cmd(self, name: str, a: dict[str, Any]) -> None:
        clock = self.clock
        if clock is None:
            raise ConsoleError("the console owns the clock only on its own lockstep rig (cangrip console --rig); "
                               "here the plant's SYNC is the clock")
        if name == "speed":
            clock.speed = a["speed"]
            if clock.free:  # re-paced from now
                clock.run_free()
            pace = "as fast as the nodes answer" if clock.speed is None else f"{clock.speed:g}x real time"
            self.say(f"speed: {pace}")
        elif name == "pause":
            await self._stop_free()
            await self._settle()
            self.say(f"paused at {self.when()}")
        elif name == "step":
            await self._advance(a["ticks"])
            self.say(f"stepped {a['ticks']} tick{'s' if a['ticks'] != 1 else ''}: paused at {self.when()}")
        elif a["mode"] == "free":
            await self._stop_free()
            clock.run_free()
            self.say(f"running freely from {self.when()} at "
                     f"{'full speed' if clock.speed is None else f'{clock.speed:g}x real time'}; 'pause' stops")
        elif a["mode"] == "for":
            n = math.ceil(a["seconds"] * self.core.rate_hz - 1e-9)
            await self._advance(n, paced=True)
            self.say(f"ran {a['seconds']:g} s ({n} ticks): paused at {self.when()}")
        else:
            await self._until(a, paced=True)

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
        dbc_s = self.core.proto.control_period_s  # the period is written when the scenario's rate is not the DBC's
        per = {f: mcu_config_items(self.scenario, finger=f, default_period_s=dbc_s)
               for f in fingers}  # with its gravity when vertical
        items = per[fingers[0]] if fingers else mcu_config_items(self.scenario, default_period_s=dbc_s)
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
        if a["until"] is None:
            await self.wait_seconds(a["seconds"])
            if self.clock is not None:
                self.say(f"waited {a['seconds']:g} s: paused at {self.when()}")
            else:
                self.say(f"waited {a['seconds']:g} s " + (f"simulated: {self.when()}" if self.sim_clock else "(wall)"))
            return
        await self._until(a, paced=False)

    async def _until(self, a: dict[str, Any], *, paced: bool) -> None:
        core = self.core
        until = a["until"]
        found: list[str] = []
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
        elif until == "fault":
            fingers = core._targets(a["finger"])
            before = {f: core.faults(f) for f in fingers}
            heard = {f: core.fingers[f].details_heard for f in fingers}

            def pred() -> bool:
                found[:] = [f"F{f} {core.faults_text(f, core.faults(f) & ~before[f])}" for f in fingers
                            if core.faults(f) & ~before[f]]
                return bool(found)
            what = f"a fault latched on {self._fingers(a['finger'])}"
        elif until == "event":
            seen, want = core.events_seen, a["event"]
            event_raw = None if want == "any" else plant_events()[want]

            def pred() -> bool:
                found[:] = [core.event_text(ev) for ev in core.events_since(seen)
                            if event_raw is None or int(ev.get("Event") or 0) == event_raw]
                return bool(found)
            what = f"PlantEvent {want}"
        else:  # done
            def pred() -> bool:
                return core.plan is None
            what = "the object plan done"
        if self.clock is not None:
            ok = await self._clock_until(pred, a["timeout_s"], paced=paced)
        else:
            ok = await self.wait_until(pred, a["timeout_s"])
        if not ok:
            raise ConsoleError(f"{what}: not reached within {a['timeout_s']:g} s "
                               f"({'simulated' if self.sim_clock else 'wall'})")
        detail = f" ({'; '.join(found)})" if found else ""
        if self.clock is not None:
            self.say(f"{what}{detail} at t={core.now_s:.3f} s (tick {core.tick}): paused at the end of that tick")
        else:
            self.say(f"{what}{detail} at {core.now_s:.3f} s" if self.sim_clock else f"{what}{detail}")
        if until == "fault":  # what the MCUs said latched it (their FaultDetail frames), as 'why' shows it
            for f in core._targets(a["finger"]):
                for line in core.details_since(f, heard[f]):
                    self.say(f"  {line}")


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


def _completer(n_fingers: int, proto: dbc.Protocol | None = None) -> Callable[[str, int], str | None]:
    """A readline completer: command names first, then the words each command takes; the DBC's message and
    signal names for ``send NAME SIG=VALUE`` (enum values by name), ``watch MESSAGE.SIGNAL`` and ``dump``."""
    import readline

    p = proto or dbc.load_protocol()
    fingers = [str(i) for i in range(1, n_fingers + 1)]
    messages = list(p.messages)
    words: dict[str, list[str]] = {
        "help": list(SPECS), "status": fingers, "why": fingers, "move": fingers, "force": fingers,
        "dump": ["off", *messages],
        "start": [*fingers, "all"], "stop": [*fingers, "all"], "clear": [*fingers, "all"],
        "reset": [*fingers, "all"], "preop": [*fingers, "all"], "arm": [*fingers, "all"],
        "calibrate": [*fingers, "all"],
        "config": [*fingers, *param_ids()], "inject": [*fault_kinds(), *fingers, "all"],
        "log": ["start", "stop"], "wait": ["blocked", "unblocked", "state", "tip", "done", *node_states()],
    }

    def dbc_words(cmd: str, toks: list[str], text: str) -> list[str] | None:
        """Completions from the DBC (no trailing space where more follows), or None for another command."""
        if cmd == "watch":
            name, dot, _ = text.partition(".")
            if not dot:
                return [m + "." for m in messages if m.lower().startswith(text.lower())]
            info = p.messages.get(name) or next((m for n, m in p.messages.items() if n.lower() == name.lower()), None)
            return [] if info is None else [f"{info.name}.{s.name} " for s in info.signals]
        if cmd == "send":
            if len(toks) <= (2 if text else 1):  # the message name
                return [m + " " for m in messages if m.lower().startswith(text.lower())]
            info = p.messages.get(toks[1])
            if info is None:
                return []
            sig, eq, _ = text.partition("=")
            if not eq:
                return [f"{s.name}=" for s in info.signals if s.name not in ("CRC", "Counter")]
            chosen = next((s for s in info.signals if s.name == sig), None)
            if chosen is None or not chosen.choices:
                return []
            return [f"{sig}={v} " for v in chosen.choices.values()]
        return None

    def complete(text: str, state: int) -> str | None:
        buf = readline.get_line_buffer().lstrip()
        toks = buf.split()
        first = not toks or (len(toks) == 1 and not buf.endswith(" "))
        if first:
            hits = [w + " " for w in SPECS if w.startswith(text)]
        else:
            cmd = toks[0].lower()
            found = dbc_words(cmd, toks, text)
            if found is not None:
                hits = [w for w in found if w.lower().startswith(text.lower())]
            else:
                hits = [w + " " for w in words.get(cmd, []) if w.startswith(text)]
        return hits[state] if state < len(hits) else None

    return complete


