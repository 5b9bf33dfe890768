"""The three node programs agree on their exit statuses: 2 for a bad bus spec, 1 for a bus that cannot be
opened (nothing listens on the loopback port), each with one line on stderr naming the program and --bus."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NODES = {"mcu": ["--finger", "1"], "host": [], "plant": []}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(node: str, bus: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cangrip", node, *NODES[node], "--bus", bus],
                          cwd=ROOT, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("node", sorted(NODES))
def test_bad_spec_exits_2_and_unopenable_bus_exits_1(node: str) -> None:
    for bus, status in (("bogus:x", 2), (f"remote:ws://127.0.0.1:{_free_port()}/", 1)):
        proc = _run(node, bus)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == status, (bus, proc.stderr)
        assert len(lines) == 1 and lines[0].startswith(f"cangrip {node}:") and "--bus" in lines[0], lines
        assert proc.stdout == "", proc.stdout  # never READY
