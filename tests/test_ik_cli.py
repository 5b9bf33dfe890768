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
import pytest
from ik_reference import fk_tip

from cangrip.firmware_py import ik_cli

ROOT = Path(__file__).resolve().parents[1]


def run(argv: list[str], stdin: str = "") -> tuple[int, list[dict], str]:
    parser = argparse.ArgumentParser()
    ik_cli.configure(parser)
    ns = parser.parse_args(argv)
    old_in, old_out, old_err = sys.stdin, sys.stdout, sys.stderr
    sys.stdin = io.TextIOWrapper(io.BytesIO(stdin.encode()), encoding="utf-8")  # a real stdin has .buffer
    sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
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


# ---- hostile inputs: one clear error each, the other lines still answered, nothing half-written


def test_hostile_batch_lines_are_error_lines_and_the_good_ones_still_answer(tmp_path: Path) -> None:
    good = line(target=[0.0, 0.1])
    raw = b"\n".join([
        line(l=int("9" * 400), target=[0.0, 0.1]).encode(),  # an integer no float holds
        b"[" * 30_000 + b"]" * 30_000,  # nesting that would exhaust the recursion limit
        b"\xff\xfe{}",  # not UTF-8
        b"a" * 200_000,  # longer than MAX_LINE_BYTES
        line(l=1e-200, target=[0.0, 1e-200]).encode(),  # a length whose tolerance underflows
        good.encode(),
    ]) + b"\n"
    src = tmp_path / "in.jsonl"
    src.write_bytes(raw)
    rc, recs, _ = run(["--batch", str(src)])
    assert rc == 2 and len(recs) == 6
    assert "too large for a float" in recs[0]["error"] and recs[0]["error"].startswith("line 1:")
    assert "nested deeper than" in recs[1]["error"]
    assert "not UTF-8" in recs[2]["error"]
    assert "longer than" in recs[3]["error"]
    assert "outside [1e-06, 1000] m" in recs[4]["error"]
    assert recs[5]["status"] == "ok"
    np.testing.assert_allclose(fk_tip(np.array(recs[5]["q"]), 0.04), [0.0, 0.1], atol=1e-12)


def test_a_missing_batch_file_or_a_bad_out_stops_before_anything_is_written(tmp_path: Path) -> None:
    out = tmp_path / "out.jsonl"
    out.write_text("earlier results\n")
    rc, recs, err = run(["--batch", str(tmp_path / "no-such.jsonl"), "--out", str(out)])
    assert rc == 2 and recs == [] and err.count("\n") == 1 and "No such file" in err
    rc, _, err = run(["--out", str(out)])  # no --target: a bad flag
    assert rc == 2 and "--target" in err
    assert out.read_text() == "earlier results\n"  # untouched, no temporary left beside it
    assert [p.name for p in tmp_path.iterdir()] == ["out.jsonl"]
    rc, _, err = run(["--target", "0", "0.1", "--out", str(tmp_path / "no" / "dir" / "x.jsonl")])
    assert rc == 2 and "not a file in an existing folder" in err


@pytest.mark.parametrize("huge", [1e8, 1e10, -3e15])
def test_huge_previous_angles_are_reduced_by_whole_turns_not_searched(huge: float) -> None:
    """q_prev far beyond 2π (no stops): the same answer as for its reduced angle, the turns kept."""
    rc, recs, _ = run(["--target", "0.05", "0.05", "--q-prev", repr(huge), "0", "0"])
    assert rc == 0 and recs[0]["status"] == "ok"
    q = np.array(recs[0]["q"])
    assert q[0] == huge  # joint 1 did not move: returned exactly
    reduced = huge - 2 * np.pi * round(huge / (2 * np.pi))
    np.testing.assert_allclose(fk_tip(np.array([reduced, q[1], q[2]]), 0.04), [0.05, 0.05], atol=1e-9)


def test_a_target_typed_in_millimetres_is_answered_in_metres_with_a_warning() -> None:
    """The console speaks mm, `cangrip ik` m: a target hundreds of reaches away gets one warning line naming
    the unit (the answer stands: the nearest reachable point, whose tip forward kinematics confirms)."""
    rc, out, err = run(["--target", "50", "50"])
    assert rc == 0 and out[0]["status"] == "unreachable_workspace"
    assert err.splitlines() == ["cangrip ik: warning: --target 50 50 is 589 times the finger's reach (0.12 m): "
                                "targets are in metres here (the console's are in mm)"]
    assert np.allclose(fk_tip(np.array(out[0]["q"]), 0.04), out[0]["tip"])
    rc, out, err = run(["--target", "0.05", "0.05"])  # within reach: no warning
    assert rc == 0 and err == "" and out[0]["status"] == "ok"
