"""`cangrip mcu` as its own OS process on a python-can-remote bus (127.0.0.1): READY, boot-up, lockstep tick, JSON."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from cangrip import dbc
from cangrip.dbc import Accepted, NodeState
from cangrip.dbc.remote import start_remote_server
from cangrip.dbc.transport import make_bus

ROOT = Path(__file__).resolve().parents[1]
PROTO = dbc.load_protocol()


def _recv_until(bus: can.BusABC, rx: dbc.Receiver, base: str, timeout_s: float = 60.0) -> Accepted:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.2)
        if msg is None:
            continue
        res = rx.receive(msg, now=0.0)
        if isinstance(res, Accepted) and res.base == base:
            return res
    raise AssertionError(f"no {base} within {timeout_s} s")


def test_cli_ready_boot_frame_tick_and_json_summary(vchannel: str) -> None:
    with start_remote_server(0, f"virtual:{vchannel}") as srv:
        client = make_bus(srv.spec)
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "cangrip.firmware_py.node_cli", "--finger", "2", "--bus", srv.spec],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )
            try:
                assert proc.stdout is not None
                assert proc.stdout.readline().strip() == "READY"
                rx = PROTO.receiver(PROTO.names(["Heartbeat", "ActuatorTorque", "Status"], [2]))
                boot = _recv_until(client, rx, "Heartbeat")
                assert NodeState(int(boot.values["State"] or 0)) == NodeState.BOOT
                # one lockstep tick as the plant plays it: SYNC(0), Encoders -> Status (host tick), torque
                client.send(PROTO.encoder("SYNC").encode({"Tick": 0}))
                client.send(PROTO.encoder("Encoders", 2).encode(
                    {"Q1": 0.1, "Q2": 0.2, "Q3": 0.3, "Transducer1": 0, "Transducer2": 0, "Transducer3": 0}))
                st = _recv_until(client, rx, "Status")
                assert NodeState(int(st.values["State"] or 0)) == NodeState.PREOP
                torque = _recv_until(client, rx, "ActuatorTorque")
                assert [torque.values[f"T{j}"] for j in (1, 2, 3)] == [0.0, 0.0, 0.0]
                proc.send_signal(signal.SIGTERM)
                out, err = proc.communicate(timeout=120)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.communicate()
            assert proc.returncode == 0, err
            summary = json.loads(out.strip().splitlines()[-1])
            assert summary["finger"] == 2 and summary["ticks"] == 1 and summary["state"] == "PREOP"
            assert summary["sent"]["Heartbeat"] == 2 and summary["sent"]["ActuatorTorque"] == 1
        finally:
            client.shutdown()


def test_cli_bad_bus_is_one_line_exit_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "cangrip.firmware_py.node_cli", "--finger", "1", "--bus", "remote:ws://10.0.0.1:1/"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--bus" in lines[0] and "loopback" in lines[0]
