"""The ``--bus`` of every command line (``cangrip mcu|host|plant|console|replay|run``, the bench rig): one
argument, one parser (:func:`cangrip.dbc.transport.parse_bus_spec`), one exit-status rule."""

from __future__ import annotations

import argparse
import sys

import can

from cangrip.dbc.transport import configured_spec, make_bus

__all__ = ["BUS_HELP", "add_bus_argument", "configured_cli_bus", "open_cli_bus"]

#: the help of ``--bus`` (docs/buses.md has the whole grammar)
BUS_HELP = ("INTERFACE[:CHANNEL][,KEY=VALUE...]: virtual[:CH] (in-process), remote:ws://127.0.0.1:PORT, or any "
            "python-can interface, e.g. socketcan:vcan0, pcan:PCAN_USBBUS1,bitrate=500000, kvaser:0, "
            "slcan:/dev/ttyACM0,bitrate=1000000 (docs/buses.md); default: python-can's configuration "
            "(CAN_INTERFACE, ~/.canrc), else virtual:cangrip")


def add_bus_argument(parser: argparse.ArgumentParser, flag: str = "--bus", *, help: str = BUS_HELP) -> None:
    """Add ``--bus SPEC`` (default None: python-can's configuration, else ``virtual:cangrip``)."""
    parser.add_argument(flag, default=None, metavar="SPEC", help=help)


def open_cli_bus(prog: str, flag: str, spec: str | None) -> can.BusABC | int:
    """:func:`make_bus` for a command-line node: the bus, or the exit status after one line on stderr
    naming the program and the flag (2: a bad spec, 1: the bus cannot be opened). ``spec`` None: python-can's
    configuration, else ``virtual:cangrip``."""
    try:
        return make_bus(spec)
    except ValueError as exc:
        print(f"{prog}: {flag}: {exc}", file=sys.stderr)
        return 2
    except can.CanError as exc:
        shown = f"{flag} {spec}" if spec is not None else f"{flag} (python-can's configuration)"
        print(f"{prog}: {shown}: cannot open: {exc}", file=sys.stderr)
        return 1


def configured_cli_bus(prog: str, missing: str) -> str | int:
    """python-can's configured bus as a spec, for a command whose ``--bus`` was left out and that has no bus
    of its own to fall back on; or the exit status 2 after one line on stderr naming the program: the
    configuration's error, or ``missing`` when it names no bus."""
    try:
        spec = configured_spec()
    except ValueError as exc:
        problem = f"--bus: {exc}"
    else:
        if spec is not None:
            return spec
        problem = missing
    print(f"{prog}: {problem}", file=sys.stderr)
    return 2
