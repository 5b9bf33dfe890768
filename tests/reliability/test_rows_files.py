"""Fault row: malformed scenario / config / DBC / log files give one clear line naming the file (and line
and field where there is one) and run nothing; a fuzz of the run-log reader never raises.

The scenario loader and the candump reader have their own fuzz tests (tests/test_scenario.py,
tests/test_candump.py); here the files go through the real command lines (``cangrip run``,
``cangrip decode``) and the run-report reader (hil_sim.report.read_run_log).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rel_helpers import RowRecord

from cangrip.hil_sim import cli
from cangrip.hil_sim.report import read_run_log
from cangrip.hil_sim.scenario import Scenario

DBC = Path(__file__).resolve().parents[2] / "dbc" / "gripper.dbc"
GOOD_LOG = "(0000000000.000000) vcan0 001#00000000\n"

SCENARIOS: dict[str, str | bytes] = {
    "truncated.yaml": "name: t\nduration_s: 1.0\nfaults:\n  - {at_s: 0.5, kind: seize, fin",
    "garbage.yaml": b"\x00\xff\xfe\x89PNG\r\n\x1a\n\x00\x00binary",
    "wrong_type.yaml": "duration_s: two seconds\n",
    "huge.yaml": "duration_s: 1e300\n",
    "huge_count.yaml": "fingers:\n  count: 100000000000000000000\n",
    "bad_kind.yaml": "faults:\n  - {at_s: 0.5, kind: explode, finger: 1}\n",
    "negative.yaml": "trajectory: {kind: line, start_s: -1}\n",
    "unknown_field.yaml": "duration_s: 1.0\ncolour: red\n",
    "list_top.yaml": "- 1\n- 2\n",
    "nan.yaml": "duration_s: .nan\n",
}
TRAJ_CSV = "t,x,y,theta\n0,0,0,0\n0.5,abc,0,0\n"


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int | None, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code if isinstance(exc.code, int) else 2
    return rc, capsys.readouterr().err.strip()


def test_malformed_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], row_record: RowRecord) -> None:
    results: dict[str, tuple[int | None, str]] = {}
    tracebacks = 0
    for name, text in SCENARIOS.items():
        path = tmp_path / name
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        out = tmp_path / f"out-{name}"
        try:
            results[name] = _cli(["run", str(path), "--out", str(out), "--no-progress", "--no-plot"], capsys)
        except Exception as exc:
            tracebacks += 1
            results[name] = (None, f"{type(exc).__name__}: {exc}")
        assert not out.exists() or not any(out.iterdir()), f"{name}: something ran"
    # DBC paths: missing, binary garbage, a truncated copy
    log = tmp_path / "ok.log"
    log.write_text(GOOD_LOG)
    (tmp_path / "garbage.dbc").write_bytes(b"\x00\x01\x02 BO_ \xff\xfe")
    (tmp_path / "truncated.dbc").write_text(DBC.read_text()[: len(DBC.read_text()) // 3])
    for name in ("missing.dbc", "garbage.dbc", "truncated.dbc"):
        try:
            results[name] = _cli(["decode", str(log), "--dbc", str(tmp_path / name)], capsys)
        except Exception as exc:
            tracebacks += 1
            results[name] = (None, f"{type(exc).__name__}: {exc}")
    bad = {}
    for name, (rc, err) in results.items():
        lines = err.splitlines()
        fname = name
        ok = rc not in (0, None) and len(lines) == 1 and fname in lines[0] and "Traceback" not in err
        if name.endswith(".yaml") and name != "garbage.yaml":
            ok = ok and re.search(rf"{re.escape(name)}:\d+:", lines[0] if lines else "") is not None
        if not ok:
            bad[name] = (rc, err[:300])
    rec = row_record("malformed scenario/config/DBC files", 0, injected=len(results),
                     detected=len(results) - len(bad), wrongly_accepted=0, uncaught=tracebacks,
                     not_one_clear_line=len(bad))
    assert not bad, f"not a one-line error naming the file (and line): {bad}"
    assert rec["uncaught"] == 0


def test_malformed_trajectory_file_named_by_a_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "traj.csv").write_text(TRAJ_CSV)
    sc = tmp_path / "traj.yaml"
    sc.write_text("duration_s: 0.5\ntrajectory: {kind: file, path: traj.csv}\n")  # relative to the scenario
    out = tmp_path / "out"
    try:
        rc, err = _cli(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot"], capsys)
    except Exception as exc:
        pytest.fail(f"traceback: {type(exc).__name__}: {exc}")
    assert rc == 2 and len(err.splitlines()) == 1 and "traj.csv:3" in err and "'x'" in err
    assert not out.exists()


def test_malformed_log_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], row_record: RowRecord) -> None:
    logs = {
        "binary.log": bytes(range(256)) * 8,
        "truncated.log": (GOOD_LOG + "(0000000000.004000) vcan0 02").encode(),
        "huge.log": (GOOD_LOG + "(99999999999999999999.000000) vcan0 001#" + "00" * 5000 + "\n").encode(),
        "types.log": b"(abc) vcan0 001#zz\n(1.0) vcan0 GGG#00\n\n\n(0.1) vcan0 001#R9\n",
    }
    errs = tracebacks = 0
    for name, data in logs.items():
        path = tmp_path / name
        path.write_bytes(data)
        try:
            _rc, err = _cli(["decode", str(path)], capsys)
            assert "Traceback" not in err
            errs += _read_or_named_error(path)
        except Exception:
            tracebacks += 1
    rec = row_record("malformed log files", 0, injected=len(logs), detected=errs, wrongly_accepted=0,
                     uncaught=tracebacks)
    assert rec["uncaught"] == 0 and errs >= len(logs)


def _read_or_named_error(path: Path) -> int:
    """Bad lines of a run log; a file that is not UTF-8 is one documented error naming the path."""
    try:
        return read_run_log(path, Scenario()).bad_lines
    except UnicodeDecodeError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc)
        return 1


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.one_of(st.binary(max_size=80), st.text(max_size=80).map(str.encode),
                          st.sampled_from([b"(0.0) vcan0 001#00000000", b"(0.1) vcan0 067#0102030405060708",
                                           b"(0.1) vcan0 025#0000", b"(1e9) can0 7FF#R"])), max_size=30))
def test_fuzz_run_log_reader_never_raises(tmp_path: Path, lines: list[bytes]) -> None:
    path = tmp_path / "fuzz.log"
    path.write_bytes(b"\n".join(lines))
    try:
        log = read_run_log(path, Scenario())
    except UnicodeDecodeError as exc:  # documented: a file that is not UTF-8, named
        assert str(path) in str(exc)
        return
    # every line is either a frame or a counted bad line (str.splitlines splits at least where files do)
    assert log.frames + log.bad_lines <= len(path.read_bytes().decode("utf-8").splitlines())
