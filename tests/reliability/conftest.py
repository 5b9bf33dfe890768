"""Fixtures of the fault matrix and the end-of-suite table of all rows.

Every row test calls ``row_record(...)`` once with its figures before it asserts; at the end of the
session the table of rows is printed (``pytest_terminal_summary``) and written as JSON to the pytest
cache of this checkout (key ``cangrip/reliability``: ``pytest --cache-show cangrip/reliability``). Under
pytest-xdist each worker hands its rows to the controller, which prints the one table.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest
from rel_helpers import ROWS, format_table, run, scenario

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


def pytest_sessionfinish(session: pytest.Session) -> None:
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # a pytest-xdist worker: its rows go to the controller
        workeroutput["cangrip_rows"] = json.dumps(ROWS, default=str)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: Any) -> None:
    """pytest-xdist's controller: collect a finished worker's rows."""
    ROWS.extend(json.loads(getattr(node, "workeroutput", {}).get("cangrip_rows", "[]")))


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    if not ROWS:
        return
    rows = sorted(ROWS, key=lambda r: str(r["test"]))  # the same order however the rows were spread
    tr = terminalreporter
    tr.section("cangrip fault matrix")
    for line in format_table(rows):
        tr.write_line(line)
    cache = getattr(config, "cache", None)
    if cache is not None:
        cache.set("cangrip/reliability", json.loads(json.dumps(rows, default=str)))
        tr.write_line("(also in the pytest cache: pytest --cache-show cangrip/reliability)")
