"""Shared pytest fixtures: unique virtual channels and a leak check for buses and threads.

Hypothesis runs derandomized (a fixed seed per test) so that a failure re-runs as it failed, on any
machine; ``--hypothesis-profile explore`` searches with fresh random examples instead.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator

import pytest
from can.interfaces.virtual import channels as _virtual_channels
from hypothesis import settings

settings.register_profile("cangrip", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile("cangrip")

_channel_ids = itertools.count()


@pytest.fixture
def vchannel(request: pytest.FixtureRequest) -> str:
    """A python-can virtual channel name no other test uses (``make_bus(f"virtual:{vchannel}")``)."""
    return f"t{next(_channel_ids)}-{request.node.name}"[:120].replace(" ", "_")


@pytest.fixture
def no_leaks() -> Iterator[None]:
    """Fail the test if it leaves a virtual channel (the project's or python-can's) or a thread open.

    Opt in with ``@pytest.mark.usefixtures("no_leaks")`` or ``pytestmark``. Threads get 2 s to end.
    """
    # imported here, not at the top: conftest must not import the package, or a mutant of cangrip.dbc
    # (tools/mutate.py) breaks conftest itself and pytest exits 4, which the tool cannot count as a kill
    from cangrip.dbc.virtual import open_channels

    threads_before = set(threading.enumerate())
    channels_before = set(_virtual_channels)
    ours_before = open_channels()
    yield
    deadline = time.monotonic() + 2.0
    while True:
        extra = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        if not extra or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    leaked_channels = (set(_virtual_channels) - channels_before) | (open_channels() - ours_before)
    names = sorted(map(str, leaked_channels))
    assert not leaked_channels, f"test left python-can virtual channel(s) open: {names}"
    assert not extra, f"test left thread(s) running: {[t.name for t in extra]}"
