"""dbc.candump (the project's candump -L writer and reader) against the real candump and canplayer on vcan0."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from cangrip.dbc.candump import CandumpWriter, LogError, LogFrame, format_line, parse_line, read_log
from cangrip.hil_sim.vcan import receivers_on, wait_for_receivers

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("can_utils")]

RX_TIMEOUT_S = 10.0  # s to wait for a frame that must arrive (generous: software emulation is slow)
OpenBus = Callable[..., can.BusABC]
Tool = Callable[..., subprocess.CompletedProcess[str]]

# classic frames of every shape candump prints differently (the project's DBC uses classic CAN)
FRAMES = [
    can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
    can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF")),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
    can.Message(arbitration_id=0x5, is_extended_id=True, data=b"\xa5"),
    can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\xff" * 8),
    can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=0),
    can.Message(arbitration_id=0x322, is_extended_id=False, is_remote_frame=True, dlc=5),
    can.Message(arbitration_id=0x10ABCDEF, is_extended_id=True, is_remote_frame=True, dlc=8),
]


def _key(m: can.Message) -> tuple[int, bool, bool, int, bytes]:
    # a remote frame carries no data (python-can's socketcan receive gives it dlc zero bytes: not data)
    data = b"" if m.is_remote_frame else bytes(m.data or b"")
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, data)


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RX_TIMEOUT_S)
    assert msg is not None, f"no frame on {bus.channel_info} within {RX_TIMEOUT_S} s"
    return msg


def _split(line: str) -> tuple[float, str]:
    """(timestamp s, the rest of the line after the timestamp) of a candump -L line."""
    stamp, rest = line.split(" ", 1)
    return float(stamp.strip("()")), rest


def _candump_alongside(channel: str, tx: can.BusABC, rx: can.BusABC, frames: list[can.Message]
                       ) -> tuple[list[str], list[can.Message]]:
    """Send frames; return candump -L's lines and python-can's received copies of the same frames."""
    before = receivers_on(channel)
    proc = subprocess.Popen(["candump", "-L", "-n", str(len(frames)), channel], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    if not wait_for_receivers(channel, before + 1, timeout_s=20.0):
        proc.kill()
        proc.communicate()
        pytest.fail(f"candump never bound to {channel}")
    for m in frames:
        tx.send(m)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return out.splitlines(), [_recv(rx) for _ in frames]


def test_format_line_writes_what_candump_writes(vcan0: str, open_bus: OpenBus) -> None:
    tx, rx = open_bus(vcan0), open_bus(vcan0)
    lines, copies = _candump_alongside(vcan0, tx, rx, FRAMES)
    assert len(lines) == len(FRAMES)
    for line, copy in zip(lines, copies, strict=True):
        ours = format_line(copy, vcan0)
        t_real, rest_real = _split(line)
        t_ours, rest_ours = _split(ours)
        assert rest_ours == rest_real  # interface and frame text byte for byte
        assert len(ours) == len(line)  # same zero-padded "(%010lu.%06lu)" width
        # both sockets saw the same kernel timestamp; candump prints it truncated to the microsecond,
        # python-can gives it as a float, so the printed values may differ by the last microsecond
        assert abs(t_ours - t_real) <= 1.5e-6


def test_parse_line_reads_real_candump_output_back_into_the_frames_sent(
    vcan0: str, open_bus: OpenBus, tmp_path: Path
) -> None:
    tx, rx = open_bus(vcan0), open_bus(vcan0)
    lines, _ = _candump_alongside(vcan0, tx, rx, FRAMES)
    log = tmp_path / "real.log"
    log.write_text("\n".join(lines) + "\n")
    entries = list(read_log(log))
    assert not [e for e in entries if isinstance(e, LogError)]
    frames = [e for e in entries if isinstance(e, LogFrame)]
    assert [(f.line_no, f.interface) for f in frames] == [(i + 1, vcan0) for i in range(len(FRAMES))]
    assert [_key(f.msg) for f in frames] == [_key(m) for m in FRAMES]


def test_parse_line_reads_a_real_can_fd_line(vcan0: str, open_bus: OpenBus) -> None:
    mtu = int(Path("/sys/class/net", vcan0, "mtu").read_text())
    if mtu != 72:
        pytest.skip(f"{vcan0} has MTU {mtu}, not 72: no CAN FD")
    fd = can.Message(arbitration_id=0x0AB, is_extended_id=False, is_fd=True, bitrate_switch=True,
                     data=bytes(range(12)))
    tx, rx = open_bus(vcan0, fd=True), open_bus(vcan0, fd=True)
    (line,), _ = _candump_alongside(vcan0, tx, rx, [fd])
    # kernels since 6.0 add CANFD_FDF (4) to the flags digit candump prints: the reader must not mind
    iface, msg = parse_line(line)
    assert (iface, msg.arbitration_id, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
            bytes(msg.data)) == (vcan0, 0x0AB, True, True, False, bytes(range(12)))


def test_candump_writer_log_replays_through_canplayer(
    vcan0: str, open_bus: OpenBus, tool: Tool, tmp_path: Path
) -> None:
    log = tmp_path / "ours.log"
    with CandumpWriter(log, interface=vcan0) as writer:
        for i, m in enumerate(FRAMES):
            writer.write(can.Message(timestamp=1_700_000_000.0 + i * 0.001, arbitration_id=m.arbitration_id,
                                     is_extended_id=m.is_extended_id, is_remote_frame=m.is_remote_frame,
                                     dlc=m.dlc, data=m.data))
    rx = open_bus(vcan0)
    tool("canplayer", "-I", str(log), f"{vcan0}={vcan0}")
    assert [_key(_recv(rx)) for _ in FRAMES] == [_key(m) for m in FRAMES]
    assert rx.recv(timeout=0.3) is None
