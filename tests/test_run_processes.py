"""`cangrip run --processes` over python-can-remote on 127.0.0.1: a process per node, same signals as one process."""

from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.hil_sim import cli

SCENARIO = """\
name: mp
duration_s: 1.2
seed: 3
trajectory: {kind: line, delta: [0.008, 0.0, 0.0], start_s: 0.2, end_s: 1.1}
faults:
  - {at_s: 0.6, kind: seize, finger: 1, joint: 3}
"""


def _signals(path: Path) -> dict[str, list[tuple[tuple[str, float | None], ...]]]:
    proto = dbc.load_protocol()
    out: dict[str, list[tuple[tuple[str, float | None], ...]]] = defaultdict(list)
    for item in read_log(path):
        assert isinstance(item, LogFrame), item
        res = proto.decode(item.msg)
        assert isinstance(res, dbc.Accepted), res
        out[res.name].append(tuple(sorted(res.values.items())))
    return out


def _our_children() -> list[str]:
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"cangrip" in cmd and any(a in cmd for a in (b"mcu", b"plant", b"host")) and int(pid) != os.getpid():
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid == os.getpid():
                found.append(pid)
    return found


@pytest.mark.slow
def test_processes_over_remote_match_in_process(tmp_path: Path) -> None:
    sc = tmp_path / "mp.yaml"
    sc.write_text(SCENARIO)
    assert cli.main(["run", str(sc), "--out", str(tmp_path / "one"), "--no-progress", "--no-plot"]) == 0
    assert cli.main(["run", str(sc), "--processes", "--bus", "remote", "--out", str(tmp_path / "many"),
                     "--no-progress", "--no-plot"]) == 0
    one, many = _signals(tmp_path / "one" / "run.log"), _signals(tmp_path / "many" / "run.log")
    assert set(one) == set(many)
    differing = [name for name in one if one[name] != many[name]]
    assert differing == [], f"signals differ between one process and several: {differing[:5]}"
    assert len(one["SYNC"]) == 300
    assert _our_children() == []
    # the figures come from the frames on the simulated clock, not from the order the log interleaves them
    import json

    r1, rn = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("one", "many"))
    for key in ("tip_rms_error_m", "target_rms_error_m", "target_max_error_m"):
        assert [f[key] for f in r1["fingers"]] == [f[key] for f in rn["fingers"]], key
    assert r1["object"]["pose_rms_error_m"] == rn["object"]["pose_rms_error_m"]


def test_node_processes_die_with_their_launcher_whatever_killed_it(tmp_path: Path) -> None:
    """SIGKILL to a `--processes` launcher: its node processes (forked, with PR_SET_PDEATHSIG) end within 2 s
    instead of living on re-parented to PID 1."""
    import signal
    import subprocess
    import sys
    import time

    sc = tmp_path / "long.yaml"
    sc.write_text(SCENARIO.replace("duration_s: 1.2", "duration_s: 600"))
    launcher = subprocess.Popen([sys.executable, "-m", "cangrip", "run", str(sc), "--processes", "--bus", "remote",
                                 "--out", str(tmp_path / "out"), "--no-progress", "--no-plot"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        nodes: list[int] = []
        while time.monotonic() < deadline and len(nodes) < 5:  # plant, 3 MCUs and the host
            time.sleep(0.2)
            nodes = _children_of(launcher.pid)
        assert len(nodes) >= 5, f"the launcher started {len(nodes)} node processes"
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(30)
        end = time.monotonic() + 2.0
        while time.monotonic() < end and any(_alive(p) for p in nodes):
            time.sleep(0.05)
        assert [p for p in nodes if _alive(p)] == [], "node processes outlived their launcher"
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(30)


def _children_of(pid: int) -> list[int]:
    out = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            if ppid == pid:
                out.append(int(p))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
