"""Scenario files: what a run simulates (fingers, object, trajectory, faults, bus), loaded from YAML.

Every field has a default, so an empty mapping ``{}`` is the built-in default scenario. A malformed file
raises :class:`hil_sim.yamlschema.SchemaError` with ``FILE:LINE: FIELD: reason`` before anything runs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from cangrip import dbc
from cangrip.firmware_py.kinematics.finger import FINGER
from cangrip.hil_sim.yamlschema import SchemaError, load_file, load_text

__all__ = [
    "MAX_RATE_HZ",
    "MIN_RATE_HZ",
    "BusConfig",
    "BusFault",
    "FingerSetup",
    "ObjectSetup",
    "Scenario",
    "ScheduledFault",
    "SchemaError",
    "Trajectory",
    "builtin_scenarios",
    "load_scenario",
    "rate_problem",
]


#: the control rates a scenario may ask for, Hz: from 100 Hz (the default gains' fastest closed-loop pole,
#: 40 1/s, needs |pole|·dt <= 0.5: 80 Hz, and the 20 ms host period at least two ticks) to 5000 Hz
#: (docs/runtime.md: the CAN load is the scenario's to judge, `cangrip busload --rate`)
MIN_RATE_HZ = 100.0
MAX_RATE_HZ = 5000.0


def rate_problem(rate_hz: float) -> str:
    """Empty when ``rate_hz`` is a control rate every node runs at, else the one-line reason: within
    [MIN_RATE_HZ, MAX_RATE_HZ] and a whole number of ticks per host period (the DBC's HostTick cycle)."""
    host_s = dbc.load_protocol().info("HostTick").cycle_time_s or 0.0
    per_host = rate_hz * host_s
    rule = (f"the control rate must be within [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz and a multiple of "
            f"{1.0 / host_s:g} Hz (the host period {host_s * 1e3:g} ms in whole ticks)")
    if not (MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ) or abs(per_host - round(per_host)) > 1e-6:
        return f"control_rate_hz: {rate_hz:g} Hz: {rule}"
    return ""


@dataclass(frozen=True)
class FingerSetup:
    """The fingers: how many, their links, stops and where their bases stand around the object."""

    count: int = field(default=3, metadata={"min": 1, "max": 8})
    #: length of each of the three equal links, m
    link_length_m: float = field(default=FINGER.link_m, metadata={"min": 0.005, "max": 0.5})
    #: distance of each finger base from the object's initial centre, m
    base_radius_m: float = field(default=0.085, metadata={"min": 0.0, "max": 1.0})
    #: joint stops [lo, hi] per joint, rad (null for no stop)
    limits_rad: tuple[tuple[float | None, float | None], ...] = (
        (-2.6, 2.6),
        (-2.6, 2.6),
        (-2.6, 2.6),
    )

    def __post_init__(self) -> None:
        if len(self.limits_rad) != 3:
            raise ValueError(f"limits_rad needs 3 [lo, hi] pairs, got {len(self.limits_rad)}")
        for j, (lo, hi) in enumerate(self.limits_rad, 1):
            if lo is not None and hi is not None and lo > hi:
                raise ValueError(f"limits_rad joint {j}: lo {lo} > hi {hi}")


@dataclass(frozen=True)
class ObjectSetup:
    """The grasped object."""

    shape: Literal["disc", "box"] = "disc"
    #: disc radius, m (shape disc)
    radius_m: float = field(default=0.025, metadata={"min": 0.001, "max": 1.0})
    #: box side lengths, m (shape box)
    size_m: tuple[float, float] = (0.05, 0.05)
    mass_kg: float = field(default=0.1, metadata={"min": 1e-4, "max": 100.0})
    friction: float = field(default=0.8, metadata={"min": 0.0, "max": 5.0})
    #: the rig's boot fixture, which holds the object still at its initial pose (as a test bench's
    #: clamp would) while the fingers boot: "none" (no fixture), "operational" (released ``fixture_s``
    #: after every finger's Status reports OPERATIONAL), "time" (released at ``fixture_s``)
    fixture: Literal["none", "operational", "time"] = "none"
    #: "operational": extra hold after the last finger is operational, s; "time": the release time, s
    fixture_s: float = field(default=0.0, metadata={"min": 0.0, "max": 3600.0})


@dataclass(frozen=True)
class Trajectory:
    """The desired object motion r(t) = (x, y, θ) relative to its initial pose."""

    kind: Literal["line", "circle", "via", "file", "hold"] = "line"
    #: line: displacement (dx m, dy m, dθ rad) reached at the end
    delta: tuple[float, float, float] = (0.015, 0.01, 0.0)
    #: circle: radius m and number of turns
    radius_m: float = field(default=0.01, metadata={"min": 0.0, "max": 1.0})
    turns: float = field(default=1.0, metadata={"min": 0.0, "max": 100.0})
    #: via: way-points (t s, dx m, dy m, dθ rad), minimum-jerk between them
    via: list[tuple[float, float, float, float]] = field(default_factory=list)
    #: file: path of a CSV file with columns t,x,y,theta (relative to the scenario file)
    path: str = ""
    #: time the motion starts and ends, s (end 0 = the scenario's duration)
    start_s: float = field(default=0.5, metadata={"min": 0.0})
    end_s: float = field(default=0.0, metadata={"min": 0.0})


@dataclass(frozen=True)
class ScheduledFault:
    """One plant fault taking effect at ``at_s``."""

    at_s: float = field(metadata={"min": 0.0})
    kind: Literal[
        "seize",
        "release",
        "transducer_stuck",
        "transducer_false_alarm",
        "transducer_late",
        "encoder_noise",
        "encoder_spike",
        "encoder_nan",
        "torque_limit",
        "clear",
    ]
    finger: int = field(metadata={"min": 1, "max": 8})
    joint: int = field(default=1, metadata={"min": 1, "max": 3})
    #: kind-specific parameter (noise σ rad, delay s, torque limit N·m, ...)
    param: float = 0.0
    #: how long it lasts, s (0 = until released/cleared)
    duration_s: float = field(default=0.0, metadata={"min": 0.0})


@dataclass(frozen=True)
class BusFault:
    """One fault of the bus itself, applied by the fault-injecting bus wrapper."""

    kind: Literal["drop", "burst", "duplicate", "delay", "bitflip", "length", "foreign", "flood", "busoff",
                  "crash"]
    #: probability per frame (drop, duplicate, delay, bitflip, length, foreign)
    rate: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    #: the node it concerns: "host", "plant" or "finger1".."finger8"; "" = every frame
    node: str = ""
    at_s: float = field(default=0.0, metadata={"min": 0.0})
    duration_s: float = field(default=0.0, metadata={"min": 0.0})
    #: burst length / delay in frames / bits to flip / flood size
    count: int = field(default=1, metadata={"min": 0, "max": 1_000_000})


@dataclass(frozen=True)
class BusConfig:
    """Which bus(es) the nodes share."""

    #: "single": one bus for everything; "split": a control bus (host <-> MCUs) and a plant I/O bus
    layout: Literal["single", "split"] = "single"
    #: "classic": CAN 2.0 frames of gripper.dbc; "fd": the CAN FD profile gripper_fd.dbc (bundled frames up
    #: to 64 bytes, bit-rate switching)
    protocol: Literal["classic", "fd"] = "classic"
    #: bit rate, bit/s (the bus load is computed against it; CAN FD: the nominal, arbitration bit rate)
    bitrate: int = field(default=1_000_000, metadata={"min": 10_000, "max": 8_000_000})
    #: CAN FD: data-phase bit rate, bit/s (at least the nominal bit rate; unused on classic)
    data_bitrate: int = field(default=5_000_000, metadata={"min": 10_000, "max": 8_000_000})

    def __post_init__(self) -> None:
        if self.protocol == "fd" and self.data_bitrate < self.bitrate:
            raise ValueError(f"bus.data_bitrate {self.data_bitrate} is below bus.bitrate {self.bitrate}: the FD data "
                             "phase is at least as fast as the arbitration")
        if self.protocol == "fd" and self.layout == "split":
            raise ValueError("bus: protocol fd with layout split is not supported (FD carries 8 fingers on one bus)")


@dataclass(frozen=True)
class SecurityConfig:
    """Authenticated commands (AUTOSAR SecOC style, docs/security.md): off unless a key file is named."""

    #: key file (JSON: one AES-128 key per finger, 32 hex digits, ``{"finger1": "...", ...}``), relative to the
    #: scenario file; "" = off (E2E only). Never put the keys themselves in a scenario or the repository
    keys: str = ""


@dataclass(frozen=True)
class Scenario:
    """A whole run."""

    name: str = "default"
    description: str = ""
    duration_s: float = field(default=6.0, metadata={"min": 0.01, "max": 3600.0})
    seed: int = field(default=1, metadata={"min": 0, "max": 2**32 - 1})
    #: the plant's SYNC rate, Hz (default: the DBC's ControlPeriodMs); every node runs at it. A multiple of
    #: the host rate (the DBC's HostTick, 50 Hz): the host period and the heartbeat are whole ticks
    control_rate_hz: float = field(default=1.0 / dbc.load_protocol().control_period_s,
                                   metadata={"min": MIN_RATE_HZ, "max": MAX_RATE_HZ})
    mode: Literal["lockstep", "realtime"] = "lockstep"
    gravity: bool = False
    #: each finger identifies its own dynamics at boot: the host sends NodeCommand calibrate once the finger
    #: is operational, the MCU runs a 12 s excitation within its stops and writes the estimates (masses,
    #: inertias, friction) into its model (docs/explanation/algorithm.md). The fingers move freely meanwhile:
    #: the object should be clear of them or held by the fixture, and the trajectory start after it
    calibrate: bool = False
    fingers: FingerSetup = field(default_factory=FingerSetup)
    object: ObjectSetup = field(default_factory=ObjectSetup)
    trajectory: Trajectory = field(default_factory=Trajectory)
    faults: list[ScheduledFault] = field(default_factory=list)
    bus_faults: list[BusFault] = field(default_factory=list)
    bus: BusConfig = field(default_factory=BusConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)

    def __post_init__(self) -> None:
        reason = rate_problem(self.control_rate_hz)
        if reason:
            raise ValueError(reason)
        if self.bus.layout == "split" and self.bus_faults:
            raise ValueError("bus_faults: a bus.layout split scenario takes none (the fault-injecting run has one bus)")
        nodes = ["host", "plant", *(f"finger{i}" for i in range(1, self.fingers.count + 1))]
        for i, b in enumerate(self.bus_faults):
            if b.node and b.node not in nodes:
                raise ValueError(f"bus_faults[{i}].node {b.node!r} is not one of {', '.join(nodes)}")
            if b.kind in ("busoff", "crash", "flood") and not b.node:
                raise ValueError(f"bus_faults[{i}] ({b.kind}) needs a node")
        for i, f in enumerate(self.faults):
            if f.finger > self.fingers.count:
                raise ValueError(f"faults[{i}].finger {f.finger} > fingers.count {self.fingers.count}")
            if f.at_s > self.duration_s:
                raise ValueError(f"faults[{i}].at_s {f.at_s} is after the end ({self.duration_s} s)")


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Load a scenario file; None or a built-in name ("default", ...) gives a shipped scenario."""
    if path is None:
        path = "default"
    shipped = builtin_scenarios()
    if str(path) in shipped and not Path(path).exists():
        text = resources.files("cangrip.hil_sim.scenarios").joinpath(f"{path}.yaml").read_text("utf-8")
        return load_text(Scenario, text, f"<builtin {path}>")
    sc = load_file(Scenario, path)
    traj = sc.trajectory
    if traj.kind == "file" and traj.path and not Path(traj.path).is_absolute():
        # a trajectory file is named relative to the scenario file, wherever the run starts from
        resolved = str((Path(path).parent / traj.path).resolve())
        sc = dataclasses.replace(sc, trajectory=dataclasses.replace(traj, path=resolved))
    keys = sc.security.keys
    if keys and not Path(keys).is_absolute():  # a key file too, relative to the scenario file
        sc = dataclasses.replace(sc, security=SecurityConfig(str((Path(path).parent / keys).resolve())))
    return sc


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in hil_sim/scenarios/."""
    folder = resources.files("cangrip.hil_sim.scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def write_scenario(scenario: Scenario, path: Path) -> Path:
    """Write the effective scenario (overrides applied) as YAML that :func:`load_scenario` reads back: for
    the node processes, and beside a run's log (what ran, its seed included)."""

    def plain(obj: Any) -> Any:
        if isinstance(obj, tuple | list):
            return [plain(v) for v in obj]
        if isinstance(obj, dict):
            return {k: plain(v) for k, v in obj.items()}
        return obj

    path.write_text(yaml.safe_dump(plain(dataclasses.asdict(scenario)), sort_keys=False))
    return path
