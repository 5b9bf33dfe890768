"""`cangrip ik` (firmware_py.ik_cli): the public JSON-lines format, error lines in place, exit status."""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import argparse
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
from ik_reference import fk_tip

from cangrip.firmware_py import ik_cli

ROOT = Path(__file__).resolve().parents[1]


def run(argv: list[str], stdin: str = "") -> tuple[int, list[dict], str]:
    parser = argparse.ArgumentParser()
    ik_cli.configure(parser)
    ns = parser.parse_args(argv)
    old_in, old_out, old_err = sys.stdin, sys.stdout, sys.stderr
    sys.stdin, sys.stdout, sys.stderr = io.StringIO(stdin), io.StringIO(), io.StringIO()
    try:
        rc = ik_cli.main(ns)
        out, err = sys.stdout.getvalue(), sys.stderr.getvalue()
    finally:
        sys.stdin, sys.stdout, sys.stderr = old_in, old_out, old_err
    return rc, [json.loads(x) for x in out.splitlines()], err


def line(**kw: object) -> str:
    base: dict[str, object] = {"l": 0.04, "q_prev": [0.1, 0.2, 0.3], "blocked": [False, False, False]}
    base.update(kw)
    return json.dumps(base)


def check_output(rec: dict, l: float, target: list[float], q_prev: list[float]) -> None:
    """Keys exactly; tip = FK(q), dq = q - q_prev, distance = |tip - target|, elbows = FK joint points."""
    assert set(rec) == {"status", "pattern", "q", "dq", "tip", "distance", "elbows"}
    q = np.array(rec["q"])
    assert np.allclose(rec["tip"], fk_tip(q, l), atol=1e-12 * l)
    assert np.allclose(rec["dq"], q - np.array(q_prev), atol=1e-15)
    assert math.isclose(rec["distance"], math.dist(rec["tip"], target), abs_tol=1e-12 * l)
    m1 = fk_tip(np.array([q[0], 0.0, 0.0]), l) / 3
    assert np.allclose(rec["elbows"][0], m1, atol=1e-15)
    assert len(rec["pattern"]) == 3 and set(rec["pattern"]) <= {"0", "1"}


def test_batch_keeps_order_reports_bad_lines_in_place_and_exits_2(tmp_path: Path) -> None:
    good1 = [0.05, 0.05]
    good2 = [0.0, 0.2]  # outside 3l = 0.12
    src = (
        "\n".join(
            [
                line(target=good1),
                "{not json",
                json.dumps({"l": 0.04, "q_prev": [0, 0, 0], "blocked": [False] * 3}),  # no target
                line(target=good2),
                line(target=[0.01, 0.02], blocked=[True, "no", False]),
                line(target=[0.03, 0.07], limits=[None, [-1.0, None], [-0.5, 0.5]], tol=1e-9, phi=None),
            ]
        )
        + "\n"
    )
    inp = tmp_path / "in.jsonl"
    inp.write_text(src)
    out = tmp_path / "out.jsonl"
    rc, recs, _ = run(["--batch", str(inp), "--out", str(out)])
    assert rc == 2 and recs == []
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 6
    assert recs[1]["error"].startswith("line 2: not valid JSON")
    assert recs[2] == {"error": "line 3: missing key 'target'"}
    assert recs[4]["error"].startswith("line 5: blocked")
    check_output(recs[0], 0.04, good1, [0.1, 0.2, 0.3])
    assert recs[0]["status"] == "ok" and math.dist(recs[0]["tip"], good1) <= 1e-9 * 0.04
    check_output(recs[3], 0.04, good2, [0.1, 0.2, 0.3])
    assert recs[3]["status"] == "unreachable_workspace"
    assert math.isclose(recs[3]["distance"], 0.2 - 0.12, abs_tol=1e-11)  # nearest: stretched towards it
    check_output(recs[5], 0.04, [0.03, 0.07], [0.1, 0.2, 0.3])
    q = recs[5]["q"]
    assert q[1] >= -1.0 and -0.5 <= q[2] <= 0.5


def test_batch_all_good_exits_0_on_stdout() -> None:
    rc, recs, _ = run(["--batch", "-"], stdin=line(target=[0.0, 0.1]) + "\n")
    assert rc == 0 and len(recs) == 1 and recs[0]["status"] == "ok"


def test_single_target_from_flags() -> None:
    rc, recs, _ = run(
        [
            "--target",
            "0.05",
            "0.05",
            "--q-prev",
            "0.1",
            "0.2",
            "0.3",
            "--blocked",
            "100",
            "--limit",
            "3",
            "-1",
            "1",
        ]
    )
    assert rc == 0
    check_output(recs[0], 0.04, [0.05, 0.05], [0.1, 0.2, 0.3])
    assert recs[0]["q"][0] == 0.1 and -1 <= recs[0]["q"][2] <= 1  # joint 1 blocked, joint 3 in its stops


def test_bad_flags_are_a_one_line_error() -> None:
    rc, recs, err = run(["--target", "0", "0.1", "--blocked", "12"])
    assert rc == 2 and recs == [] and "--blocked" in err and err.count("\n") == 1


def test_registered_subcommand_runs_as_a_process() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "cangrip", "ik", "--target", "0", "0.12"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        check=False,
    )
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout)
    assert rec["status"] == "ok" and rec["pattern"] == "000"  # the stretched default finger's tip
