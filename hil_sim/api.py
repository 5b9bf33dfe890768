"""The Python API's entry points: load a scenario, run it to the end, get its report (re-exported by ``cangrip``).

``cangrip.load_scenario("my.yaml")`` checks everything ``cangrip run`` checks before it runs (the schema,
the trajectory file, the grasp within reach) and raises :class:`ScenarioError` in one line;
``cangrip.run(scenario, out="out")`` runs it in this process as ``cangrip run`` does, writes the same
files and returns the typed :class:`~cangrip.hil_sim.report.Report`.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

from cangrip.hil_sim.launcher import run_inprocess, write_outputs
from cangrip.hil_sim.outdir import OutputDir
from cangrip.hil_sim.report import Report
from cangrip.hil_sim.scenario import Scenario, write_scenario
from cangrip.hil_sim.scenario import load_scenario as _load
from cangrip.hil_sim.yamlschema import SchemaError, check_number
from cangrip.host.scenario_map import host_setup

__all__ = ["ScenarioError", "load_scenario", "run"]

#: a scenario that cannot run: a malformed file (``FILE:LINE: FIELD: reason``), a trajectory file that
#: cannot be read, a grasp out of reach. A ``ValueError``; its message is one line.
ScenarioError = SchemaError


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and check a scenario: a YAML file, or a built-in name ("default", "hold", "replan", ...; None:
    "default").

    :raises ScenarioError: the file is malformed, or names what cannot run (one line, naming the file).
    """
    sc = _load(path)
    try:
        host_setup(sc)
    except (ValueError, OSError) as exc:
        raise ScenarioError(f"{path if path is not None else 'default'}: {exc}") from None
    return sc


def run(scenario: Scenario | str | Path | None = None, out: str | Path = "out", *, seed: int | None = None,
        duration_s: float | None = None, plot: bool = False, deadline_s: float = 0.5) -> Report:
    """Run a scenario to its end with every node in this process (``cangrip run SCENARIO --out OUT``).

    Writes ``out/run.log``, ``out/report.json``, ``out/series.csv``, ``out/scenario.yaml`` (and
    ``out/run.png`` with ``plot``), all at once at the end (a failed run leaves the folder as it was).

    :param scenario: a :class:`~cangrip.hil_sim.scenario.Scenario`, a file or a built-in name.
    :param seed: overrides the scenario's seed; ``duration_s`` its duration, s.
    :param deadline_s: lockstep: the plant's longest wall-clock wait for one tick's frames, s.
    :returns: the report (as written to report.json).
    :raises ScenarioError: a bad scenario or override. :raises OutputError: ``out`` cannot be written.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    changes: dict[str, object] = {}
    if seed is not None:
        changes["seed"] = int(check_number(Scenario, "seed", seed, "seed"))
    if duration_s is not None:
        changes["duration_s"] = check_number(Scenario, "duration_s", duration_s, "duration_s")
    if changes:
        try:
            sc = dataclasses.replace(sc, **changes)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{sc.name}: {exc}") from None
    if sc.bus.layout != "single":
        raise ScenarioError(f"{sc.name}: bus.layout {sc.bus.layout!r} is not supported by an in-process run")
    with OutputDir(Path(out)) as od:
        write_scenario(sc, od.staging / "scenario.yaml")
        summaries, wall = asyncio.run(run_inprocess(sc, od.staging, progress=False, deadline_s=deadline_s))
        write_outputs(sc, od.staging, summaries, wall, mode="in-process virtual bus", plot=plot,
                      extra={"complete": True})
        od.commit()
    return Report.load(Path(out) / "report.json")
