"""`cangrip decode`: a log of valid frames, garbage frames and malformed lines; cantools' own CLI agrees."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from cangrip import dbc
from cangrip.hil_sim import cli

ROOT = Path(__file__).resolve().parents[1]
PROTO = dbc.load_protocol()
Capture = pytest.CaptureFixture[str]

VALID: list[tuple[str, int | None, dict[str, Any]]] = [
    ("SYNC", None, {"Tick": 41}),
    ("TipTarget", 1, {"X": 0.01, "Y": -0.02, "Phi": None}),
    ("ActuatorTorque", 2, {"T1": 0.125, "T2": -0.5, "T3": 0.0}),
    ("Status", 3, {"State": 2, "IkStatus": 3, "Faults": 5, "Limits": 1, "MovedPattern": 3, "BlockedMask": 4,
                   "TargetSeq": 7, "Distance": 0.00123}),
    ("Encoders", 1, {"Q1": 0.5, "Q2": None, "Q3": -1.25, "Transducer1": 1, "Transducer2": 0,
                     "Transducer3": 0}),
]
MALFORMED = ["hello world", "(1.000000) vcan0 12#00", "(abc) vcan0 123#00", "(1.000000) vcan0 123#0",
             "(1.000000) vcan0 ZZZ#00", "(1.000000) vcan0 123#R99", "(2.000000) vcan0", "\x00\x01binary\xff",
             "(3.000000) vcan0 025#00112233445566778899"]  # 10 bytes: not a classic frame


def _write_log(path: Path) -> tuple[list[can.Message], list[tuple[can.Message, str]]]:
    """A log written by python-can's own candump -L writer, plus garbage frames and malformed lines."""
    valid = [PROTO.encoder(base, finger).encode(values, timestamp=1.0 + i / 100)
             for i, (base, finger, values) in enumerate(VALID)]
    good = valid[1]
    bad_crc = bytearray(good.data)
    bad_crc[3] ^= 0x10
    garbage: list[tuple[can.Message, str]] = [
        (can.Message(timestamp=2.0, arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),
         "unknown_id"),
        (can.Message(timestamp=2.1, arbitration_id=good.arbitration_id, data=bytes(good.data[:5]),
                     is_extended_id=False), "wrong_length"),
        (can.Message(timestamp=2.2, arbitration_id=good.arbitration_id, data=bad_crc, is_extended_id=False),
         "e2e_crc"),
        (can.Message(timestamp=2.3, arbitration_id=good.arbitration_id, is_remote_frame=True,
                     is_extended_id=False), "remote_frame"),
        (can.Message(timestamp=2.4, is_error_frame=True), "error_frame"),
        (can.Message(timestamp=2.5, arbitration_id=good.arbitration_id, data=good.data, is_extended_id=True),
         "wrong_frame_type"),
    ]
    with can.io.CanutilsLogWriter(str(path)) as writer:
        for msg in valid:
            writer.on_message_received(msg)
        for msg, _ in garbage:
            writer.on_message_received(msg)
    lines = path.read_text().splitlines()
    # a short frame written by hand (can-utils format, no direction suffix), then the malformed lines
    lines.append(f"(3.000000) vcan0 {good.arbitration_id:03X}#{bytes(good.data[:7]).hex().upper()}")
    lines += MALFORMED
    path.write_text("\n".join(lines) + "\n", encoding="utf-8", errors="surrogateescape")
    return valid, [*garbage, (good, "wrong_length")]


def test_decode_names_every_frame_and_every_bad_line(tmp_path: Path, capsys: Capture) -> None:
    log = tmp_path / "run.log"
    valid, garbage = _write_log(log)
    assert cli.main(["decode", str(log)]) == 0
    out = capsys.readouterr().out.splitlines()
    n_valid, n_bad = len(valid), len(garbage)
    frame_lines, bad_lines = out[:n_valid + n_bad], out[n_valid + n_bad:-1]
    for line, (base, finger, _values) in zip(frame_lines[:n_valid], VALID, strict=True):
        name = base if finger is None else f"{base}_F{finger}"
        assert f" {name}" in line and "REJECTED" not in line
    assert "X=0.01000 m Y=-0.02000 m Phi=none" in frame_lines[1]
    assert "Faults=COMMAND_TIMEOUT|JOINT_BLOCKED" in frame_lines[3]
    for line, (_msg, reason) in zip(frame_lines[n_valid:], garbage, strict=True):
        assert f"REJECTED {reason}" in line, (line, reason)
    assert len(bad_lines) == len(MALFORMED)
    first_bad = n_valid + n_bad + 1
    for i, line in enumerate(bad_lines):
        assert line.startswith(f"line {first_bad + i}: MALFORMED LINE ("), line
    summary = out[-1]
    assert summary.startswith(f"-- {n_valid + n_bad} frames: {n_valid} accepted, {n_bad} rejected")
    assert f"; {len(MALFORMED)} malformed lines" in summary
    assert "wrong_length 2" in summary


def test_decode_json_values_within_half_an_lsb(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.log"
    valid, garbage = _write_log(log)
    assert cli.main(["decode", "--json", str(log)]) == 0
    objs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    accepted = [o for o in objs if "values" in o]
    assert len(accepted) == len(valid)
    for obj, (base, finger, values) in zip(accepted, VALID, strict=True):
        assert (obj["base"], obj["finger"]) == (base, finger)
        info = PROTO.info(base, finger)
        for sig in info.signals:
            want, got = values[sig.name], obj["values"][sig.name]
            if want is None:
                assert got is None
            else:
                assert abs(got - want) <= sig.resolution / 2 + 1e-12
    assert [o["rejected"] for o in objs if "rejected" in o] == [r for _, r in garbage]
    assert len([o for o in objs if "malformed" in o]) == len(MALFORMED)
    assert objs[-1]["summary"]["malformed_lines"] == len(MALFORMED)


def test_decode_sequence_mode_flags_a_replayed_frame(tmp_path: Path, capsys: Capture) -> None:
    enc = PROTO.encoder("ForceSetpoint", 2)
    first = enc.encode({"Fx": 1.0, "Fy": 2.0}, timestamp=1.0)
    second = enc.encode({"Fx": 1.0, "Fy": 2.0}, timestamp=1.02)
    log = tmp_path / "replay.log"
    with can.io.CanutilsLogWriter(str(log)) as writer:
        for msg in (first, second, first):
            writer.on_message_received(msg)
    assert cli.main(["decode", "--sequence", str(log)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "REJECTED" not in out[0] + out[1]
    assert "REJECTED e2e_wrong_sequence" in out[2]


def test_decode_unreadable_file_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.log"
    assert cli.main(["decode", str(missing)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0] and err[0].startswith("cangrip decode: cannot read")
    assert cli.main(["decode", str(tmp_path)]) == 1  # a directory
    assert str(tmp_path) in capsys.readouterr().err


def test_cantools_own_cli_decodes_a_project_log(tmp_path: Path) -> None:
    log = tmp_path / "valid.log"
    with can.io.CanutilsLogWriter(str(log)) as writer:
        for i, (base, finger, values) in enumerate(VALID):
            writer.on_message_received(PROTO.encoder(base, finger).encode(values, timestamp=1.0 + i))
    with open(log) as stdin:
        cmd = [sys.executable, "-m", "cantools", "decode", "--single-line", str(ROOT / "dbc" / "gripper.dbc")]
        proc = subprocess.run(cmd, stdin=stdin, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == len(VALID)
    assert "SYNC(Tick: 41 tick)" in lines[0]
    assert "TipTarget_F1(CRC: " in lines[1] and "X: 0.01 m, Y: -0.02 m, Phi: NoValue)" in lines[1]
    assert "ActuatorTorque_F2(" in lines[2] and "T1: 0.125 N*m, T2: -0.5 N*m, T3: 0.0 N*m" in lines[2]
    assert "State: operational, IkStatus: joint_limits" in lines[3]
    assert "Q1: 0.5 rad, Q2: NoValue, Q3: -1.25 rad, Transducer1: 1" in lines[4]


@pytest.mark.parametrize("text", ["", "date Sun Dec 20\nbase hex  timestamps absolute\n", "hello\nworld\n"])
def test_a_log_without_a_single_frame_is_an_error_not_zero_frames(tmp_path: Path, text: str,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """An empty log, a Vector .asc header without a frame, or text that is no log: exit 1, one line saying so."""
    log = tmp_path / "field.asc"
    log.write_text(text)
    assert cli.main(["decode", str(log)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"cangrip decode: {log}: no CAN frame in it")
    assert cli.main(["replay", str(log), "--bus", "virtual:nothing-to-replay", "--fast"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"cangrip replay: no CAN frame in {log}")
