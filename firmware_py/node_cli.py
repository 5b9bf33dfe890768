"""`cangrip mcu --finger N --bus SPEC`: one finger MCU node as its own process (READY, then a JSON summary)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys

from cangrip.dbc.codec import load_profile
from cangrip.firmware_py.estimator import KalmanBackend
from cangrip.firmware_py.node import McuNode, NodeConfig
from cangrip.hil_sim.cli_bus import add_bus_argument, open_cli_bus

HELP = "run one finger MCU node on a bus until SIGTERM/SIGINT (prints READY, then a JSON summary)"


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `cangrip mcu`."""
    parser.add_argument("--finger", type=int, required=True, help="finger number 1..8")
    add_bus_argument(parser)
    parser.add_argument("--protocol", choices=("classic", "fd"), default="classic",
                        help="bus profile: classic (gripper.dbc) or fd (gripper_fd.dbc); default classic")
    parser.add_argument("--io-bus", default=None, metavar="SPEC",
                        help="split layout: the plant I/O bus (SYNC, Encoders, ActuatorTorque); --bus is then "
                             "the control bus")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="control rate of the plant's SYNC, Hz, pinned: a host configuring another is "
                             "refused (default: the DBC's ControlPeriodMs until the host's ConfigWrite "
                             "control_period sets the scenario's)")
    parser.add_argument("--backend", choices=("filterpy", "scalar"), default="scalar",
                        help="Kalman filter implementation (default scalar; filterpy is the reference)")
    parser.add_argument("--log-level", default="WARNING", help="logging level on stderr (default WARNING)")


async def _serve(node: McuNode) -> dict[str, object]:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, node.stop)
    task = asyncio.create_task(node.run())
    ready = asyncio.create_task(node.ready.wait())
    await asyncio.wait({task, ready}, return_when=asyncio.FIRST_COMPLETED)
    if node.ready.is_set():
        print("READY", flush=True)
    ready.cancel()
    summary = await task
    return summary.to_dict()


def main(args: argparse.Namespace) -> int:
    """Run the node; 0 at the end, 2 on a bad argument or bus spec, 1 when the bus cannot be opened."""
    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    if args.rate is not None and not args.rate > 0:
        print(f"cangrip mcu: --rate must be > 0 Hz, got {args.rate}", file=sys.stderr)
        return 2
    backend = KalmanBackend.SCALAR if args.backend == "scalar" else KalmanBackend.FILTERPY
    cfg = NodeConfig(control_period_s=None if args.rate is None else 1.0 / args.rate, backend=backend)
    bus = open_cli_bus("cangrip mcu", "--bus", args.bus)
    if isinstance(bus, int):
        return bus
    io_bus = None
    try:
        if args.io_bus is not None:
            opened = open_cli_bus("cangrip mcu", "--io-bus", args.io_bus)
            if isinstance(opened, int):
                return opened
            io_bus = opened
        try:
            node = McuNode(bus, args.finger, config=cfg, proto=load_profile(args.protocol), io_bus=io_bus)
        except ValueError as exc:
            print(f"cangrip mcu: {exc}", file=sys.stderr)
            return 2
        if io_bus is not None:
            bus.set_filters(node.can_filters)
            io_bus.set_filters(node.io_can_filters)
        summary = asyncio.run(_serve(node))
    finally:
        bus.shutdown()
        if io_bus is not None:
            io_bus.shutdown()
    print(json.dumps(summary, sort_keys=True), flush=True)
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="cangrip mcu", description=HELP)
    configure(_parser)
    sys.exit(main(_parser.parse_args()))
