"""`cangrip run` end to end in one process: outputs, the report's figures against the log, lockstep determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim import cli
from cangrip.hil_sim.report import read_series

SHORT = """\
name: short
description: 3 fingers, a 10 mm line, finger 2 joint 2 seizes at 1 s
duration_s: 2.0
seed: 7
trajectory: {kind: line, delta: [0.01, 0.005, 0.0], start_s: 0.4, end_s: 1.8}
faults:
  - {at_s: 1.0, kind: seize, finger: 2, joint: 2}
"""

REPORT_KEYS = {"scenario", "seed", "duration_s", "wall_s", "ticks", "fingers", "object", "bus",
               "faults_injected", "faults_detected", "decisions"}


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("run")
    sc = root / "short.yaml"
    sc.write_text(SHORT)
    outs = []
    for name in ("a", "b"):
        out = root / name
        extra = ["--no-plot"] if name == "b" else []
        assert cli.main(["run", str(sc), "--out", str(out), "--no-progress", *extra]) == 0
        outs.append(out)
    return outs[0], outs[1]


def test_outputs_and_report_keys(short_runs: tuple[Path, Path]) -> None:
    out, _ = short_runs
    for name in ("run.log", "report.json", "run.png"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "report.json").read_text())
    assert set(report) >= REPORT_KEYS
    assert report["ticks"] == 500 and report["seed"] == 7
    assert len(report["fingers"]) == 3
    for f in report["fingers"]:
        assert {"tip_rms_error_m", "tip_max_error_m", "faults", "ik_status_counts"} <= set(f)
    assert {"pose_rms_error_m", "dropped"} <= set(report["object"])
    assert {"frames", "load_percent", "rejected"} <= set(report["bus"])


def test_lockstep_logs_are_identical(short_runs: tuple[Path, Path]) -> None:
    a, b = short_runs
    assert (a / "run.log").read_bytes() == (b / "run.log").read_bytes()


async def test_python_cans_plain_virtual_buses_give_the_same_log(
        short_runs: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The run on plain python-can VirtualBuses (every frame copied to every bus, the nodes' filters applied
    on receive, the tap a receiver): the log the sender-side filters and the recording tap write."""
    from can.interfaces.virtual import VirtualBus

    from cangrip.hil_sim import launcher
    from cangrip.hil_sim.scenario import load_scenario

    opened: list[VirtualBus] = []

    def plain_bus(self: launcher.VirtualRig) -> VirtualBus:
        b = VirtualBus(channel=self.channel)
        self.buses.append(b)
        opened.append(b)
        return b

    monkeypatch.setattr(launcher.VirtualRig, "bus", plain_bus)
    sc = load_scenario(short_runs[0].parent / "short.yaml")
    await launcher.run_inprocess(sc, tmp_path, progress=False)
    assert len(opened) == 6 and all(type(b) is VirtualBus for b in opened)  # tap, host, 3 MCUs, plant
    assert (tmp_path / "run.log").read_bytes() == (short_runs[1] / "run.log").read_bytes()


def test_every_node_filter_passes_exactly_the_dbc_frames_its_receiver_takes() -> None:
    """Each node's can_filters against its own receiver, for a frame of every DBC id: the filter (python-can's
    rule) passes it iff the receiver does not answer NOT_ACCEPTED; frames outside the DBC do not pass."""
    import can
    from can.interfaces.virtual import VirtualBus

    from cangrip.dbc import Rejected, RejectReason
    from cangrip.firmware_py.node import McuNode
    from cangrip.hil_sim.plant_node import PlantNode
    from cangrip.hil_sim.scenario import load_scenario
    from cangrip.host.node import HostNode

    proto = dbc.load_protocol()
    sc = load_scenario("default")
    bus = VirtualBus(channel="node-filters")
    try:
        host, mcu, plant = HostNode(bus, sc, proto=proto), McuNode(bus, 2, proto=proto), PlantNode(bus, sc, proto=proto)
        for name, filters, receiver in [("host", host.can_filters, host.core.rx),
                                        ("mcu", mcu.can_filters, mcu.receiver),
                                        ("plant", plant.can_filters, plant._rx)]:
            probe = VirtualBus(channel="node-filters-probe", can_filters=filters)
            try:
                taken = 0
                for info in proto.messages.values():
                    msg = can.Message(arbitration_id=info.frame_id, data=bytes(info.length), is_extended_id=False)
                    res = receiver.receive(msg, now=0.0)
                    takes = not (isinstance(res, Rejected) and res.reason is RejectReason.NOT_ACCEPTED)
                    assert probe._matches_filters(msg) == takes, (name, info.name)
                    taken += takes
                assert 0 < taken < len(proto.messages)
                unknown = next(i for i in range(0x800) if proto.by_id(i) is None)
                assert not probe._matches_filters(can.Message(arbitration_id=unknown, is_extended_id=False))
            finally:
                probe.shutdown()
    finally:
        bus.shutdown()


def test_report_figures_follow_from_the_log(short_runs: tuple[Path, Path]) -> None:
    """Recompute a few figures straight from the candump log, independently of hil_sim.report."""
    out, _ = short_runs
    report = json.loads((out / "report.json").read_text())
    proto = dbc.load_protocol()
    frames = [x.msg for x in read_log(out / "run.log") if isinstance(x, LogFrame)]
    assert report["bus"]["frames"] == len(frames)
    bits = sum(55 + 10 * len(m.data) for m in frames)
    assert report["bus"]["load_percent"] == pytest.approx(100 * bits / 2.0 / 1e6)
    decoded = [proto.decode(m) for m in frames]
    assert all(isinstance(d, dbc.Accepted) for d in decoded)  # every node speaks the DBC
    syncs = [d.values["Tick"] for d in decoded if isinstance(d, dbc.Accepted) and d.base == "SYNC"]
    assert syncs == list(range(500))
    # the seizure was injected (PlantEvent) and reported by finger 2 (Status.BlockedMask bit 1)
    events = [d for d in decoded if isinstance(d, dbc.Accepted) and d.base == "PlantEvent"]
    seize = [e for e in events if e.values["Event"] == dbc.PlantEventKind.FAULT_APPLIED]
    assert [(int(e.values["Finger"] or 0), int(e.values["Joint"] or 0)) for e in seize] == [(2, 2)]
    assert seize[0].values["Tick"] == 250
    blocked = [d for d in decoded if isinstance(d, dbc.Accepted) and d.name == "Status_F2"
               and int(d.values["BlockedMask"] or 0) & 0b010]
    assert blocked, "finger 2 never reported joint 2 blocked"
    # the last measured tip of finger 1 is where its last TipReport said (within the report's max error)
    enc = [d for d in decoded if isinstance(d, dbc.Accepted) and d.name == "Encoders_F1"][-1]
    rep = [d for d in decoded if isinstance(d, dbc.Accepted) and d.name == "TipReport_F1"][-1]
    tip = fk([enc.values[f"Q{j}"] for j in (1, 2, 3)], 0.04)[2]
    err = float(np.hypot(tip[0] - rep.values["X"], tip[1] - rep.values["Y"]))
    assert err <= report["fingers"][0]["tip_max_error_m"] + 2e-5
    assert not report["object"]["dropped"]


def test_malformed_scenario_runs_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration_s: 2\nfingers:\n  count: 12\n")
    out = tmp_path / "out"
    assert cli.main(["run", str(bad), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"cangrip run: {bad}:3: fingers.count: 12 is above the maximum 8"
    assert not out.exists()


def test_object_carried_along_the_plan_and_the_seizure_handled(short_runs: tuple[Path, Path]) -> None:
    """The object's pose (the plant's ObjectPose frames) against the planned minimum-jerk line written out
    here, and the coordinator's decision for a finger that can still follow (joint 2 of finger 2 seized)."""
    out, _ = short_runs
    proto = dbc.load_protocol()
    tick, errors = 0, []
    dx, dy, t0, t1 = 0.01, 0.005, 0.4, 1.8
    for item in read_log(out / "run.log"):
        assert isinstance(item, LogFrame)
        res = proto.decode(item.msg)
        assert isinstance(res, dbc.Accepted)
        if res.base == "SYNC":
            tick = int(res.values["Tick"] or 0)
        elif res.base == "ObjectPose":
            tau = min(1.0, max(0.0, (tick / 250.0 - t0) / (t1 - t0)))
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            errors.append(float(np.hypot(float(res.values["X"] or 0) - s * dx, float(res.values["Y"] or 0) - s * dy)))
    assert len(errors) >= 95
    rms = float(np.sqrt(np.mean(np.square(errors))))
    print(f"\nobject pose error against the plan: rms {rms * 1e3:.3f} mm, max {max(errors) * 1e3:.3f} mm")
    assert rms < 0.5e-3 and max(errors) < 1.0e-3  # stated in the README: within 0.5 mm rms, 1 mm max
    report = json.loads((out / "report.json").read_text())
    assert report["object"]["pose_rms_error_m"] == pytest.approx(rms, rel=0.05, abs=2e-5)
    assert [d["action"] for d in report["decisions"]] == ["continue"]
    assert not report["object"]["dropped"]


def test_recording_tap_that_cannot_write_counts_it_and_never_breaks_a_send(tmp_path: Path) -> None:
    import can

    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.launcher import SimTimeTap

    tap_bus, tx = make_bus("virtual:tap-errors"), make_bus("virtual:tap-errors")
    try:
        with open(tmp_path / "run.log", "w", encoding="ascii") as fh:
            tap = SimTimeTap(tap_bus, fh, rate_hz=250.0)
            tx.send(can.Message(arbitration_id=0x001, data=(7).to_bytes(4, "little"), is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))  # the file is closed
        assert (tap.frames, tap.errors, tap.tick) == (1, 1, 7) and "closed file" in tap.last_error
        assert (tmp_path / "run.log").read_text() == "(0000000000.028000) vcan0 001#07000000\n"
    finally:
        tap_bus.shutdown()
        tx.shutdown()


def test_after_hold_the_object_is_measured_against_the_held_pose(tmp_path: Path) -> None:
    """The shipped hold scenario: two joints of finger 1 seize at 1 s, the coordinator HOLDs. Against the
    original plan (a 20 mm line) the object is centimetres off; against the plan in force, which after the
    decision is one constant pose, it stays within the README's 0.35 mm."""
    out = tmp_path / "hold"
    assert cli.main(["run", "hold", "--out", str(out), "--no-progress", "--no-plot"]) == 0
    report = json.loads((out / "report.json").read_text())
    (hold,) = [d for d in report["decisions"] if d["action"] == "hold"]
    series = read_series(out / "series.csv")  # the host's plan in force, per host tick
    plan = np.column_stack([series[c] for c in ("t_s", "plan_x_m", "plan_y_m", "plan_theta_rad")])
    after = plan[plan[:, 0] > hold["t_s"] + 0.02]
    assert len(after) > 50 and np.ptp(after[:, 1:], axis=0).max() == 0.0  # a held pose: it does not move
    # the object measured independently: ObjectPose in the log, against that held pose
    proto = dbc.load_protocol()
    poses = [proto.decode(x.msg) for x in read_log(out / "run.log") if isinstance(x, LogFrame)]
    late = [(r.values["X"], r.values["Y"]) for r in poses
            if isinstance(r, dbc.Accepted) and r.base == "ObjectPose" and r.values["X"] is not None]
    err = np.hypot(*(np.array(late[-100:]) - after[-1, 1:3]).T)
    assert err.max() < 0.35e-3
    assert report["object"]["plan_max_error_m"] < 0.35e-3 < 5e-3 < report["object"]["pose_rms_error_m"]
