"""cangrip's pytest plugin: the fixtures ``scenario`` and ``rig`` and the markers that choose them.

Installed with cangrip (entry point ``pytest11``: ``cangrip``), so any project that installs cangrip has::

    @pytest.mark.cangrip_scenario("hold", duration_s=2.0)      # a file (beside the test) or a built-in name
    def test_hold(rig: cangrip.Rig) -> None:
        rig.run_for(1.5)
        ...

- ``scenario``: the scenario of the test: the built-in default, or the one its ``cangrip_scenario`` marker
  names (a path relative to the test file's folder, else to the working folder, else a built-in name;
  keyword arguments replace top-level fields, e.g. ``duration_s=2.0``, ``seed=7``);
- ``rig``: a running :class:`cangrip.Rig` of that scenario, closed after the test; the
  ``cangrip_rig(...)`` marker passes keywords to it (``programs=``, ``nodes=``, ``external=``, ``out=``,
  ``deadline_s=``). It is a synchronous rig (it runs its own event loop): an ``async def`` test opens its
  own with ``async with cangrip.Rig(scenario) as rig``.

A bad scenario fails the test's setup with the one-line :class:`cangrip.ScenarioError`. The plugin
imports nothing of the simulator until a test asks for a fixture (``pytest -p no:cangrip`` disables it).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

import cangrip

if TYPE_CHECKING:
    from cangrip.hil_sim.rig import Rig
    from cangrip.hil_sim.scenario import Scenario

__all__ = ["rig", "scenario"]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "cangrip_scenario(source='default', **fields): the scenario of cangrip's `scenario` and `rig` fixtures "
        "(a file beside the test or a built-in name; keywords replace its top-level fields)")
    config.addinivalue_line(
        "markers", "cangrip_rig(**options): keywords for the cangrip.Rig of the `rig` fixture")


def _source(request: pytest.FixtureRequest, source: str | Path) -> str | Path:
    """A marker's scenario: a file beside the test, else as given (a path or a built-in name)."""
    beside = Path(request.path).parent / source
    return beside if beside.is_file() else source


@pytest.fixture
def scenario(request: pytest.FixtureRequest) -> Scenario:
    """The test's scenario: the built-in default, or what its ``cangrip_scenario`` marker names."""
    marker = request.node.get_closest_marker("cangrip_scenario")
    args = marker.args if marker is not None else ()
    fields = dict(marker.kwargs) if marker is not None else {}
    if len(args) > 1:
        pytest.fail("cangrip_scenario takes one scenario (a file or a built-in name)", pytrace=False)
    # imported here, not at the top: the plugin loads with every pytest run of every project that installs
    # cangrip, and must not make them import the simulator
    from cangrip.hil_sim.api import replace_scenario

    source = _source(request, args[0]) if args else "default"
    try:
        sc = cangrip.load_scenario(source)
        return replace_scenario(sc, source, **fields) if fields else sc
    except cangrip.ScenarioError as exc:
        why = str(exc)
    pytest.fail(f"cangrip_scenario: {why}", pytrace=False)


@pytest.fixture
def rig(scenario: Scenario, request: pytest.FixtureRequest) -> Iterator[Rig]:
    """A running :class:`cangrip.Rig` of ``scenario`` (the plant waits before tick 0), closed after the test."""
    marker = request.node.get_closest_marker("cangrip_rig")
    options = dict(marker.kwargs) if marker is not None else {}
    with cangrip.Rig(scenario, **options) as r:
        yield r
