"""The plant emulator's physics core: RRR finger dynamics, actuators, sensors, faults, object, contacts."""

from cangrip.hil_sim.plant.config import (
    ActuatorParams,
    ContactParams,
    EncoderParams,
    FingerBase,
    ForceSensorParams,
    LinkParams,
    ObjectParams,
    PlantConfig,
    PlantConfigError,
    SeizeParams,
    ring_bases,
)
from cangrip.hil_sim.plant.dynamics import (
    FingerModel,
    coriolis,
    coriolis_matrix,
    gravity,
    jacobian,
    kinetic_energy,
    mass_matrix,
    model_terms,
    potential_energy,
    tip_position,
)
from cangrip.hil_sim.plant.faults import FaultEvent, FaultKind, PlantEvent
from cangrip.hil_sim.plant.grasp import Grasp, GraspError, grasp_at, ring_grasp
from cangrip.hil_sim.plant.plant import Plant, PlantState, SensorReading

__all__ = [
    "ActuatorParams",
    "ContactParams",
    "EncoderParams",
    "FaultEvent",
    "FaultKind",
    "FingerBase",
    "FingerModel",
    "ForceSensorParams",
    "Grasp",
    "GraspError",
    "LinkParams",
    "ObjectParams",
    "Plant",
    "PlantConfig",
    "PlantConfigError",
    "PlantEvent",
    "PlantState",
    "SeizeParams",
    "SensorReading",
    "coriolis",
    "coriolis_matrix",
    "grasp_at",
    "gravity",
    "jacobian",
    "kinetic_energy",
    "mass_matrix",
    "model_terms",
    "potential_energy",
    "ring_bases",
    "ring_grasp",
    "tip_position",
]
