"""The whole `cangrip run` command, cold and warm, and where its time goes.

**Command.** ``python -m cangrip run default --out DIR --no-progress`` (report and run.png included) in a
fresh interpreter, timed from outside: wall s (``perf_counter`` around the child) and CPU s (the child's
user + sys, ``resource.getrusage(RUSAGE_CHILDREN)``). *Cold* is the first run after install: the caches
the command fills point to new empty folders through environment variables: ``NUMBA_CACHE_DIR`` (the
plant kernel's machine code), ``CANGRIP_CACHE_DIR`` (the parsed DBC) and ``MPLCONFIGDIR`` (matplotlib's
font list), and cangrip is imported from a copy of its folders with no ``.pyc`` files, as an editable
install leaves it (``fresh_tree``); the other installed packages' ``.pyc`` files exist, as pip writes
them. *Warm* is the same command again on the filled caches. The row is the run with the least CPU of
``--repeat`` (a loaded machine).

**Phases.** One more cold and one warm command, run in a child from its first ``cangrip`` import under a
sampling thread (:class:`Sampler`, about 1 ms: the main thread's stack and the process CPU since the last
sample; no tracing hook, so the run keeps its speed): every sample goes to the first phase found in its
stack (numba compiling or loading its cache, importing the kernel module and numba, parsing the DBC,
waiting for the process that draws run.png (``hil_sim.run_cli.PlotProcess``: it imports matplotlib while
the loop runs; its own CPU is in the command's CPU row, not in this table), decoding the frames for the
report, other imports, the loop), scaled to that child's CPU. The interpreter's own start (before the first
import) is the difference to the unprofiled command's CPU.

The loop for 1-8 fingers, the bare python-can + cantools peer and the campaign are in
``benchmarks/bench_system.py``, which also runs this command (``command_times``) in the same run.

    .venv/bin/python benchmarks/bench_command.py                     # 3 cold + 3 warm commands, phases
    .venv/bin/python benchmarks/bench_command.py --repeat 1 --no-phases
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
COMMAND = ["-m", "cangrip", "run", "default", "--no-progress"]

#: (phase, test on a stack frame's (function, file)): a sample counts for the first phase any frame matches
PHASES: list[tuple[str, str, str]] = [  # (phase, function, file suffix; "" = any file)
    ("numba: compile / load cache", "_compile_for_args", "numba/core/dispatcher.py"),
    ("import kernel + numba", "<module>", "plant/_kernel.py"),
    ("DBC: parse or load cache", "_load", "dbc/codec.py"),
    ("import matplotlib (plot)", "<module>", "hil_sim/plot.py"),
    ("plot: draw + save run.png", "plot_run", "hil_sim/plot.py"),
    ("plot: wait for the drawing process", "wait", "hil_sim/run_cli.py"),
    ("report: decode the frames", "log_from_frames", "hil_sim/report.py"),
    ("report: decode the frames", "read_run_log", "hil_sim/report.py"),
    ("other imports", "_find_and_load", ""),
    ("loop (asyncio.run)", "run", "asyncio/runners.py"),
]
PHASE_NAMES = [*dict.fromkeys(p[0] for p in PHASES), "other: CLI, scenario, output folder, report"]


#: the folders of the installed package ``cangrip`` (cangrip/ holds symlinks to the others)
PACKAGE_DIRS = ("cangrip", "dbc", "firmware_py", "host", "hil_sim")


def fresh_tree(root: Path) -> Path:
    """A copy of the package's source folders under ``root`` without any ``__pycache__``: what an editable
    install (``pip install -e .``, the README's) leaves before its first run; pip compiles the ``.pyc`` files
    of the packages it installs from wheels, not the project's own. Built extensions are copied."""
    import shutil

    dst = root / "src"
    for name in PACKAGE_DIRS:
        shutil.copytree(ROOT / name, dst / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def fresh_env(root: Path) -> dict[str, str]:
    """The environment of a cold command: every cache it fills in a new empty folder under ``root``, and the
    package imported from a copy with no ``.pyc`` files (:func:`fresh_tree`)."""
    for name in ("numba", "cangrip", "mpl"):
        (root / name).mkdir(parents=True, exist_ok=True)
    src = fresh_tree(root)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(root / "numba"), CANGRIP_CACHE_DIR=str(root / "cangrip"),
               MPLCONFIGDIR=str(root / "mpl"), PYTHONPATH=str(src) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               TQDM_DISABLE="1")
    # a user's interpreter writes .pyc files (the cold run) and reads them (the warm one); a benchmark started
    # from a shell with PYTHONDONTWRITEBYTECODE would compile every module from source in both
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def run_command(argv: list[str], env: dict[str, str]) -> tuple[float, float, str]:
    """(wall s, CPU s, stdout) of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    # run in the folder of the package copy: ``-m`` puts the working folder first on sys.path
    cwd = env["PYTHONPATH"].split(os.pathsep)[0]
    p = subprocess.run([sys.executable, *argv], env=env, cwd=cwd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"bench_command: {' '.join(argv)}: exit {p.returncode}\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p.stdout


def command_times(root: Path, repeat: int) -> dict[str, tuple[float, float]]:
    """{"cold": (wall, CPU), "warm": (wall, CPU)}: the least-CPU run of ``repeat`` each."""
    cold, warm = [], []
    for k in range(repeat):
        env = fresh_env(root / f"caches-{k}")
        out = ["--out", str(root / f"cmd-{k}")]
        cold.append(run_command([*COMMAND, *out], env)[:2])
        warm.append(run_command([*COMMAND, *out], env)[:2])
    return {"cold": min(cold, key=lambda r: r[1]), "warm": min(warm, key=lambda r: r[1])}


class Sampler:
    """A low-overhead sampling profiler of one thread: every ``interval_s`` a daemon thread takes that
    thread's stack (``sys._current_frames``) and charges it the process CPU time used since the last
    sample. No per-call hook (pyinstrument's and cProfile's tracing slows a call-heavy loop ~2x): the
    sampler only waits for the GIL, which the running thread hands over every switch interval (set to
    ``interval_s`` while sampling)."""

    def __init__(self, interval_s: float = 0.001) -> None:
        self.interval_s = interval_s
        self.samples: list[tuple[list[tuple[str, str]], float]] = []
        self._target = threading.get_ident()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        last = time.process_time()
        while not self._stop.wait(self.interval_s):
            frame = sys._current_frames().get(self._target)
            now = time.process_time()
            stack = []
            while frame is not None:
                stack.append((frame.f_code.co_name, frame.f_code.co_filename))
                frame = frame.f_back
            self.samples.append((stack, now - last))
            last = now

    def __enter__(self) -> Sampler:
        # the GIL changes hands every switch interval at most; at the default 5 ms the sampler seldom gets it
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(self.interval_s)
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()
        sys.setswitchinterval(self._switch)


def profile_child(argv: list[str]) -> None:
    """In the child: run ``cangrip`` with ``argv`` under :class:`Sampler`, print {phase: CPU s} and totals."""
    c0, w0 = time.process_time(), time.perf_counter()
    with Sampler() as sampler, open(os.devnull, "w") as devnull:
        from cangrip.hil_sim import cli

        stdout, sys.stdout = sys.stdout, devnull
        try:
            rc = cli.main(argv)
        finally:
            sys.stdout = stdout
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    shares: dict[str, float] = defaultdict(float)
    for stack, dt in sampler.samples:
        name = next((ph for ph, fn, suffix in PHASES
                     if any(f == fn and p.endswith(suffix) for f, p in stack)), PHASE_NAMES[-1])
        shares[name] += dt
    total = sum(shares.values()) or 1.0
    print(json.dumps({"rc": rc, "cpu": cpu, "wall": wall, "samples": len(sampler.samples),
                      "phases": {k: v / total * cpu for k, v in shares.items()}}))


def phases(root: Path) -> dict[str, dict[str, float]]:
    """The profiled cold and warm command: {"cold": {phase: CPU s, "total": ...}, "warm": ...}."""
    env = fresh_env(root / "caches-prof")
    out: dict[str, dict[str, float]] = {}
    for kind in ("cold", "warm"):
        argv = [str(Path(__file__).resolve()), "--profile-child", *COMMAND[2:], "--out", str(root / "prof")]
        _, _, stdout = run_command(argv, env)
        res = json.loads(stdout.strip().splitlines()[-1])
        out[kind] = dict(res["phases"], total=res["cpu"], wall=res["wall"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="cold + warm commands; the rows show the least CPU")
    ap.add_argument("--no-phases", action="store_true", help="skip the profiled cold and warm command")
    if sys.argv[1:2] == ["--profile-child"]:  # the profiled child of ``phases``: the rest is cangrip's argv
        profile_child(sys.argv[2:])
        return
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from bench_system import load_factor

    with tempfile.TemporaryDirectory(prefix="bench-command-") as tmp:
        root = Path(tmp)
        lf = load_factor()
        times = command_times(root, max(args.repeat, 1))
        print(f"`python -m cangrip run default --no-progress` (6 s simulated, report.json and run.png), a fresh "
              f"interpreter each; least CPU of {max(args.repeat, 1)}; machine load factor {lf:.2f} before "
              "(wall / CPU of a busy loop, 1.0 = a core to itself)")
        print()
        print("| command | wall s | CPU s |")
        print("|---|---:|---:|")
        for kind in ("cold", "warm"):
            wall, cpu = times[kind]
            what = ("cold (no .pyc of cangrip, empty numba, DBC and matplotlib caches)" if kind == "cold"
                    else "warm (caches filled)")
            print(f"| {what} | {wall:.2f} | {cpu:.2f} |")
        if not args.no_phases:
            ph = phases(root)
            print()
            print("where the CPU goes (one more cold and warm command, sampled about every 1 ms), CPU s")
            print()
            print("| phase | cold | warm |")
            print("|---|---:|---:|")
            for name in PHASE_NAMES:
                print(f"| {name} | {ph['cold'].get(name, 0.0):.3f} | {ph['warm'].get(name, 0.0):.3f} |")
            print(f"| **total CPU** from the first import | {ph['cold']['total']:.3f} | {ph['warm']['total']:.3f} |")
            print(f"| wall from the first import | {ph['cold']['wall']:.3f} | {ph['warm']['wall']:.3f} |")


if __name__ == "__main__":
    main()
