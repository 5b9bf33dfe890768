"""What a first user met following the README and the tutorial: `cangrip decode run.log | head` said the log
could not be read ("Broken pipe"), and a failed `rig.expect` in a pytest test printed the event loop's frames
before the one line that matters."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def test_decode_into_a_pipe_closed_early_stops_quietly(tmp_path: Path) -> None:
    # far more output than a pipe buffers (64 KiB on Linux), so decode is still writing when the reader leaves
    log = tmp_path / "sync.log"
    log.write_text("".join(f"({i / 250:.6f}) vcan0 001#{i:08X}\n" for i in range(20000)))
    proc = subprocess.Popen([sys.executable, "-m", "cangrip", "decode", str(log)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=_env())
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()  # as `| head -1` does
    err = proc.stderr.read().decode()
    rc = proc.wait(timeout=120)
    assert first.startswith(b"line 1: 0.000000 vcan0 0x001 SYNC")
    assert err == ""  # not "cannot read sync.log: Broken pipe", nor Python's "Exception ignored ..."
    assert rc == 128 + signal.SIGPIPE  # what a command killed by SIGPIPE returns (cat, seq, ...)


def test_a_failed_expect_points_at_the_test_not_into_the_event_loop(tmp_path: Path) -> None:
    test = tmp_path / "test_wrong_finger.py"
    test.write_text(
        "import pytest\n\n\n"
        "@pytest.mark.cangrip_scenario('default', duration_s=1.5, faults=[])\n"
        "def test_wrong_finger(rig):\n"
        "    rig.run_for(1.0)\n"
        "    rig.send('FaultInject', Finger=2, Joint=1, Kind='seize')\n"
        "    rig.expect('Status_F3', BlockedMask='joint1', within_s=0.1)\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider",
                           str(test)],
                          cwd=tmp_path, capture_output=True, text=True, env=_env(), timeout=300, check=False)
    out = proc.stdout
    assert proc.returncode == 1, out
    assert "test_wrong_finger.py:8: AssertionError" in out  # the test's own line is where it failed
    assert "E       AssertionError: expected Status_F3 with BlockedMask='joint1' within 0.1 s" in out
    assert "base_events.py" not in out and "rig.py" not in out  # neither asyncio's nor the rig's frames
