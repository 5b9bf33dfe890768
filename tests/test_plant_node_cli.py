"""`cangrip plant` as its own process: READY, the JSON summary, SIGTERM, bad arguments."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from cangrip.hil_sim import plant_cli

RUNNER = ("import argparse, sys; from hil_sim import plant_cli as m; p = argparse.ArgumentParser(); "
          "m.configure(p); sys.exit(m.main(p.parse_args(sys.argv[1:])))")
ROOT = Path(__file__).resolve().parents[1]


def plant(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", RUNNER, *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_runs_alone_counts_every_missing_frame_and_prints_ready_then_json(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    sc = tmp_path / "short.yaml"
    sc.write_text("name: short\nduration_s: 0.04\n")
    p = plant("--bus", "virtual:cli-alone", "--scenario", str(sc), "--deadline", "0.005", "--no-host",
              "--truth", str(truth))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    lines = out.splitlines()
    assert lines[0] == "READY" and len(lines) == 2
    s = json.loads(lines[1])
    # 10 ticks with no MCU on the bus: every ActuatorTorque missing; 3 deadlines, then the MCUs are silent
    assert s["ticks"] == 10 and s["missing_torque"] == [10, 10, 10] and s["deadline_waits"] == 3
    assert [x["node"] for x in s["silent"]] == ["finger1", "finger2", "finger3"]
    assert s["frames_sent"] == {"SYNC": 10, "TipForce": 30, "Encoders": 30, "ObjectPose": 2}
    recs = [json.loads(x) for x in truth.read_text().splitlines()]
    assert [r["tick"] for r in recs] == [0, 5]
    assert len(recs[0]["q_rad"]) == 3 and recs[0]["contact"] == [True, True, True]


def test_sigterm_ends_the_run_with_a_summary() -> None:
    p = plant("--bus", "virtual:cli-term", "--duration", "600", "--deadline", "0.002", "--no-host")
    assert p.stdout is not None
    assert p.stdout.readline().strip() == "READY"
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped"] is True and s["ticks"] < 600 * 250 and s["frames_sent"]["SYNC"] == s["ticks"] + 1


def test_bad_scenario_and_bad_bus_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    plant_cli.configure(parser)
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration_s: -1\n")
    assert plant_cli.main(parser.parse_args(["--bus", "virtual:cli-bad", "--scenario", str(bad)])) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "scenario" in err and "duration_s" in err
    assert plant_cli.main(parser.parse_args(["--bus", "nosuch:thing"])) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--bus" in err and "nosuch" in err


async def _drive_remote_plant(srv_spec: str, scenario_file: Path, seed: int) -> list[tuple[int, bytes]]:
    """The plant in its own process on a python-can-remote bus; the driver here plays the MCUs and host."""
    from test_plant_node import DELTA_NM, Driver, holding

    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.scenario import load_scenario

    drv = Driver(holding(load_scenario(scenario_file)) + DELTA_NM)
    bus = make_bus(srv_spec)
    task = asyncio.create_task(drv.serve(bus))
    try:
        p = await asyncio.create_subprocess_exec(
            sys.executable, "-c", RUNNER, "--bus", srv_spec, "--scenario", str(scenario_file), "--seed", str(seed),
            cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        out, err = await asyncio.wait_for(p.communicate(), timeout=120)
        assert p.returncode == 0, err.decode()
        s = json.loads(out.decode().splitlines()[-1])
        assert s["missing_torque"] == [0, 0, 0] and s["deadline_waits"] == 0 and s["rejected"] == {}
        await asyncio.sleep(0.2)  # the last frames cross the server
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        bus.shutdown()
    return drv.frames


async def test_lockstep_across_processes_is_bit_identical_to_one_process(tmp_path: Path, vchannel: str) -> None:
    from test_plant_node import DELTA_NM, Driver, holding, run_node

    from cangrip.dbc.remote import start_remote_server
    from cangrip.hil_sim.scenario import load_scenario

    sc_file = tmp_path / "short.yaml"
    sc_file.write_text("name: short\nduration_s: 0.06\nseed: 3\n")
    with start_remote_server(0, f"virtual:{vchannel}-srv") as srv:
        across = await _drive_remote_plant(srv.spec, sc_file, 3)
    sc = load_scenario(sc_file)
    here = Driver(holding(sc) + DELTA_NM)
    await run_node(vchannel, sc, here)
    # the plant process over python-can-remote (TCP) sent byte for byte what the in-process plant sent
    assert len(across) == 15 * 7 + 3
    assert across == here.frames
