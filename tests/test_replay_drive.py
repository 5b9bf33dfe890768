"""Closed-loop replay: a recorded run's host frames drive fresh MCUs and plant; the responses are reproduced.

The golden-log regression of the firmware: `cangrip run` -> `cangrip replay --drive` -> `cangrip diff` (exit 0);
a ConfigWrite rewritten with another omega (codec, valid CRC) -> the diff names the signals that moved.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, format_line, read_log
from cangrip.hil_sim import cli
from cangrip.hil_sim.drive import host_script, reencode

P = dbc.load_protocol()
# the host's frames according to the DBC's senders, read with cantools directly (not through the codec)
_DB = cantools.database.load_file(str(dbc.DEFAULT_DBC))
assert isinstance(_DB, cantools.database.can.Database)
HOST_IDS = {m.frame_id for m in _DB.messages if "Host" in m.senders}

SHORT = """\
name: drive-short
description: 3 fingers, an 8 mm line, finger 2 joint 2 seizes at 0.6 s
duration_s: 0.9
seed: 11
trajectory: {kind: line, delta: [0.008, 0.004, 0.0], start_s: 0.2, end_s: 0.85}
faults:
  - {at_s: 0.6, kind: seize, finger: 2, joint: 2}
"""


def test_host_frames_filed_by_the_sync_they_follow() -> None:
    sync, tt, st, ht = P.encoder("SYNC"), P.encoder("TipTarget", 1), P.encoder("Status", 1), P.encoder("HostTick")
    cw = P.encoder("ConfigWrite", 2)
    status = {"State": 2, "IkStatus": 0, "Faults": 0, "Limits": 0, "MovedPattern": 0, "BlockedMask": 0,
              "TargetSeq": 0, "Distance": 0.0}
    msgs = [
        cw.encode({"ParamId": 4, "Index": 1, "Value": 30.0}),       # before any SYNC: tick -1
        sync.encode({"Tick": 0}), tt.encode({"X": 0.01, "Y": 0.05, "Phi": None}), st.encode(status),
        ht.encode({"Tick": 0}),
        sync.encode({"Tick": 1}), st.encode(status),
        sync.encode({"Tick": 2}), ht.encode({"Tick": 2}), tt.encode({"X": 0.02, "Y": 0.05, "Phi": None}),
    ]
    lines = [format_line(m) for m in msgs] + ["garbage"]
    script = host_script(read_log(lines), P)
    assert {k: [(m.arbitration_id, bytes(m.data)) for m in v] for k, v in script.by_tick.items()} == {
        -1: [(msgs[0].arbitration_id, bytes(msgs[0].data))],
        0: [(msgs[2].arbitration_id, bytes(msgs[2].data)), (msgs[4].arbitration_id, bytes(msgs[4].data))],
        2: [(msgs[8].arbitration_id, bytes(msgs[8].data)), (msgs[9].arbitration_id, bytes(msgs[9].data))],
    }
    assert script.last_tick == 2 and script.frames == 5 and script.has_host_tick
    assert script.per_message == Counter({"TipTarget_F1": 2, "HostTick": 2, "ConfigWrite_F2": 1})
    assert script.bad_lines == ["11: not '(<sec>.<usec>) <iface> <id>#<data>'"]


def test_reencode_keeps_the_counter_and_makes_a_valid_crc() -> None:
    enc = P.encoder("ConfigWrite", 1)
    enc.counter = 200
    msg = enc.encode({"ParamId": 4, "Index": 2, "Value": 30.0}, timestamp=1.5)
    new = reencode(msg, {"Value": 20.0}, P)
    assert new.data[1] == 200 and new.timestamp == 1.5
    info = P.info("ConfigWrite", 1)
    assert info.e2e_data_ids is not None
    # byte 0 is the CRC-8H2F over bytes 1.. and the data ID of the counter's low nibble (docs/protocol.md)
    assert new.data[0] == dbc.crc8h2f(bytes(new.data[1:]) + bytes([info.e2e_data_ids[200 & 0xF]]))
    res = P.decode(new)
    assert isinstance(res, dbc.Accepted) and res.values["Value"] == 20.0 and res.values["Index"] == 2
    with pytest.raises(ValueError, match="has no signal Gain"):
        reencode(msg, {"Gain": 1.0}, P)
    bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(8))
    with pytest.raises(ValueError, match="does not decode: e2e_crc"):
        reencode(bad, {"Value": 1.0}, P)


def _host_lines(path: Path) -> list[tuple[int, bytes]]:
    return [(e.msg.arbitration_id, bytes(e.msg.data)) for e in read_log(path)
            if isinstance(e, LogFrame) and e.msg.arbitration_id in HOST_IDS]


def _responses_by_tick(path: Path) -> dict[int, Counter[tuple[int, bytes]]]:
    """The non-host frames of each SYNC tick as a multiset of (id, bytes)."""
    out: dict[int, Counter[tuple[int, bytes]]] = {}
    tick = -1
    for e in read_log(path):
        assert isinstance(e, LogFrame)
        m = e.msg
        if m.arbitration_id == 0x001:
            tick = int.from_bytes(m.data, "little")
        if m.arbitration_id not in HOST_IDS:
            out.setdefault(tick, Counter())[(m.arbitration_id, bytes(m.data))] += 1
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("drive")
    sc = root / "short.yaml"
    sc.write_text(SHORT)
    assert cli.main(["run", str(sc), "--out", str(root / "rec"), "--no-progress", "--no-plot"]) == 0
    return root / "rec" / "run.log", sc


def test_drive_reproduces_the_recorded_run(recorded: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    log, sc = recorded
    capsys.readouterr()
    rc = cli.main(["replay", str(log), "--drive", "--scenario", str(sc), "--out", str(tmp_path / "e")])
    out = capsys.readouterr().out
    assert rc == 0
    summary = json.loads(out.strip().splitlines()[-1])["summary"]
    new = tmp_path / "e" / "run.log"
    # every host frame went out again, byte for byte, in the recorded order
    assert summary["fed"] == summary["host_frames"] == len(_host_lines(log))
    assert _host_lines(new) == _host_lines(log)
    assert summary["ticks"] == 225 and summary["deadline_waits"] == 0 and summary["forced"] == 0
    # every response of every tick is reproduced exactly, and each host frame is back at its place in the
    # tick: the new log is the recorded one, line for line
    assert _responses_by_tick(new) == _responses_by_tick(log)
    assert new.read_bytes() == log.read_bytes()
    assert cli.main(["diff", str(log), str(new)]) == 0
    assert "no signal out of tolerance" in capsys.readouterr().out
    # the report computed from the new log gives the recorded run's figures; the scenario is kept beside it
    old_r = json.loads((log.parent / "report.json").read_text())
    new_r = json.loads((tmp_path / "e" / "report.json").read_text())
    for key in ("fingers", "faults_injected", "faults_detected", "ticks", "bus"):
        assert new_r[key] == old_r[key], key
    # the object against the original plan; the plan in force is the host's, and a drive has no host
    assert new_r["object"] == {k: v for k, v in old_r["object"].items() if not k.startswith("plan_")}
    assert "plan_rms_error_m" in old_r["object"]
    assert (tmp_path / "e" / "scenario.yaml").exists()
    rc = cli.main(["replay", str(new), "--drive", "--out", str(tmp_path / "e2")])  # finds e/scenario.yaml
    assert rc == 0 and (tmp_path / "e2" / "run.log").read_bytes() == new.read_bytes()


def test_another_gain_is_named_by_the_diff(recorded: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    log, sc = recorded
    omega = int(dbc.ParamId.OMEGA)
    edited = tmp_path / "edited.log"
    changed_at: list[float] = []
    with edited.open("w") as fh:
        for e in read_log(log):
            assert isinstance(e, LogFrame)
            m = e.msg
            res = P.decode(m)
            if (isinstance(res, dbc.Accepted) and res.base == "ConfigWrite" and res.finger == 1
                    and res.values["ParamId"] == omega):
                assert res.values["Value"] != 20.0
                m = reencode(m, {"Value": 20.0}, P)
                changed_at.append(m.timestamp)
            fh.write(format_line(m, e.interface) + "\n")
    assert changed_at, "the recorded run writes omega to finger 1"
    rc = cli.main(["replay", str(edited), "--drive", "--scenario", str(sc), "--out", str(tmp_path / "g")])
    assert rc == 0
    drive_summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]
    assert drive_summary["fed"] == drive_summary["host_frames"]
    rc = cli.main(["diff", str(log), str(tmp_path / "g" / "run.log"), "--json"])
    js = json.loads(capsys.readouterr().out)
    assert rc == 1 and not js["ok"]
    failing = set(js["failing"])
    # finger 1 acknowledges the new value and its torques move first; the physics spreads it to the rest
    assert "ConfigAck_F1.Value" in failing
    assert {"ActuatorTorque_F1.T1", "ActuatorTorque_F1.T2", "ActuatorTorque_F1.T3"} & failing
    by = {s["signal"]: s for s in js["signals"]}
    ack = by["ConfigAck_F1.Value"]
    assert ack["first_values"][0] != 20.0 and ack["first_values"][1] == 20.0
    first_torque = min(by[f"ActuatorTorque_F1.T{j}"]["first_tick"] or 10**9 for j in (1, 2, 3))
    first_other = min((s["first_tick"] for k, s in by.items() if k.startswith("ActuatorTorque_F")
                       and not k.startswith("ActuatorTorque_F1") and s["first_tick"] is not None), default=10**9)
    assert first_torque <= first_other
    assert int(max(changed_at) * 250) <= first_torque  # nothing moves before the changed command


def test_drive_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nosync = tmp_path / "nosync.log"
    nosync.write_text(format_line(P.encoder("HostTick").encode({"Tick": 0})) + "\n")
    assert cli.main(["replay", str(nosync), "--drive", "--out", str(tmp_path / "o")]) == 2
    assert "no SYNC frame" in capsys.readouterr().err
    assert cli.main(["replay", str(nosync), "--drive"]) == 2
    assert "--out DIR is needed" in capsys.readouterr().err
    assert cli.main(["replay", str(tmp_path / "missing.log"), "--drive", "--out", str(tmp_path / "o")]) == 2
    assert "missing.log" in capsys.readouterr().err
    one = tmp_path / "one.log"
    one.write_text(format_line(P.encoder("SYNC").encode({"Tick": 0})) + "\n")
    assert cli.main(["replay", str(one), "--drive", "--scenario", "default", "--out", str(tmp_path)]) == 2
    assert "would overwrite" in capsys.readouterr().err
    assert cli.main(["replay", str(one), "--drive", "--out", str(tmp_path / "o")]) == 2  # no silent default
    assert "no scenario.yaml beside it: give --scenario" in capsys.readouterr().err
    (tmp_path / "scenario.yaml").write_text("name: recorded\nseed: 7\n")
    assert cli.main(["replay", str(one), "--drive", "--scenario", "hold", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--scenario hold is not what" in err and "was recorded with" in err and "seed" in err
    bad_sc = tmp_path / "bad.yaml"
    bad_sc.write_text("duration_s: fast\n")
    assert cli.main(["replay", str(one), "--drive", "--scenario", str(bad_sc), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and len(err.strip().splitlines()) == 1


async def test_feeder_puts_host_frames_after_their_predecessors(vchannel: str) -> None:
    """The recorded TipTarget followed a Status: re-sent only after the Status comes again, or, if it never
    comes, after the grace time (counted as forced); HostTick last either way."""
    import asyncio

    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.drive import HostFeeder

    sync, st, tt, ht = P.encoder("SYNC"), P.encoder("Status", 1), P.encoder("TipTarget", 1), P.encoder("HostTick")
    status = st.encode({"State": 2, "IkStatus": 0, "Faults": 0, "Limits": 0, "MovedPattern": 0, "BlockedMask": 0,
                        "TargetSeq": 0, "Distance": 0.0})
    rec = [sync.encode({"Tick": 0}), status, tt.encode({"X": 0.01, "Y": 0.05, "Phi": None}),
           ht.encode({"Tick": 0}), sync.encode({"Tick": 1})]
    script = host_script(read_log([format_line(m) for m in rec]), P)
    assert script.after[0] == [{status.arbitration_id: 1}, {status.arbitration_id: 1}]
    want = [(m.arbitration_id, bytes(m.data)) for m in rec[2:4]]

    async def run(send_status: bool) -> tuple[list[tuple[int, bytes]], int, bool]:
        peer = make_bus(f"virtual:{vchannel}")
        feeder = HostFeeder(make_bus(f"virtual:{vchannel}"), script, proto=P, grace_s=0.5)
        task = asyncio.create_task(feeder.run())
        try:
            await feeder.ready.wait()
            peer.send(rec[0])
            await asyncio.sleep(0.05)  # the feeder has seen SYNC(0) (2 ms poll) and holds its batch back
            early = peer.recv(timeout=0)
            if send_status:
                peer.send(status)
            got: list[tuple[int, bytes]] = []
            while len(got) < 2:
                m = peer.recv(timeout=0)
                if m is None:
                    await asyncio.sleep(0.005)
                    continue
                got.append((m.arbitration_id, bytes(m.data)))
            feeder.stop()
            summary = await asyncio.wait_for(task, timeout=5)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            feeder.bus.shutdown()
            peer.shutdown()
        return got, summary.forced, early is None

    got, forced, held = await run(send_status=True)
    assert got == want and forced == 0 and held
    got, forced, held = await run(send_status=False)
    assert got == want and forced == 2 and held


async def test_mcus_built_with_another_estimator_tuning_are_named(recorded: tuple[Path, Path], tmp_path: Path) -> None:
    """The other route to a firmware change: every MCU constructed with settings no ConfigWrite touches
    (Kalman process noise x100): the drive runs, the diff names the estimates and what follows from them."""
    from dataclasses import replace

    from cangrip.firmware_py.node import NodeConfig
    from cangrip.firmware_py.wire import default_settings
    from cangrip.hil_sim.diff import diff_logs
    from cangrip.hil_sim.drive import drive, load_host_script, scenario_for

    log, sc = recorded
    script = load_host_script(log, P)
    scenario = scenario_for(log, sc, script)
    base = default_settings(P.control_period_s, 0.02, 0.1)
    est = base.mcu.estimator
    tuned = replace(base, mcu=replace(base.mcu, estimator=replace(est, accel_psd=est.accel_psd * 100)))
    result = await drive(script, scenario, tmp_path / "k", proto=P, mcu_config=NodeConfig(settings=tuned))
    assert result.summaries["feeder"]["sent"] == script.frames
    diff, bad = diff_logs(log, result.log_path, proto=P)
    assert not bad and not diff.ok
    failing = set(diff.failing())
    assert {f"JointMeasured_F{f}.Q{j}" for f in (1, 2, 3) for j in (1, 2, 3)} & failing
    # what the new tuning cannot change: the acknowledged configuration values
    assert not {k for k in failing if k.startswith("ConfigAck")}
