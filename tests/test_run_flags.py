"""`cangrip run` refuses a bad flag or output folder in one line, exit 2, before anything runs or is written."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_helpers import reaped, start, stop

from cangrip.hil_sim import cli

BAD_FLAGS = [
    (["--duration", "nan"], "--duration nan: expected a finite number (allowed 0.01 to 3600.0)"),
    (["--duration", "-1"], "--duration -1.0: out of range (allowed 0.01 to 3600.0)"),
    (["--duration", "0"], "--duration 0.0: out of range"),
    (["--seed", "-5"], "--seed -5: out of range (allowed 0 to 4294967295)"),
    (["--seed", str(2**40)], "out of range"),
    (["--deadline", "0"], "--deadline 0.0: expected a number of seconds in (0, 3600]"),
    (["--deadline", "inf"], "--deadline inf"),
    (["--processes"], "--processes --bus virtual: a virtual bus does not cross processes"),
    (["--processes", "--bus", "virtual:x"], "a virtual bus does not cross processes"),
    (["--bus", "pigeon:x"], "unknown kind 'pigeon'"),
]


@pytest.mark.parametrize(("flags", "needle"), BAD_FLAGS, ids=[" ".join(f) for f, _ in BAD_FLAGS])
def test_a_bad_flag_is_one_line_exit_2_and_the_previous_output_is_kept(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], needle: str) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.log").write_text("(0.000000) vcan0 001#00000000\n")  # a previous run's log
    assert cli.main(["run", "--out", str(out), "--no-progress", "--no-plot", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cangrip run: ") and needle in err[0], err
    assert sorted(p.name for p in out.iterdir()) == ["run.log"]
    assert (out / "run.log").read_text() == "(0.000000) vcan0 001#00000000\n"


def test_an_output_folder_that_cannot_be_one_is_found_before_the_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for out, needle in ((a_file, "is a file"), (a_file / "below", f"is under {a_file}, which is not a folder"),
                        (Path("/proc/cangrip-out"), "cannot write there")):
        assert cli.main(["run", "--out", str(out), "--no-progress", "--no-plot"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert a_file.read_text() == "x"


def test_a_plan_out_of_the_fingers_reach_is_refused_before_the_run(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A 1 m line (the fingers reach 0.12 m) ran into a RELEASE with exit 0; now it is refused, naming when."""
    sc = tmp_path / "far.yaml"
    sc.write_text("trajectory: {kind: line, delta: [1.0, 0, 0], start_s: 0.5, end_s: 2}\n")
    assert cli.main(["run", str(sc), "--out", str(tmp_path / "out"), "--no-progress", "--no-plot"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trajectory: at t = " in err[0] and "is out of reach: finger 1: tip target" in err[0]
    assert not (tmp_path / "out" / "run.log").exists()


def test_yaml_nested_beyond_the_parser_is_a_schema_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "deep.yaml"
    sc.write_text("[" * 5000 + "]" * 5000)
    assert cli.main(["run", str(sc), "--out", str(tmp_path / "out"), "--no-progress", "--no-plot"]) == 2
    assert capsys.readouterr().err.strip() == f"cangrip run: {sc}:?: <yaml>: nested too deep"


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_an_interrupted_run_keeps_its_log_and_says_so_and_the_folder_is_its_own(tmp_path: Path, sig: str) -> None:
    """A signal half-way: run.log holds what ran, report.json says complete: false and why, the exit status is
    the conventional one; meanwhile a second run into the same folder is refused, and nothing is mixed."""
    out = tmp_path / "out"
    args = ["run", "--duration", "600", "--out", str(out), "--no-progress", "--no-plot"]
    with reaped(start(*args)) as proc:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # until the run has written a few hundred frames
            logs = list(out.glob(".partial-*/run.log"))
            if logs and logs[0].stat().st_size > 50_000:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("the run wrote nothing within 120 s")
        second = subprocess.run([sys.executable, "-m", "cangrip", *args], capture_output=True, text=True, timeout=120)
        assert second.returncode == 2 and second.stderr.count("\n") == 1
        assert f"--out {out}: another cangrip run (pid {proc.pid}) is writing there" in second.stderr
        _, err = stop(proc, getattr(signal, sig))
    assert proc.returncode == (143 if sig == "SIGTERM" else 130), err
    assert f"interrupted by {sig} at " in err and "complete: false" in err
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is False and report["interrupted_by"] == sig
    lines = (out / "run.log").read_text().splitlines()
    assert len(lines) > 100 and all(line.startswith("(") for line in lines)  # no half-written last line
    assert report["ticks"] > 0 and 0 < report["duration_s"] < 600
    assert (out / "scenario.yaml").exists() and not list(out.glob(".partial-*"))


@pytest.mark.parametrize(("bus", "hint"), [("socketcan:nosuchcan0", "sudo modprobe vcan"),
                                           ("remote:ws://127.0.0.1:1", "no python-can-remote server there")])
def test_a_bus_that_cannot_be_opened_is_one_line_with_a_hint_before_any_node_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], bus: str, hint: str) -> None:
    assert cli.main(["run", "--processes", "--bus", bus, "--out", str(tmp_path / "out"), "--no-progress",
                     "--no-plot"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"cangrip run: --bus {bus}: cannot open it") and hint in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("sig", "status"), [("SIGTERM", 143), ("SIGINT", 130)])
def test_any_command_a_signal_stops_says_so_in_one_line(sig: str, status: int) -> None:
    """A command that has no interruption of its own (here ``decode -`` waiting on its input) still ends with
    one line naming the signal and the conventional status, never a traceback or a silent exit."""
    with reaped(start("decode", "-", stdin=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})) as proc:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write("(0.000000) vcan0 001#00000000\n")
        proc.stdin.flush()
        assert select.select([proc.stdout], [], [], 60)[0], "decode printed nothing within 60 s"
        assert "SYNC" in proc.stdout.readline()  # decoding, and waiting for the next line
        _, err = stop(proc, getattr(signal, sig), timeout_s=60)
    assert proc.returncode == status
    assert err.strip().splitlines() == [f"cangrip decode: interrupted by {sig}"]
