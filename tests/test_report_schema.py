"""report.json against its published JSON Schema, the typed Report against report.json, series.csv against the log.

The schema (cangrip/hil_sim/report.schema.json, shipped as package data) is checked by the ``jsonschema``
package, an independent validator: every report ``cangrip run`` writes (a plain run with a plant fault,
a run with bus faults) is valid, and reports with a key missing, a wrong type or an unknown key are not.
series.csv is checked against the run's own log: its object pose at each host tick is that tick's
ObjectPose frame, within the DBC's resolution.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.hil_sim import cli
from cangrip.hil_sim.report import SERIES_FILE, Report, read_series, report_schema, series_columns

SHORT = """\
name: short
duration_s: 1.2
seed: 3
trajectory: {kind: line, delta: [0.006, 0.004, 0.0], start_s: 0.3, end_s: 1.1}
faults:
  - {at_s: 0.7, kind: seize, finger: 2, joint: 2}
"""
#: the bus-fault run of tests/test_busfaults.py
BUS_FAULTS = (Path(__file__).parent / "scenarios" / "bus_faults.yaml").read_text()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Run folders of ``cangrip run``: "short" (a seized joint) and "bf" (bus faults)."""
    tmp = tmp_path_factory.mktemp("schema")
    out = {}
    for name, text in (("short", SHORT), ("bf", BUS_FAULTS)):
        (tmp / f"{name}.yaml").write_text(text)
        out[name] = tmp / name
        rc = cli.main(["run", str(tmp / f"{name}.yaml"), "--out", str(out[name]), "--no-progress", "--no-plot"])
        outcome = json.loads((out[name] / "report.json").read_text())["outcome"]
        assert rc == (0 if outcome in ("carried", "held") else 3), (name, outcome)  # exit 3: object lost
    return out


def _validator() -> jsonschema.Draft202012Validator:
    schema = report_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("name", ["short", "bf"])
def test_every_report_cangrip_run_writes_is_valid_and_reads_back_typed(runs: dict[str, Path], name: str) -> None:
    doc = json.loads((runs[name] / "report.json").read_text())
    errors = sorted(_validator().iter_errors(doc), key=str)
    assert not errors, "\n".join(f"{list(e.absolute_path)}: {e.message}" for e in errors)
    report = Report.load(runs[name] / "report.json")
    assert report.to_dict() == doc  # key for key, nothing dropped or added
    assert report.complete is True and report.series is not None
    assert report.series.rows == len(read_series(runs[name] / SERIES_FILE)["tick"]) > 40
    # the summary only: the per-tick lists went to series.csv
    assert "truth" not in doc["nodes"]["plant"] and "plan_in_force" not in doc["nodes"]["host"]
    assert (runs[name] / "report.json").stat().st_size < 100_000


def test_the_short_run_reads_as_its_log_says(runs: dict[str, Path]) -> None:
    report = Report.load(runs["short"] / "report.json")
    assert [f.finger for f in report.fingers] == [1, 2, 3]
    assert report.finger(2).blocked_joints == [2] and "JOINT_BLOCKED" in report.finger(2).faults
    assert report.actions == ["continue"] and report.decisions[0].trigger.startswith("finger 2")
    assert report.faults_injected[0].kind == "seize" and report.faults_injected[0].tick == round(0.7 * 250)
    with pytest.raises(KeyError, match="no finger 4"):
        report.finger(4)
    bf = Report.load(runs["bf"] / "report.json")
    assert {(e.kind, e.node) for e in bf.faults_injected} >= {("crash", "finger2"), ("restart", "finger2")}


def test_the_schema_refuses_what_is_not_a_report(runs: dict[str, Path]) -> None:
    v = _validator()
    doc = json.loads((runs["short"] / "report.json").read_text())
    assert v.is_valid(doc)
    broken: list[dict[str, Any]] = []
    for change in (lambda d: d.pop("ticks"), lambda d: d.update(ticks="500"), lambda d: d.update(surprise=1),
                   lambda d: d["fingers"][0].pop("tip_rms_error_m"), lambda d: d["decisions"][0].update(action="dance"),
                   lambda d: d["object"].update(dropped="no"), lambda d: d["bus"].update(frames=-1)):
        d = copy.deepcopy(doc)
        change(d)
        broken.append(d)
    assert not any(v.is_valid(d) for d in broken)
    with pytest.raises(ValueError, match="Report"):
        Report.from_dict({k: v for k, v in doc.items() if k != "ticks"})
    (runs["short"].parent / "junk.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"junk\.json: not a cangrip report"):
        Report.load(runs["short"].parent / "junk.json")


def test_the_typed_report_and_the_schema_name_the_same_keys() -> None:
    schema = report_schema()
    fields = {f.name: f for f in dataclasses.fields(Report)}
    assert set(fields) == set(schema["properties"])
    no_default = {n for n, f in fields.items()
                  if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    assert no_default <= set(schema["required"]) <= set(fields)
    for key, ref in (("fingers", "finger"), ("faults_injected", "fault_injected"),
                     ("faults_detected", "fault_detected"), ("decisions", "decision")):
        (cls,) = typing.get_args(typing.get_type_hints(Report)[key])
        assert {f.name for f in dataclasses.fields(cls)} == set(schema["$defs"][ref]["properties"]), key


def test_series_csv_is_the_plants_truth_at_each_host_tick(runs: dict[str, Path]) -> None:
    out = runs["short"]
    series = read_series(out / SERIES_FILE)
    assert list(series) == series_columns(3)
    proto = dbc.load_protocol()
    tick, pose = -1, {}
    for item in read_log(out / "run.log"):  # the ObjectPose frame of every tick, from the log
        assert isinstance(item, LogFrame)
        res = proto.decode(item.msg)
        if isinstance(res, dbc.Accepted) and res.base == "SYNC":
            tick = int(res.values["Tick"] or 0)
        elif isinstance(res, dbc.Accepted) and res.base == "ObjectPose":
            pose[tick] = (res.values["X"], res.values["Y"])
    res_m = proto.info("ObjectPose").signals[0].scale
    for k, x, y in zip(series["tick"].astype(int), series["object_x_m"], series["object_y_m"], strict=True):
        assert abs(pose[k][0] - x) <= res_m / 2 + 1e-12 and abs(pose[k][1] - y) <= res_m / 2 + 1e-12, k
    seized = series["t_s"][series["f2_seized2"] == 1.0]
    assert seized.min() == pytest.approx(0.7, abs=0.02) and series["f1_seized2"].max() == 0.0
    # the host's plan in force at each host tick: the planned line (no decision changes it in this run)
    assert series["plan_x_m"][-1] == pytest.approx(0.006, abs=1e-4)
