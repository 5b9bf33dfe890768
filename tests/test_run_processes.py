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
