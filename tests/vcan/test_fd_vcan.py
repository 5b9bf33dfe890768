"""CAN FD and the split layout on real SocketCAN: the FD profile's frames (bit-rate switching, up to 64
bytes) across vcan0 at MTU 72 and in the real candump's ``##`` lines, cantools' decode of that log, and
`cangrip run --processes` of an FD scenario on vcan0 and of a split scenario on vcan0 + vcan1."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, parse_line, read_log
from cangrip.dbc.codec import FD_DBC, SPLIT_IO_BUS, Packer, load_profile
from cangrip.hil_sim import cli
from cangrip.hil_sim.vcan import receivers_on, wait_for_receivers

pytestmark = pytest.mark.vcan

FD = load_profile("fd")
CLASSIC = dbc.load_protocol()
RX_TIMEOUT_S = 10.0
OpenBus = Callable[..., can.BusABC]


def _fd_frames() -> list[can.Message]:
    """One frame of every FD size the profile uses: a finger's sensors, torques, command, report."""
    pk = Packer(FD)
    outs: list[tuple[str, dict[str, float | None]]] = [("TipForce", {"Fx": 1.25, "Fy": -0.5}),
            ("Encoders", {"Q1": 0.1, "Q2": 0.2, "Q3": None, "Transducer1": 1, "Transducer2": 0, "Transducer3": 0}),
            ("ActuatorTorque", {"T1": 0.01, "T2": -0.02, "T3": 0.03}),
            ("TipTarget", {"X": 0.012, "Y": 0.034, "Phi": None}), ("ForceSetpoint", {"Fx": 0.5, "Fy": 1.5}),
            ("Status", {"State": 2, "IkStatus": 0, "Faults": 0, "Limits": 0, "MovedPattern": 7,
                        "BlockedMask": 0, "TargetSeq": 3, "Distance": 0.0001}),
            ("JointAngles", {"Theta1": 0.1, "Theta2": 0.2, "Theta3": 0.3}),
            ("JointMeasured", {"Q1": 0.1, "Q2": None, "Q3": 0.3}),
            ("Elbows", {"M1X": 0.01, "M1Y": 0.02, "M2X": 0.03, "M2Y": 0.04}), ("TipReport", {"X": 0.05, "Y": 0.06}),
            ("NodeCommand", {"Command": 1})]
    return [m for _, m in pk.frames(outs, finger=3)]


def test_fd_frames_cross_vcan0_and_candump_logs_them_as_fd(vcan0: str, open_bus: OpenBus, tmp_path: Path,
                                                           can_utils: None) -> None:
    tx, rx = open_bus(vcan0, fd=True), open_bus(vcan0, fd=True)
    frames = _fd_frames()
    assert {len(m.data) for m in frames} >= {8, 12, 16, 24, 32}
    before = receivers_on(vcan0)
    proc = subprocess.Popen(["candump", "-L", "-n", str(len(frames)), vcan0], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    if not wait_for_receivers(vcan0, before + 1, timeout_s=20.0):
        proc.kill()
        proc.communicate()
        pytest.fail(f"candump never bound to {vcan0}")
    for m in frames:
        tx.send(m)
    got = []
    for _ in frames:
        msg = rx.recv(timeout=RX_TIMEOUT_S)
        assert msg is not None, f"no frame on {vcan0} within {RX_TIMEOUT_S} s"
        got.append(msg)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    for sent, received in zip(frames, got, strict=True):
        assert received.is_fd and received.bitrate_switch
        assert (received.arbitration_id, bytes(received.data)) == (sent.arbitration_id, bytes(sent.data))
        assert isinstance(FD.decode(received), dbc.Accepted)
    lines = out.splitlines()
    # candump -L: '##', then the flags digit: BRS (1), and on newer kernels CANFD_FDF (4) too: "##5"
    flags = [int(line.split("##", 1)[1][0], 16) for line in lines]
    assert len(lines) == len(frames) and all(f & 0x1 and not f & 0x2 for f in flags), lines
    log = tmp_path / "candump.log"
    log.write_text(out)
    read = [i for i in read_log(log) if isinstance(i, LogFrame)]
    assert [(r.msg.arbitration_id, bytes(r.msg.data), r.msg.bitrate_switch) for r in read] == \
        [(m.arbitration_id, bytes(m.data), True) for m in frames]
    assert all(parse_line(line)[1].is_fd for line in lines)
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(FD_DBC)],
                             input=out, capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(decoded) == len(frames) and all(" :: " in d and "Unknown" not in d for d in decoded)
    assert any("Report_F3(" in d for d in decoded) and any("Sensors_F3(" in d for d in decoded)


FD_SCENARIO = """\
name: fd-vcan
description: 2 fingers on CAN FD at 500 Hz, 0.4 s
duration_s: 0.4
control_rate_hz: 500
bus: {protocol: fd}
fingers: {count: 2}
trajectory: {kind: line, delta: [0.002, 0.0, 0.0], start_s: 0.1, end_s: 0.35}
"""


def test_an_fd_run_in_processes_on_vcan0(vcan0: str, tmp_path: Path) -> None:
    sc = tmp_path / "fd.yaml"
    sc.write_text(FD_SCENARIO)
    out = tmp_path / "out"
    assert cli.main(["run", str(sc), "--processes", "--bus", f"socketcan:{vcan0}", "--deadline", "5",
                     "--out", str(out), "--no-progress", "--no-plot"]) == 0
    items = list(read_log(out / "run.log"))
    frames = [i.msg for i in items if isinstance(i, LogFrame)]
    assert frames and len(frames) == len(items)
    assert all(m.is_fd and m.bitrate_switch for m in frames)
    assert all(isinstance(FD.decode(m), dbc.Accepted) for m in frames)
    names = {FD.by_id(m.arbitration_id).base for m in frames}  # type: ignore[union-attr]
    assert {"Sensors", "Command", "Report", "ActuatorTorque", "SYNC"} <= names


def test_a_split_run_in_processes_on_vcan0_and_vcan1(vcan0: str, vcan1: str, tmp_path: Path) -> None:
    sc = tmp_path / "split.yaml"
    sc.write_text(FD_SCENARIO.replace("{protocol: fd}", "{layout: split}").replace("500", "250"))
    out = tmp_path / "out"
    assert cli.main(["run", str(sc), "--processes", "--bus", f"socketcan:{vcan0}", "--io-bus",
                     f"socketcan:{vcan1}", "--deadline", "5", "--out", str(out), "--no-progress",
                     "--no-plot"]) == 0
    ctl = [i.msg for i in read_log(out / "run.log") if isinstance(i, LogFrame)]
    io = [i.msg for i in read_log(out / "run-io.log") if isinstance(i, LogFrame)]
    io_names = {CLASSIC.by_id(m.arbitration_id).base for m in io}  # type: ignore[union-attr]
    ctl_names = {CLASSIC.by_id(m.arbitration_id).base for m in ctl}  # type: ignore[union-attr]
    assert io_names == SPLIT_IO_BUS
    assert not ctl_names & (SPLIT_IO_BUS - {"SYNC"}) and {"TipTarget", "Status", "TipForce"} <= ctl_names
    assert sum(1 for m in io if m.arbitration_id == 0x001) == 100
