"""`cangrip console`: a host console on the bus — live decoded status, moves, node commands, faults, logs, waits.

Three layers, as every node of the project:

- the parser (pure): ``parse_line(text, lineno, n_fingers) -> Command | None``; a bad line raises
  ``ConsoleError`` with one line naming the line, the command and the argument;
- ``ConsoleCore`` (pure, no I/O, no asyncio): decodes every frame it is given through the DBC (what each finger
  and the plant last said), holds the console's own encoders (one E2E counter per frame id), the targets it
  streams and the commands it has queued, and builds the batch of each host tick (``batch(tick)``);
- ``Console`` (the asyncio shell): handed its bus; a reader task feeds the core and sends each host tick's
  batch; a runner executes script lines or interactive input (readline: tab completion and history).

Time: when a plant is on the bus its SYNC is the clock (``t = tick / control_rate_hz``, simulated s) and
``wait`` counts SYNC ticks, resolved at host ticks (every 20 ms simulated); without SYNC (no plant, or none for
``sync_timeout_s``) ``wait`` is wall time. With ``--host`` the console acts as the host: after its batch of
each host tick it sends ``HostTick(k)`` (docs/runtime.md), so a plant in lockstep waits for it, and the runner's
commands between two waits all go into one host tick's batch (a script is deterministic in lockstep: the
simulation only advances while the runner waits). Use ``--host`` with a rig without a host node
(``hil_sim.bench_rig``, or ``--rig``); without ``--host`` the console only monitors, logs and injects faults
beside a running host node (its ``move`` / ``force`` / ``object`` / ``traj`` are refused: they would fight the
host's stream and its E2E counters).

Units on the command line: lengths in millimetres unless suffixed ``m`` (``12.5``, ``12.5mm``, ``0.0125m``),
angles in rad unless suffixed ``deg``, forces in N, times in s. In code everything is SI.
"""

from cangrip.hil_sim.console.cli import configure, main
from cangrip.hil_sim.console.core import ConsoleCore, FingerView
from cangrip.hil_sim.console.parse import (
    HELP,
    SPECS,
    Command,
    ConsoleError,
    fault_kinds,
    help_text,
    node_states,
    param_ids,
    parse_line,
)
from cangrip.hil_sim.console.shell import Console

__all__ = [
    "HELP",
    "SPECS",
    "Command",
    "Console",
    "ConsoleCore",
    "ConsoleError",
    "FingerView",
    "configure",
    "fault_kinds",
    "help_text",
    "main",
    "node_states",
    "param_ids",
    "parse_line",
]
