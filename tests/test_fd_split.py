"""The split classic layout end to end: a control bus (host <-> MCUs, run.log) and a plant I/O bus (SYNC,
Encoders, ActuatorTorque: run-io.log), 8 fingers at 250 Hz within 60 % on each; the MCU's merge of the two
streams is deterministic and gives exactly the single-bus run's control (the same series)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.dbc.codec import SPLIT_IO_BUS
from cangrip.hil_sim import cli
from cangrip.hil_sim.busload import frame_bits, split_loads
from cangrip.hil_sim.scenario import BusConfig, FingerSetup, load_scenario, write_scenario

PROTO = dbc.load_protocol()


def _scenario(tmp: Path, name: str, *, fingers: int = 8, duration_s: float = 1.0,
              layout: str = "split") -> Path:
    sc = load_scenario("split8")
    sc = dataclasses.replace(sc, name=name, duration_s=duration_s, fingers=FingerSetup(count=fingers),
                             trajectory=dataclasses.replace(sc.trajectory, start_s=0.2, end_s=duration_s - 0.1),
                             faults=[dataclasses.replace(sc.faults[0], at_s=duration_s * 0.6)],
                             bus=BusConfig(layout=layout))  # type: ignore[arg-type]
    return write_scenario(sc, tmp / f"{name}.yaml")


def _run(tmp: Path, scenario: Path, name: str) -> Path:
    out = tmp / name
    assert cli.main(["run", str(scenario), "--out", str(out), "--no-progress", "--no-plot"]) == 0
    return out


@pytest.fixture(scope="module")
def split_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("split")
    return _run(root, _scenario(root, "split8"), "out")


def _frames(path: Path) -> list[LogFrame]:
    items = list(read_log(path))
    assert all(isinstance(i, LogFrame) for i in items)
    return [i for i in items if isinstance(i, LogFrame)]


def test_the_shipped_split8_scenario() -> None:
    sc = load_scenario("split8")
    assert sc.fingers.count == 8 and sc.control_rate_hz == 250
    assert sc.bus.layout == "split" and sc.bus.protocol == "classic"


def test_each_bus_carries_its_messages_and_both_have_every_sync(split_run: Path) -> None:
    ctl, io = _frames(split_run / "run.log"), _frames(split_run / "run-io.log")
    assert {f.interface for f in ctl} == {"vcan0"} and {f.interface for f in io} == {"vcan1"}
    io_names = {PROTO.by_id(f.msg.arbitration_id).base for f in io}  # type: ignore[union-attr]
    ctl_names = {PROTO.by_id(f.msg.arbitration_id).base for f in ctl}  # type: ignore[union-attr]
    assert io_names == SPLIT_IO_BUS
    assert not ctl_names & (SPLIT_IO_BUS - {"SYNC"})
    assert {"TipTarget", "Status", "HostTick", "TipForce"} <= ctl_names
    syncs = [[f.msg.data for f in frames if f.msg.arbitration_id == 0x001] for frames in (ctl, io)]
    assert syncs[0] == syncs[1] and len(syncs[0]) == 250
    for frames in (ctl, io):
        assert all(isinstance(PROTO.decode(f.msg), dbc.Accepted) for f in frames)


def test_the_run_carries_the_object_and_continues(split_run: Path) -> None:
    report = json.loads((split_run / "report.json").read_text())
    assert report["object"]["dropped"] is False and report["object"]["plan_max_error_m"] < 1e-3
    assert [d["action"] for d in report["decisions"]] == ["continue"]
    assert report["fingers"][1]["blocked_joints"] == [2]
    buses = report["nodes"]["buses"]
    assert buses["control"]["frames"] + buses["io"]["frames"] == report["bus"]["frames"] + 250  # SYNC twice


def test_each_bus_measured_in_steady_state_is_its_prediction_and_within_60_percent(split_run: Path) -> None:
    """The second half of the run, each frame at its worst-case stuffed length, against
    `cangrip busload --layout split --fingers 8` per bus: within 3 %, and both under 60 %."""
    predicted = split_loads(PROTO, fingers=8, rate_hz=250)
    for bus, log in (("control", "run.log"), ("io", "run-io.log")):
        tick, bits = -1, 0
        for f in _frames(split_run / log):
            info = PROTO.by_id(f.msg.arbitration_id)
            assert info is not None
            if info.base == "SYNC":
                tick = int.from_bytes(f.msg.data, "little")
            if 125 <= tick < 250 and info.cycle_time_s:
                bits += frame_bits(len(f.msg.data))
        measured = bits / 0.5 / 1e6
        assert measured == pytest.approx(predicted[bus].load, rel=0.03), bus
        assert predicted[bus].load <= 0.60


def test_the_merge_is_deterministic_and_is_the_single_bus_control(tmp_path: Path) -> None:
    """3 fingers, 0.6 s: two split runs give the same two logs; the single-bus run of the same scenario gives
    the same series (the MCU applies the host's commands at SYNC, so the two streams' merge changes nothing)."""
    a = _run(tmp_path, _scenario(tmp_path, "s", fingers=3, duration_s=0.6), "a")
    b = _run(tmp_path, _scenario(tmp_path, "s", fingers=3, duration_s=0.6), "b")
    one = _run(tmp_path, _scenario(tmp_path, "one", fingers=3, duration_s=0.6, layout="single"), "one")
    for log in ("run.log", "run-io.log", "series.csv"):
        assert (a / log).read_bytes() == (b / log).read_bytes(), log
    assert (a / "series.csv").read_bytes() == (one / "series.csv").read_bytes()
    assert not (one / "run-io.log").exists()


def test_busload_cli_split(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["busload", "--layout", "split", "--fingers", "8", "--check"]) == 0
    out = capsys.readouterr().out
    assert "control bus (split layout)" in out and "io bus (split layout)" in out
    assert "fits: 57.0 %" in out and "fits: 54.4 %" in out
    assert cli.main(["busload", "--layout", "split", "--fingers", "8", "--rate", "300", "--check"]) == 1
    capsys.readouterr()
    assert cli.main(["busload", "--layout", "split", "--protocol", "fd"]) == 2
    assert "classic layout" in capsys.readouterr().err


def test_split_with_processes_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = _scenario(tmp_path, "p", fingers=2, duration_s=0.2)
    assert cli.main(["run", str(sc), "--out", str(tmp_path / "o"), "--processes", "--bus", "remote"]) == 2
    assert "split needs --io-bus SPEC with --processes" in capsys.readouterr().err


def test_split_takes_no_bus_faults_and_the_api_runs_it(tmp_path: Path) -> None:
    import cangrip

    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nbus: {layout: split}\nbus_faults:\n  - {kind: drop, rate: 0.01}\n")
    with pytest.raises(cangrip.ScenarioError, match=r"bus\.layout split scenario takes none"):
        cangrip.load_scenario(bad)
    report = cangrip.run(_scenario(tmp_path, "api", fingers=2, duration_s=0.4), out=tmp_path / "out", plot=False)
    assert report.outcome == "carried"
    assert (tmp_path / "out" / "run-io.log").stat().st_size > 0
    with pytest.raises(ValueError, match=r"bus\.protocol 'fd' is not supported"):
        cangrip.Rig(load_scenario("fd8"))
