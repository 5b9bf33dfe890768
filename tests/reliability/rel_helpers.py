"""Helpers of the fault-matrix tests: the short row scenario, one whole-system run, the rows' table."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from cangrip.dbc.faultbus import FaultRule
from cangrip.hil_sim.busfaults import Action
from cangrip.hil_sim.reliability import SystemRun, run_system
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import load_text

#: the ``row_record`` fixture: ``row_record(row, seed, injected=, detected=, wrongly_accepted=, uncaught=, ...)``
RowRecord = Callable[..., dict[str, Any]]

#: the records of this session's rows, in the order they ran
ROWS: list[dict[str, Any]] = []

#: the short nominal scenario every row starts from (a 10 mm line from 0.2 s to 0.1 s before the end)
SHORT = """\
name: {name}
duration_s: {duration}
seed: {seed}
trajectory: {{kind: line, delta: [0.01, 0.005, 0.0], start_s: 0.2, end_s: {end}}}
faults: {faults}
"""


def scenario(name: str, *, duration_s: float = 1.5, seed: int = 1, faults: str = "[]") -> Scenario:
    """The short row scenario (scheduled plant faults as YAML flow text)."""
    return load_text(Scenario, SHORT.format(name=name, duration=duration_s, seed=seed, faults=faults,
                                            end=round(duration_s - 0.1, 3)), f"<row {name}>")


def run(sc: Scenario, *, seed: int, faults: Mapping[str, Sequence[FaultRule]] | None = None,
        actions: Sequence[Action] = (), deadline_s: float = 0.5, **options: Any) -> SystemRun:
    """One whole-system lockstep run (prints its seed); ``options`` go to ``run_system`` (security, attacker)."""
    print(f"[{sc.name}] fault seed {seed}, scenario seed {sc.seed}")
    return asyncio.run(run_system(sc, faults=faults, seed=seed, actions=actions, deadline_s=deadline_s, **options))


def uncaught(r: SystemRun) -> int:
    """Exceptions that escaped or were caught by a node's safety net (internal errors, handler errors)."""
    n = len(r.exceptions)
    host = r.summaries.get("host")
    if host is not None:
        n += host.internal_errors
    plant = r.summaries.get("plant")
    if plant is not None:
        n += plant.rejected.get("handler_error", 0)
    return n


def format_table(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The rows as a markdown table (each row's own figures in the last column)."""
    lines = ["| row | seed | injected | detected | wrongly accepted | uncaught exc. | worst to safe s | figures |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        safe = "-" if r["worst_safe_s"] is None else f"{r['worst_safe_s']:.3f}"
        figs = ", ".join(f"{k}={_fmt(v)}" for k, v in r["figures"].items())
        lines.append(f"| {r['row']} | {r['seed']} | {r['injected']} | {r['detected']} | "
                     f"{r['wrongly_accepted']} | {r['uncaught']} | {safe} | {figs} |")
    return lines


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
