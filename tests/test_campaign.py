"""`cangrip campaign`: the grid covers every single-joint seizure and every bus row; a small campaign in a
process pool and the same cases on Dask distributed (LocalCluster on 127.0.0.1) give the same rows."""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path
from typing import Any

import pytest

from cangrip.hil_sim import cli
from cangrip.hil_sim.campaign import BUS_KINDS, OUTCOMES, default_grid, run_dask, seizure_times

ONLY = "F2 J2,bitflip 0.1"
CASES = [c for c in default_grid(1, duration_s=0.8, rates=(0.1,)) if any(w in c.name for w in ONLY.split(","))]
ARGS = ["--grid", "1", "--duration", "0.8", "--rates", "0.1", "--only", ONLY, "--workers", "2", "--no-progress"]


def test_default_grid_has_every_single_joint_seizure_and_bus_row() -> None:
    grid = default_grid(3, duration_s=2.0, rates=(0.02, 0.1))
    times = seizure_times(3, 2.0)
    assert len(times) == 3 and all(0.2 < t < 1.9 for t in times) and times == sorted(times)
    seize = {(c.finger, c.joint, c.at_s) for c in grid if c.kind == "seize"}
    assert seize == set(itertools.product((1, 2, 3), (1, 2, 3), times))
    bus = {(c.kind, c.rate) for c in grid if c.kind != "seize"}
    assert bus == set(itertools.product(BUS_KINDS, (0.02, 0.1)))
    assert len(grid) == 27 + 10 and len({c.name for c in grid}) == len(grid)


@pytest.mark.parametrize(("argv", "needle"), [
    (["--workers", "0"], "--workers"),
    (["--grid", "0"], "--grid"),
    (["--rates", "0.1,2"], "--rates"),
    (["--duration", "nan"], "--duration"),
    (["--dask", "--scheduler", "tcp://10.0.0.1:8786"], "loopback"),
])
def test_bad_arguments_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                                needle: str) -> None:
    if "--dask" in argv:
        pytest.importorskip("dask.distributed")
    rc = cli.main(["campaign", "--out", str(tmp_path / "o"), "--limit", "0", *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and needle in err and err.startswith("cangrip campaign:")


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    out = tmp_path_factory.mktemp("campaign")
    assert cli.main(["campaign", "--out", str(out), *ARGS]) == 0
    rows = json.loads((out / "campaign.json").read_text())["rows"]
    return out, rows


def test_small_campaign_outputs(pool_run: tuple[Path, list[dict[str, Any]]]) -> None:
    out, rows = pool_run
    with open(out / "campaign.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [r["case"] for r in table] == [r["case"] for r in rows] == [c.name for c in CASES]
    assert (out / "campaign.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    seize, flips = rows
    assert seize["outcome"] in OUTCOMES[:-1] and not seize["error"]
    # the scenario seized joint 2 of finger 2: that is the joint finger 2 reports blocked
    assert seize["blocked_reported"] == "2"
    # 10 % of the streamed commands corrupted: all rejected by CRC, the rest carry the object to the end
    assert flips["outcome"] == "carried" and not flips["dropped"]
    assert 0.0 < seize["tip_err_max_m"] < 0.005


def test_same_campaign_on_dask_localcluster(pool_run: tuple[Path, list[dict[str, Any]]]) -> None:
    pytest.importorskip("dask.distributed", reason="dask[distributed] is an optional extra (campaign)")
    _out, rows = pool_run
    assert [c.kind for c in CASES] == ["seize", "bitflip"]
    got = run_dask(CASES, 2, progress=False)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in got] == strip, "lockstep: same rows anywhere"


def test_gravity_variant_runs_every_case_under_gravity_with_the_boot_fixture() -> None:
    """--gravity: the same grid, names prefixed "g ", each case a vertical plane with the boot fixture; a
    seizure under gravity is carried (the plant's drop flag off, the coordinator continues)."""
    from cangrip.hil_sim.campaign import run_case

    grid = default_grid(1, duration_s=1.5, rates=(0.1,), gravity=True)
    assert all(c.gravity and c.name.startswith("g ") for c in grid)
    assert [c.name[2:] for c in grid] == [c.name for c in default_grid(1, duration_s=1.5, rates=(0.1,))]
    case = next(c for c in grid if c.kind == "seize" and c.finger == 2 and c.joint == 2)
    row = run_case(case)
    assert row["outcome"] == "carried" and not row["dropped"], row
    assert row["decisions"].startswith("continue") and row["blocked_reported"] == "2"


@pytest.mark.parametrize("gravity", [False, True])
def test_seizure_case_runs_the_same_on_the_launcher_path_as_on_fault_buses(gravity: bool) -> None:
    """A seizure case runs on the launcher's in-process path (acceptance filters, no FaultBus); run_system
    with no fault rules (every frame to every node's FaultBus) must give the same log and decisions."""
    import dataclasses

    from cangrip import dbc
    from cangrip.hil_sim.campaign import GRAVITY, SCENARIO, _run_on_fault_buses, _run_seizure
    from cangrip.hil_sim.scenario import Scenario, ScheduledFault
    from cangrip.hil_sim.yamlschema import load_text

    proto = dbc.load_protocol()
    text = SCENARIO.format(duration=1.0, seed=3, end=0.9) + (GRAVITY if gravity else "")
    sc = dataclasses.replace(load_text(Scenario, text, "<test>"),
                             faults=[ScheduledFault(at_s=0.4, kind="seize", finger=2, joint=2)])
    fast, _, fast_log, fast_errors = _run_seizure(sc, proto)
    ref, _, ref_log, ref_errors = _run_on_fault_buses(sc, {}, 3, proto)
    assert fast_log == ref_log
    assert fast_log.fingers[2].blocked_seen  # the seizure was detected: the comparison covers a decision
    def decisions(summaries: dict[str, Any]) -> list[dict[str, Any]]:
        return [{k: v for k, v in d.items() if k != "wall_s"} for d in summaries["host"]["decisions"]]

    assert decisions(fast) == decisions(ref) and decisions(fast)
    assert fast["host"]["mode"] == ref["host"]["mode"]
    assert fast["plant"]["dropped"] == ref["plant"]["dropped"]
    assert fast_errors == ref_errors == []
