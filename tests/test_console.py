"""`cangrip console` without a plant: the script parser (bad lines named), help, completion, frames on the wire
(decoded with cantools straight from the DBC) and log start/stop (read back with python-can's own reader)."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
from console_harness import mini_plant, run_script

from cangrip import dbc
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim import console as con
from cangrip.hil_sim.console import Console, ConsoleError, parse_line
from cangrip.hil_sim.console.shell import _completer

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))


# ---- parser ----------------------------------------------------------------------------------------------


def test_blank_and_comment_lines_are_nothing() -> None:
    assert parse_line("") is None
    assert parse_line("   # a comment") is None


def test_lengths_are_mm_unless_suffixed() -> None:
    a = parse_line("move 1 10 45").args  # type: ignore[union-attr]
    assert (a["x_m"], a["y_m"], a["phi_rad"]) == (pytest.approx(0.010), pytest.approx(0.045), None)
    a = parse_line("move 2 0.01m -12.5mm 90deg  # comment").args  # type: ignore[union-attr]
    assert a["finger"] == 2
    assert (a["x_m"], a["y_m"]) == (pytest.approx(0.01), pytest.approx(-0.0125))
    assert a["phi_rad"] == pytest.approx(math.pi / 2)
    a = parse_line("object 5 -3 0.1 2").args  # type: ignore[union-attr]
    assert (a["dx_m"], a["dy_m"], a["dtheta_rad"], a["duration_s"]) == pytest.approx((0.005, -0.003, 0.1, 2.0))
    assert parse_line("wait 250ms").args["seconds"] == pytest.approx(0.25)  # type: ignore[union-attr]


def test_inject_and_node_commands_take_all() -> None:
    a = parse_line("inject seize all 2").args  # type: ignore[union-attr]
    assert (a["kind"], a["finger"], a["joint"], a["param"]) == ("seize", 0, 2, 0.0)
    a = parse_line("inject encoder_noise 3 all 0.01").args  # type: ignore[union-attr]
    assert (a["finger"], a["joint"], a["param"]) == (3, 0, 0.01)
    assert parse_line("reset all").args == {"finger": 0}  # type: ignore[union-attr]


@pytest.mark.parametrize(("line", "names"), [
    ("bogus 1 2", ["unknown command 'bogus'"]),
    ("move 1 10", ["move:", "expected 3..4 argument(s), got 2"]),
    ("move 4 10 20", ["move:", "FINGER", "'4'", "usage: move FINGER X Y [mm|m] [PHI] [force]"]),
    ("move 1 ten 20", ["move:", "X:", "'ten'"]),
    ("move 1 10 20km", ["move:", "Y:", "'20km'"]),
    ("inject melt 1 2", ["inject:", "KIND", "'melt'", "seize"]),
    ("inject seize 1 4", ["inject:", "JOINT", "'4'"]),
    ("config 1 gain 3", ["config:", "PARAM", "'gain'", "omega"]),
    ("wait state 1 flying", ["wait:", "STATE", "'flying'", "operational"]),
    ("wait -1", ["wait:", "SECONDS", ">= 0"]),
    ("wait blocked 1", ["wait:", "expected 2..3"]),
    ("log begin x", ["log:", "log start FILE"]),
    ("move 1 'unterminated", ["cannot split the line"]),
    ("watch 0", ["watch:", "N (host periods)"]),
])
def test_bad_lines_say_what_and_where(line: str, names: list[str]) -> None:
    with pytest.raises(ConsoleError) as exc:
        parse_line(line, 7, n_fingers=3)
    msg = str(exc.value)
    assert "\n" not in msg
    for n in names:
        assert n in msg, msg


def test_finger_count_comes_from_the_scenario() -> None:
    assert parse_line("status 5", n_fingers=5).args == {"finger": 5}  # type: ignore[union-attr]
    with pytest.raises(ConsoleError, match=r"1\.\.2"):
        parse_line("status 3", n_fingers=2)


def test_help_lists_every_command_and_shows_one() -> None:
    text = con.help_text()
    for name in con.SPECS:
        assert f"\n  {name}" in text, name
    one = con.help_text("inject")
    assert one.startswith("inject KIND FINGER|all [JOINT|all] [PARAM]") and "FaultInject" in one
    # the fault kinds and parameters the parser takes are the DBC's VAL_ tables
    kind = DB.get_message_by_name("FaultInject").get_signal_by_name("Kind")
    assert set(con.fault_kinds()) == {str(v) for v in kind.choices.values()}


def test_completion_offers_commands_then_their_words(monkeypatch: pytest.MonkeyPatch) -> None:
    import readline

    complete = _completer(3)
    monkeypatch.setattr(readline, "get_line_buffer", lambda: "inj")
    assert complete("inj", 0) == "inject " and complete("inj", 1) is None
    monkeypatch.setattr(readline, "get_line_buffer", lambda: "inject se")
    assert complete("se", 0) == "seize "
    monkeypatch.setattr(readline, "get_line_buffer", lambda: "wait bl")
    assert complete("bl", 0) == "blocked "


# ---- scripts against a bus without a plant (wall clock) ------------------------------------------------


async def _run(vchannel: str, script: str, *, strict: bool = False, host: bool = False,
               peer_frames: list[can.Message] | None = None) -> tuple[int, str, str, list[can.Message]]:
    """Run a script on a virtual channel with a peer bus; returns status, stdout, stderr, frames the peer got."""
    return await run_script(make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}"), script,
                            strict=strict, host=host, before=peer_frames or ())


async def test_a_bad_line_is_named_and_the_script_goes_on(vchannel: str) -> None:
    status, out, err, _ = await _run(vchannel, "echo one\n\nmove 1\n# fine\necho two\nfrobnicate\necho three\n")
    assert status == 1
    assert [ln for ln in out.splitlines() if not ln.startswith("clock")] == ["one", "two", "three"]
    assert err.splitlines() == [
        "s.txt:3: move: expected 3..4 argument(s), got 1 (usage: move FINGER X Y [mm|m] [PHI] [force])",
        "s.txt:6: unknown command 'frobnicate' (try: help)",
    ]


async def test_strict_stops_at_the_first_bad_line(vchannel: str) -> None:
    status, out, err, _ = await _run(vchannel, "echo one\nwait blocked 9 1\necho two\n", strict=True)
    assert status == 1 and "two" not in out and "s.txt:2: wait: FINGER" in err


async def test_clean_script_exits_0_and_says_the_clock(vchannel: str) -> None:
    status, out, err, _ = await _run(vchannel, "echo hi\nwait 0.02\nquit\necho never\n")
    assert status == 0 and err == ""
    assert out.splitlines() == ["clock: wall (no SYNC seen)", "hi", "waited 0.02 s (wall)"]  # each command says


async def test_setpoints_need_host_mode(vchannel: str) -> None:
    status, _, err, _ = await _run(vchannel, "move 1 10 45\nforce 1 0 1\nobject 1 0\n")
    assert status == 1
    assert err.count("needs --host") == 3


async def test_a_until_wait_times_out_as_an_error(vchannel: str) -> None:
    status, _, err, _ = await _run(vchannel, "wait blocked 1 2 0.05\n")
    assert status == 1 and "finger 1 joint 2 blocked: not reached within 0.05 s (wall)" in err


async def test_commands_go_on_the_wire_as_the_dbc_defines_them(vchannel: str) -> None:
    """Without a plant, commands are sent at once; decode them with cantools from the DBC file."""
    status, _, err, got = await _run(vchannel, "inject seize 2 3 0.5\nstart all\nclear 1\ninject clear all\n")
    assert status == 0, err
    decoded: list[tuple[str, Any]] = [(DB.get_message_by_frame_id(m.arbitration_id).name,
                                       DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False))
                                      for m in got]
    names = [n for n, _ in decoded]
    assert names == ["FaultInject", "NodeCommand_F1", "NodeCommand_F2", "NodeCommand_F3", "NodeCommand_F1",
                     "FaultInject"]
    fi = decoded[0][1]
    assert (fi["Finger"], fi["Joint"], fi["Kind"], fi["Param"]) == (2, 3, 1, 0.5)  # VAL_ seize = 1
    assert [d["Command"] for _, d in decoded[1:5]] == [1, 1, 1, 3]  # start = 1, clear_faults = 3
    assert (decoded[5][1]["Finger"], decoded[5][1]["Kind"]) == (0, 10)  # every finger, clear = 10
    # each frame id has its own E2E counter, starting at 0 and advancing per frame of that id
    assert [d["Counter"] for n, d in decoded if n == "FaultInject"] == [0, 1]
    assert [d["Counter"] for n, d in decoded if n == "NodeCommand_F1"] == [0, 1]
    # and every frame passes the receiving side's checks (CRC, length, range) of a finger / the plant
    rx = dbc.load_protocol().receiver({"FaultInject", *dbc.load_protocol().names(["NodeCommand"], [1, 2, 3])})
    assert all(isinstance(rx.receive(m), dbc.Accepted) for m in got)


async def test_status_shows_what_the_fingers_said(vchannel: str) -> None:
    proto = dbc.load_protocol()
    st = proto.encoder("Status", 2).encode({"State": 2, "IkStatus": 2, "Faults": 4 | 1, "Limits": 2,
                                            "MovedPattern": 5, "BlockedMask": 2, "TargetSeq": 9,
                                            "Distance": 0.00123})
    enc = proto.encoder("Encoders", 2).encode({"Q1": 0.0, "Q2": math.pi / 2, "Q3": 0.0, "Transducer1": 0,
                                               "Transducer2": 1, "Transducer3": 0})
    bad = can.Message(arbitration_id=st.arbitration_id, data=b"\x00\x01", is_extended_id=False)
    status, out, _, _ = await _run(vchannel, "wait 0.05\nstatus 2\n", peer_frames=[st, enc, bad])
    assert status == 0
    assert ("F2 operational  ik=impossible_blocking  faults=COMMAND_TIMEOUT|JOINT_BLOCKED  limits=ON_STOP  "
            "blocked=joint2  moved=joint1|joint3  seq=9  dist=1.230 mm") in out
    # tip of (0, pi/2, 0) with 40 mm links: (0 + 40 + 40, 40 + 0 + 0) mm
    assert "tip: measured (+80.00, +40.00) mm" in out
    assert "rejected: wrong_length 1" in out


async def test_log_start_stop_records_what_was_heard_and_sent(vchannel: str, tmp_path: Path) -> None:
    log = tmp_path / "c.log"
    frames = [can.Message(arbitration_id=0x7F0 + i, data=bytes([i, 2 * i]), is_extended_id=False)
              for i in range(3)]
    bus, peer = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    out, err = io.StringIO(), io.StringIO()
    try:
        async with Console(bus, out=out, err=err, sync_timeout_s=0.05) as c:
            status = await c.run_lines([f"log start {log}", "wait 0.01"], "a")
            for m in frames[:2]:
                peer.send(m)
            status |= await c.run_lines(["wait 0.05", "inject seize 1 1", "log stop", "log stop"], "b")
            peer.send(frames[2])  # after log stop: not recorded
            status2 = await c.run_lines(["wait 0.05"], "c")
    finally:
        bus.shutdown()
        peer.shutdown()
    assert status == 1 and status2 == 0  # the second 'log stop' is an error: no log is being written
    assert "b:4: log: no log is being written" in err.getvalue()
    assert "log stopped: 3 frames" in out.getvalue()
    with can.CanutilsLogReader(log) as reader:  # python-can's own reader, not dbc.candump
        back = list(reader)
    assert [(m.arbitration_id, bytes(m.data)) for m in back[:2]] == [(m.arbitration_id, bytes(m.data))
                                                                      for m in frames[:2]]
    assert DB.get_message_by_frame_id(back[2].arbitration_id).name == "FaultInject"
    assert len(back) == 3


async def test_log_to_an_unwritable_path_is_a_line_error(vchannel: str, tmp_path: Path) -> None:
    status, _, err, _ = await _run(vchannel, f"log start {tmp_path}/no/such/dir/x.log\n")
    assert status == 1 and "s.txt:1: log: cannot write" in err and err.count("\n") == 1


# ---- the pure core: a host tick's batch and the object move through the grasp --------------------------


def _expected_local_targets(pose: tuple[float, float, float], n: int = 3, r: float = 0.025,
                            base_r: float = 0.085) -> np.ndarray:
    """Contact i at polar angle pi + 2 pi i / n on the disc, base base_r out along the same ray, the base's +y
    axis along the inward normal (paper heading from +y towards +x); the contact moved with the object."""
    out = []
    x, y, th = pose
    for i in range(n):
        a = math.pi + 2 * math.pi * i / n
        c0 = np.array([r * math.cos(a), r * math.sin(a)])
        c = np.array([math.cos(th) * c0[0] - math.sin(th) * c0[1] + x,
                      math.sin(th) * c0[0] + math.cos(th) * c0[1] + y])
        b = np.array([base_r * math.cos(a), base_r * math.sin(a)])
        h = math.atan2(-math.cos(a), -math.sin(a))
        w = c - b
        out.append([w @ np.array([math.cos(h), -math.sin(h)]), w @ np.array([math.sin(h), math.cos(h)])])
    return np.array(out)


def test_object_move_streams_every_fingers_target_through_the_grasp() -> None:
    from cangrip.hil_sim.geometry import grasp_from_scenario
    from cangrip.hil_sim.scenario import load_scenario

    proto = dbc.load_protocol()
    core = con.ConsoleCore(proto, host=True, grasp=grasp_from_scenario(load_scenario("default")))
    core.on_frame(proto.encoder("SYNC").encode({"Tick": 0}))
    core.move_object((0.005, -0.003, 0.1), 0.2)  # min-jerk over 0.2 s from tick 0
    core.node_command(2, dbc.NodeCommand.CLEAR_FAULTS)
    targets: dict[int, np.ndarray] = {}
    for k in range(0, 101, 5):
        batch = core.batch(k)
        names = [DB.get_message_by_frame_id(m.arbitration_id).name for m in batch]
        assert names[-1] == "HostTick" and DB.decode_message(batch[-1].arbitration_id, bytes(batch[-1].data))[
            "Tick"] == k
        if k == 0:
            assert names[0] == "NodeCommand_F2"  # queued commands first, then the stream, then HostTick
        tips = np.array([[DB.decode_message(m.arbitration_id, bytes(m.data))[s] for s in ("X", "Y")]
                         for m in batch if DB.get_message_by_frame_id(m.arbitration_id).name.startswith("TipTarget")])
        assert tips.shape == (3, 2)
        targets[k] = tips
    assert targets[0] == pytest.approx(_expected_local_targets((0.0, 0.0, 0.0)), abs=0.02)  # near the start
    # tick 20 streams the pose at 0.08 + 0.02 (one host period ahead) s = half of 0.2 s: min-jerk s = 1/2
    assert targets[20] == pytest.approx(_expected_local_targets((0.0025, -0.0015, 0.05)), abs=1e-5)
    assert targets[100] == pytest.approx(_expected_local_targets((0.005, -0.003, 0.1)), abs=1e-5)
    assert core.plan is None and core.pose_cmd == pytest.approx([0.005, -0.003, 0.1])
    assert _expected_local_targets((0.0, 0.0, 0.0)) == pytest.approx(np.array([[0.0, 0.06]] * 3), abs=1e-12)


def test_start_without_a_target_holds_the_measured_tip() -> None:
    proto = dbc.load_protocol()
    core = con.ConsoleCore(proto, host=True)
    core.on_frame(proto.encoder("SYNC").encode({"Tick": 0}))
    core.node_command(1, dbc.NodeCommand.START)
    q = (0.3, -0.6, 0.2)
    core.on_frame(proto.encoder("Encoders", 1).encode({"Q1": q[0], "Q2": q[1], "Q3": q[2], "Transducer1": 0,
                                                       "Transducer2": 0, "Transducer3": 0}))
    batch = core.batch(5)
    tt = [m for m in batch if DB.get_message_by_frame_id(m.arbitration_id).name == "TipTarget_F1"]
    v = DB.decode_message(tt[0].arbitration_id, bytes(tt[0].data))
    a = np.cumsum(q)
    assert (v["X"], v["Y"]) == pytest.approx((0.04 * np.sin(a).sum(), 0.04 * np.cos(a).sum()), abs=2e-5)
    core.node_command(1, dbc.NodeCommand.STOP)  # a stopped finger is not streamed any more
    names = [DB.get_message_by_frame_id(m.arbitration_id).name for m in core.batch(10)]
    assert names == ["NodeCommand_F1", "HostTick"]


async def test_traj_loads_a_file_and_names_a_bad_one(vchannel: str, tmp_path: Path) -> None:
    good = tmp_path / "t.csv"
    good.write_text("t,x,y,theta\n0,0,0,0\n0.5,0.004,0,0\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,theta\n0,0,0,0\n0.5,abc,0,0\n")
    status, out, err, _ = await _run(vchannel, f"traj {good}\ntraj {bad}\ntraj {tmp_path}/none.csv\n", host=True)
    assert status == 1
    assert f"streaming {good}: 0.5 s" in out
    lines = err.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("s.txt:2: traj: ") and "bad.csv:3" in lines[0] and "'x'" in lines[0]
    assert lines[1].startswith("s.txt:3: traj: ") and "none.csv" in lines[1]


def test_cli_runs_a_script_on_its_own_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cangrip.hil_sim import cli

    script = tmp_path / "s.txt"
    script.write_text("arm all\nwait 0.1\nstatus 1\n")
    assert cli.main(["console", "--rig", "--script", str(script)]) == 0
    out = capsys.readouterr().out
    assert "armed F1, F2, F3" in out and "F1 operational" in out
    script.write_text("status\nwait state 1 operational 0.1\n")  # never armed: stays in preop
    assert cli.main(["console", "--rig", "--script", str(script)]) == 1
    assert "s.txt:2: wait: finger 1 in state operational: not reached within 0.1 s" in capsys.readouterr().err
    assert cli.main(["console", "--script", str(script)]) == 2  # no --bus, no --rig
    assert "--bus SPEC is required" in capsys.readouterr().err


# ---- the host-tick protocol against a minimal lockstep plant (docs/runtime.md) --------------------------


async def _mini_plant(bus: can.BusABC, ticks: int, batches: dict[int, list[str]]) -> None:
    """SYNC(k) every tick; on host ticks (k % 5 == 0) wait for HostTick(k), recording the frames before it."""
    await mini_plant(bus, ticks, lambda k, name, _m: batches.setdefault(k, []).append(name))


async def test_commands_between_waits_share_one_host_tick_batch(vchannel: str) -> None:
    import asyncio

    bus, plant_bus = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    out, err = io.StringIO(), io.StringIO()
    batches: dict[int, list[str]] = {}
    try:
        async with Console(bus, out=out, err=err, host=True) as c:
            plant = asyncio.create_task(_mini_plant(plant_bus, 31, batches))
            status = await c.run_lines(["wait 0.02", "inject seize 1 2", "inject release 1 2", "wait 40ms",
                                        "clear all", "wait 0.001"], "s")
            await plant
    finally:
        bus.shutdown()
        plant_bus.shutdown()
    assert status == 0, err.getvalue()
    assert "clock: simulated (SYNC ticks); acting as the host (HostTick)" in out.getvalue()
    # wait 0.02 s = 5 ticks from tick 0; 40 ms = 10 ticks from tick 5; 1 ms rounds up to the next host tick
    assert batches[0] == ["HostTick"]
    assert batches[5] == ["FaultInject", "FaultInject", "HostTick"]
    assert batches[10] == ["HostTick"]
    assert batches[15] == ["NodeCommand_F1", "NodeCommand_F2", "NodeCommand_F3", "HostTick"]
    assert all(batches[k] == ["HostTick"] for k in (20, 25, 30))  # after the script: HostTick goes on


async def test_a_wait_fails_when_the_plant_stops(vchannel: str) -> None:
    import asyncio

    bus, plant_bus = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    err = io.StringIO()
    batches: dict[int, list[str]] = {}
    try:
        async with Console(bus, out=io.StringIO(), err=err, host=True, sync_timeout_s=0.2) as c:
            plant = asyncio.create_task(_mini_plant(plant_bus, 3, batches))
            status = await c.run_lines(["wait 1"], "s")
            await plant
    finally:
        bus.shutdown()
        plant_bus.shutdown()
    assert status == 1 and "s:1: wait: no SYNC for 0.2 s: the plant stopped" in err.getvalue()


def test_values_out_of_range_are_refused_with_the_range_never_clamped() -> None:
    """`inject encoder_noise 1 1 1e30` was saturated to 1000 and `object 1e9 0` sent the fingers out of
    reach; both are refused, and nothing is queued."""
    from cangrip.hil_sim.geometry import grasp_from_scenario
    from cangrip.hil_sim.scenario import load_scenario

    proto = dbc.load_protocol()
    core = con.ConsoleCore(proto, host=True, grasp=grasp_from_scenario(load_scenario("default")))
    core.on_frame(proto.encoder("SYNC").encode({"Tick": 0}))
    param = next(s for s in proto.info("FaultInject", None).signals if s.name == "Param")
    with pytest.raises(ConsoleError, match=rf"FaultInject.Param = 1e\+30 .*outside the DBC's \[{param.minimum:g}, "):
        core.fault_inject(con.fault_kinds()["encoder_noise"], 1, 1, 1e30)
    with pytest.raises(ConsoleError, match=r"object: the end pose \(1e\+12 mm, 0 mm, 0 rad\) is out of the fingers'"):
        core.move_object((1e9, 0.0, 0.0), 1.0)
    assert core.plan is None
    assert [DB.get_message_by_frame_id(m.arbitration_id).name for m in core.batch(0)] == ["HostTick"]


def test_an_overlong_line_is_refused_before_it_is_split() -> None:
    with pytest.raises(ConsoleError, match=r"line of 2000000 characters: at most 4096"):
        parse_line("status " + "x" * (2_000_000 - 7))
