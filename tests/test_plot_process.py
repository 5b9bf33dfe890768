"""`cangrip run`'s drawing process (hil_sim.run_cli.PlotProcess, ``python -m cangrip.hil_sim.plot``): the same
run.png as drawing in the run's own process, and a figure that cannot be drawn is an error, not a silence."""

from __future__ import annotations

import json
from pathlib import Path

from cangrip.hil_sim import cli
from cangrip.hil_sim.plot import plot_run
from cangrip.hil_sim.report import LogData, read_run_log
from cangrip.hil_sim.run_cli import PlotProcess
from cangrip.hil_sim.scenario import load_scenario


def test_child_draws_the_same_png_as_this_process(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert cli.main(["run", "quick", "--out", str(out), "--no-progress", "--duration", "0.4"]) == 0
    sc = load_scenario(out / "scenario.yaml")
    report = json.loads((out / "report.json").read_text())
    plan = (report["nodes"].get("host") or {}).get("plan_in_force")
    log = read_run_log(out / "run.log", sc)
    plot_run(sc, log, report, tmp_path / "here.png", plan=plan)  # report.json's extra keys are not drawn
    assert (out / "run.png").read_bytes() == (tmp_path / "here.png").read_bytes()
    child = PlotProcess()
    child(sc, log, report, tmp_path / "child.png", plan=plan)
    assert child.wait() is None
    assert (tmp_path / "child.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_figure_that_cannot_be_written_is_reported(tmp_path: Path) -> None:
    child = PlotProcess()
    target = tmp_path / "no-such-folder" / "run.png"
    child(load_scenario("quick"), LogData(rate_hz=250.0), {}, target)
    why = child.wait()
    assert why is not None and "no-such-folder" in why and "exit 1" in why
    assert not target.exists()


def test_nothing_sent_nothing_drawn() -> None:
    child = PlotProcess()
    assert child.wait() is None  # closed without a job: killed, no error
    assert child.proc is None or child.proc.returncode is not None
