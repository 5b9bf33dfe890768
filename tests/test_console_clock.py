"""The console owns the simulated time of its own lockstep rig (``cangrip console --rig``): pause, step, run,
speed; paused while a line is typed. Simulated times are checked against the ticks the plant ran, counted
in the console's candump logs (read with python-can's reader, decoded with cantools from the DBC file):
N steps = N SYNC frames = N / rate s."""

from __future__ import annotations

import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from cangrip import dbc
from cangrip.hil_sim import cli
from cangrip.hil_sim.console import ConsoleError, parse_line
from cangrip.hil_sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))
RATE_HZ = load_scenario("default").control_rate_hz
HOST_EVERY = round(0.02 * RATE_HZ)  # HostTick's cycle time in the DBC is 20 ms
JOINT_BLOCKED = next(bit for bit, name in DB.get_message_by_name("Status_F1").get_signal_by_name("Faults")
                     .choices.items() if str(name) == "JOINT_BLOCKED")


def _frames(log: Path) -> list[tuple[str, dict[str, Any]]]:
    with can.CanutilsLogReader(log) as reader:
        msgs = list(reader)
    out = []
    for m in msgs:
        msg = DB.get_message_by_frame_id(m.arbitration_id)
        out.append((msg.name, msg.decode(bytes(m.data), decode_choices=False)))
    return out


def _syncs(frames: list[tuple[str, dict[str, Any]]]) -> list[int]:
    return [int(v["Tick"]) for n, v in frames if n == "SYNC"]


def test_unknown_commands_get_a_did_you_mean() -> None:
    with pytest.raises(ConsoleError, match=r"unknown command 'stauts'; did you mean status"):
        parse_line("stauts")
    with pytest.raises(ConsoleError, match=r"did you mean stop or step or speed\?"):  # difflib's closest first
        parse_line("stpe 3")
    with pytest.raises(ConsoleError, match=r"unknown command 'xyzzy' \(try: help\)"):  # nothing close: no guess
        parse_line("xyzzy")
    with pytest.raises(ConsoleError, match=r"help: unknown command 'pasue'; did you mean pause"):
        parse_line("help pasue")


def test_clock_commands_parse_and_refuse_bad_arguments() -> None:
    assert parse_line("step").args == {"ticks": 1}  # type: ignore[union-attr]
    assert parse_line("run for 20ms").args == {"mode": "for", "seconds": 0.02}  # type: ignore[union-attr]
    assert parse_line("run").args == {"mode": "free"}  # type: ignore[union-attr]
    assert parse_line("speed max").args == {"speed": None}  # type: ignore[union-attr]
    assert parse_line("speed 2x").args == {"speed": 2.0}  # type: ignore[union-attr]
    until = parse_line("run until fault all 3").args  # type: ignore[union-attr]
    assert until == {"mode": "until", "until": "fault", "finger": 0, "timeout_s": 3.0}
    for bad, why in (("step 0", "N (ticks): expected an integer"), ("speed 0", "must be in (0,"),
                     ("run until nothing", "unknown condition 'nothing'"), ("run later", "expected 'run'"),
                     ("wait event boom", "KIND: unknown 'boom'")):
        with pytest.raises(ConsoleError, match=re.escape(why)):
            parse_line(bad)


def test_a_script_pauses_steps_sees_a_latched_fault_and_resumes(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    logs = [tmp_path / f"{i}.log" for i in range(4)]
    script = tmp_path / "s.txt"
    script.write_text(f"""\
log start {logs[0]}
step 7
log stop
log start {logs[1]}
wait 0.1
log stop
speed max
arm all
log start {logs[2]}
inject seize 1 2
run until fault 1
log stop
log start {logs[3]}
step 5
run for 0.04
log stop
pause
""")
    assert cli.main(["console", "--rig", "--script", str(script)]) == 0
    out = capsys.readouterr().out
    # nothing ran before the first step: the console's clock starts paused at tick 0
    assert f"paused at t={0:.3f} s (tick 0)" in out.splitlines()[0]
    # step 7 = 7 ticks = SYNC(0..6) and nothing else, 7 / rate s
    assert _syncs(_frames(logs[0])) == list(range(7))
    assert f"stepped 7 ticks: paused at t={7 / RATE_HZ:.3f} s (tick 7)" in out
    # wait 0.1 = exactly 0.1 * rate ticks from there
    n = round(0.1 * RATE_HZ)
    assert _syncs(_frames(logs[1])) == list(range(7, 7 + n))
    assert f"waited 0.1 s: paused at t={(7 + n) / RATE_HZ:.3f} s (tick {7 + n})" in out
    # the seizure goes into the batch the console names; the fault latches; the clock stops at that tick's end
    frames = _frames(logs[2])
    said = re.search(r"FaultInject seize to F1, joint 2: in the batch of host tick (\d+)", out)
    assert said is not None
    k_inject = int(said.group(1))
    i = next(i for i, (name, _) in enumerate(frames) if name == "FaultInject")
    assert frames[i][1]["Kind"] == 1 and frames[i][1]["Finger"] == 1 and frames[i][1]["Joint"] == 2
    j = next(j for j in range(i, len(frames)) if frames[j][0] == "HostTick")  # the batch closes with HostTick(k)
    assert frames[j][1]["Tick"] == k_inject and k_inject % HOST_EVERY == 0
    assert "SYNC" not in [name for name, _ in frames[i:j]]
    latched = re.search(r"a fault latched on F1 \(F1 JOINT_BLOCKED\) at t=([\d.]+) s \(tick (\d+)\)", out)
    assert latched is not None
    k_fault = int(latched.group(2))
    assert float(latched.group(1)) == pytest.approx(k_fault / RATE_HZ, abs=5e-4)
    tick, first_blocked = -1, None
    for name, v in frames:  # the first Status_F1 with JOINT_BLOCKED, by the SYNC before it
        if name == "SYNC":
            tick = int(v["Tick"])
        elif name == "Status_F1" and int(v["Faults"]) & JOINT_BLOCKED and first_blocked is None:
            first_blocked = tick
    # conditions are checked at host ticks, on what was heard before that tick's SYNC: the first host tick after
    assert first_blocked is not None and first_blocked < k_fault <= first_blocked + HOST_EVERY
    assert k_fault % HOST_EVERY == 0
    assert _syncs(frames)[-1] == k_fault  # nothing ran past the end of that tick
    # resumed: step 5 then run for 0.04 s = 5 + 0.04 * rate ticks, from the tick after the fault
    m = round(0.04 * RATE_HZ)
    assert _syncs(_frames(logs[3])) == list(range(k_fault + 1, k_fault + 1 + 5 + m))
    assert f"ran 0.04 s ({m} ticks): paused at t={(k_fault + 1 + 5 + m) / RATE_HZ:.3f} s" in out
    assert f"paused at t={(k_fault + 1 + 5 + m) / RATE_HZ:.3f} s (tick {k_fault + 1 + 5 + m})" in out.splitlines()[-1]


def test_clock_commands_are_refused_without_the_console_s_own_rig(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    script = tmp_path / "s.txt"
    script.write_text("step 3\n")
    assert cli.main(["console", "--bus", "virtual:console-clock-no-rig", "--script", str(script),
                     "--sync-timeout", "0.05"]) == 1
    assert "s.txt:1: step: the console owns the clock only on its own lockstep rig" in capsys.readouterr().err


PROMPT = r"\[(\d+\.\d{3}) s (paused|running) \| F1 (\w+) F2 (\w+) F3 (\w+)\] cangrip> "


def test_a_terminal_session_is_paused_while_typing(tmp_path: Path) -> None:
    """Through a pseudo-terminal (pexpect): the prompt shows the simulated time and the fingers' states; the
    clock stands still while nothing is typed; step / run until fault / pause / resume move it."""
    pexpect = pytest.importorskip("pexpect")
    env = dict(os.environ, HOME=str(tmp_path), PYTHONPATH=os.pathsep.join(sys.path))
    child = pexpect.spawn(sys.executable, ["-m", "cangrip", "console", "--rig"], env=env, encoding="utf-8",
                          timeout=60, dimensions=(50, 300))
    log: list[str] = []

    def command(line: str) -> tuple[str, re.Match[str]]:
        child.sendline(line)
        child.expect(PROMPT)
        log.append(child.before + child.after)
        return child.before, child.match

    try:
        child.expect(PROMPT)
        assert child.match.group(1, 2, 3) == ("0.000", "paused", "boot")
        time.sleep(1.0)  # wall time passes at the prompt: the simulated time does not
        said, prompt = command("status 1")
        assert "clock: paused at t=0.000 s (tick 0)" in said and prompt.group(1) == "0.000"
        command("arm all")
        said, prompt = command("status 1")
        k0 = int(re.search(r"paused at t=[\d.]+ s \(tick (\d+)\)", said).group(1))  # type: ignore[union-attr]
        assert prompt.group(3) == "operational"
        said, prompt = command("step 10")
        assert f"stepped 10 ticks: paused at t={(k0 + 10) / RATE_HZ:.3f} s (tick {k0 + 10})" in said
        assert prompt.group(1) == f"{(k0 + 10) / RATE_HZ:.3f}"
        time.sleep(0.5)
        said, _ = command("status 1")
        assert f"(tick {k0 + 10})" in said  # still there
        said, prompt = command("run")  # free running: the prompt comes back while the plant runs
        assert "running freely" in said and prompt.group(2) == "running"
        time.sleep(0.5)
        said, prompt = command("pause")
        k1 = int(re.search(r"paused at t=[\d.]+ s \(tick (\d+)\)", said).group(1))  # type: ignore[union-attr]
        assert k1 > k0 + 10 and prompt.group(2) == "paused" and prompt.group(1) == f"{k1 / RATE_HZ:.3f}"
        said, _ = command("inject seize 2 2")
        assert "FaultInject seize to F2, joint 2: in the batch of host tick" in said
        said, _ = command("speed max")
        said, prompt = command("run until fault 2")
        hit = re.search(r"a fault latched on F2 \(F2 JOINT_BLOCKED\) at t=([\d.]+) s \(tick (\d+)\)", said)
        assert hit is not None
        k2 = int(hit.group(2))
        assert k1 < k2 < k1 + RATE_HZ and prompt.group(1) == f"{(k2 + 1) / RATE_HZ:.3f}"
        said, _ = command("stauts")
        assert "did you mean status" in said
        said, prompt = command("step 5")  # resumes from the tick after the fault
        assert f"(tick {k2 + 6})" in said and prompt.group(1) == f"{(k2 + 6) / RATE_HZ:.3f}"
        child.sendline("quit")
        child.expect(pexpect.EOF)
    finally:
        child.close(force=True)
    assert child.exitstatus == 0, "".join(log)
