"""python-can's socketcan interface on a real vcan: frames cross the kernel intact, filters, two buses."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import can
import pytest

from cangrip.hil_sim.vcan import all_registrations_on, count_receivers, receivers_on, vcan_skip_reason

pytestmark = pytest.mark.vcan

RX_TIMEOUT_S = 10.0  # s to wait for a frame that must arrive (generous: software emulation is slow)

OpenBus = Callable[..., can.BusABC]

# (arbitration id, extended?, data): edges of the id spaces and of the payload length
CLASSIC_FRAMES = [
    (0x000, False, b""),
    (0x123, False, bytes.fromhex("DEADBEEF")),
    (0x7FF, False, bytes(range(8))),
    (0x00000123, True, b"\x01"),
    (0x1FFFFFFF, True, b"\xff" * 8),
]


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RX_TIMEOUT_S)
    assert msg is not None, f"no frame on {bus.channel_info} within {RX_TIMEOUT_S} s"
    return msg


def test_frames_sent_on_one_socket_arrive_exactly_on_another(vcan0: str, open_bus: OpenBus) -> None:
    tx, rx = open_bus(vcan0), open_bus(vcan0)
    for arb_id, ext, data in CLASSIC_FRAMES:
        tx.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=data, check=True))
    got = [_recv(rx) for _ in CLASSIC_FRAMES]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc) for m in got] == [
        (arb_id, ext, data, len(data)) for arb_id, ext, data in CLASSIC_FRAMES
    ]
    assert all(m.channel == vcan0 and not m.is_remote_frame and not m.is_error_frame for m in got)
    # kernel receive timestamps are wall-clock seconds and never go backwards
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps) and stamps[0] > 1e9


def test_remote_frame_keeps_its_dlc(vcan0: str, open_bus: OpenBus) -> None:
    tx, rx = open_bus(vcan0), open_bus(vcan0)
    tx.send(can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=4, check=True))
    msg = _recv(rx)
    assert (msg.arbitration_id, msg.is_remote_frame, msg.dlc) == (0x321, True, 4)


def test_sender_does_not_hear_itself_unless_asked(vcan0: str, open_bus: OpenBus) -> None:
    quiet = open_bus(vcan0)
    echo = open_bus(vcan0, receive_own_messages=True)
    quiet.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"q"))
    echo.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=b"e"))
    # quiet hears only echo's frame; echo hears quiet's frame and its own
    assert [_recv(quiet).arbitration_id] == [0x20]
    assert quiet.recv(timeout=0.3) is None
    assert sorted(_recv(echo).arbitration_id for _ in range(2)) == [0x10, 0x20]


def test_kernel_filter_passes_only_matching_ids(vcan0: str, open_bus: OpenBus) -> None:
    tx = open_bus(vcan0)
    rx = open_bus(vcan0, can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    ids = [0x0FF, 0x100, 0x105, 0x10F, 0x110, 0x200]
    for i in ids:
        tx.send(can.Message(arbitration_id=i, is_extended_id=False, data=b""))
    tx.send(can.Message(arbitration_id=0x105, is_extended_id=True, data=b""))  # extended: filtered out
    expected = [i for i in ids if i & 0x7F0 == 0x100]
    assert [_recv(rx).arbitration_id for _ in expected] == expected == [0x100, 0x105, 0x10F]
    assert rx.recv(timeout=0.3) is None


def test_vcan0_and_vcan1_are_separate_buses(vcan0: str, vcan1: str, open_bus: OpenBus) -> None:
    tx0, rx0 = open_bus(vcan0), open_bus(vcan0)
    tx1, rx1 = open_bus(vcan1), open_bus(vcan1)
    tx0.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x00"))
    tx1.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\x01"))
    m0, m1 = _recv(rx0), _recv(rx1)
    assert (m0.arbitration_id, m0.channel) == (0x100, vcan0)
    assert (m1.arbitration_id, m1.channel) == (0x101, vcan1)
    assert rx0.recv(timeout=0.3) is None and rx1.recv(timeout=0.3) is None


def test_can_fd_frame_crosses_with_flags(vcan0: str, open_bus: OpenBus) -> None:
    mtu = int(Path("/sys/class/net", vcan0, "mtu").read_text())
    if mtu != 72:
        pytest.skip(f"{vcan0} has MTU {mtu}, not 72: no CAN FD (ip link set {vcan0} mtu 72)")
    tx, rx = open_bus(vcan0, fd=True), open_bus(vcan0, fd=True)
    data = bytes(range(64))
    short = bytes(range(12))
    tx.send(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True, bitrate_switch=True,
                        data=data))
    tx.send(can.Message(arbitration_id=0x55, is_extended_id=False, is_fd=True, data=short))
    got = [_recv(rx), _recv(rx)]
    assert [(m.arbitration_id, m.is_fd, m.bitrate_switch, bytes(m.data), m.dlc) for m in got] == [
        (0x1ABCDE, True, True, data, 64),
        (0x55, True, False, short, 12),
    ]


def test_missing_interface_reason_agrees_with_python_can(vcan0: str) -> None:
    # vcan0 exists (the fixture says so): the helper reports it usable, and python-can can open it
    assert vcan_skip_reason(vcan0) is None
    reason = vcan_skip_reason("nosuchcan7")
    assert reason is not None and "nosuchcan7" in reason and "no such interface" in reason
    # python-can 4.6 lets the kernel's ENODEV through as OSError; a later one may wrap it in a CanError
    with pytest.raises((OSError, can.CanError)):
        can.Bus(interface="socketcan", channel="nosuchcan7")


def test_receiver_count_follows_open_sockets(vcan0: str, open_bus: OpenBus) -> None:
    before = receivers_on(vcan0)
    buses = [open_bus(vcan0) for _ in range(3)]
    assert receivers_on(vcan0) == before + 3
    buses[0].shutdown()
    assert receivers_on(vcan0) == before + 2
    text = Path("/proc/net/can/rcvlist_all").read_text()
    assert count_receivers(text, vcan0) == before + 2
    assert count_receivers(text, "vcan9") == 0


def test_all_registrations_count_filtered_and_unfiltered_sockets(vcan0: str, open_bus: OpenBus) -> None:
    before_all, before_unfiltered = all_registrations_on(vcan0), receivers_on(vcan0)
    plain = open_bus(vcan0)
    filters = [{"can_id": 0x100, "can_mask": 0x7FF}, {"can_id": 0x200, "can_mask": 0x7FF}]
    filtered = open_bus(vcan0, can_filters=filters)
    # the filtered socket is not an unfiltered receiver, but each of its two filters is a registration
    assert receivers_on(vcan0) == before_unfiltered + 1
    grown = all_registrations_on(vcan0) - before_all
    plain.shutdown()
    filtered.shutdown()
    assert all_registrations_on(vcan0) == before_all
    # af_can.c: plain = one rx_all entry (id 0, mask 0) + one rx_err entry (python-can asks for error
    # frames); filtered = one rx_fil entry per filter (a mask without the EFF bit) + one rx_err entry
    assert grown == 5
