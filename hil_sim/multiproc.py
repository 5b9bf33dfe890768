"""One OS process per node: the launcher behind ``cangrip run --processes --bus SPEC``.

Each node runs ``cangrip <node> --bus SPEC ...`` in its own process and prints ``READY`` once it listens,
then one JSON summary line when it ends. Two ways to start the processes: ``exec`` (a fresh
``python -m cangrip <node>`` each) and ``fork`` (the default on Linux: the launcher imports the
nodes' code once, then forks a child per node that runs the same command line; in an emulated VM every
fresh interpreter pays tens of seconds of imports, a fork pays none). Start order: host, the MCUs, the
plant (the plant's first SYNC starts the clock). The launcher records every frame with its own bus
tap. When the plant ends, the other nodes get SIGTERM; a node that dies early is reported and the
others are stopped. Nothing is left running: every child is terminated, then killed, before this
returns.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

from cangrip.dbc.candump import CandumpWriter
from cangrip.dbc.remote import start_remote_server
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.scenario import Scenario, write_scenario

READY_TIMEOUT_S = 120.0  # imports inside an emulated VM take tens of seconds
#: after the plant ends: the bus must be quiet this long (s) before the nodes are stopped, at most SETTLE_MAX
TAP_SETTLE_QUIET_S, TAP_SETTLE_MAX_S = 0.3, 30.0
#: once the nodes are stopped the tap reads on until one read waits this long (s) for nothing
TAP_DRAIN_QUIET_S = 0.2


class NodeFailed(RuntimeError):
    """A node process died or never became ready; the message names it and its last stderr line."""


@dataclasses.dataclass
class NodeProcess:
    name: str
    proc: Any  # subprocess.Popen[str] or _ForkedProcess
    stdout_lines: list[str] = dataclasses.field(default_factory=list)
    stderr_tail: list[str] = dataclasses.field(default_factory=list)


class _ForkedProcess:
    """A forked child running ``hil_sim.cli.main(argv)``, with the part of Popen's interface used here."""

    def __init__(self, argv: list[str]) -> None:
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child: never returns
            code = 1
            try:
                os.close(out_r)
                os.close(err_r)
                devnull = os.open(os.devnull, os.O_RDONLY)
                os.dup2(devnull, 0)
                os.dup2(out_w, 1)
                os.dup2(err_w, 2)
                sys.stdin = open(0, closefd=False)  # noqa: SIM115
                sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
                sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
                signal.signal(signal.SIGINT, signal.default_int_handler)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                from cangrip.hil_sim import cli

                cli.die_with_parent(parent)

                code = cli.main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException:  # report and leave: a forked child must never return
                import traceback

                traceback.print_exc()
            finally:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                    sys.stderr.flush()
                os._exit(code)
        os.close(out_w)
        os.close(err_w)
        self.pid = pid
        self.stdout: IO[str] = open(out_r, encoding="utf-8", errors="replace")  # noqa: SIM115
        self.stderr: IO[str] = open(err_r, encoding="utf-8", errors="replace")  # noqa: SIM115
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.01)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _preload() -> None:
    """Import (and JIT-compile) what every node needs, so forked children start at once."""
    import cangrip.firmware_py.node_cli
    import cangrip.hil_sim.plant_cli
    import cangrip.host.node_cli  # noqa: F401


def spawn_node(name: str, argv: list[str], start: str = "fork") -> NodeProcess:
    """Start ``cangrip <argv>`` as a node process (forked from this one, or a fresh interpreter)."""
    proc: Any
    if start == "fork":
        proc = _ForkedProcess(argv)
    else:
        env = dict(os.environ, PYTHONUNBUFFERED="1", CANGRIP_DIE_WITH=str(os.getpid()))
        proc = subprocess.Popen([sys.executable, "-m", "cangrip", *argv], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    child = NodeProcess(name, proc)

    def pump(stream: IO[str], sink: list[str], keep: int | None) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))
            if keep is not None and len(sink) > keep:
                del sink[0]

    assert proc.stdout is not None and proc.stderr is not None
    threading.Thread(target=pump, args=(proc.stdout, child.stdout_lines, None), daemon=True).start()
    threading.Thread(target=pump, args=(proc.stderr, child.stderr_tail, 20), daemon=True).start()
    return child


def wait_ready(child: NodeProcess, deadline: float) -> None:
    """Wait (until the monotonic ``deadline``) for the node's READY line; NodeFailed if it dies first."""
    while time.monotonic() < deadline:
        if "READY" in child.stdout_lines:
            return
        if child.proc.poll() is not None:
            break
        time.sleep(0.02)
    last = child.stderr_tail[-1] if child.stderr_tail else "no output"
    state = f"exited with {child.proc.returncode}" if child.proc.poll() is not None else "not ready in time"
    raise NodeFailed(f"node {child.name} {state}: {last}")


def node_summary(child: NodeProcess) -> dict[str, Any]:
    """The node's last JSON line on stdout, or {"error": ...}."""
    for line in reversed(child.stdout_lines):
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                return dict(json.loads(line))
    tail = child.stderr_tail[-1] if child.stderr_tail else ""
    return {"error": f"no summary (exit {child.proc.returncode}) {tail}".strip()}


def stop_nodes(children: list[NodeProcess], timeout_s: float = 10.0) -> None:
    """SIGTERM every live node, then SIGKILL what is still running after ``timeout_s``."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for c in children:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait(5)


def fd_spec(spec: str) -> str:
    """A bus spec for CAN FD frames: socketcan gets ``fd=True`` (its raw socket then takes FD frames; vcan
    needs MTU 72); other interfaces are as given."""
    if spec.startswith("socketcan:") and "fd=" not in spec:
        return f"{spec},fd=True"
    return spec


def run_processes(scenario: Scenario, scenario_ref: str, out_dir: Path, *, bus_spec: str,
                  progress: bool = False, start: str | None = None,
                  deadline_s: float = 0.5, io_bus_spec: str | None = None) -> tuple[dict[str, Any], float]:
    """Run every node in its own process on ``bus_spec``; returns the node summaries and the wall time.

    ``start``: "fork" (default where os.fork exists) or "exec" (a fresh interpreter per node).
    ``io_bus_spec``: the split layout's plant I/O bus (the MCUs and the plant on both; logged to run-io.log).
    A scenario on the FD profile opens socketcan buses with ``fd=True`` (CAN FD frames, MTU 72).
    """
    del scenario_ref, progress  # the effective scenario is written out; progress is in-process only
    start = start or ("fork" if hasattr(os, "fork") else "exec")
    if start not in ("fork", "exec"):
        raise ValueError(f"run_processes start: expected 'fork' or 'exec', got {start!r}")
    if start == "fork":
        _preload()
    out_dir.mkdir(parents=True, exist_ok=True)
    sc_path = write_scenario(scenario, out_dir / "scenario.yaml")
    server = None
    if bus_spec == "remote" or bus_spec.startswith("remote:auto"):
        server = start_remote_server(0)
        bus_spec = server.spec
    fd = scenario.bus.protocol == "fd"
    if fd:
        bus_spec = fd_spec(bus_spec)
    split = scenario.bus.layout == "split"
    if split and io_bus_spec is None:
        raise ValueError("run_processes: a split-layout scenario needs io_bus_spec (the plant I/O bus)")
    io_spec = io_bus_spec if split else None
    io_server = None
    if io_spec is not None and (io_spec == "remote" or io_spec.startswith("remote:auto")):
        io_server = start_remote_server(0, "virtual:remote-io")  # a channel of its own
        io_spec = io_server.spec
    mcu_extra = (["--protocol", "fd"] if fd else []) + (["--io-bus", io_spec] if io_spec else [])
    plant_extra = ["--io-bus", io_spec] if io_spec else []
    children: list[NodeProcess] = []
    summaries: dict[str, Any] = {}
    stop_tap = threading.Event()
    frames = 0

    last_frame_at = [time.monotonic()]

    def record(out: IO[str], bus: Any = None, interface: str = "vcan0") -> None:
        nonlocal frames
        writer = CandumpWriter(out, interface=interface)
        while True:
            # once stopped, drain what the socket still holds (a tap behind a loaded CPU must not lose the
            # last frames), then end on the first quiet read
            msg = (bus or tap).recv(0.05 if not stop_tap.is_set() else TAP_DRAIN_QUIET_S)
            if msg is not None:
                writer.write(msg)
                frames += 1
                last_frame_at[0] = time.monotonic()
            elif stop_tap.is_set():
                break
        writer.flush()

    t0 = time.perf_counter()
    io_file = open(out_dir / "run-io.log", "w", encoding="ascii") if io_spec else None  # noqa: SIM115
    io_tap: Any = None
    io_recorder: threading.Thread | None = None
    with open(out_dir / "run.log", "w", encoding="ascii") as log_file:
        recorder = threading.Thread(target=record, args=(log_file,), name="cangrip-tap")
        tap: Any = None
        try:
            if io_spec and io_file is not None:
                io_tap = make_bus(io_spec)
                io_recorder = threading.Thread(target=record, args=(io_file, io_tap, "vcan1"),
                                               name="cangrip-io-tap")
                io_recorder.start()
            deadline = time.monotonic() + READY_TIMEOUT_S
            # the tap listens first, so the log has the MCUs' boot-up frames; forked children inherit its
            # socket but never read it
            tap = make_bus(bus_spec)
            recorder.start()
            children.append(spawn_node("host", ["host", "--bus", bus_spec, "--scenario", str(sc_path)], start))
            wait_ready(children[-1], deadline)
            for i in range(1, scenario.fingers.count + 1):
                children.append(spawn_node(f"finger{i}", ["mcu", "--finger", str(i), "--bus", bus_spec,
                                                                   "--rate", repr(scenario.control_rate_hz),
                                                                   *mcu_extra], start))
            for c in children[1:]:
                wait_ready(c, deadline)
            plant = spawn_node("plant", ["plant", "--bus", bus_spec, "--scenario", str(sc_path),
                                         "--deadline", str(deadline_s), *plant_extra], start)
            children.append(plant)
            wait_ready(plant, deadline)
            t0 = time.perf_counter()
            while plant.proc.poll() is None:
                dead = [c for c in children if c is not plant and c.proc.poll() is not None]
                if dead:
                    raise NodeFailed(f"node {dead[0].name} died with exit {dead[0].proc.returncode}: "
                                     + (dead[0].stderr_tail[-1] if dead[0].stderr_tail else "no output"))
                time.sleep(0.05)
            wall = time.perf_counter() - t0
            # the nodes' answers to the plant's last SYNC may still be on their way (a slow or loaded CPU):
            # wait until the bus has been quiet for a while before stopping anyone (no SYNC, no traffic)
            quiet_until = time.monotonic() + TAP_SETTLE_MAX_S
            while time.monotonic() < quiet_until and time.monotonic() - last_frame_at[0] < TAP_SETTLE_QUIET_S:
                time.sleep(0.05)
        except NodeFailed as exc:
            wall = time.perf_counter() - t0
            summaries["error"] = str(exc)
        finally:
            stop_nodes(children)
            stop_tap.set()
            if recorder.is_alive():
                recorder.join(5)
            if io_recorder is not None and io_recorder.is_alive():
                io_recorder.join(5)
            if tap is not None:
                tap.shutdown()
            if io_tap is not None:
                io_tap.shutdown()
            if io_file is not None:
                io_file.close()
            if server is not None:
                server.stop()
            if io_server is not None:
                io_server.stop()
    for c in children:
        summaries[c.name] = node_summary(c)
    return summaries, wall
