"""Real SocketCAN (vcan) helpers: is there kernel CAN, does vcanN exist, wait for a process to bind to it.

``run-tests.sh`` beside this file brings vcan0/vcan1 up (natively, or in a virtme-ng VM when the host kernel
has no CAN) and runs ``pytest -m vcan tests/vcan``. These functions let tests and the launcher say *why*
SocketCAN is not usable here (``vcan_skip_reason``) and wait until another process (candump, an MCU node)
has bound its CAN socket before sending to it (``wait_for_receivers``), instead of sleeping and hoping.
"""

from __future__ import annotations

import errno
import re
import shutil
import socket
import time
from collections.abc import Iterable
from pathlib import Path

__all__ = [
    "CAN_UTILS",
    "PROC_CAN",
    "RCVLIST_ALL",
    "all_registrations_on",
    "count_receivers",
    "interface_exists",
    "missing_tools",
    "receivers_on",
    "socketcan_supported",
    "vcan_skip_reason",
    "wait_for_receivers",
]

#: can-utils programs the vcan tests drive as independent third-party clients.
CAN_UTILS: tuple[str, ...] = ("candump", "cansend", "canplayer", "cangen")

#: The kernel's CAN proc folder (exists once the can module is loaded).
PROC_CAN = Path("/proc/net/can")

#: The kernel's list of CAN_RAW receivers that take every id (a raw socket with no filter, e.g. candump).
#: It exists once the can-raw module is loaded (after the first CAN socket is opened).
RCVLIST_ALL = PROC_CAN / "rcvlist_all"

_IFACE_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")


def _check_iface(name: str) -> str:
    if not isinstance(name, str) or not _IFACE_RE.match(name):
        raise ValueError(f"hil_sim.vcan: bad interface name {name!r} (1-15 of A-Z a-z 0-9 _ . -)")
    return name


def socketcan_supported() -> tuple[bool, str]:
    """Whether this kernel can open a CAN_RAW socket; (False, one-line reason) if not."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            return False, "the kernel has no SocketCAN (AF_CAN: address family not supported)"
        return False, f"cannot open a CAN_RAW socket: {exc}"
    sock.close()
    return True, ""


def interface_exists(name: str) -> bool:
    """Whether the network interface ``name`` (e.g. ``vcan0``) exists on this machine."""
    return Path("/sys/class/net", _check_iface(name)).exists()


def _is_up(name: str) -> bool:
    try:
        flags = int(Path("/sys/class/net", name, "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)  # IFF_UP


def vcan_skip_reason(name: str = "vcan0") -> str | None:
    """None if ``name`` is a usable SocketCAN interface (kernel CAN, exists, up); else a one-line reason."""
    ok, why = socketcan_supported()
    if not ok:
        return f"{name}: {why}; run hil_sim/vcan/run-tests.sh (it boots a VM with CAN)"
    if not interface_exists(name):
        return (
            f"{name}: no such interface; bring it up with "
            f"'ip link add dev {name} type vcan && ip link set up {name}' or run hil_sim/vcan/run-tests.sh"
        )
    if not _is_up(name):
        return f"{name}: interface exists but is down ('ip link set up {name}')"
    return None


def missing_tools(tools: Iterable[str] = CAN_UTILS) -> list[str]:
    """The programs of ``tools`` that are not on PATH (install Debian's ``can-utils`` for the defaults)."""
    return [t for t in tools if shutil.which(t) is None]


def count_receivers(rcvlist_text: str, name: str) -> int:
    """Receivers registered on interface ``name`` in the text of a ``/proc/net/can/rcvlist_*`` file.

    Each receiver is one line whose first field is the device name; headers and ``(vcan0: no entry)``
    lines do not count.
    """
    _check_iface(name)
    return sum(1 for line in rcvlist_text.splitlines() if line.split()[:1] == [name])


def receivers_on(name: str, rcvlist: Path = RCVLIST_ALL) -> int:
    """How many unfiltered CAN_RAW sockets are bound to ``name`` now (0 if the CAN proc files are absent)."""
    try:
        text = rcvlist.read_text()
    except FileNotFoundError:
        return 0
    return count_receivers(text, name)


def all_registrations_on(name: str, proc_can: Path = PROC_CAN) -> int:
    """Every receive registration on ``name`` in all ``rcvlist_*`` lists (filtered, error, unfiltered).

    One socket can hold several (python-can's bus: one in ``rcvlist_all`` or per filter, one in
    ``rcvlist_err``), so only compare counts: a count that grew over a test means a socket was left open.
    """
    total = 0
    for path in sorted(proc_can.glob("rcvlist_*")):
        try:
            total += count_receivers(path.read_text(), name)
        except FileNotFoundError:
            continue
    return total


def wait_for_receivers(name: str, at_least: int, timeout_s: float = 20.0, poll_s: float = 0.01) -> bool:
    """Wait until at least ``at_least`` unfiltered receivers are bound to ``name``; False after ``timeout_s``.

    Use it to know that a process just started (``candump``, a node) has bound its socket: count with
    ``receivers_on`` first, start the process, then wait for that count + 1. Blocking (not for async code).
    """
    if at_least < 0 or not timeout_s >= 0 or not poll_s > 0:
        raise ValueError(
            f"wait_for_receivers: bad arguments at_least={at_least} timeout_s={timeout_s} poll_s={poll_s}"
        )
    deadline = time.monotonic() + timeout_s
    while True:
        if receivers_on(name) >= at_least:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
