"""`cangrip plant`: run the plant emulator node on a bus until the scenario ends or SIGTERM/SIGINT.

Prints ``READY`` (flushed) once its bus is open and it is about to send SYNC(0), then, at the end, one
line of JSON: the node's summary (ticks, frames, rejections by reason, missing frames per finger,
events, faults applied with their tick). ``--truth FILE`` writes the per-host-tick ground truth (object
pose, joint angles, tips, contact forces) as JSON lines for the run report. Exit 0 after a run (also
when stopped by a signal), 2 for a bad argument or scenario, 1 when a bus cannot be opened.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import signal
import sys

from cangrip.dbc.codec import load_profile
from cangrip.hil_sim.cli_bus import BUS_HELP, add_bus_argument, open_cli_bus
from cangrip.hil_sim.plant_node import PlantNode, PlantSummary
from cangrip.hil_sim.scenario import SchemaError, load_scenario

HELP = "the plant emulator node: SYNC time master, sensor frames, integrates on ActuatorTorque"


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip plant``."""
    add_bus_argument(parser, help=f"the control bus; also the plant I/O unless --io-bus. {BUS_HELP}")
    add_bus_argument(parser, "--io-bus", help="bus spec of a separate plant I/O bus (SYNC, Encoders, TipForce, "
                     "ActuatorTorque); default: none, the I/O is on --bus")
    parser.add_argument("--scenario", default=None, help="scenario YAML file or built-in name (default: default)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                        help="override the scenario's mode")
    parser.add_argument("--deadline", type=float, default=0.5,
                        help="lockstep: longest wall-clock wait for a tick's frames, s (default 0.5)")
    parser.add_argument("--duration", type=float, default=None, help="override the scenario's duration, s")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    parser.add_argument("--no-host", action="store_true",
                        help="lockstep: do not wait for HostTick (a run with MCUs but no host)")
    parser.add_argument("--truth", default=None, help="write the per-host-tick truth here (JSON lines)")


def _error(text: str) -> None:
    print(f"cangrip plant: {text}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip plant``; see the module docstring for the exit statuses."""
    try:
        scenario = load_scenario(args.scenario)
        changes: dict[str, object] = {}
        if args.duration is not None:
            changes["duration_s"] = args.duration
        if args.seed is not None:
            changes["seed"] = args.seed
        if changes:
            scenario = dataclasses.replace(scenario, **changes)  # type: ignore[arg-type]
    except (SchemaError, ValueError, OSError) as exc:
        _error(f"scenario: {exc}")
        return 2
    bus = open_cli_bus("cangrip plant", "--bus", args.bus)
    if isinstance(bus, int):
        return bus
    io_bus = None
    try:
        if args.io_bus is not None:
            opened = open_cli_bus("cangrip plant", "--io-bus", args.io_bus)
            if isinstance(opened, int):
                return opened
            io_bus = opened
        try:
            node = PlantNode(bus, scenario, io_bus=io_bus, mode=args.mode or scenario.mode,
                             proto=load_profile(scenario.bus.protocol),
                             deadline_s=args.deadline, expect_host=not args.no_host)
        except ValueError as exc:
            _error(str(exc))
            return 2
        summary = asyncio.run(_run(node))
    finally:
        for b in (bus, io_bus):
            if b is not None:
                with contextlib.suppress(Exception):
                    b.shutdown()
    if args.truth:
        try:
            with open(args.truth, "w", encoding="utf-8") as fh:
                for rec in summary.truth:
                    fh.write(json.dumps(dataclasses.asdict(rec)) + "\n")
        except OSError as exc:
            _error(f"--truth {args.truth}: {exc.strerror or exc}")
    print(json.dumps(summary.to_json(), separators=(",", ":")), flush=True)
    return 0


async def _run(node: PlantNode) -> PlantSummary:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, node.stop)
    print("READY", flush=True)
    return await node.run()
