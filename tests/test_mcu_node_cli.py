"""`cangrip mcu` as its own OS process on a python-can-remote bus (127.0.0.1): READY, boot-up, lockstep tick, JSON."""

from __future__ import annotations

import subprocess
import sys

from proc_helpers import ROOT, last_json, play_one_mcu_tick, reaped, start, stop

from cangrip.dbc.remote import start_remote_server
from cangrip.dbc.transport import make_bus


def test_cli_ready_boot_frame_tick_and_json_summary(vchannel: str) -> None:
    with start_remote_server(0, f"virtual:{vchannel}") as srv:
        client = make_bus(srv.spec)
        try:
            # one lockstep tick as the plant plays it: SYNC(0), Encoders -> Status (host tick), torque
            with reaped(start("--finger", "2", "--bus", srv.spec, module="cangrip.firmware_py.node_cli")) as proc:
                play_one_mcu_tick(proc, client, 2)
                out, err = stop(proc)
            assert proc.returncode == 0, err
            summary = last_json(out)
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
