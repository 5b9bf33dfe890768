"""SIGINT and SIGTERM as one exception, so that a command stops the same way for both and says so.

SIGTERM is raised as :class:`Interrupted`, a ``KeyboardInterrupt``, so that asyncio stops its loop for it as
for SIGINT (any other exception raised by a signal handler would only end the task that happened to run).
The conventional exit statuses: 130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")

__all__ = ["Interrupted", "exit_status", "on_sigterm_raise", "run_stoppable", "signal_name"]


class Interrupted(KeyboardInterrupt):
    """SIGTERM asked the command to stop (its text is the signal's name)."""


def _raise(signum: int, _frame: object) -> None:
    raise Interrupted(signal.Signals(signum).name)


def on_sigterm_raise() -> Callable[..., Any] | int | None:
    """From now on SIGTERM raises :class:`Interrupted`; returns the handler it replaced (to restore)."""
    return signal.signal(signal.SIGTERM, _raise)


def signal_name(exc: KeyboardInterrupt) -> str:
    """The signal behind a KeyboardInterrupt: ``"SIGTERM"`` for :class:`Interrupted`, else ``"SIGINT"``."""
    return str(exc) if isinstance(exc, Interrupted) else "SIGINT"


def exit_status(name: str) -> int:
    """The conventional exit status of a command a signal stopped: 128 + the signal's number."""
    return 128 + int(signal.Signals[name])


async def _stoppable(coro: Coroutine[Any, Any, T], got: list[str]) -> T:
    task = asyncio.current_task()
    assert task is not None
    loop = asyncio.get_running_loop()

    def stop() -> None:
        got.append("SIGTERM")
        task.cancel()

    loop.add_signal_handler(signal.SIGTERM, stop)
    try:
        return await coro
    finally:
        loop.remove_signal_handler(signal.SIGTERM)


def run_stoppable(coro: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(coro)``, with SIGTERM treated as asyncio treats SIGINT: the main task is cancelled (every
    node's ``finally`` runs, at an await, never in the middle of a statement), then :class:`Interrupted`
    (SIGTERM) or ``KeyboardInterrupt`` (SIGINT) is raised here. Afterwards SIGTERM raises again."""
    got: list[str] = []
    try:
        result = asyncio.run(_stoppable(coro, got))
    except asyncio.CancelledError:
        if got:
            raise Interrupted(got[0]) from None
        raise
    else:
        if got:  # the coroutine ended on its own cancellation: still a run a signal stopped
            raise Interrupted(got[0])
        return result
    finally:
        on_sigterm_raise()  # the loop's handler is gone with it: back to raising
