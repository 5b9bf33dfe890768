"""``cangrip console``: the command line of the console (its options, the rig it may start, the exit status).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
from pathlib import Path

import can

from cangrip.hil_sim.cli_bus import BUS_HELP, add_bus_argument, configured_cli_bus
from cangrip.hil_sim.console.clock import RigClock
from cangrip.hil_sim.console.parse import MAX_SCRIPT_BYTES
from cangrip.hil_sim.console.shell import Console
from cangrip.hil_sim.rig import Gate
from cangrip.hil_sim.wiring import PLANT
from cangrip.hil_sim.yamlschema import read_bounded


def configure(parser: argparse.ArgumentParser) -> None:
    add_bus_argument(parser, help=f"{BUS_HELP}; without --bus and without a python-can configuration: --rig "
                     "is needed")
    parser.add_argument("--script", metavar="FILE", help="run the commands of FILE ('-': standard input); "
                        "default: interactive on a terminal, else standard input")
    parser.add_argument("--host", action="store_true", help="act as the host: stream set-points, send HostTick "
                        "(for a rig without a host node)")
    parser.add_argument("--keys", metavar="FILE",
                        help="with --rig: authenticate commands (docs/security.md) with this JSON key file's keys "
                             "(overrides the scenario's security.keys)")
    parser.add_argument("--rig", action="store_true", help="start a bench rig (plant + MCUs, no host) in this "
                        "process on a fresh virtual channel; implies --host; in lockstep the console owns its "
                        "clock (paused until step/run/wait)")
    parser.add_argument("--scenario", default="default", metavar="FILE|NAME",
                        help="fingers, rate and grasp geometry (and the rig's plant), default: default")
    parser.add_argument("--strict", action="store_true", help="stop a script at its first bad line")
    parser.add_argument("--sync-timeout", type=float, default=1.0, metavar="S",
                        help="no SYNC for this long (wall s) = no plant: waits in wall time (default 1)")


async def _amain(args: argparse.Namespace) -> int:
    from cangrip.dbc.transport import make_bus
    from cangrip.hil_sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if scenario.bus.protocol != "classic":  # its encoders and its rig are classic (gripper.dbc) only so far
        print(f"cangrip console: {args.scenario}: bus.protocol {scenario.bus.protocol}: the console runs on the "
              "classic profile only so far", file=sys.stderr)
        return 2
    lines: list[str] | None = None
    source = ""
    if args.script is not None or not sys.stdin.isatty():
        source = "<stdin>" if args.script in (None, "-") else args.script
        try:
            if source == "<stdin>":
                got = sys.stdin.buffer.read(MAX_SCRIPT_BYTES + 1)
                raw: bytes | None = None if len(got) > MAX_SCRIPT_BYTES else got
            else:
                raw = read_bounded(Path(args.script), MAX_SCRIPT_BYTES)
            if raw is None:
                raise ValueError(f"larger than the {MAX_SCRIPT_BYTES} bytes a script may have")
            lines = raw.decode("utf-8").splitlines()
        except (OSError, ValueError) as exc:  # UnicodeDecodeError is a ValueError
            print(f"cangrip console: cannot read {source}: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
            return 1
    rig = None
    clock: RigClock | None = None
    buses: list[can.BusABC] = []
    try:
        if args.keys is not None:
            from cangrip.hil_sim.scenario import SecurityConfig

            scenario = dataclasses.replace(scenario, security=SecurityConfig(str(Path(args.keys).resolve())))
        if scenario.security.keys and not args.rig:
            print("cangrip console: --keys / security.keys: authenticated commands need --rig (the console signs "
                  "with the freshness epoch its own rig provisioned)", file=sys.stderr)
            return 2
        if args.rig:
            from cangrip.hil_sim.bench_rig import BenchRig, virtual_factory

            name, factory = virtual_factory()
            if scenario.mode == "lockstep":  # the console owns its clock: the plant waits at its gate
                gate = Gate()
                rig = BenchRig(factory, scenario, gate=gate)
                clock = RigClock(gate, rig.scenario.control_rate_hz,
                                 round(rig.scenario.duration_s * rig.scenario.control_rate_hz))
            else:
                rig = BenchRig(factory, scenario)
            buses += rig.buses
            bus = make_bus(f"virtual:{name}")
        else:
            bus = make_bus(args.bus)
        buses.append(bus)
        async with Console(bus, scenario=scenario, host=args.host or args.rig, strict=args.strict,
                           sync_timeout_s=args.sync_timeout, clock=clock,
                           security=None if rig is None else rig.security) as console:
            if rig is not None:
                await rig.start()
            if clock is not None and rig is not None:
                clock.attach(rig.wiring.tasks[PLANT])
                await clock.parked()  # before tick 0's SYNC
            if lines is None:
                return await console.interactive()
            return await console.run_lines(lines, source)
    finally:
        if clock is not None:
            clock.close()  # the plant ends at its gate
        if rig is not None:
            await rig.stop()
        for b in buses:
            b.shutdown()


def main(args: argparse.Namespace) -> int:
    """`cangrip console`: exit 0, 1 when a script line failed, 2 for a bad argument."""
    from cangrip.hil_sim.scenario import SchemaError

    if not args.rig and not args.bus:
        spec = configured_cli_bus("cangrip console", "--bus SPEC is required (or --rig, or a python-can configuration)")
        if isinstance(spec, int):
            return spec
        args.bus = spec
    try:
        return asyncio.run(_amain(args))
    except SchemaError as exc:
        print(f"cangrip console: {exc}", file=sys.stderr)
        return 2
    except (ValueError, can.CanError, OSError) as exc:
        print(f"cangrip console: {exc}", file=sys.stderr)
        return 2
