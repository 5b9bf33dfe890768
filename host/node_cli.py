"""`cangrip host`: run the host coordinator node on a bus until SIGTERM/SIGINT (or the scenario's end).

Prints ``READY`` (flushed) once it listens on its bus, then, at the end, one line of JSON: the node's
summary (host ticks, frames sent and received, rejections by reason, missing statuses, node events,
decisions with tick, time, action and reason). Exit 0 after a run (also when stopped by a signal), 2 for
a bad argument or scenario, 1 when the bus cannot be opened.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from cangrip.dbc.codec import load_profile
from cangrip.hil_sim.cli_bus import add_bus_argument, open_cli_bus
from cangrip.hil_sim.scenario import SchemaError, load_scenario

if TYPE_CHECKING:  # the node (scipy, quadprog) is imported only when the command runs
    from cangrip.host.node import HostNode, HostSummary

HELP = "the host coordinator node: arms the fingers, streams tip targets and forces, decides on faults"


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cangrip host``."""
    add_bus_argument(parser)
    parser.add_argument("--scenario", default=None, help="scenario YAML file or built-in name (default: default)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                        help="override the scenario's mode (realtime: decisions off the loop, in an executor)")
    parser.add_argument("--exit-at-end", action="store_true",
                        help="stop by itself once a SYNC past the scenario's duration arrives")
    parser.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="python logging level on stderr (default WARNING; INFO shows every decision)")


def _error(text: str) -> None:
    print(f"cangrip host: {text}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    """Run ``cangrip host``; see the module docstring for the exit statuses."""
    from cangrip.hil_sim.jsonout import to_jsonable
    from cangrip.host.node import HostNode

    logging.basicConfig(level=getattr(logging, args.log_level), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        scenario = load_scenario(args.scenario)
    except (SchemaError, ValueError, OSError) as exc:
        _error(f"scenario: {exc}")
        return 2
    base_dir = Path(args.scenario).parent if args.scenario and Path(args.scenario).exists() else None
    bus = open_cli_bus("cangrip host", "--bus", args.bus)
    if isinstance(bus, int):
        return bus
    try:
        try:
            node = HostNode(bus, scenario, clock_mode=args.mode, base_dir=base_dir,
                            proto=load_profile(scenario.bus.protocol))
        except ValueError as exc:
            _error(str(exc))
            return 2
        summary = asyncio.run(_run(node, scenario.duration_s if args.exit_at_end else None))
    finally:
        with contextlib.suppress(Exception):
            bus.shutdown()
    print(json.dumps(to_jsonable(dataclasses.asdict(summary)), separators=(",", ":")), flush=True)
    return 0


async def _run(node: HostNode, end_s: float | None) -> HostSummary:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, node.stop)
    task = asyncio.create_task(node.run())
    await node.ready.wait()
    print("READY", flush=True)
    if end_s is not None:
        while not task.done():
            await asyncio.sleep(0.05)
            if node.core.t_s > end_s + node.core.host_period_s:
                node.stop()
    return await task

