"""A hostile-input sweep of the command line: every case runs as its own process, and is judged.

Each case is a ``cangrip`` command line (with optional standard input and files made for it), what it must
do (``refuse``: exit non-zero with one clear line on stderr; ``run``: exit 0), and a time bound. A case
fails on a traceback, a hang (past its bound), a wrong exit status (a refused input with exit 0, a good one
that fails), a multi-line error, a process it left running (2 s after it ended), or an interrupted run whose
report.json claims it completed. Prints a table and a summary, and with
``--markdown FILE`` writes the table for the docs.

    python tools/hostile_sweep.py [--jobs 2] [--only SUBSTRING] [--markdown docs/hostile-sweep.md]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

PY = sys.executable
ROOT = Path(__file__).resolve().parent.parent
GOOD_IK = '{"l": 0.04, "q_prev": [0, 0, 0], "blocked": [false, false, false], "target": [0, 0.1]}'
SHORT = "name: s\nduration_s: 0.3\ntrajectory: {kind: line, delta: [0.002, 0, 0], start_s: 0.05, end_s: 0.25}\n"


@dataclass
class Case:
    """One command line and what it must do."""

    group: str
    name: str
    argv: list[str]
    expect: str = "refuse"  # "refuse" (exit != 0, one stderr line) or "run" (exit 0)
    stdin: bytes = b""
    files: dict[str, bytes] = field(default_factory=dict)  # name -> content, made in the case's folder
    timeout_s: float = 120.0
    signal_after_s: float | None = None  # send ``sig`` this long after start (an interrupted run)
    expect_rc: int | None = None  # an exact exit status (e.g. 130 for SIGINT, -9 for SIGKILL)
    sig: int = signal.SIGINT
    #: "incomplete": {dir}/out/report.json must say complete: false; "none": there must be no report.json
    #: claiming a complete run (a killed launcher writes none)
    report: str = ""


@dataclass
class Outcome:
    case: Case
    rc: int | None
    wall_s: float
    verdict: str  # "ok" or what went wrong
    err_line: str


def _yaml(text: str) -> bytes:
    return text.encode()


def cases() -> list[Case]:
    c: list[Case] = []
    add = c.append
    # ---- cangrip run: flags
    for flags, why in ((["--duration", "nan"], "nan"), (["--duration", "-1"], "negative"),
                       (["--duration", "0"], "zero"), (["--duration", "1e9"], "huge"),
                       (["--duration", "inf"], "inf"), (["--seed", "-5"], "negative seed"),
                       (["--seed", str(2**64)], "seed > 32 bit"), (["--deadline", "0"], "deadline 0"),
                       (["--deadline", "-1"], "deadline < 0"), (["--deadline", "nan"], "deadline nan"),
                       (["--processes"], "processes on virtual"), (["--processes", "--bus", "virtual:x"],
                                                                    "processes on virtual:x"),
                       (["--bus", "pigeon:x"], "unknown bus kind"), (["--bus", "socketcan:"], "empty iface"),
                       (["--bus", "remote:ws://10.0.0.1:1"], "remote not loopback"),
                       (["--bus", "remote:http://127.0.0.1:1"], "remote not ws"),
                       (["--out", "/proc/cangrip-sweep"], "out unwritable"),
                       (["--out", "{dir}/a-file"], "out is a file"), (["--out", "{dir}/a-file/x"], "out under a file"),
                       (["no-such-scenario"], "missing scenario"), (["--seed", "x"], "seed not a number"),
                       (["--processes", "--bus", "socketcan:nosuchcan0"], "processes on a missing socketcan"),
                       (["--processes", "--bus", "remote:ws://127.0.0.1:1"], "processes on no remote server")):
        add(Case("run flags", why, ["run", *flags, "--no-progress", "--no-plot", "--out", "{dir}/out"]
                 if "--out" not in flags else ["run", *flags, "--no-progress", "--no-plot"],
                 files={"a-file": b"x"}, timeout_s=60))
    add(Case("run flags", "a short good run", ["run", "{dir}/s.yaml", "--out", "{dir}/out", "--no-progress",
                                               "--no-plot"], expect="run", files={"s.yaml": _yaml(SHORT)}))
    # ---- cangrip run: scenario files
    bad_scenarios = {
        "empty file": b"", "not yaml": b"{{{", "a list": b"- 1\n- 2\n", "unknown key": b"nmae: x\n",
        "rate nan": b"control_rate_hz: .nan\n", "rate 1e9": b"control_rate_hz: 1e9\n",
        "duration string": b"duration_s: soon\n", "fingers 0": b"fingers: {count: 0}\n",
        "fingers 99": b"fingers: {count: 99}\n", "link negative": b"fingers: {link_length_m: -0.04}\n",
        "fault after end": b"duration_s: 1\nfaults: [{at_s: 5, kind: seize, finger: 1, joint: 1}]\n",
        "fault finger 9": b"faults: [{at_s: 1, kind: seize, finger: 9, joint: 1}]\n",
        "fault kind bogus": b"faults: [{at_s: 1, kind: bogus, finger: 1, joint: 1}]\n",
        "binary": b"\x00\x01\x02", "not utf-8": b"name: \xff\xfe\n",
        "deep nesting": b"[" * 5000 + b"]" * 5000, "anchor bomb": b"a: &a [1,1,1,1,1,1,1,1,1]\n" +
        b"".join(f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)}]\n"
                 .encode() for i in range(8)),
        "trajectory /dev/zero": b"trajectory: {kind: file, path: /dev/zero}\n",
        "trajectory missing": b"trajectory: {kind: file, path: /no/such.csv}\n",
        "object unreachable": b"trajectory: {kind: line, delta: [1.0, 0, 0], start_s: 0.5, end_s: 2}\n",
        "python tag": b"name: !!python/object/apply:os.system ['true']\n",
        "bus fault node bogus": b"bus_faults: [{kind: drop, node: finger9, p: 0.1}]\n",
    }
    for why, text in bad_scenarios.items():
        add(Case("scenario files", why, ["run", "{dir}/s.yaml", "--out", "{dir}/out", "--no-progress",
                                         "--no-plot"], files={"s.yaml": text}, timeout_s=60))
    add(Case("scenario files", "scenario is /dev/zero", ["run", "/dev/zero", "--out", "{dir}/out"], timeout_s=60))
    add(Case("scenario files", "scenario is a folder", ["run", "{dir}", "--out", "{dir}/out"], timeout_s=60))
    # ---- cangrip ik: flags and batch lines
    for flags, why in ((["--target", "0.05", "0.05", "--q-prev", "1e10", "0", "0"], "q_prev 1e10"),
                       (["--target", "0.05", "0.05", "--q-prev", "1e8", "0", "0"], "q_prev 1e8"),
                       (["--target", "0", "0.1"], "plain target"),
                       (["--target", "50", "50"], "target typed in mm (a warning, the nearest point)")):
        add(Case("ik flags", why, ["ik", *flags], expect="run", timeout_s=30))
    for flags, why in ((["--l", "1e-200", "--target", "0", "0"], "l 1e-200"), (["--l", "nan", "--target", "0", "0"],
                                                                                  "l nan"),
                       (["--l", "1e300", "--target", "0", "1"], "l 1e300"), (["--target", "nan", "0"], "target nan"),
                       (["--blocked", "2x1", "--target", "0", "0.1"], "blocked bad"), ([], "no target"),
                       (["--limit", "1", "1", "-1", "--target", "0", "0.1"], "limit lo > hi"),
                       (["--tol", "-1", "--target", "0", "0.1"], "tol negative"),
                       (["--batch", "/no/such.jsonl"], "batch missing"), (["--batch", "{dir}"], "batch a folder"),
                       (["--target", "0", "0.1", "--out", "/no/dir/x"], "out in no folder")):
        add(Case("ik flags", why, ["ik", *flags], timeout_s=30))
    batch_lines = {
        "400-digit integer": ('{"l": ' + "9" * 400 + ', "q_prev": [0,0,0], "blocked": [false,false,false], '
                              '"target": [0, 0.1]}').encode(),
        "nested 30000": b"[" * 30000 + b"]" * 30000, "non-utf8": b"\xff\xfe{}", "200 KB line": b"a" * 200_000,
        "not json": b"{nope", "a list": b"[1, 2]", "missing key": b'{"l": 0.04}',
        "blocked not bool": b'{"l": 0.04, "q_prev": [0,0,0], "blocked": [0,0,0], "target": [0, 0.1]}',
        "target 3 numbers": b'{"l": 0.04, "q_prev": [0,0,0], "blocked": [false,false,false], "target": [0,0,0]}',
        "q_prev nan": b'{"l": 0.04, "q_prev": [NaN,0,0], "blocked": [false,false,false], "target": [0, 0.1]}',
    }
    for why, line in batch_lines.items():  # each bad line: an error line in place, exit 2, the good one answered
        add(Case("ik batch", why, ["ik", "--batch", "-"], stdin=line + b"\n" + GOOD_IK.encode() + b"\n",
                 timeout_s=30, expect_rc=2))
    add(Case("ik batch", "batch /dev/zero", ["ik", "--batch", "/dev/zero"], timeout_s=60, expect_rc=2))
    # ---- logs: decode, replay, diff
    logs = {"empty log": b"", "asc log of foreign frames": b"date Sun Dec 20\n   0.000 1  123  Rx   d 2 00 01\n",
            "binary log": bytes(range(256)) * 10, "only garbage": b"hello\nworld\n",
            "huge line": b"(0.0) vcan0 " + b"1" * 100_000 + b"\n"}
    for why, text in logs.items():
        add(Case("logs", f"decode {why}", ["decode", "{dir}/x.log"], files={"x.log": text}, timeout_s=30))
        if why != "asc log of foreign frames":  # replay plays any frame (as canplayer does): see below
            add(Case("logs", f"replay {why}", ["replay", "{dir}/x.log", "--bus", "virtual:sweep", "--fast"],
                     files={"x.log": text}, timeout_s=30))
    asc = b"date Sun Dec 20\n   0.000 1  1  Rx   d 4 00 00 00 00\n"  # a SYNC frame in Vector ASC
    add(Case("logs", "decode asc log", ["decode", "{dir}/x.asc"], files={"x.asc": asc}, expect="run", timeout_s=30))
    add(Case("logs", "replay asc log", ["replay", "{dir}/x.asc", "--bus", "virtual:sweep", "--fast"],
             files={"x.asc": asc}, expect="run", timeout_s=30))
    add(Case("logs", "decode missing", ["decode", "/no/such.log"], timeout_s=30))
    add(Case("logs", "decode a folder", ["decode", "{dir}"], timeout_s=30))
    add(Case("logs", "diff missing", ["diff", "/no/a.log", "/no/b.log"], timeout_s=30))
    add(Case("logs", "diff empty", ["diff", "{dir}/a.log", "{dir}/b.log"], files={"a.log": b"", "b.log": b""},
             timeout_s=30))
    add(Case("logs", "replay without bus", ["replay", "{dir}/x.log"], files={"x.log": b"(0.0) vcan0 123#00\n"},
             timeout_s=30))
    add(Case("logs", "replay bad bus", ["replay", "{dir}/x.log", "--bus", "pigeon:1"],
             files={"x.log": b"(0.0) vcan0 123#00\n"}, timeout_s=30))
    add(Case("logs", "replay negative loop", ["replay", "{dir}/x.log", "--bus", "virtual:s", "--loop", "-1"],
             files={"x.log": b"(0.0) vcan0 123#00\n"}, timeout_s=30))
    add(Case("logs", "a good replay", ["replay", "{dir}/x.log", "--bus", "virtual:s", "--fast"],
             files={"x.log": b"(0.000000) vcan0 123#00\n(0.001000) vcan0 124#0102\n"}, expect="run", timeout_s=30))
    # ---- console lines (a script on its own rig)
    console_lines = {"unknown command": "stauts", "move out of range": "move 2 1e9 0",
                     "inject huge param": "inject encoder_noise 1 1 1e30", "object huge": "object 1e9 0",
                     "finger 9": "status 9", "2 MB line": "status " + "x" * 2_000_000,
                     "unbalanced quote": 'echo "abc', "wait negative": "wait -1", "config unknown": "config 1 bogus 1",
                     "traj missing": "traj /no/such.csv"}
    for why, line in console_lines.items():
        add(Case("console", why, ["console", "--rig", "--strict", "--script", "-"], stdin=line.encode() + b"\n",
                 timeout_s=90))
    add(Case("console", "script /dev/zero", ["console", "--rig", "--script", "/dev/zero"], timeout_s=90))
    add(Case("console", "script not utf-8", ["console", "--rig", "--script", "{dir}/s.txt"],
             files={"s.txt": b"status\n\xff\n"}, timeout_s=90))
    # ---- node programs
    for node, extra in (("mcu", ["--finger", "1"]), ("host", []), ("plant", [])):
        add(Case("nodes", f"{node} bad bus", [node, *extra, "--bus", "pigeon:x"], timeout_s=60))
        add(Case("nodes", f"{node} remote not loopback", [node, *extra, "--bus", "remote:ws://192.0.2.1:1"],
                 timeout_s=60))
    add(Case("nodes", "mcu finger 0", ["mcu", "--finger", "0", "--bus", "virtual:x"], timeout_s=60))
    add(Case("nodes", "mcu finger 99", ["mcu", "--finger", "99", "--bus", "virtual:x"], timeout_s=60))
    # ---- signals to a running run
    for sig_after in (1.5,):
        add(Case("signals", "SIGINT during a run", ["run", "--duration", "60", "--out", "{dir}/out", "--no-progress",
                                                     "--no-plot"], signal_after_s=sig_after, timeout_s=90,
                 expect_rc=130))
    # ---- signals to a running multi-process run (the launcher only, not its process group): its exit
    # status, what the report says, and no node process left within ORPHAN_WAIT_S
    procs = ["run", "--processes", "--bus", "remote", "--duration", "60", "--out", "{dir}/out", "--no-progress",
             "--no-plot"]
    for sig, rc, rep in ((signal.SIGINT, 130, "incomplete"), (signal.SIGTERM, 143, "incomplete"),
                         (signal.SIGKILL, -9, "none")):
        add(Case("signals", f"{sig.name} to a --processes run", procs, signal_after_s=6.0, timeout_s=90,
                 expect_rc=rc, sig=sig, report=rep))
    # ---- control rates: the scenario's rule (multiples of 50 Hz in 100..5000) refused before anything
    # runs, and every accepted rate carries the object (exit 0; 3 if it were dropped or released)
    for hz in (10, 20, 100, 500, 1000, 2000, 5000):
        add(Case("rates", f"control_rate_hz {hz}", ["run", "{dir}/s.yaml", "--out", "{dir}/out", "--no-progress",
                                                    "--no-plot"], expect="refuse" if hz < 100 else "run",
                 files={"s.yaml": _yaml(SHORT + f"control_rate_hz: {hz}\n")}, timeout_s=120))
    add(Case("cli", "unknown subcommand", ["frobnicate"], timeout_s=30))
    add(Case("cli", "no subcommand", [], timeout_s=30))
    return c


#: how long a case's processes may take to end after it returned (or was killed), s
ORPHAN_WAIT_S = 2.0


def _orphans(marker: str) -> list[int]:
    """Processes whose command line or environment carries this case's marker (left running)."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes()
        except OSError:
            continue
        if marker.encode() in env:
            found.append(int(pid))
    return found


def _report_problem(path: Path, want: str) -> str:
    """What is wrong with the report of an interrupted run ("" when nothing, or nothing was asked)."""
    if not want:
        return ""
    if not path.exists():
        return "" if want == "none" else "no report.json"
    try:
        complete = json.loads(path.read_text()).get("complete")
    except (OSError, ValueError) as exc:
        return f"report.json unreadable: {exc}"
    return "" if complete is False else f"report.json says complete: {complete}"


def run_case(case: Case) -> Outcome:
    with tempfile.TemporaryDirectory(prefix="cangrip-sweep-") as d:
        for name, content in case.files.items():
            Path(d, name).write_bytes(content)
        argv = [a.replace("{dir}", d) for a in case.argv]
        marker = f"CANGRIP_SWEEP_CASE={os.getpid()}-{id(case)}"
        env = dict(os.environ, CANGRIP_SWEEP_CASE=marker.split("=", 1)[1])
        t0 = time.monotonic()
        proc = subprocess.Popen([PY, "-m", "cangrip", *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, cwd=d, env=env, start_new_session=True)
        try:
            if case.signal_after_s is not None:
                time.sleep(case.signal_after_s)
                proc.send_signal(case.sig)
            _, err = proc.communicate(case.stdin, timeout=case.timeout_s)
            rc: int | None = proc.returncode
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
            rc = None
        wall = time.monotonic() - t0
        gone_by = time.monotonic() + ORPHAN_WAIT_S
        time.sleep(0.2)
        left = _orphans(marker.split("=", 1)[1])
        while left and time.monotonic() < gone_by:
            time.sleep(0.1)
            left = _orphans(marker.split("=", 1)[1])
        report_problem = _report_problem(Path(d, "out", "report.json"), case.report)
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    text = err.decode("utf-8", "replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    verdict = "ok"
    if rc is None:
        verdict = f"hang (> {case.timeout_s:g} s)"
    elif "Traceback (most recent call last)" in text:
        verdict = "traceback"
    elif left:
        verdict = f"left {len(left)} processes running"
    elif report_problem:
        verdict = report_problem
    elif case.expect_rc is not None and rc != case.expect_rc:
        verdict = f"exit {rc}, expected {case.expect_rc}"
    elif case.expect == "refuse" and rc == 0:
        verdict = "exit 0 on a bad input"
    elif case.expect == "run" and rc != 0:
        verdict = f"exit {rc} on a good input"
    elif case.expect == "refuse" and case.expect_rc is None and not lines:
        verdict = "refused without a word"
    return Outcome(case, rc, wall, verdict, lines[-1][:160] if lines else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default="", help="only the cases whose group or name contains this")
    ap.add_argument("--markdown", type=Path, help="write the table here")
    ap.add_argument("--json", type=Path, help="write the outcomes here")
    args = ap.parse_args(argv)
    todo = [c for c in cases() if args.only in c.group or args.only in c.name]
    if not todo:
        print("hostile_sweep: no case matches", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, args.jobs)) as ex:
        outcomes = list(ex.map(run_case, todo))
    wall = time.monotonic() - t0
    bad = [o for o in outcomes if o.verdict != "ok"]
    kinds: Callable[[str], int] = lambda w: sum(1 for o in outcomes if o.verdict.startswith(w))  # noqa: E731
    rows = ["| group | input | exit | verdict | what it said (last stderr line) |", "|---|---|---|---|---|"]
    for o in outcomes:
        said = o.err_line.replace("|", "\\|")
        rows.append(f"| {o.case.group} | {o.case.name} | {o.rc if o.rc is not None else 'killed'} | {o.verdict} "
                    f"| {said} |")
    summary = (f"{len(outcomes)} inputs in {wall:.0f} s: {len(outcomes) - len(bad)} ok, {kinds('traceback')} "
               f"tracebacks, {kinds('hang')} hangs, {kinds('exit 0 on a bad')} wrong exit 0, "
               f"{kinds('left')} with orphan processes, {len(bad)} failing in all")
    print("\n".join(rows))
    print(summary)
    if args.markdown:
        args.markdown.write_text(f"Generated by `python tools/hostile_sweep.py --markdown {args.markdown}`.\n\n"
                                 + summary + "\n\n" + "\n".join(rows) + "\n")
    if args.json:
        args.json.write_text(json.dumps([{"group": o.case.group, "name": o.case.name, "rc": o.rc,
                                          "verdict": o.verdict, "said": o.err_line} for o in outcomes], indent=1))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
