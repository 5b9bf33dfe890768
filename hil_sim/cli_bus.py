"""The bus opener of the node programs' command lines (``cangrip mcu|host|plant``): one exit-status rule."""

from __future__ import annotations

import sys

import can

from cangrip.dbc.transport import make_bus

__all__ = ["open_cli_bus"]


def open_cli_bus(prog: str, flag: str, spec: str) -> can.BusABC | int:
    """:func:`make_bus` for a command-line node: the bus, or the exit status after one line on stderr
    naming the program and the flag (2: a bad spec, 1: the bus cannot be opened)."""
    try:
        return make_bus(spec)
    except ValueError as exc:
        print(f"{prog}: {flag}: {exc}", file=sys.stderr)
        return 2
    except can.CanError as exc:
        print(f"{prog}: {flag} {spec}: cannot open: {exc}", file=sys.stderr)
        return 1
