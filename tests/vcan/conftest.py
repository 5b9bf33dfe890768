"""Fixtures for the real-SocketCAN tests: vcan0/vcan1 (skip with a reason when absent), buses, can-utils.

The pattern for every test in this folder (multi-process system tests included):

* mark the module ``pytestmark = pytest.mark.vcan`` (the default run deselects ``vcan``; run them with
  ``bash hil_sim/vcan/run-tests.sh``, which brings vcan0/vcan1 up natively or in a VM);
* ask for the ``vcan0`` (and ``vcan1``) fixture: it skips with a one-line reason when the interface cannot
  be used, so ``pytest -m vcan`` on a machine without vcan says why instead of erroring;
* open python-can buses through ``open_bus`` (shut down after the test, even on failure), or build them
  with ``dbc.transport.make_bus("socketcan:vcan0")`` and close them yourself;
* leave no socket behind: an autouse check fails a test after which vcan0/vcan1 have more kernel receive
  registrations than before (a bus not shut down, a node process still running);
* before sending to a process you started (``candump``, a node), wait until it has bound its socket:
  ``n = receivers_on(vcan0)``, start it, ``wait_for_receivers(vcan0, n + 1)`` (``hil_sim.vcan``).
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from cangrip.hil_sim.vcan import all_registrations_on, missing_tools, vcan_skip_reason

#: interfaces the leak check watches
WATCHED = ("vcan0", "vcan1")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Refuse a test in tests/vcan without the ``vcan`` mark (it would run, and skip, in the fast suite)."""
    unmarked = [
        item.nodeid
        for item in items
        if "tests/vcan/" in item.nodeid.replace("\\", "/") and item.get_closest_marker("vcan") is None
    ]
    if unmarked:
        raise pytest.UsageError(f"tests/vcan: tests without @pytest.mark.vcan: {', '.join(unmarked)}")


@pytest.fixture(autouse=True)
def no_socket_left_open() -> Iterator[None]:
    """Fail a test that leaves a CAN socket bound to vcan0/vcan1 (a bus not shut down, a process still up).

    Like python-can's own conftest, which fails a test that leaves a virtual channel open.
    """
    usable = [n for n in WATCHED if vcan_skip_reason(n) is None]
    before = {n: all_registrations_on(n) for n in usable}
    yield
    grown = {n: all_registrations_on(n) - c for n, c in before.items()}
    leaked = {n: d for n, d in grown.items() if d > 0}
    if leaked:
        pytest.fail(f"test left CAN sockets open (more kernel receive registrations than before): {leaked}")


def _interface(name: str) -> str:
    reason = vcan_skip_reason(name)
    if reason is not None:
        pytest.skip(reason)
    return name


@pytest.fixture
def vcan0() -> str:
    """The name of a usable SocketCAN interface ``vcan0`` (skips with the reason when there is none)."""
    return _interface("vcan0")


@pytest.fixture
def vcan1() -> str:
    """The name of a usable SocketCAN interface ``vcan1``, a second, separate bus."""
    return _interface("vcan1")


@pytest.fixture
def can_utils() -> None:
    """Skip unless candump, cansend, canplayer and cangen (Debian's can-utils) are on PATH."""
    missing = missing_tools()
    if missing:
        pytest.skip(f"can-utils missing: {', '.join(missing)} (apt-get install can-utils)")


@pytest.fixture
def open_bus() -> Iterator[Callable[..., can.BusABC]]:
    """Factory ``open_bus(channel, **kw)`` of python-can ``socketcan`` buses, shut down after the test."""
    buses: list[can.BusABC] = []

    def _open(channel: str, **kw: Any) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=channel, **kw)
        buses.append(bus)
        return bus

    yield _open
    for bus in buses:
        bus.shutdown()


def run_tool(*argv: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    """Run a can-utils program to completion; fail the test with its stderr if it exits non-zero."""
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        pytest.fail(f"{' '.join(argv)}: exit {proc.returncode}: {proc.stderr.strip()}")
    return proc


@pytest.fixture
def tool() -> Callable[..., subprocess.CompletedProcess[str]]:
    """``tool("cansend", "vcan0", "123#00")``: run a program, failing the test on a non-zero exit."""
    return run_tool
