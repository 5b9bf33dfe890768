"""For tests that run a ``cangrip`` command as its own OS process (imported as ``from proc_helpers import ...``,
like ``oracles``): start it from the repository root, stop it with a signal, never leave it running, read
the JSON summary it prints last, and play the plant for one lockstep tick against an ``mcu`` node."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can

from cangrip import dbc
from cangrip.dbc import Accepted, NodeState

ROOT = Path(__file__).resolve().parents[1]


def start(*args: str, module: str = "cangrip", **popen: Any) -> subprocess.Popen[str]:
    """``python -m MODULE ARGS`` (default ``cangrip``) in the repository root, stdout and stderr piped, text;
    ``popen``: more :class:`subprocess.Popen` arguments (``stdin``, ``env``)."""
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **popen)


@contextmanager
def reaped(proc: subprocess.Popen[str]) -> Iterator[subprocess.Popen[str]]:
    """The process; killed and waited for on the way out if it still runs (a failed assert leaves no child)."""
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def stop(proc: subprocess.Popen[str], sig: signal.Signals = signal.SIGTERM,
         timeout_s: float = 120.0) -> tuple[str, str]:
    """Send ``sig`` and wait for the process to end: what it wrote to stdout and to stderr."""
    proc.send_signal(sig)
    return proc.communicate(timeout=timeout_s)


def wait_ready(proc: subprocess.Popen[str]) -> None:
    """Wait for the node's first line, which must be ``READY``."""
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "READY"


def last_json(out: str) -> Any:
    """The JSON object on the last line of ``out`` (a node's summary)."""
    return json.loads(out.strip().splitlines()[-1])


def recv_until(bus: can.BusABC, rx: dbc.Receiver, base: str, timeout_s: float = 60.0) -> Accepted:
    """The first frame ``rx`` accepts as message ``base`` on ``bus`` within ``timeout_s`` (others skipped)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.2)
        if msg is None:
            continue
        res = rx.receive(msg, now=0.0)
        if isinstance(res, Accepted) and res.base == base:
            return res
    raise AssertionError(f"no {base} within {timeout_s} s")


def play_one_mcu_tick(proc: subprocess.Popen[str], plant: can.BusABC, finger: int) -> None:
    """Play the plant on ``plant`` for one lockstep tick of an ``mcu --finger FINGER`` process: its READY,
    its boot-up Heartbeat (state BOOT); then SYNC(0) and the finger's Encoders, and its Status (PREOP, the
    host's tick) and its ActuatorTorque (zero: not configured)."""
    proto = dbc.load_protocol()
    wait_ready(proc)
    rx = proto.receiver(proto.names(["Heartbeat", "ActuatorTorque", "Status"], [finger]))
    boot = recv_until(plant, rx, "Heartbeat")
    assert NodeState(int(boot.values["State"] or 0)) == NodeState.BOOT
    plant.send(proto.encoder("SYNC").encode({"Tick": 0}))
    plant.send(proto.encoder("Encoders", finger).encode(
        {"Q1": 0.1, "Q2": 0.2, "Q3": 0.3, "Transducer1": 0, "Transducer2": 0, "Transducer3": 0}))
    st = recv_until(plant, rx, "Status")
    assert NodeState(int(st.values["State"] or 0)) == NodeState.PREOP
    torque = recv_until(plant, rx, "ActuatorTorque")
    assert [torque.values[f"T{j}"] for j in (1, 2, 3)] == [0.0, 0.0, 0.0]
