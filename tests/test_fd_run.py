"""`cangrip run` on the CAN FD profile: 8 fingers at 500 Hz on one FD bus (the shipped fd8 scenario, shortened),
the log's FD lines written and read (also by cantools' own CLI), the bus load measured from the log against
`cangrip busload`'s prediction, and the FD profile changing the wire, not the control (the same series as on
classic CAN)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.dbc.codec import FD_DBC, load_profile
from cangrip.hil_sim import cli
from cangrip.hil_sim.busload import bus_load, fd_frame_bits
from cangrip.hil_sim.scenario import BusConfig, FingerSetup, SchemaError, load_scenario, write_scenario

FD = load_profile("fd")


def _short(tmp: Path, name: str, **bus: object) -> Path:
    """fd8 in 1 s: the same 8 fingers, bus and seizure (joint 2 of finger 2), earlier."""
    sc = load_scenario("fd8")
    sc = dataclasses.replace(sc, duration_s=1.0, trajectory=dataclasses.replace(sc.trajectory, start_s=0.2,
                                                                                   end_s=0.9),
                             faults=[dataclasses.replace(sc.faults[0], at_s=0.6)],
                             bus=dataclasses.replace(sc.bus, **bus))  # type: ignore[arg-type]
    return write_scenario(sc, tmp / f"{name}.yaml")


@pytest.fixture(scope="module")
def fd_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fd")
    out = root / "out"
    assert cli.main(["run", str(_short(root, "fd8")), "--out", str(out), "--no-progress", "--no-plot"]) == 0
    return out


def test_the_shipped_fd8_scenario_is_eight_fingers_at_500_hz_on_fd() -> None:
    sc = load_scenario("fd8")
    assert sc.fingers.count == 8 and sc.control_rate_hz == 500
    assert sc.bus == BusConfig(protocol="fd", bitrate=1_000_000, data_bitrate=5_000_000)
    assert [(f.kind, f.finger, f.joint) for f in sc.faults] == [("seize", 2, 2)]


def test_every_logged_frame_is_fd_with_brs_and_decodes(fd_run: Path) -> None:
    lines = (fd_run / "run.log").read_text().splitlines()
    assert lines and all("##1" in line for line in lines)  # candump -L: '##' then the flags digit, BRS = 1
    items = list(read_log(fd_run / "run.log"))
    assert all(isinstance(i, LogFrame) for i in items)
    rx = FD.receiver()
    names: Counter[str] = Counter()
    for item in items:
        assert isinstance(item, LogFrame) and item.msg.is_fd and item.msg.bitrate_switch
        res = FD.decode(item.msg)
        assert isinstance(res, dbc.Accepted), res
        rx.receive(item.msg, now=0.0)
        names[res.base] += 1
    assert {"Sensors", "Command", "Report", "ActuatorTorque", "SYNC", "HostTick"} <= set(names)
    assert names["Sensors"] == names["ActuatorTorque"] == 8 * 500  # every finger, every tick


def test_cantools_decodes_the_fd_log(fd_run: Path) -> None:
    log = (fd_run / "run.log").read_text()
    head = "\n".join(log.splitlines()[:3000]) + "\n"
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(FD_DBC)],
                         input=head, capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(out) == 3000
    assert all(" :: " in line and "Unknown frame id" not in line for line in out)
    assert any(":: Sensors_F8(" in line for line in out) and any(":: Report_F1(" in line for line in out)


def test_the_run_carries_the_object_and_continues_after_the_seizure(fd_run: Path) -> None:
    report = json.loads((fd_run / "report.json").read_text())
    assert report["object"]["dropped"] is False
    assert report["object"]["plan_max_error_m"] < 1e-3
    assert [d["action"] for d in report["decisions"]] == ["continue"]
    f2 = report["fingers"][1]
    assert "JOINT_BLOCKED" in f2["faults"] and f2["blocked_joints"] == [2]
    assert report["bus"]["rejected"] == 0


def test_the_load_measured_from_the_log_is_the_predicted_load(fd_run: Path) -> None:
    """The second half of the run (steady state: every finger operational) measured frame by frame, each at
    its FD wire time, against `cangrip busload`'s prediction for 8 fingers at 500 Hz: within 3 %."""
    frames = [i.msg for i in read_log(fd_run / "run.log") if isinstance(i, LogFrame)]
    tick, busy_s, t0, t1 = -1, 0.0, 250, 500
    for msg in frames:
        info = FD.by_id(msg.arbitration_id)
        assert info is not None
        if info.base == "SYNC":
            tick = int.from_bytes(msg.data, "little")
        if t0 <= tick < t1 and info.cycle_time_s:
            nominal, data = fd_frame_bits(len(msg.data))
            busy_s += nominal / 1e6 + data / 5e6
    measured = busy_s / ((t1 - t0) / 500)
    predicted = bus_load(FD, fingers=8, rate_hz=500)
    assert measured == pytest.approx(predicted.load, rel=0.03)
    assert predicted.load <= 0.60


def test_fd_changes_the_wire_not_the_control(tmp_path: Path) -> None:
    """3 fingers at 1 kHz, classic and FD: the same per-tick series (the FD profile carries every signal at
    the classic scaling, in the classic order), a different log."""
    outs = {}
    for protocol in ("classic", "fd"):
        sc = load_scenario("fd8")
        sc = dataclasses.replace(sc, duration_s=0.5, control_rate_hz=1000, fingers=FingerSetup(count=3),
                                 trajectory=dataclasses.replace(sc.trajectory, start_s=0.1, end_s=0.45),
                                 faults=[dataclasses.replace(sc.faults[0], at_s=0.3)],
                                 bus=BusConfig(protocol=protocol))  # type: ignore[arg-type]
        out = tmp_path / protocol
        assert cli.main(["run", str(write_scenario(sc, tmp_path / f"{protocol}.yaml")), "--out", str(out),
                         "--no-progress", "--no-plot"]) == 0
        outs[protocol] = out
    assert (outs["classic"] / "series.csv").read_bytes() == (outs["fd"] / "series.csv").read_bytes()
    assert (outs["classic"] / "run.log").read_bytes() != (outs["fd"] / "run.log").read_bytes()
    assert bus_load(FD, fingers=3, rate_hz=1000).load <= 0.60


@pytest.mark.parametrize(("bus", "words"), [
    ("{protocol: fd, layout: split}", "protocol fd with layout split is not supported"),
    ("{protocol: fd, data_bitrate: 500000}", "bus.data_bitrate 500000 is below bus.bitrate 1000000"),
    ("{protocol: fdx}", "protocol"),
])
def test_bad_bus_sections_are_refused_naming_the_field(tmp_path: Path, bus: str, words: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(f"name: bad\nbus: {bus}\n")
    with pytest.raises(SchemaError, match=words) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}:2: bus")
