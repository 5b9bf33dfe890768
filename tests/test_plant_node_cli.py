"""`cangrip plant` as its own process: READY, the JSON summary, SIGTERM, bad arguments."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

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
    # 10 ticks with no MCU on the bus: every ActuatorTorque missing, every tick ended by the deadline
    assert s["ticks"] == 10 and s["missing_torque"] == [10, 10, 10] and s["deadline_waits"] == 10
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
    assert s["stopped"] is True and 0 < s["ticks"] < 600 * 250


def test_bad_scenario_and_bad_bus_are_one_line_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration_s: -1\n")
    p = plant("--bus", "virtual:cli-bad", "--scenario", str(bad))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and len(err.strip().splitlines()) == 1
    assert "scenario" in err and "duration_s" in err
    p = plant("--bus", "nosuch:thing")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and len(err.strip().splitlines()) == 1 and "--bus" in err
