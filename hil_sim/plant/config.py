"""Plant emulator parameters: one frozen dataclass per part, every number in SI units with its default."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Literal

from cangrip.firmware_py.kinematics.finger import FINGER
from cangrip.hil_sim.geometry import FingerBase

DynamicsModel = Literal["rigid", "diagonal"]
ShapeKind = Literal["circle", "box"]


class PlantConfigError(ValueError):
    """A plant parameter is out of range; the message names the field and the value."""


def _positive(where: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise PlantConfigError(f"{where} must be a finite number > 0, got {value!r}")


def _check(obj: object, positive: str = "", non_negative: str = "") -> None:
    """Check the named scalar fields of a parameter dataclass (space-separated names), in field order;
    the error names ``<Class>.<field>``."""
    rules = dict.fromkeys(positive.split(), _positive) | dict.fromkeys(non_negative.split(), _non_negative)
    for f in fields(obj):  # type: ignore[arg-type]
        rule = rules.get(f.name)
        if rule is not None:
            rule(f"{type(obj).__name__}.{f.name}", getattr(obj, f.name))


def _non_negative(where: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise PlantConfigError(f"{where} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class LinkParams:
    """Mechanics of one RRR finger (three equal links).

    Rigid model: each link is a uniform rod of mass ``link_mass_kg`` and length ``link_length_m``
    (centroidal inertia m l^2 / 12), plus a motor rotor inertia reflected through the gearbox at each
    joint, ``rotor_inertia_kgm2``: 0.5 N*m at the joint from a 16 mm DC micro-motor (~5 mN*m
    continuous) needs a ~100:1 gearbox, and its rotor's ~1e-7 kg*m^2 times 100^2 is 1e-3 kg*m^2 (the
    same figure as the MCU's default model). The rotor's gyroscopic coupling to the link motion is
    neglected, as usual for high ratios.

    Diagonal model (the paper's eq. 5 with constant diagonal M, C): ``diag_inertia_kgm2`` and
    ``diag_damping_Nms`` are used instead, and ``viscous_Nms`` is not added again.
    """

    link_length_m: float = FINGER.link_m
    link_mass_kg: float = 0.03
    rotor_inertia_kgm2: float = 1.0e-3
    viscous_Nms: float = 1.0e-3
    """Joint viscous friction, N*m*s/rad (rigid model)."""
    coulomb_Nm: float = 5.0e-3
    """Joint Coulomb friction, N*m, handled as exact stick-slip (static = kinetic)."""
    model: DynamicsModel = "rigid"
    diag_inertia_kgm2: tuple[float, float, float] = (1.2e-3, 1.1e-3, 1.0e-3)
    """The paper's constant diagonal M, kg*m^2 (the rigid M(q) diagonal at the grasp pose, rounded)."""
    diag_damping_Nms: tuple[float, float, float] = (2.0e-3, 2.0e-3, 2.0e-3)
    """The paper's constant diagonal C, N*m*s/rad."""

    def __post_init__(self) -> None:
        _check(self, "link_length_m link_mass_kg", "rotor_inertia_kgm2 viscous_Nms coulomb_Nm")
        if self.model not in ("rigid", "diagonal"):
            raise PlantConfigError(f"LinkParams.model must be 'rigid' or 'diagonal', got {self.model!r}")
        for i, v in enumerate(self.diag_inertia_kgm2):
            _positive(f"LinkParams.diag_inertia_kgm2[{i}]", v)
        for i, v in enumerate(self.diag_damping_Nms):
            _non_negative(f"LinkParams.diag_damping_Nms[{i}]", v)


@dataclass(frozen=True)
class ActuatorParams:
    """Joint actuators: saturation and a first-order torque lag (current loop), exact ZOH discretisation."""

    torque_limit_Nm: float = FINGER.torque_limit_nm
    time_constant_s: float = 1.0e-3

    def __post_init__(self) -> None:
        _check(self, "torque_limit_Nm", "time_constant_s")


@dataclass(frozen=True)
class SeizeParams:
    """A seized joint holds its angle against any torque up to ``breakaway_Nm``; above it slips
    against ``slip_Nm`` (kinetic) and sticks again when its speed crosses zero."""

    breakaway_Nm: float = 2.0
    slip_Nm: float = 1.6

    def __post_init__(self) -> None:
        _check(self, "breakaway_Nm", "slip_Nm")
        if self.slip_Nm > self.breakaway_Nm:
            raise PlantConfigError(
                f"SeizeParams.slip_Nm ({self.slip_Nm}) must not exceed breakaway_Nm ({self.breakaway_Nm})"
            )


@dataclass(frozen=True)
class EncoderParams:
    """Absolute joint encoders: ``bits`` per turn (LSB = 2*pi / 2**bits rad) and Gaussian noise in rad
    added before quantisation (the reading is not wrapped: a multi-turn count)."""

    bits: int = 14
    noise_std_rad: float = 1.0e-4

    @property
    def lsb_rad(self) -> float:
        """One count, rad."""
        return 2.0 * math.pi / float(1 << self.bits)

    def __post_init__(self) -> None:
        if not (isinstance(self.bits, int) and 4 <= self.bits <= 32):
            raise PlantConfigError(f"EncoderParams.bits must be an int in 4..32, got {self.bits!r}")
        _non_negative("EncoderParams.noise_std_rad", self.noise_std_rad)


@dataclass(frozen=True)
class ForceSensorParams:
    """Fingertip 2-axis force sensor (finger frame, the force the tip exerts on the object), N."""

    noise_std_N: float = 0.02
    resolution_N: float = 0.01
    range_N: float = 20.0

    def __post_init__(self) -> None:
        _check(self, "resolution_N range_N", "noise_std_N")


@dataclass(frozen=True)
class ContactParams:
    """Compliant fingertip contact: linear spring-damper normal force (clamped >= 0) and an elastic
    (stick-spring) Coulomb friction: a tangential spring anchored where the contact stuck, its force
    capped at mu * F_n; when capped the contact slips and the anchor follows the tip."""

    normal_stiffness_Npm: float = 2.0e4
    """5 N gives 0.25 mm penetration."""
    normal_damping_Nspm: float = 40.0
    tangential_stiffness_Npm: float = 2.0e4
    tangential_damping_Nspm: float = 40.0
    friction_coefficient: float = 0.8

    def __post_init__(self) -> None:
        _check(self, "normal_stiffness_Npm tangential_stiffness_Npm",
               "normal_damping_Nspm tangential_damping_Nspm friction_coefficient")


@dataclass(frozen=True)
class ObjectParams:
    """The held planar rigid object. ``size_m``: (radius,) for a circle, (half width, half height) for a
    box (body frame). Inertia about the centre of mass defaults to the uniform-lamina value."""

    shape: ShapeKind = "circle"
    size_m: tuple[float, ...] = (0.025,)
    mass_kg: float = 0.1
    inertia_kgm2: float | None = None

    def __post_init__(self) -> None:
        if self.shape == "circle":
            if len(self.size_m) != 1:
                raise PlantConfigError(f"ObjectParams.size_m for a circle is (radius,), got {self.size_m!r}")
        elif self.shape == "box":
            if len(self.size_m) != 2:
                raise PlantConfigError(
                    f"ObjectParams.size_m for a box is (half_width, half_height), got {self.size_m!r}"
                )
        else:
            raise PlantConfigError(f"ObjectParams.shape must be 'circle' or 'box', got {self.shape!r}")
        for i, v in enumerate(self.size_m):
            _positive(f"ObjectParams.size_m[{i}]", v)
        _positive("ObjectParams.mass_kg", self.mass_kg)
        if self.inertia_kgm2 is not None:
            _positive("ObjectParams.inertia_kgm2", self.inertia_kgm2)

    @property
    def inertia(self) -> float:
        """Inertia about the centre of mass, kg*m^2 (uniform disc m r^2/2 or box m (w^2+h^2)/12)."""
        if self.inertia_kgm2 is not None:
            return self.inertia_kgm2
        if self.shape == "circle":
            return 0.5 * self.mass_kg * self.size_m[0] ** 2
        a, b = self.size_m
        return self.mass_kg * ((2 * a) ** 2 + (2 * b) ** 2) / 12.0


DEFAULT_BASE_OFFSET_M = 0.08
"""Default distance from a contact point to its finger's base, m."""


def ring_angles(n: int, first_rad: float = math.pi / 2) -> list[float]:
    """n contact directions equally spaced on the circle, rad (counter-clockwise from +x)."""
    return [first_rad + 2.0 * math.pi * i / n for i in range(n)]


def base_facing(point_w: Sequence[float], normal_w: Sequence[float], offset_m: float) -> FingerBase:
    """The base of a finger whose +y axis points along -normal at distance ``offset_m`` from ``point_w``."""
    nx, ny = normal_w
    psi = math.atan2(ny, nx)
    return FingerBase.ccw(point_w[0] + offset_m * nx, point_w[1] + offset_m * ny, psi + math.pi / 2)


def ring_bases(
    n: int,
    radius_m: float = 0.025,
    offset_m: float = DEFAULT_BASE_OFFSET_M,
    center_w: Sequence[float] = (0.0, 0.0),
) -> tuple[FingerBase, ...]:
    """Bases of n fingers around a disc of ``radius_m`` centred at ``center_w``, each facing the centre."""
    out = []
    for psi in ring_angles(n):
        nrm = (math.cos(psi), math.sin(psi))
        pt = (center_w[0] + radius_m * nrm[0], center_w[1] + radius_m * nrm[1])
        out.append(base_facing(pt, nrm, offset_m))
    return tuple(out)


@dataclass(frozen=True)
class CollisionParams:
    """The per-tick link collision check (``hil_sim.plant.collision``): each link a capsule of radius
    ``link_radius_m`` (m); a penetration deeper than ``tol_m`` (m) counts (below it: rounding of the
    touching distal link's depth, which is 0 by geometry); ``enabled`` False skips the check."""

    link_radius_m: float = 0.003
    tol_m: float = 1e-6
    enabled: bool = True

    def __post_init__(self) -> None:
        _check(self, positive="tol_m", non_negative="link_radius_m")


def _default_bases() -> tuple[FingerBase, ...]:
    return ring_bases(3)


@dataclass(frozen=True)
class PlantConfig:
    """Everything the plant needs. ``dt_s`` is the control tick (torques held over it), integrated in
    ``substeps`` semi-implicit Euler steps. Gravity acts in the plane only when ``gravity_mps2`` is not
    None (default None: the gripper works on a horizontal table plane, gravity is normal to it)."""

    bases: tuple[FingerBase, ...] = field(default_factory=_default_bases)
    links: LinkParams = field(default_factory=LinkParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    seize: SeizeParams = field(default_factory=SeizeParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)
    force_sensor: ForceSensorParams = field(default_factory=ForceSensorParams)
    contact: ContactParams = field(default_factory=ContactParams)
    obj: ObjectParams | None = field(default_factory=ObjectParams)
    collision: CollisionParams = field(default_factory=CollisionParams)
    dt_s: float = 0.004
    substeps: int = 16
    gravity_mps2: tuple[float, float] | None = None
    drop_after_s: float = 0.1
    """All contacts lost for longer than this: the object counts as dropped."""

    def __post_init__(self) -> None:
        if len(self.bases) < 1:
            raise PlantConfigError("PlantConfig.bases must hold at least one finger base")
        _positive("PlantConfig.dt_s", self.dt_s)
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise PlantConfigError(f"PlantConfig.substeps must be an int >= 1, got {self.substeps!r}")
        _positive("PlantConfig.drop_after_s", self.drop_after_s)
        if self.gravity_mps2 is not None and len(self.gravity_mps2) != 2:
            raise PlantConfigError(
                f"PlantConfig.gravity_mps2 must be (gx, gy) or None, got {self.gravity_mps2!r}"
            )

    @property
    def n_fingers(self) -> int:
        return len(self.bases)
