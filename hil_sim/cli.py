"""The `cangrip` command line: one entry point, one subcommand per tool, each imported only when used.

Every subcommand lives in its own module, which exposes

- ``HELP``: one line for ``cangrip --help``;
- ``configure(parser: argparse.ArgumentParser) -> None``: adds its arguments;
- ``main(args: argparse.Namespace) -> int``: runs it and returns the exit status.

Importing only the chosen module keeps ``cangrip decode`` from paying for scipy and matplotlib.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import os
import signal
import sys
from collections.abc import Sequence

from cangrip.hil_sim.interrupts import exit_status, on_sigterm_raise, signal_name

#: subcommand -> module that implements it (see the module docstring for the protocol)
COMMANDS: dict[str, str] = {
    "run": "cangrip.hil_sim.run_cli",
    "ik": "cangrip.firmware_py.ik_cli",
    "workspace": "cangrip.firmware_py.workspace_cli",
    "decode": "cangrip.hil_sim.decode",
    "busload": "cangrip.hil_sim.busload",
    "plant": "cangrip.hil_sim.plant_cli",
    "mcu": "cangrip.firmware_py.node_cli",
    "host": "cangrip.host.node_cli",
    "console": "cangrip.hil_sim.console",
    "replay": "cangrip.hil_sim.replay",
    "diff": "cangrip.hil_sim.diff",
    "campaign": "cangrip.hil_sim.campaign",
}


def _usage() -> str:
    lines = ["usage: cangrip <command> [options]", "", "commands:"]
    for name, modname in COMMANDS.items():
        try:
            helptext = getattr(importlib.import_module(modname), "HELP", "")
        except ImportError as exc:  # a command whose module is missing must not hide the others
            helptext = f"(unavailable: {exc})"
        lines.append(f"  {name:<10} {helptext}")
    lines += ["", "`cangrip <command> --help` for the options of one command."]
    return "\n".join(lines)


def die_with_parent(parent_pid: int) -> None:
    """Linux: this process gets SIGTERM when the process that started it dies, whatever killed it (even
    SIGKILL), so no node outlives its launcher; if the parent is already gone, exit now."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _drop_stdout() -> None:
    """Point standard output at /dev/null, so that Python's flush at exit does not fail on the closed pipe
    again ('Exception ignored ... BrokenPipeError')."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``cangrip <command> ...``; returns the process exit status. A node started by a launcher
    (``CANGRIP_DIE_WITH`` = the launcher's pid) dies with it."""
    if os.environ.get("CANGRIP_DIE_WITH", "").isdigit():
        die_with_parent(int(os.environ.pop("CANGRIP_DIE_WITH")))
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help", "help"}:
        print(_usage(), file=sys.stdout if args else sys.stderr)  # no command at all is a usage error
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"cangrip: unknown command {name!r} (known: {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    previous = on_sigterm_raise()  # a command stopped by SIGINT or SIGTERM says so, whenever it came
    try:
        module = importlib.import_module(COMMANDS[name])
        parser = argparse.ArgumentParser(prog=f"cangrip {name}", description=getattr(module, "HELP", None))
        module.configure(parser)
        ns = parser.parse_args(rest)
        return int(module.main(ns) or 0)
    except BrokenPipeError:  # `cangrip decode x.log | head`: the reader has what it wanted; stop quietly, as cat does
        _drop_stdout()
        return exit_status("SIGPIPE")
    except KeyboardInterrupt as exc:
        why = signal_name(exc)
        print(f"cangrip {name}: interrupted by {why}", file=sys.stderr)
        return exit_status(why)
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
