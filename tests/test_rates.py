"""Control rates: every node takes its tick from the scenario (issue #15).

The default scenario's motion, shortened to 2 s (the same line at about the same speed, the seizure half-way),
run at 100, 500 and 1000 Hz in one process and, at 500 Hz, with a process per node on python-can-remote;
the MCU's control_period parameter (adopted when the MCU was started without a rate, checked when it was
started with one); the scenario's rate rule; and the exit status of a run that loses its object.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, Fault, NodeCommand, ParamId
from cangrip.firmware_py.blockdetect import BlockConfig
from cangrip.firmware_py.estimator import EstimatorConfig
from cangrip.firmware_py.node import McuProgram, NodeConfig
from cangrip.hil_sim import cli
from cangrip.hil_sim.scenario import Scenario, SchemaError, load_scenario
from cangrip.hil_sim.yamlschema import load_text
from cangrip.host.scenario_map import mcu_config_items

PROTO = dbc.load_protocol()

#: the default scenario (hil_sim/scenarios/default.yaml) in 2 s: 7.2 mm in 1.5 s instead of 18 mm in 5 s,
#: finger 2's joint 2 seized half-way, as there
SCENARIO = """\
name: rates
duration_s: 2.0
seed: 1
control_rate_hz: {rate}
trajectory: {{kind: line, delta: [0.006, 0.004, 0.0], start_s: 0.3, end_s: 1.8}}
faults:
  - {{at_s: 1.0, kind: seize, finger: 2, joint: 2}}
"""

#: a rate's object pose rms error may exceed the 250 Hz run's by this factor: the rate changes only how
#: finely the same control law, filter and detector are sampled; on the default scenario (6 s) the rms error
#: was 0.233 mm at 100 Hz, 0.216 at 250, 0.206 at 500 and 0.202 at 1000 (+8 % .. -6 %), so 1.5 is a wide
#: margin that a period left in ticks somewhere (a window 2.5x too long at 100 Hz, 4x too short at 1000)
#: would still break, as the 100 Hz run did before (every finger refused its configuration: dropped)
POSE_FACTOR = 1.5
#: issue 18's goal for the default run's RMS error, m
POSE_GOAL_M = 1e-4


def _run(tmp_path: Path, rate: float, *extra: str) -> tuple[int, dict[str, Any]]:
    sc = tmp_path / f"r{rate:g}.yaml"
    sc.write_text(SCENARIO.format(rate=rate))
    out = tmp_path / f"out{rate:g}{'-'.join(extra)}"
    rc = cli.main(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot", *extra])
    return rc, json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    rc, report = _run(tmp_path_factory.mktemp("ref"), 250)
    assert rc == 0
    return report


def _check(report: dict[str, Any], rate: float, ref: dict[str, Any]) -> None:
    assert report["ticks"] == round(2.0 * rate)
    assert report["outcome"] == "carried" and not report["object"]["dropped"]
    for f in ("1", "2", "3"):
        host_view = report["nodes"]["host"]["fingers"][f]
        assert host_view["state"] == "operational" and host_view["failure"] == "", host_view
        mcu = report["nodes"][f"finger{f}"]
        assert mcu["state"] == "OPERATIONAL" and set(mcu["config_acks"]) == {"ok"}, mcu["config_acks"]
    # the host wrote the period (the rate is not the DBC's): one more acked item than at 250 Hz
    assert report["nodes"]["finger1"]["config_acks"]["ok"] == ref["nodes"]["finger1"]["config_acks"]["ok"] + 1
    # the seizure is detected as at 250 Hz: the detector's windows are in s
    blocked = {(d["finger"], d["fault"]) for d in report["faults_detected"]}
    assert (2, "JOINT_BLOCKED") in blocked
    ref_rms = ref["object"]["pose_rms_error_m"]
    # within POSE_FACTOR of 250 Hz's, or of the goal for the default run (0.1 mm RMS) when that is
    # the larger: at 250 Hz the calibrated model tracks to 0.02 mm, at 100 Hz to 0.06 mm
    assert report["object"]["pose_rms_error_m"] <= max(POSE_FACTOR * ref_rms, POSE_GOAL_M), (report["object"], ref_rms)
    assert report["object"]["pose_max_error_m"] <= max(POSE_FACTOR * ref["object"]["pose_max_error_m"], 2 * POSE_GOAL_M)


@pytest.mark.parametrize("rate", [100, 500, 1000])
def test_the_default_motion_runs_at_other_rates(tmp_path: Path, rate: float, reference: dict[str, Any]) -> None:
    rc, report = _run(tmp_path, rate)
    assert rc == 0
    _check(report, rate, reference)


@pytest.mark.slow
def test_processes_take_the_rate_too(tmp_path: Path, reference: dict[str, Any]) -> None:
    rc, report = _run(tmp_path, 500, "--processes", "--bus", "remote")
    assert rc == 0
    _check(report, 500, reference)


def test_reference_run_writes_no_period(reference: dict[str, Any]) -> None:
    """At the DBC's rate nothing is written that the MCU boots with (the default run stays byte-identical)."""
    assert 1.0 / PROTO.control_period_s == 250.0
    assert reference["nodes"]["finger1"]["config_acks"] == {"ok": 43}  # 25 + the finger's dynamics (18)


# ---- the MCU's period --------------------------------------------------------------------------------


def _frame(base: str, values: dict[str, float | None], enc: dict[str, dbc.Encoder]) -> Accepted:
    e = enc.setdefault(base, PROTO.encoder(base, None if base == "SYNC" else 1))
    res = PROTO.decode(e.encode(values))
    assert isinstance(res, Accepted)
    return res


class Bench:
    """One McuProgram fed frames tick by tick (the frames encoded and decoded by the codec)."""

    def __init__(self, cfg: NodeConfig | None = None) -> None:
        self.prog = McuProgram(PROTO, 1, cfg)
        self.enc: dict[str, dbc.Encoder] = {}
        self.prog.boot()
        self.k = 0
        self.out: list[tuple[str, dict[str, float | None]]] = []

    def tick(self, *cmds: Accepted) -> None:
        for c in cmds:
            self.prog.on_accepted(c)
        self.out += self.prog.on_accepted(_frame("SYNC", {"Tick": self.k}, self.enc))
        q: dict[str, float | None] = {"Q1": 0.3, "Q2": 0.6, "Q3": 0.5, "Transducer1": 0, "Transducer2": 0,
                                      "Transducer3": 0}
        self.out += self.prog.on_accepted(_frame("Encoders", q, self.enc))
        self.k += 1

    def write(self, pid: ParamId, value: float) -> dict[str, float | None]:
        self.tick(_frame("ConfigWrite", {"ParamId": int(pid), "Index": 0, "Value": value}, self.enc))
        acks = [v for name, v in self.out if name == "ConfigAck"]
        return acks[-1]

    def command(self, c: NodeCommand) -> None:
        self.tick(_frame("NodeCommand", {"Command": int(c)}, self.enc))


def test_an_mcu_started_without_a_rate_takes_the_period_the_host_configures() -> None:
    b = Bench()  # `cangrip mcu` without --rate: the DBC's 4 ms at boot
    assert b.prog.dt_s == PROTO.control_period_s and b.prog.host_every == 5
    ack = b.write(ParamId.CONTROL_PERIOD, 0.01)
    assert ack["Result"] == ConfigResult.OK and ack["Value"] == pytest.approx(0.01, rel=1e-7)
    assert b.prog.dt_s == 0.01  # 1 / 100 Hz to the last bit, although the frame carried float32(0.01)
    assert b.prog.host_every == 2 and b.prog.heartbeat_every == 10  # 20 ms and 100 ms, as at 250 Hz
    assert b.prog.settings.mcu.estimator.dt_s == 0.01 and b.prog.settings.mcu.host_period_s == pytest.approx(0.02)
    assert b.prog.core.detector.cfg.detect_ticks == 10  # 0.1 s
    # the heartbeat written after it is rounded to ticks of the new period
    assert b.write(ParamId.HEARTBEAT_PERIOD, 0.1)["Value"] == pytest.approx(0.1, rel=1e-6)
    b.command(NodeCommand.START)
    b.tick()
    assert b.prog.state.name == "OPERATIONAL"
    assert b.prog.now_s == pytest.approx((b.k - 1) * 0.01)
    # a reset forgets the period with every other parameter: the host configures it again after the boot-up
    b.command(NodeCommand.RESET)
    assert b.prog.dt_s == PROTO.control_period_s


def test_a_period_the_gains_cannot_run_at_is_refused_and_one_out_of_range_too() -> None:
    b = Bench()
    ack = b.write(ParamId.CONTROL_PERIOD, 0.05)  # 20 Hz: the 40 1/s pole times 0.05 s is 2 > 0.5
    assert ack["Result"] == ConfigResult.REFUSED_UNSTABLE and b.prog.dt_s == PROTO.control_period_s
    assert "too fast" in b.prog.summary.refusal_reasons[-1]
    for hz in (5000, 100):  # the ends of the scenario's range, although float32(1/5000) < 1/5000
        assert Bench().write(ParamId.CONTROL_PERIOD, 1 / hz)["Result"] == ConfigResult.OK
    ack = b.write(ParamId.CONTROL_PERIOD, 1.0)
    assert ack["Result"] == ConfigResult.OUT_OF_RANGE and "control_period" in b.prog.summary.refusal_reasons[-1]
    assert ack["Value"] == pytest.approx(PROTO.control_period_s)  # the period in force


def test_an_mcu_started_with_a_rate_refuses_another_and_will_not_start_unconfirmed() -> None:
    b = Bench(NodeConfig(control_period_s=0.002))  # `cangrip mcu --rate 500`
    ack = b.write(ParamId.CONTROL_PERIOD, 0.01)  # a host at 100 Hz
    assert ack["Result"] == ConfigResult.OUT_OF_RANGE and b.prog.dt_s == 0.002
    assert "--rate 500" in b.prog.summary.refusal_reasons[-1]
    # no host confirmed 2 ms (a host at the DBC's rate writes no period): START latches CONFIG_REFUSED
    b.command(NodeCommand.START)
    b.tick()
    assert b.prog.state.name == "FAULT" and b.prog.faults & Fault.CONFIG_REFUSED
    assert "control_period" in b.prog.summary.refusal_reasons[-1]
    # the same MCU under a host at 500 Hz: confirmed, it starts
    ok = Bench(NodeConfig(control_period_s=0.002))
    assert ok.write(ParamId.CONTROL_PERIOD, 0.002)["Result"] == ConfigResult.OK
    ok.command(NodeCommand.START)
    ok.tick()
    assert ok.prog.state.name == "OPERATIONAL"


# ---- windows and filters in s ------------------------------------------------------------------------


def test_windows_are_the_same_time_at_every_rate() -> None:
    c = BlockConfig()
    for dt, detect, probe in ((0.004, 25, 15), (0.01, 10, 6), (0.001, 100, 60), (0.0002, 500, 300)):
        t = c.ticks(dt)
        assert (t.detect_ticks, t.probe_ticks) == (detect, probe)
        assert t.disagree_ticks * dt == pytest.approx(0.3) and t.moving_ticks * dt == pytest.approx(0.04)
    assert BlockConfig(probe_s=0.0).ticks(0.01).probe_ticks == 0  # no probe stays no probe
    with pytest.raises(ValueError, match="dt_s"):
        c.ticks(0.0)


def test_kalman_process_noise_is_a_density() -> None:
    """The same continuous acceleration noise at every tick: Q's velocity entry grows with dt, var * dt²
    = psd * dt (the piecewise white noise model of filterpy's Q_discrete_white_noise)."""
    for dt in (0.01, 0.004, 0.001):
        cfg = EstimatorConfig(dt_s=dt)
        assert cfg.accel_var() * dt * dt == pytest.approx(cfg.accel_psd * dt)
    assert EstimatorConfig().accel_var() == 250.0  # 250 Hz: 1 (rad/s²)²·s (docs/explanation/algorithm.md)


# ---- the scenario's rates and the exit status ----------------------------------------------------------


@pytest.mark.parametrize("rate", [10, 20, 50, 125, 333, 5001])
def test_rates_outside_the_rule_are_refused_naming_value_and_file(tmp_path: Path, rate: float,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "bad.yaml"
    sc.write_text(SCENARIO.format(rate=rate))
    out = tmp_path / "out"
    assert cli.main(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(sc) in err[0] and "control_rate_hz" in err[0] and f"{rate}" in err[0], err
    assert not out.exists()  # nothing ran, nothing written


def test_the_rule_accepts_multiples_of_the_host_rate() -> None:
    for rate in (100, 150, 250, 500, 1000, 2000, 5000):
        assert load_text(Scenario, f"control_rate_hz: {rate}\n").control_rate_hz == rate
    assert load_scenario("default").control_rate_hz == 1.0 / PROTO.control_period_s
    with pytest.raises(SchemaError, match="multiple of 50 Hz"):
        load_text(Scenario, "control_rate_hz: 175\n")


def test_a_run_that_releases_its_object_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every finger's encoder reads NaN at once (SENSOR_FAULT): the host has no finger to carry with and
    RELEASEs; the run is complete, but not a success (exit 3, outcome released or dropped)."""
    sc = tmp_path / "lose.yaml"
    sc.write_text(SCENARIO.format(rate=250).split("faults:")[0].replace("2.0", "1.0", 1) + """\
faults:
  - {at_s: 0.4, kind: encoder_nan, finger: 1, joint: 1}
  - {at_s: 0.4, kind: encoder_nan, finger: 2, joint: 1}
  - {at_s: 0.4, kind: encoder_nan, finger: 3, joint: 1}
""")
    out = tmp_path / "out"
    rc = cli.main(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot"])
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] is True and report["outcome"] in ("released", "dropped")
    assert any(d["action"] == "release" for d in report["decisions"]) or report["object"]["dropped"]
    assert rc == 3
    assert "exit 3" in capsys.readouterr().err
    assert math.isfinite(report["object"]["pose_rms_error_m"])


def test_the_host_writes_the_period_first_and_only_off_the_dbc_rate() -> None:
    dbc_s = PROTO.control_period_s
    at_250 = mcu_config_items(Scenario(), default_period_s=dbc_s)
    at_100 = mcu_config_items(Scenario(control_rate_hz=100.0), default_period_s=dbc_s)
    assert ParamId.CONTROL_PERIOD not in {it.param for it in at_250}
    assert at_100[0].param == ParamId.CONTROL_PERIOD and at_100[0].value == 0.01 and at_100[1:] == at_250
