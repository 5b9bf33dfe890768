"""Fixtures of the fault matrix and the end-of-suite table of all rows.

Every row test calls ``row_record(...)`` once with its figures before it asserts; at the end of the
session the table of rows is printed (``pytest_terminal_summary``) and written as JSON to the pytest
cache (key ``cangrip/reliability``) and to ``$TMPDIR/cangrip-reliability.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest
from rel_helpers import JSON_PATH, ROWS, format_table, run, scenario

from cangrip import dbc
from cangrip.hil_sim.reliability import SystemRun


@pytest.fixture(scope="session")
def proto() -> dbc.Protocol:
    return dbc.load_protocol()


@pytest.fixture(scope="session")
def baseline() -> SystemRun:
    """The nominal run (no fault at all) the flood, stall and false-alarm rows compare with."""
    return run(scenario("baseline"), seed=100)


@pytest.fixture
def row_record(request: pytest.FixtureRequest) -> Callable[..., dict[str, Any]]:
    """``row_record(row, seed, injected=, detected=, wrongly_accepted=, uncaught=, worst_safe_s=, **figures)``."""

    def record(row: str, seed: int, *, injected: int, detected: int, wrongly_accepted: int, uncaught: int,
               worst_safe_s: float | None = None, **figures: Any) -> dict[str, Any]:
        rec = {"row": row, "seed": seed, "injected": injected, "detected": detected,
               "wrongly_accepted": wrongly_accepted, "uncaught": uncaught, "worst_safe_s": worst_safe_s,
               "figures": figures, "test": request.node.nodeid}
        ROWS.append(rec)
        print(json.dumps(rec, default=str))
        return rec

    return record


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    if not ROWS:
        return
    tr = terminalreporter
    tr.section("cangrip fault matrix")
    for line in format_table(ROWS):
        tr.write_line(line)
    text = json.dumps(ROWS, indent=1, default=str)
    JSON_PATH.write_text(text + "\n")
    cache = getattr(config, "cache", None)
    if cache is not None:
        cache.set("cangrip/reliability", json.loads(text))
    tr.write_line(f"(also in {JSON_PATH} and the pytest cache key cangrip/reliability)")
