"""Run every benchmark in benchmarks/ as a subprocess, print its tables, and write them all to a markdown file.

    .venv/bin/python benchmarks/run_all.py [--quick] [--out FILE] [--only NAME ...] [--update] [--timeout-s S]

Each ``bench_*.py`` runs in its own interpreter (this one's, ``sys.executable``), one after the other (the
cores are shared), with its own short arguments under ``--quick`` (``QUICK`` below; a benchmark not listed
there runs with its defaults). The file (default benchmarks/RESULTS.md) starts with the date, the machine
(``platform``, ``os.cpu_count()``, the load average before each benchmark) and the git commit, then one
section per benchmark: the command, its exit status and wall time, and what it printed. Ratios are each
benchmark's own, against the peer it measures in the same run: timings from different sections are from
different moments of a shared machine and are not compared here.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

#: arguments for a quick run (the whole --quick set stays within about 10 minutes on 2 loaded cores)
QUICK: dict[str, list[str]] = {
    "bench_busload": ["--duration-s", "2"],
    "bench_campaign": ["--workers", "1,2"],
    "bench_codec": ["--frames", "5000"],
    "bench_fd_busload": ["--duration-s", "2"],
    "bench_command": ["--repeat", "1"],
    "bench_forces": ["--ticks", "200", "--tc-ticks", "10"],
    "bench_ik": ["--n", "300"],
    "bench_latency": ["--frames", "3000", "--duration-s", "2"],
    "bench_mcu": ["--repeat", "3", "--calls", "200"],
    "bench_plant": ["--ticks", "500", "--skip-study"],
    "bench_plant_node": ["--ticks", "300", "--realtime-s", "1"],
    "bench_realtime": ["--duration-s", "6"],
    "bench_replay": ["--repeat", "1"],
    "bench_secoc": ["--fingers", "3,8", "--sim-s", "1"],
    "bench_system": ["--fingers", "1,2,3,5,8", "--sim-s", "2"],
    "bench_tracking": [],
    "bench_transport": ["--n", "500"],
}


@dataclass
class Outcome:
    """One benchmark's run."""

    name: str
    argv: list[str]
    returncode: int | None  # None = timed out
    wall_s: float
    load_before: float
    stdout: str
    stderr: str


def discover(only: list[str] | None = None) -> list[Path]:
    """The benchmark scripts (``bench_*.py``), sorted; ``only`` keeps those named (with or without .py)."""
    found = sorted(HERE.glob("bench_*.py"))
    if only:
        want = {n.removesuffix(".py") for n in only}
        unknown = want - {p.stem for p in found}
        if unknown:
            raise SystemExit(f"run_all: no benchmark {', '.join(sorted(unknown))} in {HERE}")
        found = [p for p in found if p.stem in want]
    return found


def run_one(script: Path, quick: bool, timeout_s: float) -> Outcome:
    """Run one benchmark script; a timeout or a crash is an outcome, not an exception."""
    args = QUICK.get(script.stem, []) if quick else []
    argv = [sys.executable, str(script), *args]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                           env=dict(os.environ, PYTHONUNBUFFERED="1", TQDM_DISABLE="1"))
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        rc = None
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        err = f"timed out after {timeout_s:g} s"
    return Outcome(script.name, [f".venv/bin/python benchmarks/{script.name}", *args], rc,
                   time.perf_counter() - t0, load, out, err)


def git_commit() -> str:
    """The checked-out commit, with "+ changes" when benchmarks/ has uncommitted edits."""
    try:
        p = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                           timeout=10)
        d = subprocess.run(["git", "status", "--porcelain", "--", str(HERE)], cwd=ROOT, capture_output=True,
                           text=True, timeout=10)
        dirty = any(line and not line.endswith("RESULTS.md") for line in d.stdout.splitlines())
        return (p.stdout.strip() or "unknown") + (" + uncommitted changes in benchmarks/" if dirty else "")
    except OSError:
        return "unknown"


def _body(text: str) -> str:
    """Markdown tables pass through; other output goes in a text fence."""
    text = text.rstrip()
    if not text:
        return "(no output)"
    if any(line.startswith("|") for line in text.splitlines()):
        return text
    return f"```text\n{text}\n```"


def _status(o: Outcome) -> str:
    return "timed out" if o.returncode is None else ("ok" if o.returncode == 0 else f"exit {o.returncode}")


def render(outcomes: list[Outcome], quick: bool, started: dt.datetime, commit: str) -> str:
    """The markdown file."""
    u = platform.uname()
    lines = [
        "# Benchmark results",
        "",
        f"Written by `.venv/bin/python benchmarks/run_all.py{' --quick' if quick else ''}` on "
        f"{started:%Y-%m-%d %H:%M} UTC, commit {commit} (at the start).",
        "",
        f"Machine: {platform.platform()}, {u.machine}, {os.cpu_count()} CPUs (`os.cpu_count()`), "
        f"Python {platform.python_version()}; load average at the start "
        f"{outcomes[0].load_before if outcomes else os.getloadavg()[0]:.2f}, at the end "
        f"{os.getloadavg()[0]:.2f} (the cores are shared with other jobs: wall-clock figures move with the load; "
        "each benchmark's ratios compare rows measured in the same run).",
        "",
        "| benchmark | command | status | wall s | load average before |",
        "|---|---|---|---:|---:|",
    ]
    for o in outcomes:
        lines.append(f"| [{o.name}](#{o.name.replace('.', '')}) | `{' '.join(o.argv)}` | {_status(o)} | "
                     f"{o.wall_s:.1f} | {o.load_before:.2f} |")
    for o in outcomes:
        lines += ["", f"## {o.name}", "", f"`{' '.join(o.argv)}`: {_status(o)}, {o.wall_s:.1f} s wall, "
                  f"load average {o.load_before:.2f} before", "", _body(o.stdout)]
        if o.returncode != 0:
            tail = "\n".join(o.stderr.rstrip().splitlines()[-15:])
            lines += ["", "stderr (last lines):", "", f"```text\n{tail}\n```"]
    return "\n".join(lines) + "\n"


def update(old: str, outcomes: list[Outcome], quick: bool, started: dt.datetime, commit: str) -> str:
    """``old`` (a file :func:`render` wrote) with the summary rows and sections of ``outcomes`` replaced (or
    added, in name order); each new section names its own date, commit and load, as the file's header
    speaks for the other sections only."""
    fresh = render(outcomes, quick, started, commit)
    new_rows = {o.name: line for o in outcomes for line in fresh.splitlines()
                if line.startswith(f"| [{o.name}](")}
    new_sections = {part.split("\n", 1)[0]: part for part in fresh.split("\n## ")[1:]}
    head, *sections = old.split("\n## ")
    rows = [line for line in head.splitlines() if line.startswith("| [")]
    by_name = {line.split("]", 1)[0][3:]: line for line in rows} | new_rows
    head_lines = [line for line in head.splitlines() if not line.startswith("| [")]
    table_at = next(i for i, line in enumerate(head_lines) if line.startswith("|---"))
    head = "\n".join([*head_lines[:table_at + 1], *(by_name[n] for n in sorted(by_name)),
                      *head_lines[table_at + 1:]])
    parts = {part.split("\n", 1)[0]: part for part in sections}
    for name, part in new_sections.items():
        title, _, body = part.partition("\n")
        how = f"run_all.py{' --quick' if quick else ''} --only {name.removesuffix('.py')} --update"
        parts[name] = (f"{title}\n\nUpdated alone by `.venv/bin/python benchmarks/{how}` on {started:%Y-%m-%d %H:%M} "
                       f"UTC, commit {commit}; load average at the end {os.getloadavg()[0]:.2f}.\n{body.rstrip()}\n")
    return "\n## ".join([head.rstrip("\n") + "\n", *(parts[n].rstrip("\n") + "\n" for n in sorted(parts))])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short arguments per benchmark (about 10 minutes)")
    ap.add_argument("--out", type=Path, default=HERE / "RESULTS.md", help="markdown file (default "
                    "benchmarks/RESULTS.md)")
    ap.add_argument("--only", nargs="+", default=None, help="run only these benchmarks (bench_x or bench_x.py)")
    ap.add_argument("--update", action="store_true",
                    help="with --only: replace only those benchmarks' rows and sections in the existing --out file "
                         "(each updated section says when and at which commit it ran), keep the rest as it is")
    ap.add_argument("--timeout-s", type=float, default=None,
                    help="per benchmark (default 300 with --quick, 1800 without)")
    a = ap.parse_args(argv)
    timeout = a.timeout_s or (300.0 if a.quick else 1800.0)
    started = dt.datetime.now(dt.UTC)
    commit = git_commit()
    outcomes = []
    for script in discover(a.only):
        print(f"== {script.name} ...", flush=True)
        o = run_one(script, a.quick, timeout)
        outcomes.append(o)
        print(o.stdout.rstrip())
        print(f"== {script.name}: {_status(o)}, {o.wall_s:.1f} s", flush=True)
        if o.returncode != 0:
            print("\n".join(o.stderr.rstrip().splitlines()[-5:]), file=sys.stderr)
        print()
    if a.update:
        if not a.only or not a.out.exists():
            raise SystemExit("run_all: --update needs --only and an existing --out file")
        text = update(a.out.read_text(encoding="utf-8"), outcomes, a.quick, started, commit)
    else:
        text = render(outcomes, a.quick, started, commit)
    a.out.write_text(text, encoding="utf-8")
    print(f"wrote {a.out}")
    return 0 if all(o.returncode == 0 for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
