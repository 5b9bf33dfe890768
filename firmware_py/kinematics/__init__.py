"""The paper's inverse kinematics for a planar RRR finger with blocked joints and stops (pure, no I/O)."""

from .finger import FINGER, FingerSpec
from .geometry import fk, fk_batch, headings, jacobian, jacobian_batch, jacobian_rows, tip, wrap
from .obstacles import Capsule, Disc, Obstacles, clearance
from .solver import PATTERN_ORDER, STATUSES, IKResult, family_refiner, reachable_ignoring_stops, solve
from .walker import MESSAGES, IKWalker, WalkStep

__all__ = [
    "FINGER",
    "MESSAGES",
    "PATTERN_ORDER",
    "STATUSES",
    "Capsule",
    "Disc",
    "FingerSpec",
    "IKResult",
    "IKWalker",
    "Obstacles",
    "WalkStep",
    "clearance",
    "family_refiner",
    "fk",
    "fk_batch",
    "headings",
    "jacobian",
    "jacobian_batch",
    "jacobian_rows",
    "reachable_ignoring_stops",
    "solve",
    "tip",
    "wrap",
]
