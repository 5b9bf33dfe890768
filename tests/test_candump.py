"""Tests of dbc/candump.py: byte-exact candump -L text, round trips, can-utils' examples, bad lines, taps."""

from __future__ import annotations

import asyncio
import io
import time
from pathlib import Path

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cangrip.dbc.asyncbus import AsyncBus, record
from cangrip.dbc.candump import CandumpWriter, LogError, LogFrame, format_line, parse_line, read_log
from cangrip.dbc.transport import make_bus

pytestmark = pytest.mark.usefixtures("no_leaks")

T0 = 1436509052.249713  # the timestamp of can-utils' own log examples


def msg(arb: int, data: bytes = b"", ts: float = T0, **kw: object) -> can.Message:
    return can.Message(timestamp=ts, arbitration_id=arb, data=data, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------- writing


@pytest.mark.parametrize(
    ("message", "line"),
    [
        (msg(0x123, bytes.fromhex("DEADBEEF"), is_extended_id=False),
         "(1436509052.249713) vcan0 123#DEADBEEF"),
        (msg(0x5D7, b"", is_extended_id=False), "(1436509052.249713) vcan0 5D7#"),
        (msg(0x1F334455, bytes.fromhex("1122334455667788"), is_extended_id=True),
         "(1436509052.249713) vcan0 1F334455#1122334455667788"),
        (msg(0x00000123, b"\x00", is_extended_id=True), "(1436509052.249713) vcan0 00000123#00"),
        (msg(0x0C4, is_extended_id=False, is_remote_frame=True), "(1436509052.249713) vcan0 0C4#R"),
        (msg(0x0C4, is_extended_id=False, is_remote_frame=True, dlc=5), "(1436509052.249713) vcan0 0C4#R5"),
        (msg(0x123, bytes.fromhex("11223344"), is_extended_id=False, is_fd=True, bitrate_switch=True),
         "(1436509052.249713) vcan0 123##111223344"),
        (msg(0x123, b"", is_extended_id=False, is_fd=True), "(1436509052.249713) vcan0 123##0"),
        (msg(0x0A, bytes(8), is_error_frame=True, is_extended_id=True, dlc=8),
         "(1436509052.249713) vcan0 2000000A#0000000000000000"),
        (msg(0x7FF, b"\xab", ts=0.5, is_extended_id=False), "(0000000000.500000) vcan0 7FF#AB"),
        (msg(0x001, b"", ts=12.0000004, is_extended_id=False), "(0000000012.000000) vcan0 001#"),
        (msg(0x001, b"", ts=12.9999996, is_extended_id=False), "(0000000013.000000) vcan0 001#"),
    ],
)
def test_line_is_byte_exact_candump_L(message: can.Message, line: str) -> None:
    assert format_line(message) == line


def test_written_file_is_exactly_candump_text(tmp_path: Path) -> None:
    path = tmp_path / "x.log"
    with CandumpWriter(path, interface="can1") as w:
        w.write(msg(0x123, bytes.fromhex("DEADBEEF"), is_extended_id=False))
        w.write(msg(0x12345678, b"", ts=T0 + 1, is_extended_id=True, is_remote_frame=True))
    assert path.read_bytes() == (
        b"(1436509052.249713) can1 123#DEADBEEF\n(1436509053.249713) can1 12345678#R\n"
    )


def test_bad_frames_are_refused_by_format_and_counted_by_the_listener(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="negative"):
        format_line(msg(1, ts=-1.0))
    with pytest.raises(ValueError, match="interface"):
        format_line(msg(1), interface="has blank")
    with CandumpWriter(tmp_path / "y.log") as w:
        w.on_message_received(msg(1, ts=-1.0))
        w.on_message_received(msg(2, is_extended_id=False))
    assert (w.skipped, w.written) == (1, 1)


# ---------------------------------------------------------------------------------------- reading


CAN_UTILS_FRAMES = {
    # frame strings documented by can-utils (cansend usage / lib.h), as candump -L writes them
    "123#DEADBEEF": dict(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF")),
    "5AA#": dict(arbitration_id=0x5AA, is_extended_id=False, data=b""),
    "1F334455#1122334455667788": dict(arbitration_id=0x1F334455, is_extended_id=True,
                                      data=bytes.fromhex("1122334455667788")),
    "1F334455#1122334455667788_B": dict(arbitration_id=0x1F334455, is_extended_id=True,
                                        data=bytes.fromhex("1122334455667788")),
    "123#R": dict(arbitration_id=0x123, is_remote_frame=True, dlc=0),
    "00000123#R3": dict(arbitration_id=0x123, is_extended_id=True, is_remote_frame=True, dlc=3),
    "333#R8_E": dict(arbitration_id=0x333, is_remote_frame=True, dlc=8),
    "123##1": dict(arbitration_id=0x123, is_fd=True, bitrate_switch=True, data=b""),
    "213##311": dict(arbitration_id=0x213, is_fd=True, bitrate_switch=True, error_state_indicator=True,
                     data=b"\x11"),
    "20000080#0000000000000000": dict(is_error_frame=True, arbitration_id=0x80, data=bytes(8)),
}


@pytest.mark.parametrize("frame_text", list(CAN_UTILS_FRAMES))
def test_can_utils_documented_frames_are_read(frame_text: str) -> None:
    iface, m = parse_line(f"(1436509052.249713) vcan0 {frame_text}\n")
    assert iface == "vcan0" and m.timestamp == pytest.approx(T0, abs=1e-7)
    for attr, want in CAN_UTILS_FRAMES[frame_text].items():
        got = bytes(m.data) if attr == "data" else getattr(m, attr)
        assert got == want, attr


def test_padded_interface_names_and_python_can_direction_suffix_are_read() -> None:
    # candump pads names to the longest ("%*s") when it logs several interfaces; python-can adds R/T
    assert parse_line("(0000000001.000000)  can1 123#00")[0] == "can1"
    assert parse_line("(0000000001.000000) vcan0 123#00 T")[1].is_rx is False


BAD_LINES = [
    ("garbage", "not '("),
    ("(123.45) vcan0 123#00", "not '("),
    ("(\u0661\u0662.000000) vcan0 123#00", "not '("),  # Arabic-Indic digits are not candump's
    ("(1.000000) vcan0 1234#00", "3 (standard) or 8 (extended)"),
    ("(1.000000) vcan0 123#ABC", "odd number"),
    ("(1.000000) vcan0 123#GG", "not hex"),
    ("(1.000000) vcan0 123#001122334455667788", "at most 8"),
    ("(1.000000) vcan0 800#00", "above 7FF"),
    ("(1.000000) vcan0 123#R9", "remote frame DLC"),
    ("(1.000000) vcan0 123##", "flags digit"),
    ("(1.000000) vcan0 123##1001122334455667788AA", "not a valid FD length"),
    ("(1.000000) vcan0 C0000123#00", "flag bits"),
    ("(1.000000) vcan0 123#0011_9", "raw DLC"),
]


def test_reader_reports_each_bad_line_and_keeps_going(tmp_path: Path) -> None:
    lines = []
    for k, (bad, _) in enumerate(BAD_LINES):
        lines.append(f"({k:010d}.000000) vcan0 {k:03X}#{k:02X}")
        lines.append(bad)
    lines.append("")
    lines.append("(0000000099.000001) vcan0 7FF#FF")
    path = tmp_path / "mixed.log"
    path.write_text("\n".join(lines) + "\n")
    records = list(read_log(path))
    frames = [r for r in records if isinstance(r, LogFrame)]
    errors = [r for r in records if isinstance(r, LogError)]
    assert [f.line_no for f in frames] == [*range(1, 2 * len(BAD_LINES), 2), 2 * len(BAD_LINES) + 2]
    assert [f.msg.arbitration_id for f in frames[:-1]] == list(range(len(BAD_LINES)))
    assert [e.line_no for e in errors] == list(range(2, 2 * len(BAD_LINES) + 1, 2))
    for e, (bad, reason) in zip(errors, BAD_LINES, strict=True):
        assert e.line == bad and reason in e.reason, (bad, e.reason)


def test_unreadable_file_names_the_path(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.log"):
        list(read_log(tmp_path / "nope.log"))
    binary = tmp_path / "bin.log"
    binary.write_bytes(b"(0000000001.000000) vcan0 123#00\n\xff\xfe\n")
    with pytest.raises(UnicodeDecodeError, match=r"bin\.log"):
        list(read_log(binary))


# ---------------------------------------------------------------------------------------- round trips

frames_st = st.builds(
    lambda ext, arb, data, remote, dlc, us: can.Message(
        timestamp=us / 1e6, arbitration_id=arb if ext else arb & 0x7FF, is_extended_id=ext,
        is_remote_frame=remote, dlc=dlc if remote else len(data), data=None if remote else data),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.booleans(), st.integers(0, 8),
    st.integers(0, 4_102_444_800_000_000),  # up to year 2100, in microseconds
)


def _same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.dlc, bytes(a.data)) == (
        b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.dlc, bytes(b.data)) and round(
        a.timestamp * 1e6) == round(b.timestamp * 1e6)


@given(st.lists(frames_st, max_size=20))
def test_round_trip_and_python_can_reader_agrees(frames: list[can.Message]) -> None:
    buf = io.StringIO()
    w = CandumpWriter(buf, interface="vcan0")
    for f in frames:
        w.write(f)
    text = buf.getvalue()
    back = [r for r in read_log(io.StringIO(text))]
    assert all(isinstance(r, LogFrame) for r in back)
    assert all(_same(f, r.msg) for f, r in zip(frames, back, strict=True))  # type: ignore[union-attr]
    # an independent parser: python-can's own candump reader sees the same frames
    theirs = list(can.CanutilsLogReader(io.StringIO(text)))
    assert len(theirs) == len(frames)
    for f, t in zip(frames, theirs, strict=True):
        assert (t.arbitration_id, t.is_extended_id, t.is_remote_frame) == (
            f.arbitration_id, f.is_extended_id, f.is_remote_frame)
        if not f.is_remote_frame:
            assert bytes(t.data) == bytes(f.data)
        assert round(t.timestamp * 1e6) == round(f.timestamp * 1e6)
    # and every line we wrote is written back identically
    assert [format_line(r.msg) for r in back] == text.splitlines()  # type: ignore[union-attr]


def test_python_can_writer_output_is_read(tmp_path: Path) -> None:
    path = tmp_path / "pc.log"
    w = can.CanutilsLogWriter(path)
    sent = [msg(0x123, b"\x01\x02", is_extended_id=False),
            msg(0x1ABCDEF, b"", ts=T0 + 1, is_extended_id=True)]
    for m in sent:
        w.on_message_received(m)
    w.stop()
    got = [r for r in read_log(path)]
    assert all(isinstance(r, LogFrame) for r in got)
    assert [(r.msg.arbitration_id, bytes(r.msg.data)) for r in got] == [  # type: ignore[union-attr]
        (0x123, b"\x01\x02"), (0x1ABCDEF, b"")]


# ---------------------------------------------------------------------------------------- taps


def test_listener_with_notifier_records_a_bus(tmp_path: Path, vchannel: str) -> None:
    tx, rx = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    path = tmp_path / "tap.log"
    writer = CandumpWriter(path)
    notifier = can.Notifier(rx, [writer], timeout=0.01)
    try:
        for i in range(20):
            tx.send(can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False))
        for _ in range(500):
            if writer.written == 20:
                break
            time.sleep(0.002)
    finally:
        notifier.stop()
        writer.stop()
        tx.shutdown()
        rx.shutdown()
    frames = [r for r in read_log(path) if isinstance(r, LogFrame)]
    assert [(f.msg.arbitration_id, bytes(f.msg.data)) for f in frames] == [
        (0x300 + i, bytes([i])) for i in range(20)]


async def test_async_tap_records_every_frame_of_other_nodes(tmp_path: Path, vchannel: str) -> None:
    path = tmp_path / "async.log"
    writer = CandumpWriter(path)
    a = AsyncBus(make_bus(f"virtual:{vchannel}"))
    b = AsyncBus(make_bus(f"virtual:{vchannel}"))
    tap_bus = AsyncBus(make_bus(f"virtual:{vchannel}"))
    task = asyncio.create_task(record(tap_bus, writer))
    for i in range(10):
        await a.send(can.Message(arbitration_id=0x10, data=bytes([i]), is_extended_id=False))
        await b.send(can.Message(arbitration_id=0x20, data=bytes([i]), is_extended_id=False))
    for _ in range(100):
        if writer.written == 20:
            break
        await asyncio.sleep(0.001)
    await tap_bus.aclose()
    assert await task == 20
    writer.stop()
    await a.aclose()
    await b.aclose()
    frames = [r for r in read_log(path) if isinstance(r, LogFrame)]
    assert [(f.msg.arbitration_id, f.msg.data[0]) for f in frames] == [
        (arb, i) for i in range(10) for arb in (0x10, 0x20)]
    assert all(f.interface == "vcan0" for f in frames)


line_parts = st.sampled_from(["(", ")", "#", "##", "R", "_", " ", ".", "vcan0", "0", "7FF", "800", "123",
                              "12345678", "DEADBEEF", "G", "\t", "(1436509052.249713)", "\x00", "é"])


@given(st.lists(st.one_of(st.text(max_size=40), st.lists(line_parts, max_size=12).map("".join)), max_size=30))
def test_reader_never_raises_and_accounts_for_every_nonblank_line(lines: list[str]) -> None:
    flat = [part for line in lines for part in line.splitlines() or [""]]
    records = list(read_log(flat))
    assert [r.line_no for r in records] == [k for k, line in enumerate(flat, 1) if line.strip()]
    for r in records:
        if isinstance(r, LogFrame):  # whatever was accepted is written back as a valid line
            assert parse_line(format_line(r.msg, r.interface))[1].arbitration_id == r.msg.arbitration_id
