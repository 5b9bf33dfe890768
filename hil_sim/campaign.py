"""`cangrip campaign`: seeded whole-system runs (joint seizures, bus faults) in parallel: a table, a heat map.

Each case is one lockstep run of a short scenario (``run_system`` of hil_sim.reliability: every node in
one event loop of a worker process). The grid: every single-joint seizure of every finger at ``grid``
points of the trajectory, plus the bus-fault rows (host commands dropped, bit-flipped, duplicated,
delayed by 16 frames, of a wrong length) at several rates. Per case the table says what became of the
object: ``carried`` (followed the plan to the end), ``replanned`` (carried on a scaled plan), ``held``,
``set down`` (the host released it) or ``dropped`` (the plant lost every contact), from the host's
decisions and the plant's ``dropped`` flag, and the worst tip error of the blocked finger against its
goal (TipReport: the target or, when blocked, the nearest reachable point), m.

Cases run in a ``concurrent.futures.ProcessPoolExecutor`` (spawned workers) or, with ``--dask``, on Dask
distributed (a ``LocalCluster`` on 127.0.0.1, or ``--scheduler tcp://127.0.0.1:PORT``). Outputs:
DIR/campaign.csv, DIR/campaign.json, DIR/campaign.png; the table is printed.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import dataclasses
import json
import math
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HELP = "a parallel grid of seizures and bus faults: outcome per case, DIR/campaign.csv and campaign.png"

#: outcome labels, from best to worst (the heat map's marks, in this order)
OUTCOMES = ("carried", "replanned", "held", "set down", "dropped", "error")
#: bus-fault rows of the grid: name -> FaultBus rule factory (host's command frames to every finger)
BUS_KINDS = ("drop", "bitflip", "duplicate", "delay16", "length")
DEFAULT_RATES = (0.02, 0.1)

SCENARIO = """\
name: campaign
description: campaign case
duration_s: {duration}
seed: {seed}
trajectory: {{kind: line, delta: [0.012, 0.006, 0.0], start_s: 0.2, end_s: {end}}}
"""
#: added to SCENARIO for the gravity variant (--gravity): a vertical plane and the rig's boot fixture
GRAVITY = """gravity: true
object: {fixture: operational}
"""


@dataclass(frozen=True)
class Case:
    """One run of the grid: a seizure (finger, joint 1..3, at_s) or a bus fault (kind, rate per frame)."""

    name: str
    kind: str  # "seize" or one of BUS_KINDS
    finger: int = 0
    joint: int = 0
    at_s: float = 0.0
    rate: float = 0.0
    duration_s: float = 2.0
    seed: int = 1
    gravity: bool = False  # a vertical plane (gravity -y), the object clamped until the fingers are operational


def seizure_times(grid: int, duration_s: float, tick_s: float | None = None) -> list[float]:
    """``grid`` seizure times spread over the motion (0.2 s .. duration - 0.1 s), s, rounded to a tick of
    ``tick_s`` (None: the DBC's ControlPeriodMs, the cases' control period)."""
    if grid < 1:
        raise ValueError(f"campaign: --grid must be >= 1, got {grid}")
    from cangrip import dbc  # imported where used, as the cases' modules are: the CLI starts without them

    tick = dbc.load_protocol().control_period_s if tick_s is None else tick_s
    t0, t1 = 0.2, duration_s - 0.1
    return [round((t0 + (t1 - t0) * (i + 0.5) / grid) / tick) * tick for i in range(grid)]


def default_grid(grid: int = 2, *, duration_s: float = 2.0, fingers: int = 3,
                 rates: Sequence[float] = DEFAULT_RATES, seed: int = 1, gravity: bool = False) -> list[Case]:
    """Every single-joint seizure of every finger at ``grid`` times, then every bus kind at every rate
    (with ``gravity``: each under gravity, names prefixed "g ")."""
    g = "g " if gravity else ""
    cases = [Case(f"{g}seize F{f} J{j} @{t:.3f}s", "seize", f, j, t, duration_s=duration_s, seed=seed,
                  gravity=gravity)
             for f in range(1, fingers + 1) for j in (1, 2, 3) for t in seizure_times(grid, duration_s)]
    cases += [Case(f"{g}{k} {r:g}", k, rate=r, duration_s=duration_s, seed=seed, gravity=gravity)
              for k in BUS_KINDS for r in rates]
    return cases


def _bus_rules(case: Case, proto: Any) -> dict[str, list[Any]]:
    from cangrip.dbc.faultbus import BitFlip, Delay, Drop, Duplicate, WrongLength
    from cangrip.hil_sim.reliability import host_command_ids

    ids = host_command_ids(proto, [1, 2, 3], ("TipTarget", "ForceSetpoint"))
    p = case.rate
    rule = {"drop": lambda: Drop(p=p, ids=ids), "bitflip": lambda: BitFlip(p=p, ids=ids),
            "duplicate": lambda: Duplicate(p=p, ids=ids), "delay16": lambda: Delay(p=p, frames=16, ids=ids),
            "length": lambda: WrongLength(p=p, ids=ids)}[case.kind]()
    return {"host": [rule]}


def run_case(case: Case) -> dict[str, Any]:
    """Run one case in this process; returns its table row (never raises: an error is the outcome)."""
    t0 = time.perf_counter()
    try:
        return _run_case(case) | {"wall_s": round(time.perf_counter() - t0, 2)}
    except Exception as exc:
        return {"case": case.name, "kind": case.kind, "finger": case.finger, "joint": case.joint,
                "at_s": case.at_s, "rate": case.rate, "outcome": "error", "decisions": "",
                "blocked_reported": "", "tip_err_max_m": math.nan, "pose_err_end_m": math.nan,
                "dropped": False, "error": f"{type(exc).__name__}: {exc}",
                "wall_s": round(time.perf_counter() - t0, 2)}


def _run_case(case: Case) -> dict[str, Any]:
    from cangrip import dbc
    from cangrip.hil_sim.report import build_report
    from cangrip.hil_sim.scenario import Scenario, ScheduledFault
    from cangrip.hil_sim.yamlschema import load_text

    proto = dbc.load_protocol()
    text = SCENARIO.format(duration=case.duration_s, seed=case.seed, end=round(case.duration_s - 0.1, 3))
    sc = load_text(Scenario, text + (GRAVITY if case.gravity else ""), f"<campaign {case.name}>")
    if case.kind == "seize":
        sc = dataclasses.replace(sc, faults=[ScheduledFault(at_s=case.at_s, kind="seize", finger=case.finger,
                                                            joint=case.joint)])
        summaries, wall, log, errors = _run_seizure(sc, proto)
    else:
        summaries, wall, log, errors = _run_on_fault_buses(sc, _bus_rules(case, proto), case.seed, proto)
    report = build_report(sc, log, wall_s=wall, summaries=summaries)
    host = summaries.get("host") or {}
    plant = summaries.get("plant") or {}
    dropped = bool(plant.get("dropped", False)) or bool(report["object"].get("dropped"))
    actions = [d["action"] for d in host.get("decisions", [])]
    mode = host.get("mode", "follow")
    if dropped:
        outcome = "dropped"
    elif mode in ("release", "released") or "release" in actions:
        outcome = "set down"
    elif mode == "hold" or (actions and actions[-1] == "hold"):
        outcome = "held"
    elif "replan" in actions:
        outcome = "replanned"
    else:
        outcome = "carried"
    fingers = [case.finger] if case.kind == "seize" else list(range(1, sc.fingers.count + 1))
    worst = 0.0
    for f in fingers:
        s = log.fingers.get(f)
        if s is None:
            continue
        for t, m, g in zip(s.t_host, s.tip_meas, s.tip_goal, strict=True):
            if t >= case.at_s:
                worst = max(worst, math.hypot(m[0] - g[0], m[1] - g[1]))
    blocked = ""
    if case.kind == "seize":
        s = log.fingers.get(case.finger)
        blocked = ",".join(map(str, sorted(s.blocked_seen))) if s is not None else ""
    end_err = math.nan
    if log.pose:
        import numpy as np

        from cangrip.hil_sim.report import desired_pose

        want = desired_pose(sc, np.array([log.t_pose[-1]]))[0]
        end_err = math.hypot(log.pose[-1][0] - want[0], log.pose[-1][1] - want[1])
    return {"case": case.name, "kind": case.kind, "finger": case.finger, "joint": case.joint,
            "at_s": case.at_s, "rate": case.rate, "outcome": outcome, "decisions": " ".join(actions),
            "blocked_reported": blocked, "tip_err_max_m": worst, "pose_err_end_m": end_err,
            "dropped": dropped, "error": "; ".join(errors)[:200]}


def _run_seizure(sc: Any, proto: Any) -> tuple[dict[str, Any], float, Any, list[str]]:
    """A case without bus faults: the launcher's in-process run (``run_inprocess``, as ``cangrip run``: each
    node's acceptance filters, no FaultBus), its log's frames kept in memory. The same frames as
    ``run_system`` (every node on a FaultBus without rules, no filters) at about half the CPU.
    Returns (node summaries as JSON, wall s, the decoded log, the nodes' errors)."""
    from cangrip.hil_sim.launcher import run_inprocess
    from cangrip.hil_sim.report import log_from_frames

    frames: list[Any] = []
    with tempfile.TemporaryDirectory(prefix="cangrip-campaign-") as tmp:
        summaries, wall = asyncio.run(run_inprocess(sc, Path(tmp), progress=False, proto=proto, deadline_s=0.1,
                                                    frames=frames))
    errors = [f"{name}: {s['error']}" for name, s in summaries.items() if isinstance(s, dict) and s.get("error")]
    return summaries, wall, log_from_frames(frames, sc, proto), errors


def _run_on_fault_buses(sc: Any, faults: dict[str, list[Any]], seed: int,
                        proto: Any) -> tuple[dict[str, Any], float, Any, list[str]]:
    """A bus-fault case: ``run_system`` (every node's bus a FaultBus seeded from ``seed``, with ``faults``'
    rules per node); the tap's frames in memory (what its candump log would hold). The same returns as
    :func:`_run_seizure`."""
    from cangrip.hil_sim.reliability import run_system, summaries_json
    from cangrip.hil_sim.report import log_from_frames

    run = asyncio.run(run_system(sc, faults=faults, seed=seed, proto=proto, deadline_s=0.1))
    log = log_from_frames((m for _tick, m in run.frames), sc, proto)
    return summaries_json(run), run.wall_s, log, list(run.exceptions)


# ---------------------------------------------------------------------------------------------- running

def run_pool(cases: Sequence[Case], workers: int, *, progress: bool = True) -> list[dict[str, Any]]:
    """Run ``cases`` in a ProcessPoolExecutor of ``workers`` spawned processes; rows in case order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    rows: dict[int, dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_case, c): i for i, c in enumerate(cases)}
        for fut in _progress(as_completed(futures), len(cases), progress):
            rows[futures[fut]] = fut.result()
    return [rows[i] for i in range(len(cases))]


def run_dask(cases: Sequence[Case], workers: int, *, scheduler: str | None = None,
             progress: bool = True) -> list[dict[str, Any]]:
    """Run ``cases`` on Dask distributed: a LocalCluster on 127.0.0.1 (``workers`` processes) or ``scheduler``."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise RuntimeError("--dask needs dask[distributed] (pip install 'dask[distributed]')") from exc
    if scheduler is not None and not _loopback(scheduler):
        raise ValueError(f"--scheduler {scheduler!r}: only a loopback address (127.0.0.1 / localhost) is allowed")
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(host="127.0.0.1", n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
    try:
        with Client(scheduler if cluster is None else cluster) as client:
            futures = client.map(run_case, list(cases), pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            rows: dict[int, dict[str, Any]] = {}
            for fut in _progress(as_completed(futures), len(cases), progress):
                rows[index[fut.key]] = fut.result()
    finally:
        if cluster is not None:
            cluster.close()
    return [rows[i] for i in range(len(cases))]


def _loopback(address: str) -> bool:
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host.startswith("127.")


def _progress(it: Iterable[Any], total: int, on: bool) -> Iterable[Any]:
    if not on:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, unit="case", desc="campaign")


# ---------------------------------------------------------------------------------------------- output

COLUMNS = ("case", "kind", "finger", "joint", "at_s", "rate", "outcome", "decisions", "blocked_reported",
           "tip_err_max_m", "pose_err_end_m", "dropped", "wall_s", "error")


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the rows."""
    head = f"{'case':<26} {'outcome':<10} {'decisions':<28} {'blocked':<8} {'tip err mm':>10} {'end err mm':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['case']:<26} {r['outcome']:<10} {r['decisions'][:28]:<28} {r['blocked_reported']:<8} "
                     f"{r['tip_err_max_m'] * 1e3:>10.3f} {r['pose_err_end_m'] * 1e3:>10.3f}")
    counts = {o: sum(1 for r in rows if r["outcome"] == o) for o in OUTCOMES}
    lines.append("outcomes: " + ", ".join(f"{o} {n}" for o, n in counts.items() if n))
    return "\n".join(lines)


#: the heat map's mark per outcome (matplotlib marker), in OUTCOMES order
OUTCOME_MARKS = ("o", "^", "s", "v", "D", "x")


def plot_heatmap(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Write :func:`heatmap_figure` of ``rows`` to ``path`` (PNG)."""
    import matplotlib.pyplot as plt

    fig = heatmap_figure(rows)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def heatmap_figure(rows: Sequence[dict[str, Any]]) -> Any:
    """The campaign's figure (a matplotlib Figure, Agg): two panels, seizures (finger x joint rows, seizure
    time columns) and bus faults (kind x rate), each cell coloured by the case's worst tip error, mm (one
    colour bar for both panels, from the campaign's least to its largest error; grey: no error measured),
    its outcome a mark (:data:`OUTCOME_MARKS`, legend below) and its last decision and error as text."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from matplotlib.lines import Line2D

    errs = [r["tip_err_max_m"] * 1e3 for r in rows if math.isfinite(r["tip_err_max_m"])]
    lo, hi = (min(errs), max(errs)) if errs else (0.0, 1.0)
    norm = Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1e-3)
    cmap = plt.get_cmap("YlOrRd").with_extremes(bad="#bdbdbd")
    seize = [r for r in rows if r["kind"] == "seize"]
    bus = [r for r in rows if r["kind"] != "seize"]
    panels = [(seize, lambda r: f"F{r['finger']} J{r['joint']}", lambda r: f"{r['at_s']:.2f} s", "seizure at"),
              (bus, lambda r: r["kind"], lambda r: f"{r['rate']:g}", "rate per frame")]
    panels = [p for p in panels if p[0]]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels) + 1, 5), squeeze=False)
    fig.subplots_adjust(left=0.07, right=0.97, bottom=0.2, top=0.9, wspace=0.3)  # before the bar takes its room
    image = None
    for ax, (sel, row_of, col_of, xlabel) in zip(axes[0], panels, strict=True):
        rlabels = sorted({row_of(r) for r in sel}, key=lambda s: (len(s), s))
        clabels = sorted({col_of(r) for r in sel}, key=lambda s: float(s.split()[0]))
        grid = [[math.nan] * len(clabels) for _ in rlabels]
        for r in sel:
            i, j = rlabels.index(row_of(r)), clabels.index(col_of(r))
            err = r["tip_err_max_m"] * 1e3
            grid[i][j] = err
            dark = math.isfinite(err) and norm(err) > 0.6  # white text on the dark end of the map
            k = OUTCOMES.index(r["outcome"])
            ax.plot(j, i - 0.22, OUTCOME_MARKS[k], color="white" if dark else "black", ms=7, mfc="none",
                    mew=1.5, gid=f"outcome {r['case']}: {r['outcome']}")
            chose = r["decisions"].split()[-1] if r["decisions"] else "no decision"
            ax.text(j, i + 0.18, f"{chose}\n{err:.2f} mm" if math.isfinite(err) else chose, ha="center",
                    va="center", fontsize=7, color="white" if dark else "black")
        image = ax.imshow(grid, cmap=cmap, norm=norm, aspect="auto")
        ax.set_xticks(range(len(clabels)), clabels)
        ax.set_yticks(range(len(rlabels)), rlabels)
        ax.set_xlabel(xlabel)
    if image is not None:
        bar = fig.colorbar(image, ax=list(axes[0]), fraction=0.04, pad=0.02)
        bar.set_label("worst tip error of the blocked finger vs its goal, mm")
    handles = [Line2D([], [], ls="none", marker=m, color="black", mfc="none", mew=1.5)
               for m in OUTCOME_MARKS]
    fig.legend(handles, OUTCOMES, loc="lower center", ncol=len(OUTCOMES), fontsize=8, title="outcome",
               title_fontsize=8)
    fig.suptitle("cangrip campaign: worst tip error per case (colour; bus rows: every finger), outcome (mark), "
                 "the coordinator's last decision", fontsize=9)
    return fig


# ---------------------------------------------------------------------------------------------- CLI

def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--grid", type=int, default=2, metavar="N",
                        help="seizure times per finger and joint (default 2)")
    parser.add_argument("--workers", type=int, default=2, metavar="W", help="worker processes (default 2)")
    parser.add_argument("--out", default="campaign", metavar="DIR", help="output folder (default: campaign)")
    parser.add_argument("--duration", type=float, default=2.0, metavar="S", help="scenario length, s (default 2)")
    parser.add_argument("--rates", default=",".join(map(str, DEFAULT_RATES)), metavar="P,P",
                        help="bus-fault rates per frame (default 0.02,0.1; empty: no bus rows)")
    parser.add_argument("--limit", type=int, default=None, metavar="K", help="only the first K cases")
    parser.add_argument("--only", default=None, metavar="TEXT,TEXT",
                        help="only the cases whose name contains one of these (e.g. 'F2 J2,bitflip')")
    parser.add_argument("--seed", type=int, default=1, help="scenario and fault seed (default 1)")
    parser.add_argument("--dask", action="store_true", help="run on Dask distributed (LocalCluster on 127.0.0.1)")
    parser.add_argument("--scheduler", default=None, metavar="ADDR",
                        help="with --dask: an existing scheduler, e.g. tcp://127.0.0.1:8786")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--gravity", action="store_true",
                        help="every case in a vertical plane (gravity -y) with the rig's boot fixture")


def main(args: argparse.Namespace) -> int:
    try:
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if not (math.isfinite(args.duration) and 0.5 <= args.duration <= 60):
            raise ValueError(f"--duration must be within 0.5..60 s, got {args.duration}")
        rates = [float(x) for x in args.rates.split(",") if x.strip()]
        if any(not 0 < r <= 1 for r in rates):
            raise ValueError(f"--rates must be within (0, 1], got {args.rates!r}")
        cases = default_grid(args.grid, duration_s=args.duration, rates=rates, seed=args.seed,
                             gravity=args.gravity)
    except ValueError as exc:
        print(f"cangrip campaign: {exc}", file=sys.stderr)
        return 2
    if args.only:
        wanted = [w.strip() for w in args.only.split(",") if w.strip()]
        cases = [c for c in cases if any(w in c.name for w in wanted)]
    if args.limit is not None:
        cases = cases[: max(0, args.limit)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()
    if args.dask:
        try:
            rows = run_dask(cases, args.workers, scheduler=args.scheduler, progress=progress)
        except (RuntimeError, ValueError) as exc:
            print(f"cangrip campaign: {exc}", file=sys.stderr)
            return 2
    else:
        rows = run_pool(cases, args.workers, progress=progress)
    wall = time.perf_counter() - t0
    write_csv(rows, out / "campaign.csv")
    (out / "campaign.json").write_text(json.dumps({"wall_s": wall, "workers": args.workers,
                                                   "dask": bool(args.dask), "rows": rows}, indent=1) + "\n")
    if rows:
        plot_heatmap(rows, out / "campaign.png")
    print(format_table(rows))
    print(f"\n{len(rows)} cases in {wall:.1f} s wall on {args.workers} workers"
          f"{' (dask)' if args.dask else ''}; wrote {out / 'campaign.csv'}, {out / 'campaign.png'}")
    errors = [r for r in rows if r["outcome"] == "error"]
    for r in errors:
        print(f"cangrip campaign: {r['case']}: {r['error']}", file=sys.stderr)
    return 1 if errors else 0
