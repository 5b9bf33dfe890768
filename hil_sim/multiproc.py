"""One OS process per node: the launcher behind ``cangrip run --processes --bus SPEC``.

Each node runs as ``python -m hil_sim.cli <node> --bus SPEC ...`` and prints ``READY`` once it listens,
then one JSON summary line when it ends. Start order: host, the MCUs, the plant (the plant's first SYNC
starts the clock). The launcher records every frame with its own bus tap. When the plant ends, the other
nodes get SIGTERM; a node that dies early is reported and the others are stopped. Nothing is left
running: every child is terminated, then killed, before this returns.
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

import yaml

from dbc.candump import CandumpWriter
from dbc.transport import make_bus, start_remote_server
from hil_sim.scenario import Scenario

READY_TIMEOUT_S = 120.0  # imports inside an emulated VM take tens of seconds


class NodeFailed(RuntimeError):
    """A node process died or never became ready; the message names it and its last stderr line."""


@dataclasses.dataclass
class _Child:
    name: str
    proc: subprocess.Popen[str]
    stdout_lines: list[str] = dataclasses.field(default_factory=list)
    stderr_tail: list[str] = dataclasses.field(default_factory=list)


def write_scenario(scenario: Scenario, path: Path) -> Path:
    """Write the effective scenario (overrides applied) as YAML, for the node processes."""

    def plain(obj: Any) -> Any:
        if isinstance(obj, tuple | list):
            return [plain(v) for v in obj]
        if isinstance(obj, dict):
            return {k: plain(v) for k, v in obj.items()}
        return obj

    path.write_text(yaml.safe_dump(plain(dataclasses.asdict(scenario)), sort_keys=False))
    return path


def _spawn(name: str, argv: list[str]) -> _Child:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "hil_sim.cli", *argv], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    child = _Child(name, proc)

    def pump(stream: IO[str], sink: list[str], keep: int | None) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))
            if keep is not None and len(sink) > keep:
                del sink[0]

    assert proc.stdout is not None and proc.stderr is not None
    threading.Thread(target=pump, args=(proc.stdout, child.stdout_lines, None), daemon=True).start()
    threading.Thread(target=pump, args=(proc.stderr, child.stderr_tail, 20), daemon=True).start()
    return child


def _wait_ready(child: _Child, deadline: float) -> None:
    while time.monotonic() < deadline:
        if "READY" in child.stdout_lines:
            return
        if child.proc.poll() is not None:
            break
        time.sleep(0.02)
    last = child.stderr_tail[-1] if child.stderr_tail else "no output"
    state = f"exited with {child.proc.returncode}" if child.proc.poll() is not None else "not ready in time"
    raise NodeFailed(f"node {child.name} {state}: {last}")


def _summary(child: _Child) -> dict[str, Any]:
    for line in reversed(child.stdout_lines):
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                return dict(json.loads(line))
    tail = child.stderr_tail[-1] if child.stderr_tail else ""
    return {"error": f"no summary (exit {child.proc.returncode}) {tail}".strip()}


def _stop_all(children: list[_Child], timeout_s: float = 10.0) -> None:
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


def run_processes(scenario: Scenario, scenario_ref: str, out_dir: Path, *, bus_spec: str,
                  progress: bool = False) -> tuple[dict[str, Any], float]:
    """Run every node in its own process on ``bus_spec``; returns the node summaries and the wall time."""
    del scenario_ref, progress  # the effective scenario is written out; progress is in-process only
    out_dir.mkdir(parents=True, exist_ok=True)
    sc_path = write_scenario(scenario, out_dir / "scenario.yaml")
    server = None
    if bus_spec == "remote" or bus_spec.startswith("remote:auto"):
        server = start_remote_server(0)
        bus_spec = server.spec
    children: list[_Child] = []
    summaries: dict[str, Any] = {}
    tap = make_bus(bus_spec)
    stop_tap = threading.Event()
    frames = 0

    def record(out: IO[str]) -> None:
        nonlocal frames
        writer = CandumpWriter(out, interface="vcan0")
        while not stop_tap.is_set():
            msg = tap.recv(0.05)
            if msg is not None:
                writer.write(msg)
                frames += 1
        writer.flush()

    t0 = time.perf_counter()
    with open(out_dir / "run.log", "w", encoding="ascii") as log_file:
        recorder = threading.Thread(target=record, args=(log_file,), name="cangrip-tap")
        recorder.start()
        try:
            deadline = time.monotonic() + READY_TIMEOUT_S
            children.append(_spawn("host", ["host", "--bus", bus_spec, "--scenario", str(sc_path)]))
            _wait_ready(children[-1], deadline)
            for i in range(1, scenario.fingers.count + 1):
                children.append(_spawn(f"finger{i}", ["mcu", "--finger", str(i), "--bus", bus_spec]))
            for c in children[1:]:
                _wait_ready(c, deadline)
            plant = _spawn("plant", ["plant", "--bus", bus_spec, "--scenario", str(sc_path)])
            children.append(plant)
            _wait_ready(plant, deadline)
            t0 = time.perf_counter()
            while plant.proc.poll() is None:
                dead = [c for c in children if c is not plant and c.proc.poll() is not None]
                if dead:
                    raise NodeFailed(f"node {dead[0].name} died with exit {dead[0].proc.returncode}: "
                                     + (dead[0].stderr_tail[-1] if dead[0].stderr_tail else "no output"))
                time.sleep(0.05)
            wall = time.perf_counter() - t0
            time.sleep(0.2)  # let the last frames reach the tap
        except NodeFailed as exc:
            wall = time.perf_counter() - t0
            summaries["error"] = str(exc)
        finally:
            _stop_all(children)
            stop_tap.set()
            recorder.join(5)
            tap.shutdown()
            if server is not None:
                server.stop()
    for c in children:
        summaries[c.name] = _summary(c)
    return summaries, wall
