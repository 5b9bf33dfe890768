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
from typing import Any

import yaml

from cangrip.hil_sim.launcher import run_inprocess, write_outputs
from cangrip.hil_sim.outdir import OutputDir
from cangrip.hil_sim.report import Report
from cangrip.hil_sim.scenario import Scenario, write_scenario
from cangrip.hil_sim.scenario import load_scenario as _load
from cangrip.hil_sim.yamlschema import SchemaError, load_text
from cangrip.host.scenario_map import host_setup

__all__ = ["ScenarioError", "check_scenario", "load_scenario", "replace_scenario", "run"]

ScenarioError = SchemaError
"""A scenario that cannot run: a malformed file (``FILE:LINE: FIELD: reason``), a trajectory file that cannot
be read, a grasp out of reach. A ``ValueError``; its message is one line."""


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load and check a scenario: a YAML file, or a built-in name ("default", "hold", "replan", ...; None:
    "default").

    :raises ScenarioError: the file is malformed, or names what cannot run (one line, naming the file).
    """
    return check_scenario(_load(path), path if path is not None else "default")


def check_scenario(scenario: Scenario, where: str | Path | None = None) -> Scenario:
    """``scenario`` if everything it names can run (the trajectory and its file, the grasp within reach),
    as ``cangrip run`` checks before it starts.

    :raises ScenarioError: one line, starting with ``where`` (default: the scenario's name).
    """
    try:
        host_setup(scenario)
    except (ValueError, OSError) as exc:
        raise ScenarioError(f"{where if where is not None else scenario.name}: {exc}") from None
    return scenario


def _plain(obj: Any) -> Any:
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _plain(dataclasses.asdict(obj))
    return obj


def replace_scenario(scenario: Scenario, where: str | Path | None = None, **fields: Any) -> Scenario:
    """``scenario`` with some top-level fields replaced (``duration_s=2.0``, ``faults=[...]``; a nested one
    as a mapping or its dataclass), checked as a scenario file is (the schema, then :func:`check_scenario`).

    :raises ScenarioError: one line, starting with ``where`` (default: the scenario's name).
    """
    src = f"{where if where is not None else scenario.name} with {', '.join(fields)} replaced"
    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(Scenario)})
    if unknown:
        raise ScenarioError(f"{src}: no scenario field {', '.join(unknown)}")
    text = yaml.safe_dump(_plain(dataclasses.asdict(scenario)) | _plain(fields), sort_keys=False)
    return check_scenario(load_text(Scenario, text, f"<{src}>"), where)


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
    sc = check_scenario(scenario) if isinstance(scenario, Scenario) else load_scenario(scenario)
    changes: dict[str, Any] = {}
    if seed is not None:
        changes["seed"] = seed
    if duration_s is not None:
        changes["duration_s"] = duration_s
    if changes:
        sc = replace_scenario(sc, **changes)
    with OutputDir(Path(out)) as od:
        write_scenario(sc, od.staging / "scenario.yaml")
        summaries, wall = asyncio.run(run_inprocess(sc, od.staging, progress=False, deadline_s=deadline_s))
        write_outputs(sc, od.staging, summaries, wall, mode="in-process virtual bus", plot=plot,
                      extra={"complete": True})
        od.commit()
    return Report.load(Path(out) / "report.json")
