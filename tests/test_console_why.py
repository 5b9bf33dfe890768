"""`why F` (the MCU's FaultDetail frames in words), `watch MESSAGE.SIGNAL ...` and the DBC names in tab completion.

Truths: the faults the console injects at a known finger and joint, the tick the plant reports applying them
(PlantEvent fault_applied in the console's candump log), the frames of that log decoded with cantools straight
from dbc/gripper.dbc (names, values, the SYNC tick each frame follows), and the DBC's own message and signal
names for completion.
"""

from __future__ import annotations

import itertools
import os
import re
import sys
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from cangrip import dbc
from cangrip.hil_sim import cli
from cangrip.hil_sim.console import ConsoleError, parse_line
from cangrip.hil_sim.console.shell import _completer, sparkline
from cangrip.hil_sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))
RATE_HZ = load_scenario("default").control_rate_hz


def _frames(log: Path) -> list[tuple[int, str, dict[str, Any]]]:
    """(SYNC tick the frame follows, message name, values with choice names) of every frame of the log."""
    with can.CanutilsLogReader(log) as reader:
        msgs = list(reader)
    out, tick = [], -1
    for m in msgs:
        msg = DB.get_message_by_frame_id(m.arbitration_id)
        v = msg.decode(bytes(m.data))
        if msg.name == "SYNC":
            tick = int(v["Tick"])
        out.append((tick, msg.name, v))
    return out


def _applied(frames: list[tuple[int, str, dict[str, Any]]], finger: int, joint: int, kind: str) -> int:
    """The tick of the plant's PlantEvent fault_applied for this fault (the plant's own report)."""
    return next(int(v["Tick"]) for _, n, v in frames if n == "PlantEvent" and str(v["Event"]) == "fault_applied"
                and int(v["Finger"]) == finger and int(v["Joint"]) == joint and str(v["Kind"]) == kind)


def test_why_explains_the_faults_injected_and_watch_samples_what_the_bus_said(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "s.log"
    script = tmp_path / "s.txt"
    script.write_text(f"""\
speed max
arm all
log start {log}
why 2
step 10
inject seize 2 2
run until fault 2
why 2
watch JointMeasured_F2.Q2 Status_F2.Faults 1 4
inject encoder_nan 1 3
run until fault 1
why 1
log stop
""")
    assert cli.main(["console", "--rig", "--script", str(script)]) == 0
    out = capsys.readouterr().out
    frames = _frames(log)
    assert "F2 latched faults now: -; no FaultDetail heard" in out  # before any fault
    # the seizure: the MCU's FaultDetail_F2, as cantools decodes it from the log
    k_seize = _applied(frames, 2, 2, "seize")
    (d2,) = [(k, v) for k, n, v in frames if n == "FaultDetail_F2"]
    k2, v2 = d2
    assert (str(v2["Fault"]), v2["Joint"], str(v2["Reason"])) == ("JOINT_BLOCKED", 2, "blocked_transducer")
    assert v2["TickLow"] == k2 % 65536  # its tick is the tick of the SYNC it follows
    assert k_seize <= k2 <= k_seize + 1  # the transducer fires with the seizure: that tick's Encoders frame
    said2 = (f"F2: JOINT_BLOCKED at t={k2 / RATE_HZ:.3f} s (tick {k2}): joint 2 blocked: its blocked-joint "
             f"transducer fired [blocked_transducer]")
    lines = out.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("a fault latched on F2 (F2 JOINT_BLOCKED)"))
    assert lines[at + 1] == f"  {said2}"  # 'run until fault' says what latched it, as 'why' does
    assert f"  {said2}" in lines[at + 2:]  # ... and 'why 2'
    # the encoder NaN on finger 1 joint 3: SENSOR_FAULT, that joint, no value
    k_nan = _applied(frames, 1, 3, "encoder_nan")
    (d1,) = [(k, v) for k, n, v in frames if n == "FaultDetail_F1"]
    k1, v1 = d1
    assert (str(v1["Fault"]), v1["Joint"], str(v1["Reason"])) == ("SENSOR_FAULT", 3, "encoder_nan")
    assert str(v1["Value"]) == str(v1["Limit"]) == "NoValue" and k_nan <= k1 <= k_nan + 1
    assert (f"F1: SENSOR_FAULT at t={k1 / RATE_HZ:.3f} s (tick {k1}): encoder joint 3 gave no valid reading "
            f"(NaN / NoValue) [encoder_nan]") in out
    assert "F1 latched faults now: SENSOR_FAULT:" in out
    # watch: 4 samples, one host period apart, each the last value the bus carried by then
    rows = re.findall(r"^(\d+\.\d{3}) s  JointMeasured_F2\.Q2=(\S+) rad  Status_F2\.Faults=(\S+)$", out, re.M)
    assert len(rows) == 4
    ticks = [round(float(t) * RATE_HZ) for t, _, _ in rows]
    assert [b - a for a, b in itertools.pairwise(ticks)] == [5, 5, 5]
    for tick, (_, q2, faults) in zip(ticks, rows, strict=True):
        last = [v for k, n, v in frames if n == "JointMeasured_F2" and k <= tick][-1]
        assert float(q2) == pytest.approx(last["Q2"], abs=1e-9)
        status = [v for k, n, v in frames if n == "Status_F2" and k <= tick][-1]
        assert faults == str(status["Faults"]) == "JOINT_BLOCKED"


def test_a_seizure_its_transducer_misses_is_explained_by_the_residual_with_its_values(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The transducer stuck free, the joint seized, the object moved: the motion residual latches it, after at
    least its documented 0.1 s of evidence (BlockConfig.detect_s), with the error against its 0.02 rad."""
    log = tmp_path / "r.log"
    script = tmp_path / "s.txt"
    script.write_text(f"""\
speed max
arm all
log start {log}
inject transducer_stuck 2 2
inject seize 2 2
object 5 3 0 1
run until fault 2
log stop
why 2
""")
    assert cli.main(["console", "--rig", "--script", str(script)]) == 0
    out = capsys.readouterr().out
    frames = _frames(log)
    k_seize = _applied(frames, 2, 2, "seize")
    (d,) = [(k, v) for k, n, v in frames if n == "FaultDetail_F2"]
    k, v = d
    assert (str(v["Fault"]), v["Joint"], str(v["Reason"])) == ("JOINT_BLOCKED", 2, "blocked_residual")
    assert k - k_seize >= round(0.1 * RATE_HZ)
    assert v["Limit"] == pytest.approx(0.02) and v["Value"] >= v["Limit"]
    assert (f"F2: JOINT_BLOCKED at t={k / RATE_HZ:.3f} s (tick {k}): joint 2 blocked by the motion residual: "
            f"error {v['Value']:.4f} rad >= 0.0200 rad under torque, still, growing [blocked_residual]") in out


def test_watch_and_why_parse_and_refuse_bad_arguments() -> None:
    assert parse_line("watch JointMeasured_F2.Q2 2 7").args == {  # type: ignore[union-attr]
        "every": 2, "count": 7, "signals": ["JointMeasured_F2.Q2"]}
    assert parse_line("watch 3").args == {"every": 3, "count": 10, "signals": []}  # type: ignore[union-attr]
    assert parse_line("why 2").args == {"finger": 2, "last": 5}  # type: ignore[union-attr]
    for bad, why in (("watch Q2", "'Q2': expected MESSAGE.SIGNAL"), ("why", "expected 1..2 argument(s), got 0"),
                     ("why 4", "FINGER: expected an integer 1..3"), ("watch 1 2 3", "N (host periods)")):
        with pytest.raises(ConsoleError, match=re.escape(why)):
            parse_line(bad)


@pytest.mark.parametrize(("line", "said"), [
    ("watch JointMesured_F2.Q2", "no message 'JointMesured_F2' in gripper.dbc; did you mean JointMeasured_F2"),
    ("watch JointMeasured_F2.Q9", "JointMeasured_F2 has no signal 'Q9'; did you mean Q"),
])
def test_watch_of_an_unknown_signal_is_refused_with_a_did_you_mean(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], line: str, said: str) -> None:
    script = tmp_path / "s.txt"
    script.write_text(line + "\n")
    assert cli.main(["console", "--rig", "--script", str(script)]) == 1
    err = capsys.readouterr().err
    assert f"s.txt:1: watch: {said}" in err and len(err.strip().splitlines()) == 1


def test_completion_offers_the_dbc_s_message_signal_and_value_names(monkeypatch: pytest.MonkeyPatch) -> None:
    import readline

    complete = _completer(3)

    def all_of(buf: str) -> list[str]:
        monkeypatch.setattr(readline, "get_line_buffer", lambda: buf)
        text = "" if buf.endswith(" ") else buf.split()[-1]
        out, i = [], 0
        while (hit := complete(text, i)) is not None:
            out.append(hit)
            i += 1
        return out

    names = [m.name for m in DB.messages]
    assert all_of("send TipT") == [f"{n} " for n in names if n.startswith("TipT")] and len(all_of("send TipT")) == 8
    tip = DB.get_message_by_name("TipTarget_F2")
    assert all_of("send TipTarget_F2 ") == [f"{s.name}=" for s in tip.signals if s.name not in ("CRC", "Counter")]
    cmd = DB.get_message_by_name("NodeCommand_F1").get_signal_by_name("Command")
    assert all_of("send NodeCommand_F1 Command=st") == [f"Command={v} " for v in cmd.choices.values()
                                                        if str(v).startswith("st")]
    assert all_of("watch JointMeas") == [f"{n}." for n in names if n.startswith("JointMeas")]
    jm = DB.get_message_by_name("JointMeasured_F2")
    assert all_of("watch JointMeasured_F2.Q") == [f"JointMeasured_F2.{s.name} " for s in jm.signals]
    assert all_of("dump FaultD") == [f"{n} " for n in names if n.startswith("FaultD")]
    assert all_of("why ") == ["1 ", "2 ", "3 "]


def test_a_sparkline_scales_from_the_smallest_to_the_largest() -> None:
    assert sparkline([0.0, 1.0, None, 2.0]) == "▁▅ █"  # (v - lo) / (hi - lo) * 7, rounded: 0, 3.5 -> 4, 7
    assert sparkline([3.0, 3.0]) == "▁▁" and sparkline([None]) == " "


PROMPT = r"\[(\d+\.\d{3}) s (paused|running) \| F1 (\w+) F2 (\w+) F3 (\w+)\] cangrip> "


def test_a_terminal_session_pauses_steps_explains_a_latched_fault_and_resumes(tmp_path: Path) -> None:
    """Through a pseudo-terminal (pexpect): pause, step, a seizure latched and explained by `why` with the
    joint injected and the tick of the plant's report, a live `watch` redrawn with sparklines, then resumed."""
    pexpect = pytest.importorskip("pexpect")
    env = dict(os.environ, HOME=str(tmp_path), PYTHONPATH=os.pathsep.join(sys.path))
    child = pexpect.spawn(sys.executable, ["-m", "cangrip", "console", "--rig"], env=env, encoding="utf-8",
                          timeout=60, dimensions=(50, 300))
    log: list[str] = []

    def command(line: str) -> tuple[str, Any]:
        child.sendline(line)
        child.expect(PROMPT)
        log.append(child.before + child.after)
        return child.before, child.match

    try:
        child.expect(PROMPT)
        command("speed max")
        command("arm all")
        command("run")
        said, prompt = command("pause")
        k0 = int(re.search(r"paused at t=[\d.]+ s \(tick (\d+)\)", said).group(1))  # type: ignore[union-attr]
        assert prompt.group(2) == "paused"
        said, prompt = command("step 10")
        assert f"(tick {k0 + 10})" in said and prompt.group(1) == f"{(k0 + 10) / RATE_HZ:.3f}"
        command(f"log start {tmp_path / 'tty.log'}")
        said, _ = command("inject seize 3 1")
        assert "FaultInject seize to F3, joint 1" in said
        said, prompt = command("run until fault 3")
        assert "a fault latched on F3 (F3 JOINT_BLOCKED)" in said
        said, _ = command("why 3")
        hit = re.search(r"F3: JOINT_BLOCKED at t=([\d.]+) s \(tick (\d+)\): joint 1 blocked", said)
        assert hit is not None, said
        k_fault = int(hit.group(2))
        said, _ = command("watch JointMeasured_F3.Q2 Status_F3.State 1 3")
        assert "watch: 3 samples, done" in said and "\x1b[2A" in said  # redrawn in place (2 lines up)
        assert re.search(r"JointMeasured_F3\.Q2 [▁▂▃▄▅▆▇█]{3}\s+[-+\d.]+ rad", said), said
        said, prompt = command("step 5")  # resumed
        k1 = int(re.search(r"\(tick (\d+)\)", said).group(1))  # type: ignore[union-attr]
        assert prompt.group(2) == "paused" and prompt.group(5) == "operational"  # JOINT_BLOCKED does not stop it
        command("log stop")
        child.sendline("quit")
        child.expect(pexpect.EOF)
    finally:
        child.close(force=True)
    assert child.exitstatus == 0, "".join(log)
    frames = _frames(tmp_path / "tty.log")
    k_seize = _applied(frames, 3, 1, "seize")
    assert k_seize <= k_fault <= k_seize + 1 < k1
