"""`cangrip run`: the main job — a whole scenario, with progress, a summary, a candump log, a report and a plot."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
from pathlib import Path

from cangrip.hil_sim.scenario import SchemaError, builtin_scenarios, load_scenario

HELP = "run a scenario (default: the built-in one): summary, DIR/run.log, DIR/report.json, DIR/run.png"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="default",
                        help=f"a scenario YAML file or a built-in name ({', '.join(builtin_scenarios())})")
    parser.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--duration", type=float, metavar="S", help="override the scenario's duration, s")
    parser.add_argument("--realtime", action="store_true", help="pace ticks by the wall clock")
    parser.add_argument("--processes", action="store_true",
                        help="one OS process per node (needs --bus socketcan:IFACE or remote:...)")
    parser.add_argument("--bus", default="virtual", metavar="SPEC",
                        help="virtual (in-process), socketcan:vcan0, remote:ws://127.0.0.1:PORT")
    parser.add_argument("--deadline", type=float, default=0.5, metavar="S",
                        help="lockstep: longest wall-clock wait for a tick's frames before they count as "
                             "missing, s (default 0.5; raise it on a slow or emulated machine)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--no-plot", action="store_true", help="skip run.png")


def main(args: argparse.Namespace) -> int:
    from cangrip.hil_sim.launcher import run_inprocess, write_outputs
    from cangrip.hil_sim.report import format_summary

    try:
        scenario = load_scenario(args.scenario)
    except SchemaError as exc:
        print(f"cangrip run: {exc}", file=sys.stderr)
        return 2
    changes: dict[str, object] = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.duration is not None:
        changes["duration_s"] = args.duration
    if args.realtime:
        changes["mode"] = "realtime"
    if changes:
        try:
            scenario = dataclasses.replace(scenario, **changes)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            print(f"cangrip run: {exc}", file=sys.stderr)
            return 2
    from cangrip.host.scenario_map import host_setup

    if scenario.bus.layout == "split":  # the plant node has an io_bus; the MCU node and launchers not yet
        print(f"cangrip run: {args.scenario}: bus.layout split is not supported by cangrip run yet "
              "(the plant node takes --io-bus; the MCUs take one bus)", file=sys.stderr)
        return 2

    try:  # everything the scenario names (trajectory file, grasp within reach) before anything runs
        host_setup(scenario)
    except (ValueError, OSError) as exc:
        print(f"cangrip run: {args.scenario}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    progress = not args.no_progress and sys.stderr.isatty()
    if args.processes:
        from cangrip.hil_sim.multiproc import run_processes

        summaries, wall = run_processes(scenario, args.scenario, out, bus_spec=args.bus, progress=progress,
                                        deadline_s=args.deadline)
        mode = f"processes on {args.bus}"
    else:
        if args.bus != "virtual" and not args.bus.startswith("virtual"):
            print("cangrip run: a bus other than virtual needs --processes", file=sys.stderr)
            return 2
        summaries, wall = asyncio.run(run_inprocess(scenario, out, progress=progress, deadline_s=args.deadline))
        mode = "in-process virtual bus"
    report = write_outputs(scenario, out, summaries, wall, mode=mode, plot=not args.no_plot)
    print(format_summary(report))
    print(f"\nwrote {out / 'run.log'}, {out / 'report.json'}" + ("" if args.no_plot else f", {out / 'run.png'}"))
    failed = {n: s["error"] for n, s in summaries.items() if isinstance(s, dict) and s.get("error")}
    if "error" in summaries:
        failed["launcher"] = summaries["error"]
    for name, why in failed.items():
        print(f"cangrip run: {name}: {why}", file=sys.stderr)
    return 1 if failed else 0
