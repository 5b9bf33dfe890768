"""`cangrip run` with a key file: the run authenticates every host command (the MCUs' report.json counts the
Auth frames they verified and refuses nothing), the key never reaches the outputs, and a key file that cannot
be used is one line, exit 2, before anything runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cangrip.dbc.secoc import KeyStore
from cangrip.hil_sim import cli


def test_run_with_keys_authenticates_and_writes_no_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keys = KeyStore.generate(tmp_path / "keys.json", 3)
    sc = tmp_path / "sc.yaml"
    sc.write_text("name: secured\nduration_s: 0.6\nsecurity: {keys: keys.json}\n")  # relative to the scenario
    out = tmp_path / "out"
    assert cli.main(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot"]) == 0
    report = json.loads((out / "report.json").read_text())
    for f in (1, 2, 3):
        node = report["nodes"][f"finger{f}"]
        assert node["rejected"] == {}
        commands = sum(node["accepted"].get(b, 0)
                       for b in ("NodeCommand", "ConfigWrite", "TipTarget", "ForceSetpoint", "Obstacle"))
        assert commands > 0 and node["accepted"]["Auth"] == commands
    secrets = json.loads(keys.read_text()).values()
    for p in out.iterdir():
        text = p.read_text(errors="replace").lower()
        assert not any(k in text for k in secrets), p.name
    assert "keys.json" in (out / "scenario.yaml").read_text()  # the path of the key file, not a key
    # a closed-loop replay of the secured log: its fresh MCUs take the recorded commands on E2E alone (the recorded
    # Auth frames are of another epoch), and the new log is the recording, byte for byte
    again = tmp_path / "drive"
    assert cli.main(["replay", str(out / "run.log"), "--drive", "--out", str(again)]) == 0
    assert (again / "run.log").read_bytes() == (out / "run.log").read_bytes()


@pytest.mark.parametrize(("content", "flags", "needle"), [
    ('{"finger1": "00"}', [], "finger1: 1 bytes, an AES-128 key is 16"),
    (None, [], "cannot read key file"),
    ("{}", [], "a key file is a JSON object"),
])
def test_a_bad_key_file_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           content: str | None, flags: list[str], needle: str) -> None:
    path = tmp_path / "k.json"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out"
    assert cli.main(["run", "--keys", str(path), "--out", str(out), "--no-progress", "--no-plot", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and str(path) in err[0], err
    assert not out.exists()


def test_keys_with_processes_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keys = KeyStore.generate(tmp_path / "keys.json", 3)
    out = tmp_path / "out"
    assert cli.main(["run", "--keys", str(keys), "--processes", "--bus", "remote", "--out", str(out),
                     "--no-progress", "--no-plot"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "in-process only" in err[0], err


def test_fd_run_with_keys_authenticates_every_command_in_frame(tmp_path: Path) -> None:
    """A 3-finger CAN FD run with keys: every host command frame to a finger on the bus (the log is the truth)
    carries its own MAC and was verified by its MCU, none refused; no key in the outputs; and the bus carries
    exactly the frames, of the same lengths, that the same run without keys carries (the MAC travels in the
    frames' reserved fields: no companion frame, the same load)."""
    from cangrip.dbc.candump import LogFrame, read_log
    from cangrip.dbc.codec import load_profile

    fd = load_profile("fd")
    keys = KeyStore.generate(tmp_path / "keys.json", 3)
    body = "duration_s: 0.6\nbus: {protocol: fd, bitrate: 1000000, data_bitrate: 5000000}\n"
    (tmp_path / "plain.yaml").write_text("name: fd-plain\n" + body)
    (tmp_path / "sec.yaml").write_text("name: fd-secured\n" + body + "security: {keys: keys.json}\n")
    for name in ("plain", "sec"):
        assert cli.main(["run", str(tmp_path / f"{name}.yaml"), "--out", str(tmp_path / name), "--no-progress",
                         "--no-plot"]) == 0
    out = tmp_path / "sec"
    report = json.loads((out / "report.json").read_text())
    frames = [i.msg for i in read_log(out / "run.log") if isinstance(i, LogFrame)]
    for f in (1, 2, 3):
        ids = {fd.info(b, f).frame_id for b in ("NodeCommand", "Command", "ConfigWrite", "Obstacle")}
        on_bus = [m for m in frames if m.arbitration_id in ids]
        node = report["nodes"][f"finger{f}"]
        assert node["rejected"] == {}
        assert on_bus and node["accepted"]["Auth"] == len(on_bus), (f, len(on_bus), node["accepted"])
        for m in on_bus:  # the MAC field is filled (64 zero bits would be a chance of 2^-64)
            mac = fd.by_id(m.arbitration_id).mac  # type: ignore[union-attr]
            assert mac is not None and any(m.data[mac[0] // 8:(mac[0] + mac[1]) // 8])
    secrets = json.loads(keys.read_text()).values()
    for p in out.iterdir():
        text = p.read_text(errors="replace").lower()
        assert not any(k in text for k in secrets), p.name
    plain = json.loads((tmp_path / "plain" / "report.json").read_text())
    plain_frames = [i.msg for i in read_log(tmp_path / "plain" / "run.log") if isinstance(i, LogFrame)]
    assert [(m.arbitration_id, len(m.data)) for m in plain_frames] == [(m.arbitration_id, len(m.data)) for m in frames]
    assert plain["bus"]["load_percent"] == report["bus"]["load_percent"]
