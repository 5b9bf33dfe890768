"""can-utils (cansend, candump, canplayer, cangen) and python-can agree on frames and logs on a real vcan."""

from __future__ import annotations

import io
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from cangrip.hil_sim.vcan import receivers_on, wait_for_receivers

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("can_utils")]

RX_TIMEOUT_S = 10.0  # s to wait for a frame that must arrive (generous: software emulation is slow)
OpenBus = Callable[..., can.BusABC]
Tool = Callable[..., subprocess.CompletedProcess[str]]


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RX_TIMEOUT_S)
    assert msg is not None, f"no frame on {bus.channel_info} within {RX_TIMEOUT_S} s"
    return msg


def _key(m: can.Message) -> tuple[int, bool, bool, int, bytes]:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, bytes(m.data or b""))


# cansend's frame syntax (can-utils lib.c): 3 hex digits = 11-bit id, 8 hex digits = 29-bit id,
# "#R" = remote request; expected (id, extended, remote, dlc, data) written out by hand.
CANSEND_CASES = [
    ("123#DEADBEEF", (0x123, False, False, 4, bytes.fromhex("DEADBEEF"))),
    ("7FF#", (0x7FF, False, False, 0, b"")),
    ("000#0001020304050607", (0x000, False, False, 8, bytes(range(8)))),
    ("1ABCDEF0#0102", (0x1ABCDEF0, True, False, 2, b"\x01\x02")),
    ("00000123#11", (0x123, True, False, 1, b"\x11")),  # 8 digits: extended even if the value is small
    ("321#R", (0x321, False, True, 0, b"")),
    ("5A5#11.22.33", (0x5A5, False, False, 3, b"\x11\x22\x33")),  # '.' separators are allowed
]


def test_cansend_frames_arrive_exactly_in_python_can(vcan0: str, open_bus: OpenBus, tool: Tool) -> None:
    rx = open_bus(vcan0)
    for arg, _ in CANSEND_CASES:
        tool("cansend", vcan0, arg)
    got = [_key(_recv(rx)) for _ in CANSEND_CASES]
    assert got == [expected for _, expected in CANSEND_CASES]


# frames python-can sends, and the exact line candump -L must print for each (candump's log format:
# "(seconds.micros) iface ID#DATA", ids as 3 or 8 upper-case hex digits, data upper-case hex, R for remote)
CANDUMP_CASES = [
    (can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF")), "123#DEADBEEF"),
    (can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02"), "1ABCDEF0#0102"),
    (can.Message(arbitration_id=0x5, is_extended_id=True, data=b""), "00000005#"),
    (can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(0xF8, 0x100))),
     "7FF#F8F9FAFBFCFDFEFF"),
    (can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=0), "321#R"),
]


def _start_candump(channel: str, n: int, *extra: str) -> subprocess.Popen[str]:
    """Start ``candump -L -n n channel`` and return once it has bound its socket."""
    before = receivers_on(channel)
    proc = subprocess.Popen(
        ["candump", "-L", "-n", str(n), *extra, channel],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
    )
    if not wait_for_receivers(channel, before + 1, timeout_s=20.0):
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"candump never bound to {channel} (exit {proc.returncode}): {err.strip()}")
    return proc


def test_python_can_frames_appear_in_candump_and_parse_back(vcan0: str, open_bus: OpenBus) -> None:
    tx = open_bus(vcan0)
    proc = _start_candump(vcan0, len(CANDUMP_CASES))
    t_before = time.time()
    for msg, _ in CANDUMP_CASES:
        tx.send(msg)
    t_after = time.time()
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == len(CANDUMP_CASES), out
    # the text: "(<timestamp>) vcan0 <frame>" exactly
    for line, (_, frame_text) in zip(lines, CANDUMP_CASES, strict=True):
        stamp, iface, frame = line.split(" ")
        assert (iface, frame) == (vcan0, frame_text)
        seconds, micros = stamp.removeprefix("(").removesuffix(")").split(".")
        assert stamp == f"({seconds}.{micros})" and seconds.isdigit()
        assert micros.isdigit() and len(micros) == 6
    # and the same lines read back through python-can's candump-log reader give the frames that were sent
    parsed = list(can.CanutilsLogReader(io.StringIO(out)))
    assert [_key(m) for m in parsed] == [_key(m) for m, _ in CANDUMP_CASES]
    assert all(m.channel == vcan0 for m in parsed)
    stamps = [m.timestamp for m in parsed]
    assert stamps == sorted(stamps)
    assert t_before - 5.0 <= stamps[0] and stamps[-1] <= t_after + 5.0  # same clock, seconds since the epoch


def test_can_fd_frame_in_candump(vcan0: str, open_bus: OpenBus) -> None:
    mtu = int(Path("/sys/class/net", vcan0, "mtu").read_text())
    if mtu != 72:
        pytest.skip(f"{vcan0} has MTU {mtu}, not 72: no CAN FD")
    tx = open_bus(vcan0, fd=True)
    proc = _start_candump(vcan0, 1)
    data = bytes(range(12))
    tx.send(can.Message(arbitration_id=0x0AB, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        data=data))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    # CAN FD in candump -L: "ID##<flags: one hex digit><data>"; flags: 1 = BRS, 2 = ESI, and kernels since
    # 6.0 also set 4 = FDF (CAN FD frame) on every FD frame
    iface, frame = out.split()[1:]
    ident, flags, payload = frame[:3], int(frame[5], 16), frame[6:]
    assert (iface, ident, frame[3:5], payload) == (vcan0, "0AB", "##", data.hex().upper())
    assert flags & 0x1 and not flags & 0x2 and flags & ~0x7 == 0, f"flags {flags:#x}"
    (m,) = list(can.CanutilsLogReader(io.StringIO(out)))
    assert (m.arbitration_id, m.is_fd, m.bitrate_switch, bytes(m.data)) == (0x0AB, True, True, data)


# a candump log written by hand; canplayer maps the log's interface names with "log_if=real_if"
HAND_LOG = """\
(1700000000.000000) vcan0 123#DEADBEEF
(1700000000.001000) vcan0 1ABCDEF0#0102
(1700000000.001500) can9 555#AA
(1700000000.002000) vcan0 7FF#
(1700000000.003000) vcan0 321#R
"""
HAND_LOG_ON_VCAN0 = [
    (0x123, False, False, 4, bytes.fromhex("DEADBEEF")),
    (0x1ABCDEF0, True, False, 2, b"\x01\x02"),
    (0x7FF, False, False, 0, b""),
    (0x321, False, True, 0, b""),
]


def test_canplayer_replays_a_candump_log_into_python_can(
    vcan0: str, open_bus: OpenBus, tool: Tool, tmp_path: Path
) -> None:
    log = tmp_path / "hand.log"
    log.write_text(HAND_LOG)
    rx = open_bus(vcan0)
    tool("canplayer", "-I", str(log), f"{vcan0}=vcan0")
    got = [_key(_recv(rx)) for _ in HAND_LOG_ON_VCAN0]
    assert got == HAND_LOG_ON_VCAN0
    assert rx.recv(timeout=0.3) is None  # the can9 line has no assignment: canplayer skips it


def test_python_can_log_writer_output_replays_through_canplayer(
    vcan0: str, open_bus: OpenBus, tool: Tool, tmp_path: Path
) -> None:
    sent = [
        can.Message(timestamp=100.0 + i * 0.001, arbitration_id=0x200 + i, is_extended_id=i % 2 == 1,
                    data=bytes([i] * (i % 9)), channel=vcan0)
        for i in range(12)
    ]
    log = tmp_path / "python-can.log"
    with can.CanutilsLogWriter(log) as writer:
        for m in sent:
            writer.on_message_received(m)
    rx = open_bus(vcan0)
    tool("canplayer", "-I", str(log), f"{vcan0}={vcan0}")
    got = [_key(_recv(rx)) for _ in sent]
    assert got == [_key(m) for m in sent]


def test_cangen_incrementing_payload_arrives_complete_and_in_order(
    vcan0: str, open_bus: OpenBus, tool: Tool
) -> None:
    n = 50
    rx = open_bus(vcan0)
    # fixed id 0x42A, length 8, payload = frame index as a 64-bit little-endian counter (cangen -D i)
    tool("cangen", vcan0, "-n", str(n), "-g", "0", "-I", "42A", "-L", "8", "-D", "i")
    got = [_recv(rx) for _ in range(n)]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
        (0x42A, False, k.to_bytes(8, "little")) for k in range(n)
    ]
    assert rx.recv(timeout=0.3) is None
