"""Scenario -> plant: the PlantConfig, the initial grasp in the host's geometry, the fault schedule, frame maps.

Pure (no I/O, no asyncio). Units SI: m, rad, N, N*m, s. The system uses ONE grasp geometry, the host's
(:mod:`host.grasp` via :mod:`host.scenario_map`): the plant's finger bases, object and initial joint
angles are built from the same :class:`host.grasp.Grasp` the host coordinator plans with. Conventions:

- a host base's paper heading ``h`` (its +y axis measured from world +y towards +x, clockwise) is the
  plant's counter-clockwise frame angle ``-h`` (``host.grasp.base_matrix(h) == plant rotation(-h)``);
- scenario fingers and joints count from 1 (as on the wire), the plant's from 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

import cangrip.hil_sim.geometry as geo
from cangrip.hil_sim.plant import (
    ContactParams,
    FaultEvent,
    FaultKind,
    FingerBase,
    GraspStart,
    LinkParams,
    ObjectParams,
    Plant,
    PlantConfig,
    PlantEvent,
)
from cangrip.hil_sim.plant.dynamics import FingerModel
from cangrip.hil_sim.plant.grasp import holding_torques
from cangrip.hil_sim.scenario import Scenario, ScheduledFault

Array = NDArray[np.float64]

GRAVITY_MPS2 = geo.GRAVITY_MPS2
DEFAULT_SQUEEZE_N = 1.0
"""Initial normal force of each fingertip on the object, N (a small squeeze: the tip touches its
contact pressed ``squeeze / k_n`` = 50 um into the surface)."""
FOREVER_S = 1.0e9
"""Duration given to a plant fault that lasts until it is released or cleared, s."""

#: plant fault kinds that end a fault (sent as PlantEvent ``fault_cleared``)
CLEARING_KINDS = frozenset({FaultKind.RELEASE, FaultKind.CLEAR, FaultKind.TRANSDUCER_OK})


class PlantMapError(ValueError):
    """A scenario or a FaultInject frame cannot be mapped onto the plant (the message says what)."""


# ------------------------------------------------------------------------------------------- geometry
def host_grasp(scenario: Scenario) -> geo.Grasp:
    """The grasp the host coordinator plans with (``cangrip.hil_sim.geometry.grasp_from_scenario``)."""
    return geo.grasp_from_scenario(scenario)


def plant_bases(grasp: geo.Grasp) -> tuple[FingerBase, ...]:
    """The host grasp's finger bases as the plant's (``cangrip.hil_sim.geometry.base_poses_ccw``: world
    position, m, and the CCW frame angle = -paper heading, rad)."""
    return tuple(FingerBase.ccw(x, y, a) for x, y, a in geo.base_poses_ccw(grasp))


def plant_config(scenario: Scenario, grasp: geo.Grasp | None = None) -> PlantConfig:
    """The PlantConfig of a scenario: bases from the host grasp, link length, object, friction, rate,
    gravity; every other number is the plant's default (docs/plant.md)."""
    grasp = host_grasp(scenario) if grasp is None else grasp
    obj = scenario.object
    if obj.shape == "disc":
        oparams = ObjectParams("circle", (obj.radius_m,), obj.mass_kg)
    else:
        oparams = ObjectParams("box", (obj.size_m[0] / 2.0, obj.size_m[1] / 2.0), obj.mass_kg)
    return PlantConfig(
        bases=plant_bases(grasp),
        links=LinkParams(link_length_m=scenario.fingers.link_length_m),
        contact=ContactParams(friction_coefficient=obj.friction),
        obj=oparams,
        dt_s=1.0 / scenario.control_rate_hz,
        gravity_mps2=GRAVITY_MPS2 if scenario.gravity else None,
    )


Stops = Sequence[tuple[float, float]]


def initial_grasp(grasp: geo.Grasp, config: PlantConfig, stops: Stops,
                  squeeze_N: float = DEFAULT_SQUEEZE_N) -> GraspStart:
    """The plant's initial state for the host's grasp: each tip on its contact (object at rest at the
    origin pose) pressed ``squeeze_N / k_n`` along the inward normal, in the host's initial
    configuration for that point (``cangrip.hil_sim.geometry.initial_configuration``: the joint angles furthest
    inside ``stops`` and from a tangent last link, rad), and the holding torques ``g(q) + J^T F`` with
    F = ``squeeze_N`` along the inward normal (finger frame), N*m."""
    if not (math.isfinite(squeeze_N) and squeeze_N >= 0.0):
        raise PlantMapError(f"initial_grasp squeeze_N: expected a finite number >= 0, got {squeeze_N!r}")
    pose0 = (0.0, 0.0, 0.0)
    depth = squeeze_N / config.contact.normal_stiffness_Npm
    link = config.links.link_length_m
    model = FingerModel.from_params(config.links)
    targets = grasp.tip_targets(pose0)  # contact points, base frames
    n_in = grasp.vectors_to_local(grasp.normals_world(pose0))  # inward normals, base frames
    qs, taus = [], []
    for i in range(grasp.n_fingers):
        try:
            q = np.array(geo.initial_configuration(targets[i] + depth * n_in[i], link, stops,
                                                   approach_rad=math.atan2(n_in[i][0], n_in[i][1])))
        except geo.ScenarioMapError as exc:
            raise PlantMapError(f"finger {i + 1}: {exc}") from exc
        g_f = (np.zeros(2) if config.gravity_mps2 is None
               else geo.base_matrix(grasp.bases[i].heading_rad).T @ np.asarray(config.gravity_mps2))
        taus.append(holding_torques(q, squeeze_N * n_in[i], g_f, model))
        qs.append(q)
    return GraspStart(config.bases, np.array(qs), np.array(taus), grasp.contact_points_world(pose0),
                 -grasp.normals_world(pose0), squeeze_N)


def build_plant(scenario: Scenario, *, seed: int | None = None, squeeze_N: float = DEFAULT_SQUEEZE_N,
                schedule: bool = True) -> tuple[Plant, GraspStart, geo.Grasp]:
    """The plant of a scenario holding its object (seed: the scenario's unless given); with
    ``schedule`` the scenario's faults are queued. Returns (plant, plant grasp, host grasp)."""
    hgrasp = host_grasp(scenario)
    cfg = plant_config(scenario, hgrasp)
    pgrasp = initial_grasp(hgrasp, cfg, geo.stops_from_scenario(scenario), squeeze_N)
    plant = Plant(cfg, seed=scenario.seed if seed is None else seed, grasp=pgrasp)
    if schedule:
        plant.schedule(fault_schedule(scenario))
    return plant, pgrasp, hgrasp


# ------------------------------------------------------------------------------------------- faults
def _kind(name: str, where: str) -> FaultKind:
    try:
        return FaultKind(name)
    except ValueError:
        raise PlantMapError(f"{where}: unknown fault kind {name!r}") from None


def fault_event(kind: FaultKind, tick: int, finger0: int, joint0: int, param: float,
                duration_s: float = 0.0) -> FaultEvent:
    """One plant FaultEvent from a kind and its single parameter (the scenario's ``param``, the frame's
    ``Param``): rad for encoder noise (std) and spikes, s for a late transducer's delay, N*m for a
    torque limit. ``duration_s`` 0 = until released or cleared (noise and NaN last ``FOREVER_S``)."""
    span = duration_s if duration_s > 0.0 else FOREVER_S
    if kind is FaultKind.TRANSDUCER_LATE:
        return FaultEvent(tick, kind, finger0, joint0, delay_s=abs(param))
    if kind in (FaultKind.ENCODER_NOISE_BURST, FaultKind.ENCODER_NAN):
        return FaultEvent(tick, kind, finger0, joint0, magnitude=param, duration_s=span)
    return FaultEvent(tick, kind, finger0, joint0, magnitude=param)


def _ending(f: ScheduledFault, kind: FaultKind, tick: int, finger0: int, joint0: int,
            torque_limit_Nm: float) -> FaultEvent | None:
    """The event that ends a scheduled fault after its ``duration_s`` (None: it ends by itself)."""
    if kind is FaultKind.SEIZE:
        return FaultEvent(tick, FaultKind.RELEASE, finger0, joint0)
    if kind in (FaultKind.TRANSDUCER_STUCK, FaultKind.TRANSDUCER_FALSE_ALARM, FaultKind.TRANSDUCER_LATE):
        return FaultEvent(tick, FaultKind.TRANSDUCER_OK, finger0, joint0)
    if kind is FaultKind.TORQUE_LIMIT:
        return FaultEvent(tick, FaultKind.TORQUE_LIMIT, finger0, joint0, magnitude=torque_limit_Nm)
    return None


def fault_schedule(scenario: Scenario, torque_limit_Nm: float = 0.5) -> list[FaultEvent]:
    """The scenario's faults as plant events: tick = round(at_s * rate); a fault with ``duration_s`` > 0
    also gets its end (release, transducer healthy, full torque) ``duration_s`` later; noise and NaN
    carry their duration themselves."""
    rate = scenario.control_rate_hz
    out: list[FaultEvent] = []
    for i, f in enumerate(scenario.faults):
        where = f"scenario {scenario.name!r} faults[{i}]"
        kind = _kind(f.kind, where)
        if not 1 <= f.finger <= scenario.fingers.count:
            raise PlantMapError(f"{where}: finger {f.finger} outside 1..{scenario.fingers.count}")
        tick = round(f.at_s * rate)
        out.append(fault_event(kind, tick, f.finger - 1, f.joint - 1, f.param, f.duration_s))
        if f.duration_s > 0.0:
            end = _ending(f, kind, tick + max(1, round(f.duration_s * rate)), f.finger - 1, f.joint - 1,
                          torque_limit_Nm)
            if end is not None:
                out.append(end)
    return sorted(out)


def faults_from_frame(values: Mapping[str, float | None], n_fingers: int, tick: int,
                      kind_names: Mapping[int, str]) -> list[FaultEvent]:
    """The plant events of one accepted FaultInject frame (Finger 0 = every finger, Joint 0 = every
    joint; else 1-based). ``kind_names``: the DBC's Kind table (raw -> name). Raises PlantMapError
    naming the field when the frame asks for a finger the plant does not have."""
    finger, joint, raw = (int(values.get(k) or 0) for k in ("Finger", "Joint", "Kind"))
    param = float(values.get("Param") or 0.0)
    name = kind_names.get(raw)
    if name is None:
        raise PlantMapError(f"FaultInject.Kind: raw {raw} is not a fault kind")
    kind = _kind(name, "FaultInject.Kind")
    if finger > n_fingers:
        raise PlantMapError(f"FaultInject.Finger: {finger} but the plant has {n_fingers} fingers")
    fingers = range(n_fingers) if finger == 0 else [finger - 1]
    joints = range(3) if joint == 0 else [joint - 1]
    return [fault_event(kind, tick, i, j, param) for i in fingers for j in joints]


# ------------------------------------------------------------------------------------------- events
def event_frame(ev: PlantEvent, event_raw: Mapping[str, int],
                kind_raw: Mapping[str, int]) -> dict[str, float | None] | None:
    """The values of the PlantEvent frame of one plant event (enum raws; Finger/Joint 1-based, 0 = n.a.),
    or None for events the DBC has no code for (slip ends,
    joint breakaway/restick, dropped/regrasped, non-finite commands: they stay in the node's summary).
    ``event_raw``: the Event table (name -> raw); ``kind_raw``: the Kind table (name -> raw)."""
    kind = ev.kind
    fault_kind = None
    if kind == "slip_start":
        event = "slip"
    elif kind in ("contact_lost", "contact_made", "collision"):
        event = kind  # collision: Joint carries the link
    else:
        try:
            fk = FaultKind(kind)
        except ValueError:
            return None
        event = "fault_cleared" if fk in CLEARING_KINDS else "fault_applied"
        fault_kind = "clear" if fk is FaultKind.TRANSDUCER_OK else fk.value
    return {
        "Event": event_raw[event],
        "Finger": ev.finger + 1 if ev.finger >= 0 else 0,
        "Joint": ev.joint + 1 if ev.joint >= 0 else 0,
        "Kind": 0 if fault_kind is None else kind_raw[fault_kind],
        "Tick": ev.tick,
    }


def wrap_angle(theta_rad: float) -> float:
    """An angle wrapped to (-pi, pi], rad."""
    w = math.remainder(theta_rad, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def host_every_ticks(host_cycle_s: float, tick_cycle_s: float) -> int:
    """Host period in control ticks from the DBC's cycle times (HostTick / SYNC: 20 ms / 4 ms = 5)."""
    k = round(host_cycle_s / tick_cycle_s)
    if k < 1 or abs(k * tick_cycle_s - host_cycle_s) > 1e-9:
        raise PlantMapError(f"host cycle {host_cycle_s} s is not a whole number of {tick_cycle_s} s ticks")
    return k

