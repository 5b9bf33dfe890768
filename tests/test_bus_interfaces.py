"""``--bus INTERFACE:CHANNEL[,KEY=VALUE...]`` for real, without hardware: the spec grammar, python-can's
configuration as the default, the ``cangrip`` entry point, and python-can's ``slcan`` and ``serial``
interfaces over a pseudo-terminal pair whose other end is an adapter emulated by the test.

The emulated adapter (:class:`PtyAdapter`) is the test's own: it speaks the wire protocol on the pty's
master side as the device would (slcan: the LAWICEL ASCII lines, ``O`` / ``C`` / ``Sn`` answered with CR,
a frame line acknowledged with ``z``; serial: python-can's binary ``0xAA`` ... ``0xBB`` records) and puts
the frames on a project channel (``virtual:CH``), and the channel's frames on the wire.
"""

from __future__ import annotations

import os
import select
import struct
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Literal

import can
import pytest
from proc_helpers import ROOT, last_json, play_one_mcu_tick, reaped, start, stop

from cangrip.dbc.transport import configured_spec, format_bus_spec, make_bus, parse_bus_spec
from cangrip.dbc.virtual import ChannelBus, open_channels
from cangrip.hil_sim import cli

pytest.importorskip("serial", reason="pyserial (the 'serial' extra) runs python-can's slcan and serial interfaces")

pytestmark = pytest.mark.usefixtures("no_leaks")

Wire = Literal["slcan", "serial"]

#: LAWICEL / CANUSB "Sn" bit-rate codes (the protocol's table, not python-can's)
LAWICEL_S = {10_000: "S0", 20_000: "S1", 50_000: "S2", 100_000: "S3", 125_000: "S4", 250_000: "S5",
             500_000: "S6", 800_000: "S7", 1_000_000: "S8"}


# ---------------------------------------------------------------------------------------------- the adapter


class PtyAdapter:
    """A CAN adapter on the master side of a pty: the slave's path is the device (``self.path``)."""

    def __init__(self, channel: str, wire: Wire) -> None:
        self.wire = wire
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing: the bytes as the client writes them
        self.path = os.ttyname(self.slave)
        self.bus = make_bus(f"virtual:{channel}")
        self.commands: list[str] = []  # slcan command lines other than frames, in order
        self.bad: list[bytes] = []  # input the adapter could not parse
        self.is_open = wire == "serial"  # an slcan adapter forwards frames only between O and C
        self._buf = bytearray()
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._from_wire, name="pty-adapter-rx", daemon=True),
                         threading.Thread(target=self._to_wire, name="pty-adapter-tx", daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def spec_channel(self) -> str:
        return self.path

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5.0)
        self.bus.shutdown()
        os.close(self.master)
        os.close(self.slave)

    def __enter__(self) -> PtyAdapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- wire -> channel

    def _from_wire(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self.master, 4096)
            except OSError:  # the slave side went away for a moment
                time.sleep(0.01)
                continue
            self._buf += chunk
            if self.wire == "slcan":
                self._slcan_lines()
            else:
                self._serial_records()

    def _slcan_lines(self) -> None:
        while (end := self._buf.find(b"\r")) >= 0:
            line = bytes(self._buf[:end]).decode("ascii", "replace")
            del self._buf[:end + 1]
            if not line:
                continue
            kind = line[0]
            if kind in "tTrR":
                ext, remote = kind in "TR", kind in "rR"
                n = 8 if ext else 3
                try:
                    arb, dlc = int(line[1:1 + n], 16), int(line[1 + n])
                    data = b"" if remote else bytes.fromhex(line[2 + n:2 + n + 2 * dlc])
                except ValueError:
                    self.bad.append(line.encode())
                    os.write(self.master, b"\a")
                    continue
                self.bus.send(can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=remote,
                                          dlc=dlc, data=None if remote else data))
                os.write(self.master, b"Z\r" if ext else b"z\r")
            else:
                self.commands.append(line)
                if line == "O":
                    self.is_open = True
                elif line == "C":
                    self.is_open = False
                os.write(self.master, b"\r")

    def _serial_records(self) -> None:
        while self._buf:
            if self._buf[0] != 0xAA:
                self.bad.append(bytes(self._buf[:1]))
                del self._buf[:1]
                continue
            if len(self._buf) < 10:
                return
            dlc = self._buf[5]
            size = 1 + 4 + 1 + 4 + dlc + 1
            if len(self._buf) < size:
                return
            rec = bytes(self._buf[:size])
            del self._buf[:size]
            (raw_id,) = struct.unpack("<I", rec[6:10])
            if rec[-1] != 0xBB:
                self.bad.append(rec)
                continue
            ext = bool(raw_id & 0x80000000)
            self.bus.send(can.Message(arbitration_id=raw_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                                      is_remote_frame=bool(raw_id & 0x40000000), dlc=dlc, data=rec[10:10 + dlc]))

    # ---- channel -> wire

    def _to_wire(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except can.CanOperationError:
                return
            if msg is None or not self.is_open:
                continue
            os.write(self.master, self._encode(msg))

    def _encode(self, msg: can.Message) -> bytes:
        if self.wire == "slcan":
            if msg.is_extended_id:
                head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc}"
            else:
                head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc}"
            body = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
            return (head + body + "\r").encode("ascii")
        raw_id = msg.arbitration_id | (0x80000000 if msg.is_extended_id else 0)
        raw_id |= 0x40000000 if msg.is_remote_frame else 0
        stamp = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF  # the adapter's own ms clock
        data = b"" if msg.is_remote_frame else bytes(msg.data)
        return b"\xaa" + struct.pack("<IB", stamp, msg.dlc) + struct.pack("<I", raw_id) + data + b"\xbb"


def client_spec(adapter: PtyAdapter, extra: str = "") -> str:
    """The ``--bus`` of a python-can client of the adapter (slcan: no 2 s settling sleep for a pty)."""
    if adapter.wire == "slcan":
        return f"slcan:{adapter.path},bitrate=500000,sleep_after_open=0{extra}"
    return f"serial:{adapter.path}{extra}"


def frames(wire: Wire) -> list[can.Message]:
    """Standard, extended, empty and remote frames. python-can's serial format writes a remote frame's DLC
    but no data bytes, and its reader then reads DLC bytes: only a remote frame of DLC 0 crosses it."""
    return [can.Message(arbitration_id=0x123, data=bytes([1, 2, 3]), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE01, data=bytes(range(8)), is_extended_id=True),
            can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x055, is_remote_frame=True, dlc=4 if wire == "slcan" else 0,
                        is_extended_id=False)]


def same(a: can.Message, b: can.Message) -> bool:
    return ((a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.dlc, bytes(a.data or b""))
            == (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.dlc, bytes(b.data or b"")))


def recv_n(bus: can.BusABC, n: int, timeout_s: float = 10.0) -> list[can.Message]:
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        m = bus.recv(timeout=0.1)
        if m is not None:
            got.append(m)
    return got


# ---------------------------------------------------------------------------------------------- the grammar


@pytest.mark.parametrize(("spec", "want"), [
    ("pcan:PCAN_USBBUS1,bitrate=500000", {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500000}),
    ("kvaser:0", {"interface": "kvaser", "channel": 0}),
    ("slcan:/dev/pts/3,bitrate=1000000", {"interface": "slcan", "channel": "/dev/pts/3", "bitrate": 1000000}),
    ("serial:/dev/pts/4", {"interface": "serial", "channel": "/dev/pts/4"}),
    ("vector:0,app_name=CANalyzer,fd=true,data_bitrate=2000000,sjw_abr=0.5",
     {"interface": "vector", "channel": 0, "app_name": "CANalyzer", "fd": True, "data_bitrate": 2000000,
      "sjw_abr": 0.5}),
    ("gs_usb", {"interface": "gs_usb"}),
    ("socketcan:vcan0", {"interface": "socketcan", "channel": "vcan0"}),
    ("virtual:ch,receive_own_messages=True", {"interface": "virtual", "channel": "ch", "receive_own_messages": True}),
    ("cangrip:ch", {"interface": "virtual", "channel": "ch", "receive_own_messages": False}),
])
def test_a_spec_is_the_interface_the_channel_and_typed_options(spec: str, want: dict) -> None:
    got = parse_bus_spec(spec)
    assert got == want and all(type(got[k]) is type(v) for k, v in want.items())
    assert parse_bus_spec(format_bus_spec(got)) == got


@pytest.mark.parametrize(("spec", "needle"), [
    ("pigeon:x", "known: virtual, remote"),
    ("udp_multicast:239.0.0.1", "multicast leaves this host"),
    ("pcan:PCAN_USBBUS1,bitrate", "'bitrate' is not KEY=VALUE"),
    ("pcan:PCAN_USBBUS1,bitrate=", "'bitrate=' is not KEY=VALUE"),
    ("pcan:PCAN_USBBUS1,channel=2", "'channel' is given by the spec's"),
    ("pcan:PCAN_USBBUS1,bitrate=1,bitrate=2", "'bitrate' given twice"),
    ("pcan:", "empty channel"),
    ("remote:ws://127.0.0.1:5000,x=1", "remote takes no"),
    ("9pcan:x", "expected INTERFACE[:CHANNEL]"),
])
def test_a_bad_spec_is_one_line_naming_it(spec: str, needle: str) -> None:
    with pytest.raises(ValueError) as info:
        make_bus(spec)
    text = str(info.value)
    assert repr(spec) in text and needle in text and "\n" not in text


def test_an_unknown_interface_lists_the_ones_python_can_knows() -> None:
    from can.interfaces import VALID_INTERFACES

    with pytest.raises(ValueError) as info:
        parse_bus_spec("pigeon:x")
    listed = str(info.value).rsplit("python-can's: ", 1)[1].split(", ")
    assert set(listed) == set(VALID_INTERFACES) - {"virtual", "remote", "cangrip", "udp_multicast"}


def test_a_value_the_interface_refuses_is_a_value_error_naming_the_spec(vchannel: str) -> None:
    with pytest.raises(ValueError, match=rf"^bus spec 'virtual:{vchannel},rx_queue_size=-1': .*rx_queue_size"):
        make_bus(f"virtual:{vchannel},rx_queue_size=-1")
    assert vchannel not in open_channels()


@pytest.fixture
def no_python_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> pytest.MonkeyPatch:
    """python-can's configuration emptied: no can.rc, no CAN_* variables, and its one config file ~/.canrc
    with HOME a fresh folder (not /etc/can.conf either)."""
    for var in [v for v in os.environ if v.startswith("CAN_")]:
        monkeypatch.delenv(var)
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/.canrc"])
    return monkeypatch


def test_no_spec_and_no_python_can_config_is_the_projects_virtual_channel(
        no_python_can_config: pytest.MonkeyPatch) -> None:
    assert parse_bus_spec(None) == {"interface": "virtual", "channel": "cangrip", "receive_own_messages": False}
    assert configured_spec() is None
    bus = make_bus(None)
    try:
        assert isinstance(bus, ChannelBus) and bus.channel_name == "cangrip"
    finally:
        bus.shutdown()


def test_no_spec_reads_python_cans_environment_and_config_file(
        no_python_can_config: pytest.MonkeyPatch, tmp_path: Path, vchannel: str) -> None:
    mp = no_python_can_config
    mp.setenv("CAN_INTERFACE", "slcan")
    mp.setenv("CAN_CHANNEL", "/dev/ttyACM0")
    mp.setenv("CAN_BITRATE", "250000")
    got = parse_bus_spec(None)
    assert (got["interface"], got["channel"], got["bitrate"]) == ("slcan", "/dev/ttyACM0", 250000)
    assert parse_bus_spec(configured_spec()) == {"interface": "slcan", "channel": "/dev/ttyACM0", "bitrate": 250000}
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
        mp.delenv(var)
    (tmp_path / ".canrc").write_text(f"[default]\ninterface = virtual\nchannel = {vchannel}\n")
    peer = make_bus(f"virtual:{vchannel}")
    bus = make_bus(None)  # python-can's "virtual" is the project's channel, as the spec virtual:CH
    try:
        assert isinstance(bus, ChannelBus) and bus.channel_name == vchannel
        bus.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
        got_msg = peer.recv(timeout=5.0)
        assert got_msg is not None and got_msg.arbitration_id == 0x42
    finally:
        bus.shutdown()
        peer.shutdown()
    (tmp_path / ".canrc").write_text("[default]\ninterface = pigeon\n")
    with pytest.raises(ValueError, match=r"python-can configuration.*pigeon.*known: virtual, remote"):
        parse_bus_spec(None)


def test_cli_without_bus_names_the_unknown_configured_interface_and_exits_2(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")} | {"CAN_INTERFACE": "pigeon",
                                                                             "HOME": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "cangrip", "mcu", "--finger", "1"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pigeon" in lines[0]
    assert lines[0].startswith("cangrip mcu: --bus: python-can configuration")


@pytest.mark.parametrize(("argv", "missing"), [
    (["console"], "--bus SPEC is required (or --rig, or a python-can configuration)"),
    (["replay", "no-such.log"], "--bus SPEC is needed (or --drive, or a python-can configuration)")])
def test_a_command_with_no_bus_of_its_own_needs_one_configured(
        no_python_can_config: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], argv: list[str],
        missing: str) -> None:
    """``console`` and ``replay`` without ``--bus`` take python-can's configuration, never the project's default
    channel (nobody would be on it): none configured, or one python-can does not know, is one line, exit 2."""
    assert cli.main(argv) == 2
    assert capsys.readouterr().err == f"cangrip {argv[0]}: {missing}\n"
    no_python_can_config.setenv("CAN_INTERFACE", "pigeon")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"cangrip {argv[0]}: --bus: python-can configuration") and "pigeon" in err
    assert err.count("\n") == 1


def test_the_cangrip_entry_point_opens_the_channel_through_can_bus(tmp_path: Path, vchannel: str) -> None:
    """python-can finds the interface through the ``can.interface`` entry point that pyproject.toml
    declares: here installed as a bare distribution on a fresh interpreter's path (what ``pip install``
    writes), and the bus from ``can.Bus(interface="cangrip")`` reaches a ``make_bus("virtual:...")`` peer."""
    import tomllib

    ep = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["can.interface"]
    dist = tmp_path / "cangrip_ep_probe-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: cangrip-ep-probe\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[can.interface]\n" + "".join(f"{k} = {v}\n" for k, v in ep.items()))
    code = ("import can, sys\n"
            "assert 'cangrip' in can.VALID_INTERFACES, sorted(can.VALID_INTERFACES)\n"
            f"with can.Bus(interface='cangrip', channel={vchannel!r}) as a, "
            f"can.Bus(interface='cangrip', channel={vchannel!r}) as b:\n"
            "    from cangrip.dbc.transport import make_bus\n"
            f"    c = make_bus('virtual:{vchannel}')\n"
            "    a.send(can.Message(arbitration_id=0x7, data=b'\\x05', is_extended_id=False))\n"
            "    got = [b.recv(5.0), c.recv(5.0)]\n"
            "    c.shutdown()\n"
            "    assert all(m is not None and bytes(m.data) == b'\\x05' for m in got), got\n"
            "    print(type(a).__module__ + '.' + type(a).__name__)\n")
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "cangrip.dbc.virtual.ChannelBus"


# ---------------------------------------------------------------------------------------------- slcan, serial


@pytest.mark.parametrize("wire", ["slcan", "serial"])
def test_frames_cross_a_python_can_serial_interface_both_ways(wire: Wire, vchannel: str) -> None:
    with PtyAdapter(vchannel, wire) as adapter:
        client = make_bus(client_spec(adapter))
        peer = make_bus(f"virtual:{vchannel}")
        try:
            for m in frames(wire):
                client.send(m)
            got = recv_n(peer, len(frames(wire)))
            assert len(got) == len(frames(wire)) and all(same(a, b) for a, b in zip(got, frames(wire), strict=True))
            for m in frames(wire):
                peer.send(m)
            back = recv_n(client, len(frames(wire)))
            assert len(back) == len(frames(wire)) and all(same(a, b) for a, b in zip(back, frames(wire), strict=True))
            assert adapter.bad == []
        finally:
            client.shutdown()
            peer.shutdown()
        if wire == "slcan":  # the LAWICEL set-up: the bit rate then open; close at shutdown
            deadline = time.monotonic() + 10.0
            while adapter.commands[-1:] != ["C"] and time.monotonic() < deadline:
                time.sleep(0.01)
            cmds = adapter.commands
            assert "O" in cmds[cmds.index(LAWICEL_S[500_000]) + 1:] and cmds[-1] == "C", cmds


@pytest.mark.parametrize("wire", ["slcan", "serial"])
def test_an_mcu_node_process_runs_a_lockstep_tick_over_the_interface(wire: Wire, vchannel: str) -> None:
    """``cangrip mcu --finger 2 --bus slcan:/dev/pts/N,...`` (or ``serial:``) in its own process; the test
    plays the plant on the project channel behind the emulated adapter: boot, one tick, the JSON summary."""
    with PtyAdapter(vchannel, wire) as adapter:
        plant = make_bus(f"virtual:{vchannel}")
        try:
            with reaped(start("mcu", "--finger", "2", "--bus", client_spec(adapter))) as proc:
                play_one_mcu_tick(proc, plant, 2)
                out, err = stop(proc)
            assert proc.returncode == 0, err
            summary = last_json(out)
            assert summary["finger"] == 2 and summary["ticks"] == 1 and summary["state"] == "PREOP"
            assert adapter.bad == []
        finally:
            plant.shutdown()


def test_a_missing_device_is_one_line_exit_1(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "cangrip", "mcu", "--finger", "1", "--bus",
                           f"slcan:{tmp_path / 'no-such-tty'},sleep_after_open=0"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and "cannot open" in lines[0] and "no-such-tty" in lines[0]
