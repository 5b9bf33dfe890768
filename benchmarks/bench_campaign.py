"""`cangrip campaign`'s default grid (28 cases of 2 s) on 1 and 2 workers: the process pool and Dask.

Each row is the whole command, ``python -m cangrip campaign --out DIR --no-progress --workers W [--dask]``, in
a fresh interpreter, timed from outside: wall s (``perf_counter`` around the child) and CPU s (user + sys of
the command and every worker it waited for, ``resource.getrusage(RUSAGE_CHILDREN)``). The caches are warm
(numba's kernel, the parsed DBC: a warm-up case runs first). "speed-up" is the 1-worker wall over this
row's; on a 2-core machine shared with other work it is at most 2 and falls with the load factor printed
above the table (wall / CPU of a fixed busy loop just before: 1.0 = a core to ourselves). Dask runs a
``LocalCluster`` on 127.0.0.1 (``--dask``); a real cluster takes ``--scheduler tcp://HOST:PORT`` and nothing
else.

    .venv/bin/python benchmarks/bench_campaign.py                    # pool and Dask, 1 and 2 workers
    .venv/bin/python benchmarks/bench_campaign.py --workers 2 --no-dask
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def run(argv: list[str]) -> tuple[float, float, dict[str, object]]:
    """(wall s, CPU s, campaign.json) of ``python -m cangrip campaign ARGV`` in a fresh interpreter."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), TQDM_DISABLE="1")
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # a user's interpreter keeps .pyc files (bench_command.fresh_env)
    out = Path(argv[argv.index("--out") + 1])
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "cangrip", "campaign", *argv], env=env, cwd=ROOT,
                       capture_output=True, text=True, check=False)
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_campaign: campaign {' '.join(argv)}: exit {p.returncode}\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, json.loads((out / "campaign.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    ap.add_argument("--no-dask", action="store_true", help="only the process pool")
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from bench_system import load_factor

    counts = [int(x) for x in args.workers.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        root = Path(tmp)
        run(["--out", str(root / "warm-up"), "--no-progress", "--workers", "1", "--limit", "1"])  # caches filled
        lf = load_factor()
        print(f"`python -m cangrip campaign --no-progress --workers W` (the default grid: 28 cases of 2 s "
              f"simulated, campaign.csv, campaign.png), a fresh interpreter each, warm caches; machine load "
              f"factor {lf:.2f} before (wall / CPU of a busy loop, 1.0 = a core to itself)")
        print()
        print("| runner | workers | cases | wall s | CPU s | CPU s per case | speed-up vs 1 worker |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for runner in ("pool", *(() if args.no_dask else ("dask",))):
            one: float | None = None
            for w in counts:
                argv = ["--out", str(root / f"{runner}-{w}"), "--no-progress", "--workers", str(w)]
                wall, cpu, res = run([*argv, "--dask"] if runner == "dask" else argv)
                rows = res["rows"]
                assert isinstance(rows, list)
                one = wall if w == 1 else one
                speedup = f"{one / wall:.2f}" if one is not None else ""
                print(f"| {runner} | {w} | {len(rows)} | {wall:.1f} | {cpu:.1f} | {cpu / len(rows):.2f} | {speedup} |")


if __name__ == "__main__":
    main()
