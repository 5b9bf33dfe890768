"""cangrip: hardware-in-the-loop simulation of a fault-tolerant multi-finger gripper's firmware over CAN.

The stable Python API is the names of ``__all__`` (docs/api.md)::

    import cangrip

    scenario = cangrip.load_scenario("my.yaml")     # a bad file raises cangrip.ScenarioError (one line)
    report = cangrip.run(scenario, out="out")       # the whole run: out/run.log, report.json, series.csv
    with cangrip.Rig(scenario) as rig:              # the nodes in lockstep, driven in simulated time
        rig.run_for(0.5)
        rig.send("FaultInject", Finger=2, Joint=1, Kind="seize")
        rig.expect("Status_F2", Faults="JOINT_BLOCKED", within_s=0.1)
    assert rig.report.actions == ["continue"]

They are loaded on first use, so ``import cangrip`` stays cheap. The design card's folders are installed
as sub-packages of this one namespace: ``cangrip.dbc`` (the wire protocol), ``cangrip.firmware_py`` (one
finger MCU), ``cangrip.host`` (the coordinator) and ``cangrip.hil_sim`` (the plant, the scenario schema,
the wiring and the tools); their other names may change between versions. Nothing else is installed
top-level.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cangrip.firmware_py.node import McuProgram
    from cangrip.hil_sim.api import ScenarioError, load_scenario, run
    from cangrip.hil_sim.report import (
        BusReport,
        Decision,
        FaultDetected,
        FaultInjected,
        FingerReport,
        ObjectReport,
        Report,
        SeriesInfo,
        read_series,
        report_schema,
    )
    from cangrip.hil_sim.rig import Frame, McuProgramFactory, Rig, RigError
    from cangrip.hil_sim.scenario import Scenario
    from cangrip.hil_sim.wiring import Node

#: public name -> the module that defines it (imported on first use)
_LAZY = {
    "load_scenario": "cangrip.hil_sim.api",
    "run": "cangrip.hil_sim.api",
    "ScenarioError": "cangrip.hil_sim.api",
    "Scenario": "cangrip.hil_sim.scenario",
    "Rig": "cangrip.hil_sim.rig",
    "RigError": "cangrip.hil_sim.rig",
    "Frame": "cangrip.hil_sim.rig",
    "McuProgramFactory": "cangrip.hil_sim.rig",
    "McuProgram": "cangrip.firmware_py.node",
    "Node": "cangrip.hil_sim.wiring",
    "Report": "cangrip.hil_sim.report",
    "FingerReport": "cangrip.hil_sim.report",
    "ObjectReport": "cangrip.hil_sim.report",
    "BusReport": "cangrip.hil_sim.report",
    "FaultInjected": "cangrip.hil_sim.report",
    "FaultDetected": "cangrip.hil_sim.report",
    "Decision": "cangrip.hil_sim.report",
    "SeriesInfo": "cangrip.hil_sim.report",
    "read_series": "cangrip.hil_sim.report",
    "report_schema": "cangrip.hil_sim.report",
}

__all__ = [
    "BusReport",
    "Decision",
    "FaultDetected",
    "FaultInjected",
    "FingerReport",
    "Frame",
    "McuProgram",
    "McuProgramFactory",
    "Node",
    "ObjectReport",
    "Report",
    "Rig",
    "RigError",
    "Scenario",
    "ScenarioError",
    "SeriesInfo",
    "__version__",
    "load_scenario",
    "read_series",
    "report_schema",
    "run",
]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cangrip")
    except PackageNotFoundError:  # running from a checkout that was never installed
        return "0+unknown"


def __getattr__(name: str) -> Any:
    """The public names, each imported on first use (PEP 562)."""
    if name == "__version__":
        value: Any = _version()
    elif name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'cangrip' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
