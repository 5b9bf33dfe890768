"""The Python API (``import cangrip``), the Rig and the pytest plugin, against independent truths.

Truths: ``cangrip run``'s own run.log (the Rig run to the end in pieces writes the same bytes); the plant's
per-tick truth in series.csv (what the Rig decodes from Encoders and ObjectPose is the true state within
the DBC's resolution); the plant's tick protocol (a FaultInject is applied at the tick after it was sent);
the host supervisor's heartbeat timeout (a finger whose MCU stops its heartbeats is declared lost that
long after its last one, and the decision drops it from the load).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import cangrip
from cangrip import dbc
from cangrip.dbc.remote import start_remote_server
from cangrip.firmware_py.node import McuNode, McuProgram
from cangrip.hil_sim import cli
from cangrip.hil_sim.plant.config import EncoderParams
from cangrip.hil_sim.report import read_series
from cangrip.hil_sim.scenario import write_scenario
from cangrip.host.supervisor import TIMEOUT_PERIODS

ROOT = Path(__file__).resolve().parent.parent
PROTO = dbc.load_protocol()


def short(duration_s: float = 1.2, **changes: Any) -> cangrip.Scenario:
    """The default scenario, shorter: finger 2 joint 2 seizes at 0.8 s (unless ``faults`` is given)."""
    sc = cangrip.load_scenario("default")
    faults = [dataclasses.replace(sc.faults[0], at_s=0.8)]
    return dataclasses.replace(sc, **({"duration_s": duration_s, "faults": faults} | changes))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The short scenario's file and the folder ``cangrip run`` wrote for it."""
    tmp = tmp_path_factory.mktemp("api-ref")
    path = write_scenario(short(), tmp / "short.yaml")
    assert cli.main(["run", str(path), "--out", str(tmp / "run"), "--no-progress", "--no-plot"]) == 0
    return path, tmp / "run"


def test_import_cangrip_and_its_plugin_load_nothing_of_the_simulator_until_a_name_is_used() -> None:
    code = ("import sys, cangrip, cangrip.hil_sim.pytest_plugin; heavy = [m for m in ('numpy', 'can', 'cantools', "
            "'cangrip.hil_sim.rig') if m in sys.modules]; print(heavy); cangrip.Rig; "
            "print('cangrip.hil_sim.rig' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split("\n")[:2] == ["[]", "True"]
    assert set(cangrip.__all__) <= set(dir(cangrip))
    for name in cangrip.__all__:
        assert getattr(cangrip, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = cangrip.nope  # type: ignore[attr-defined]


def test_load_scenario_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration_s: -1\n")
    with pytest.raises(cangrip.ScenarioError) as e:
        cangrip.load_scenario(bad)
    assert "\n" not in str(e.value) and str(bad) in str(e.value) and "duration_s" in str(e.value)
    far = tmp_path / "far.yaml"  # parses, but the plan leaves the fingers' reach: found before any run
    far.write_text("trajectory: {kind: line, delta: [0.3, 0.0, 0.0]}\n")
    with pytest.raises(cangrip.ScenarioError) as e:
        cangrip.load_scenario(far)
    assert "\n" not in str(e.value) and str(far) in str(e.value)


def test_run_returns_the_report_it_wrote_and_the_rig_in_pieces_writes_cangrip_runs_log(
        reference: tuple[Path, Path], tmp_path: Path) -> None:
    path, ref = reference
    report = cangrip.run(path, out=tmp_path / "api")
    assert (tmp_path / "api" / "run.log").read_bytes() == (ref / "run.log").read_bytes()
    assert report.to_dict() == json.loads((tmp_path / "api" / "report.json").read_text())
    assert report.actions == ["continue"] and report.complete is True and not report.object.dropped
    with cangrip.Rig(path, out=tmp_path / "rig") as rig:
        rig.run_for(0.3)
        rig.step()
        rig.step(3)
        rig.expect("Status_F2", Faults="JOINT_BLOCKED", within_s=1.0)  # stops mid-run, at that frame's tick
        rig.run_for(short().duration_s - rig.t_s)
        assert rig.done and rig.t_s == pytest.approx(1.2)
    assert (tmp_path / "rig" / "run.log").read_bytes() == (ref / "run.log").read_bytes()
    assert rig.report.actions == report.actions and rig.report.complete is True
    assert rig.report.faults_detected == report.faults_detected


def _frames_by_tick(log: Path) -> dict[int, Counter[str]]:
    out: dict[int, Counter[str]] = defaultdict(Counter)
    for line in log.read_text().splitlines():
        stamp, _iface, frame = line.split()
        out[int(float(stamp.strip("()")) * 250 + 1e-3)][frame] += 1  # tick / rate + 1 µs per frame
    return out


def _ticks_by_id(log: Path) -> dict[str, list[int]]:
    """Each frame id of a log: the sorted ticks its frames were logged at."""
    out: dict[str, list[int]] = defaultdict(list)
    for tick, frames in _frames_by_tick(log).items():
        for frame, n in frames.items():
            out[frame.split("#")[0]] += [tick] * n
    return {k: sorted(v) for k, v in out.items()}


def test_on_a_remote_bus_the_rig_sees_every_tick_as_the_in_process_run(reference: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:
    """Over a python-can-remote server (127.0.0.1) every tick carries cangrip run's messages (their order
    within a tick is the server's; a frame no node waits for may come a tick late, and the values after it
    may then differ: docs/api.md)."""
    path, ref = reference
    with start_remote_server(0) as server, cangrip.Rig(path, bus=server.spec, out=tmp_path) as rig:
        rig.run_for(0.6)
        assert rig.last("Status_F3") is not None and rig.last("Status_F3").tick == 145  # the last host tick
        blocked = rig.expect("Status_F2", BlockedMask="joint2", within_s=0.5)
        # on a real bus a tick's frames may come after the next SYNC went out: the rig stops at most a tick late
        assert blocked.tick + 1 <= rig.tick <= blocked.tick + 2
        rig.run_for(1.2 - rig.t_s)
    # over the server a frame can come after the next SYNC (the plant waits for the torques and HostTick, not
    # for every report to reach the host), so the closed loop may then differ from the in-process run in
    # its values: every tick has the in-process run's messages, each id as often, each in its tick or the next
    got, want = _ticks_by_id(tmp_path / "run.log"), _ticks_by_id(ref / "run.log")
    assert got.keys() == want.keys()
    for can_id, ticks in want.items():
        assert len(got[can_id]) == len(ticks), can_id
        assert all(0 <= g - w <= 1 for g, w in zip(got[can_id], ticks, strict=True)), (can_id, got[can_id], ticks)
    assert rig.report.mode == "rig on remote bus" and rig.report.actions == ["continue"]


def test_an_external_mcu_process_plays_the_finger_the_rig_leaves_out(tmp_path: Path) -> None:
    """``cangrip mcu --finger 3`` as its own OS process on a remote bus (127.0.0.1) in place of the rig's."""
    with start_remote_server(0) as server:
        proc = subprocess.Popen([sys.executable, "-m", "cangrip", "mcu", "--finger", "3", "--bus", server.spec],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
            with cangrip.Rig(short(faults=[]), bus=server.spec, external={"finger3"}) as rig:
                status = rig.expect("Status_F3", State="operational", within_s=0.6)
                rig.run_for(0.2)
        finally:
            proc.terminate()
            out, _ = proc.communicate(timeout=30)
    summary = json.loads(out.strip().splitlines()[-1])
    assert status.t_s <= 0.6 and "finger3" not in rig.summaries
    assert summary["finger"] == 3 and summary["ticks"] == rig.summaries["plant"]["ticks"] == rig.tick
    assert rig.summaries["plant"]["missing_torque"] == [0, 0, 0]


def test_the_rigs_decoded_frames_are_the_plants_truth(tmp_path: Path) -> None:
    with cangrip.Rig(short(), out=tmp_path) as rig:
        rig.run_for(1.0)
        encoders = {f.tick: f for f in rig.history("Encoders_F2")}
        poses = {f.tick: f for f in rig.history("ObjectPose")}
        status = rig.history("Status_F2")
    truth = read_series(tmp_path / "series.csv")  # the plant's state at each host tick, written by the plant
    # the encoders' model (docs/plant.md): Gaussian noise, then a 14-bit count, then the DBC's resolution
    enc = EncoderParams()
    q_bound = 5 * enc.noise_std_rad + enc.lsb_rad + PROTO.info("Encoders", 2).signals[0].scale
    xy_res = PROTO.info("ObjectPose").signals[0].scale  # ObjectPose is the truth itself, in the DBC's units
    ticks = truth["tick"].astype(int)
    assert len(ticks) > 40
    err = []
    for i, k in enumerate(ticks):
        if k not in encoders:  # the last row can be the tick the rig closed in
            continue
        err += [encoders[k][f"Q{j}"] - truth[f"f2_q{j}_rad"][i] for j in (1, 2, 3)]
        assert abs(poses[k]["X"] - truth["object_x_m"][i]) <= xy_res / 2 + 1e-12
        assert abs(poses[k]["Y"] - truth["object_y_m"][i]) <= xy_res / 2 + 1e-12
    assert len(err) > 120 and np.abs(err).max() < q_bound
    assert abs(np.mean(err)) < 4 * enc.noise_std_rad / math.sqrt(len(err)) + enc.lsb_rad / 2  # unbiased
    # finger 2 reports joint 2 blocked only once the plant's truth has it seized (0.8 s), and then does
    seized_from = truth["t_s"][truth["f2_seized2"] == 1.0].min()
    assert seized_from == pytest.approx(0.8, abs=0.021)
    blocked = [f.t_s for f in status if "joint2" in f["BlockedMask"]]
    assert blocked and min(blocked) >= seized_from
    assert all(f["State"] == "operational" for f in status if f.t_s >= 0.5)


def test_expect_fails_with_what_came_and_after_exactly_its_window() -> None:
    with cangrip.Rig(short()) as rig:
        rig.run_for(0.6)
        with pytest.raises(AssertionError) as e:
            rig.expect("Status_F1", State="fault", within_s=0.1)
        text = str(e.value)
        assert text.startswith("expected Status_F1 with State='fault' within 0.1 s (t=0.600..0.700 s)")
        assert "none matching" in text and "State=operational" in text
        assert rig.tick == round(0.7 * 250)  # the window, not a tick more
        with pytest.raises(AssertionError, match="no FaultInject frame came"):
            rig.expect("FaultInject", within_s=0.02)
        # a typo is found before anything runs
        for bad in ({"Stat": "fault"}, {"State": "faulty"}, {"Distance": "far"}):
            with pytest.raises(ValueError):
                rig.expect("Status_F1", within_s=0.1, **bad)
        with pytest.raises(KeyError, match="did you mean Status_F1"):
            rig.expect("Status_1")
        assert rig.tick == round(0.72 * 250)
        with pytest.raises(cangrip.RigError, match=r"ends at 1\.2 s"):
            rig.run_for(1.0)


def test_a_fault_sent_by_name_is_applied_by_the_plant_at_the_next_tick() -> None:
    with cangrip.Rig(short(faults=[])) as rig:
        rig.run_for(0.6)
        sent = rig.send("FaultInject", Finger=1, Joint=3, Kind="seize")
        assert sent.tick == 149 and sent.counter == 0 and sent["Kind"] == "seize"
        applied = rig.expect("PlantEvent", Event="fault_applied", Finger=1, Joint=3, Kind="seize", within_s=0.1)
        # in the log before SYNC(150): the plant applies it at the start of tick 150 (docs/runtime.md)
        assert applied["Tick"] == 150 and applied.tick == 150
        blocked = rig.expect("Status_F1", BlockedMask="joint3", within_s=0.3)
        assert blocked["Faults"] >= {"JOINT_BLOCKED"}
        assert rig.send("FaultInject", Finger=1, Joint=3, Kind="release").counter == 1  # the E2E counter runs on
        with pytest.raises(ValueError, match="Kind"):
            rig.send("FaultInject", Finger=1, Kind="melt")
    assert rig.summaries["plant"]["fault_frames"] == 2 and rig.summaries["plant"]["fault_frames_refused"] == []


class QuietMcu(McuProgram):
    """Finger firmware that stops its Heartbeat and Status frames at 0.6 s and drives its torques on."""

    def on_accepted(self, acc: dbc.Accepted) -> list[tuple[str, dict[str, float | None]]]:
        outs = super().on_accepted(acc)
        return outs if self.now_s < 0.6 else [o for o in outs if o[0] == "ActuatorTorque"]


def test_a_swapped_mcu_that_goes_quiet_is_declared_lost_by_the_host_after_its_heartbeat_timeout() -> None:
    with cangrip.Rig(short(faults=[]), programs={2: QuietMcu}) as rig:
        rig.run_for(1.2)
        last_heartbeat = rig.history("Heartbeat_F2")[-1].t_s
    timeout = TIMEOUT_PERIODS * (PROTO.info("Heartbeat", 2).cycle_time_s or 0)  # the supervisor's rule
    host_period = PROTO.info("HostTick").cycle_time_s or 0
    (decision,) = rig.report.decisions
    assert last_heartbeat < 0.6 and decision.trigger == "finger 2: operational -> lost"
    assert last_heartbeat + timeout < decision.t_s <= last_heartbeat + timeout + host_period + 1e-9
    assert decision.active == [True, False, True]  # finger 2 carries no load from then on
    assert rig.summaries["plant"]["missing_torque"] == [0, 0, 0]  # it kept answering the plant


async def test_async_rig_with_an_external_node_of_the_test() -> None:
    sc = short(faults=[])
    async with cangrip.Rig(sc, external={"finger3"}) as rig:
        node = McuNode(rig.open_bus(), 3, proto=PROTO)  # the finger the rig left out: this test's own
        import asyncio

        task = asyncio.create_task(node.run())
        await node.ready.wait()
        await rig.arun_for(0.5)
        status = await rig.aexpect("Status_F3", State="operational", within_s=0.2)
        assert status.t_s >= 0.5
        node.stop()
        summary = await task
    assert summary.ticks == rig.summaries["plant"]["ticks"] == rig.tick
    assert "finger3" not in rig.summaries
    with pytest.raises(cangrip.RigError, match="not entered with `with`"):
        rig.run_for(0.1)


def test_rig_refuses_what_it_cannot_run() -> None:
    with pytest.raises(ValueError, match="no node 'finger4'"):
        cangrip.Rig(short(), external={"finger4"})
    with pytest.raises(ValueError, match="both external and swapped"):
        cangrip.Rig(short(), external={"finger2"}, programs={2: QuietMcu})
    rig = cangrip.Rig(short())
    with pytest.raises(cangrip.RigError, match="closes"):
        _ = rig.report


PLUGIN_TEST = '''
import pytest

@pytest.mark.cangrip_scenario("mine.yaml", duration_s=0.4)
def test_marked(rig, scenario):
    assert scenario.name == "mine" and scenario.duration_s == 0.4 and rig.scenario is scenario
    rig.expect("Status_F1", State="operational", within_s=0.4)

def test_default(scenario):
    assert scenario.name == "default"

@pytest.mark.cangrip_scenario("missing.yaml")
def test_bad(scenario):
    pass

@pytest.mark.cangrip_scenario(seed=-1)
def test_bad_override(scenario):
    pass
'''


def test_the_pytest_plugin_gives_scenario_and_rig_fixtures(tmp_path: Path) -> None:
    (tmp_path / "test_user.py").write_text(PLUGIN_TEST)
    (tmp_path / "mine.yaml").write_text("name: mine\nfingers: {count: 2}\ntrajectory: {kind: hold}\n")
    installed = any(ep.name == "cangrip" for ep in importlib.metadata.entry_points(group="pytest11"))
    plugin = [] if installed else ["-p", "cangrip.hil_sim.pytest_plugin"]
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider",
                          "-p", "no:xdist", *plugin, "test_user.py"], cwd=tmp_path, capture_output=True, text=True,
                         check=False)
    out = res.stdout
    assert "2 passed, 2 errors" in out, out
    assert "cangrip_scenario: missing.yaml:?: <file>: cannot read" in out, out
    assert "cangrip_scenario: <default with seed replaced>:5: seed: -1 is below the minimum 0" in out, out


def test_frame_values_name_enums_and_bits() -> None:
    with cangrip.Rig(short(faults=[])) as rig:
        rig.run_for(0.6)
        status = rig.last("Status_F1")
        assert rig.last("ConfigWrite_F1") is not None and rig.last("FaultInject") is None
    assert status is not None and status.name == "Status_F1" and status["State"] == "operational"
    assert status["Faults"] == frozenset() and isinstance(status["Distance"], float)
    assert status.raw["State"] == dbc.NodeState.OPERATIONAL.value
    assert math.isclose(status.t_s, status.tick / 250)
    assert np.isfinite(status["Distance"])
