"""A console script drives the bench rig (plant + 3 MCUs, no host) on one virtual channel: it moves a finger,
seizes a joint, releases and clears it; the effects are checked in the console's own candump log, read with
python-can's reader and decoded with cantools from the DBC file, the tip through an independent FK."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.bench_rig import BenchRig
from cangrip.hil_sim.console import Console
from cangrip.hil_sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))
LINK_M = 0.04
TARGET_M = (0.010, 0.045)  # finger 1's commanded tip, base frame: 10 mm across, 15 mm back from the contact
TIP_TOL_M = 0.2e-3  # measured tip (Encoders through FK) vs the command, after 1 s

SCRIPT = """\
# drive the rig: finger 1 moves, its joint 2 seizes, is released and cleared
log start {log}
config 1 command_timeout 99     # beyond the MCU's 10 s
config 1 command_timeout 0.5
arm all
wait 0.2
move 1 10 45          # mm, finger 1's base frame
wait 1.0
inject seize 1 2
wait blocked 1 2 1
wait 0.2
inject release 1 2
wait 0.1              # the transducer clears one tick after the release: a clear before it re-latches
clear 1
wait unblocked 1 2 1
wait 0.2
log stop
"""


def fk_tip(q: np.ndarray, link_m: float) -> np.ndarray:
    """Tip of three equal links, angles from +y towards +x (x = l sin t1 + l sin(t1 + t2) + ...)."""
    a = np.cumsum(q)
    return np.array([link_m * np.sin(a).sum(), link_m * np.cos(a).sum()])


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    import asyncio

    log = tmp_path_factory.mktemp("console") / "session.log"
    return asyncio.run(_session(log, SCRIPT))


async def _session(log: Path, script: str) -> dict[str, Any]:
    channel = f"console-rig-{log.parent.name}-{log.stem}"
    scenario = load_scenario("default")
    rig = BenchRig(lambda: make_bus(f"virtual:{channel}"), scenario)
    bus = make_bus(f"virtual:{channel}")
    out, err = io.StringIO(), io.StringIO()
    try:
        async with Console(bus, scenario=scenario, host=True, out=out, err=err) as c:
            await rig.start()
            status = await c.run_lines(script.format(log=log).splitlines(), "session.txt")
            summaries = await rig.stop()  # while the console still closes the host ticks
    finally:
        for b in [*rig.buses, bus]:
            b.shutdown()
    with can.CanutilsLogReader(log) as reader:
        frames = list(reader)
    decoded = []
    for m in frames:
        msg = DB.get_message_by_frame_id(m.arbitration_id)
        decoded.append((m.timestamp, msg.name, DB.decode_message(m.arbitration_id, bytes(m.data),
                                                                 decode_choices=False)))
    return {"status": status, "out": out.getvalue(), "err": err.getvalue(), "summaries": summaries,
            "decoded": decoded}


def _frames(session: dict[str, Any], name: str) -> list[tuple[float, dict[str, Any]]]:
    return [(t, v) for t, n, v in session["decoded"] if n == name]


def test_script_runs_clean_and_closes_every_host_tick(session: dict[str, Any]) -> None:
    assert session["status"] == 0, session["err"]
    assert "armed F1, F2, F3" in session["out"]
    assert "F1 ConfigAck command_timeout: out_of_range, value in effect 0.2" in session["out"]
    assert "F1 ConfigAck command_timeout: ok, value in effect 0.5" in session["out"]
    plant = session["summaries"]["plant"]
    assert plant["missing_host_ticks"] == 0 and plant["deadline_waits"] == 0
    assert plant["rejected"] == {}
    for f in (1, 2, 3):
        assert session["summaries"][f"finger{f}"]["rejected"] == {}, f
    # HostTick(k) only on host ticks (k % 5 == 0), each after SYNC(k) and before SYNC(k+1)
    order = [(n, v) for _, n, v in session["decoded"] if n in ("SYNC", "HostTick")]
    last_sync = None
    for n, v in order:
        if n == "SYNC":
            last_sync = v["Tick"]
        elif last_sync is None:  # the batch of tick 0: its SYNC came before 'log start'
            assert v["Tick"] == 0
        else:
            assert v["Tick"] == last_sync and v["Tick"] % 5 == 0


def test_the_moved_finger_reaches_the_commanded_point(session: dict[str, Any]) -> None:
    targets = _frames(session, "TipTarget_F1")
    moved = [(t, v) for t, v in targets if abs(v["X"] - TARGET_M[0]) < 1e-9]
    assert moved, "no TipTarget_F1 at the commanded point"
    assert moved[0][1]["Y"] == pytest.approx(TARGET_M[1], abs=1e-9)  # mm on the command line -> m on the wire
    t_move = moved[0][0]
    t_seize = next(t for t, v in _frames(session, "FaultInject") if v["Kind"] == 1)
    enc = [(t, v) for t, v in _frames(session, "Encoders_F1") if t_move + 0.8 <= t < t_seize]
    assert len(enc) > 40
    errs = [np.linalg.norm(fk_tip(np.array([v["Q1"], v["Q2"], v["Q3"]]), LINK_M) - TARGET_M) for _, v in enc]
    print(f"finger 1 tip error over the last {len(enc)} ticks before the seizure: max {max(errs) * 1e3:.3f} mm")
    assert max(errs) < TIP_TOL_M
    # and it really moved: at the start the tip was on its contact point, 15 mm further out
    first = _frames(session, "Encoders_F1")[0][1]
    assert np.linalg.norm(fk_tip(np.array([first["Q1"], first["Q2"], first["Q3"]]), LINK_M) - TARGET_M) > 0.015


def test_seizure_shows_as_a_plant_event_and_a_blocked_mask(session: dict[str, Any]) -> None:
    t_seize = next(t for t, v in _frames(session, "FaultInject") if v["Kind"] == 1)
    events = _frames(session, "PlantEvent")
    applied = [(t, v) for t, v in events if v["Event"] == 4]  # fault_applied
    assert [(v["Kind"], v["Finger"], v["Joint"]) for _, v in applied] == [(1, 1, 2)]  # seize, finger 1, joint 2
    assert applied[0][0] > t_seize
    status = _frames(session, "Status_F1")
    assert all(v["BlockedMask"] == 0 for t, v in status if t < t_seize)
    blocked = [t for t, v in status if v["BlockedMask"] & 0b010]
    assert blocked and blocked[0] >= applied[0][0]
    assert all(v["BlockedMask"] == 0 for t, v in _frames(session, "Status_F2") + _frames(session, "Status_F3"))
    # the seized joint stands still while seized
    t_release = next(t for t, v in _frames(session, "FaultInject") if v["Kind"] == 2)
    q2 = [v["Q2"] for t, v in _frames(session, "Encoders_F1") if applied[0][0] + 0.01 < t < t_release]
    assert max(q2) - min(q2) <= 1e-3  # a few encoder LSBs of noise (joint 2 moved 0.28 rad for the move)


def test_release_and_clear_remove_them(session: dict[str, Any]) -> None:
    inject = _frames(session, "FaultInject")
    t_release = next(t for t, v in inject if v["Kind"] == 2)
    cleared = [(t, v) for t, v in _frames(session, "PlantEvent") if v["Event"] == 5]  # fault_cleared
    assert [(v["Kind"], v["Finger"], v["Joint"]) for _, v in cleared] == [(2, 1, 2)]  # release
    assert cleared[0][0] > t_release
    t_clear = next(t for t, v in _frames(session, "NodeCommand_F1") if v["Command"] == 3 and t > t_release)
    after = [v for t, v in _frames(session, "Status_F1") if t > t_clear + 0.05]
    assert after, "no Status_F1 after the clear"
    assert all(v["BlockedMask"] == 0 and not v["Faults"] & 0x4 for v in after)  # JOINT_BLOCKED = 0x4
    assert all(v["State"] == 2 for v in after)  # still operational


SHORT = """\
log start {log}
arm all
wait 0.1
move 2 -5 50
inject seize 2 1
wait 0.3
status 2
log stop
"""


async def test_a_lockstep_script_repeats_byte_for_byte(tmp_path: Path) -> None:
    """Commands between two waits go into one host tick's batch and the simulation only advances while the
    script waits, so the same script on the same rig gives the same log (simulated timestamps)."""
    a = await _session(tmp_path / "a.log", SHORT)
    b = await _session(tmp_path / "b.log", SHORT)
    assert a["status"] == b["status"] == 0, a["err"] + b["err"]
    log_a, log_b = (tmp_path / "a.log").read_bytes(), (tmp_path / "b.log").read_bytes()
    assert len(log_a) > 10000 and log_a == log_b
    assert a["out"].replace("a.log", "b.log") == b["out"]


def test_console_and_rig_as_processes_over_python_can_remote() -> None:
    """`python -m cangrip.hil_sim.bench_rig` and `cangrip console --host` as two OS processes on one remote server."""
    import json
    import subprocess
    import sys

    from cangrip.dbc.remote import start_remote_server

    root = Path(__file__).resolve().parent.parent
    with start_remote_server(0, "virtual:remote") as srv:
        rig = subprocess.Popen([sys.executable, "-m", "cangrip.hil_sim.bench_rig", "--bus", srv.spec], cwd=root,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert rig.stdout is not None and rig.stdout.readline().strip() == "READY"
            con = subprocess.run([sys.executable, "-m", "cangrip", "console", "--bus", srv.spec, "--host",
                                  "--script", "-"], cwd=root, input="arm all\ninject seize 1 2\nwait blocked 1 2 1\n",
                                 capture_output=True, text=True, timeout=120)
        finally:
            rig.terminate()
            out, err = rig.communicate(timeout=120)
    assert con.returncode == 0, con.stderr
    assert "armed F1, F2, F3" in con.stdout and "finger 1 joint 2 blocked at" in con.stdout
    assert rig.returncode == 0, err
    plant = json.loads(out.strip().splitlines()[-1])["plant"]
    assert plant["fault_frames"] == 1 and plant["faults_applied"][0]["kind"] == "seize"
    assert plant["faults_applied"][0]["finger"] == 1 and plant["faults_applied"][0]["joint"] == 2


async def test_monitoring_beside_a_host_node_injects_without_disturbing_it() -> None:
    """Host node + MCUs + plant (lockstep) and a console without --host: it sees the fingers armed, injects a
    seizure that the plant applies and finger 2 reports, and the host still closes every host tick."""
    import asyncio
    import dataclasses

    from cangrip.firmware_py.node import McuNode
    from cangrip.hil_sim.plant_node import PlantNode
    from cangrip.host.node import HostNode

    scenario = dataclasses.replace(load_scenario("default"), faults=[], duration_s=1.6)
    channel = "console-monitor"
    buses = [make_bus(f"virtual:{channel}") for _ in range(6)]
    out, err = io.StringIO(), io.StringIO()
    host = HostNode(buses[0], scenario)
    mcus = [McuNode(buses[1 + i], i + 1) for i in range(3)]
    plant = PlantNode(buses[4], scenario, deadline_s=60.0)  # a liveness guard: no deadline on a loaded machine
    try:
        async with Console(buses[5], scenario=scenario, out=out, err=err, sync_timeout_s=30.0) as c:  # loaded CPU
            tasks: list[asyncio.Task[Any]] = [asyncio.create_task(host.run())]
            tasks += [asyncio.create_task(m.run()) for m in mcus]
            await asyncio.sleep(0)
            ptask = asyncio.create_task(plant.run())
            status = await c.run_lines(["wait state 2 operational 1", "move 1 10 45", "inject seize 2 2",
                                        "wait blocked 2 2 0.5", "status 2"], "mon")
            psum = await ptask
            host.stop()
            for m in mcus:
                m.stop()
            hsum = (await asyncio.gather(*tasks))[0]
    finally:
        for b in buses:
            b.shutdown()
    assert status == 1  # the move line: refused without --host
    assert err.getvalue().splitlines() == ["mon:2: move: needs --host (without it the console only monitors and "
                                           "injects; a host node streams the set-points)"]
    assert "clock: simulated (SYNC ticks)" in out.getvalue() and "finger 2 joint 2 blocked at" in out.getvalue()
    assert "F2 operational" in out.getvalue() and "blocked=joint2" in out.getvalue()
    assert psum.missing_host_ticks == 0 and psum.deadline_waits == 0
    assert [(f["kind"], f["finger"], f["joint"], f["source"]) for f in psum.faults_applied] == [
        ("seize", 2, 2, "frame")]
    assert hsum.rejected == {}  # the console sent nothing on the host's ids


OBJECT = """\
log start {log}
arm all
wait 0.2
object 3 0 0 0.5      # 3 mm along +x in 0.5 s, every finger's target through the grasp
wait done 2
wait 0.5
wait tip 2 0.5 1      # finger 2's measured tip within 0.5 mm of its streamed target
log stop
"""


async def test_object_command_moves_the_object_through_the_grasp(tmp_path: Path) -> None:
    s = await _session(tmp_path / "obj.log", OBJECT)
    assert s["status"] == 0, s["err"]
    assert "the object plan done at" in s["out"] and "finger 2 tip within 0.5 mm of its target" in s["out"]
    poses = _frames(s, "ObjectPose")
    x0, y0 = poses[0][1]["X"], poses[0][1]["Y"]
    x1, y1 = poses[-1][1]["X"], poses[-1][1]["Y"]
    print(f"object moved ({(x1 - x0) * 1e3:.3f}, {(y1 - y0) * 1e3:.3f}) mm for (3, 0) mm commanded")
    assert abs(x1 - x0 - 0.003) < 0.3e-3 and abs(y1 - y0) < 0.3e-3  # the plant's true pose
