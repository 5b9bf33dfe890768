"""The rig's geometry, shared by the plant and the host: finger bases around the object, contact points,
fingertip targets from an object pose, the joint stops and the initial joint angles of a scenario.

Conventions (SI units: m, rad):

- World frame: x to the right, y up (gravity, when enabled, along -y).
- Object pose ``r = (x, y, theta)``: ``theta`` is counter-clockwise (right-hand, about +z), so that the
  object's rotational equation is ``I0 * theta_ddot = sum_i p_i x F_i`` with ``p x F = p_x F_y - p_y F_x``
  (the grasp map of the paper's eq. 9). ``R(theta)`` is the usual CCW rotation matrix.
- Finger frames follow the paper: a finger's joint angles and its base ``heading_rad`` are measured from
  +y towards +x (clockwise). A point ``p_local`` in a finger's base frame is ``base + B(heading) p_local``
  in the world, with ``B(h) = [[cos h, sin h], [-sin h, cos h]]`` (the local +y axis is
  ``(sin h, cos h)``, the paper's ``e(h)``).
- A fingertip is a point contact: the tip target of finger i is its contact point, in its base frame.
- Contact normals are unit vectors pointing INTO the object (the direction in which the finger pushes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cangrip.firmware_py.kinematics.finger import FINGER
from cangrip.firmware_py.kinematics.geometry import tip
from cangrip.hil_sim.scenario import Scenario

FloatArray = NDArray[np.float64]

GRAVITY_MPS2 = (0.0, -9.81)
"""In-plane gravity when ``scenario.gravity`` is set (a vertical plane), m/s^2."""

NO_STOP_RAD = 2.0 * math.pi
"""What a stop given as None (no stop) becomes, rad: a full turn (ConfigWrite needs a finite value and the
MCU takes stops up to 2 pi)."""

LINK_M = FINGER.link_m
"""Default link length of the three equal links of a finger, m (the shared ``FINGER``)."""
N_LINKS = FINGER.n_links
MAX_FINGERS = 8


class GraspError(ValueError):
    """A grasp cannot be built as asked (bad argument, target out of reach)."""


POSE_EXPECTED = "(x_m, y_m, theta_rad) as 3 finite numbers"
"""What an object pose must be (the error messages' words)."""


def rot_ccw(theta_rad: float) -> FloatArray:
    """The counter-clockwise rotation matrix R(theta) used for the object's orientation."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s], [s, c]])


def base_matrix(heading_rad: float) -> FloatArray:
    """B(h): base-frame coordinates -> world directions for a frame whose +y axis has paper heading h."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return np.array([[c, s], [-s, c]])


def heading(v: Sequence[float] | FloatArray) -> float:
    """The paper's heading hd(v) = atan2(v_x, v_y): the angle of v from +y towards +x, rad."""
    return math.atan2(float(v[0]), float(v[1]))


def finite_array(value: Sequence[float] | FloatArray, shape: tuple[int, ...], what: str, expected: str,
                 error: type[ValueError] = GraspError) -> FloatArray:
    """``value`` as a float array of ``shape`` with finite entries; else ``error``
    ``"<what>: expected <expected>, got <value>"``."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise error(f"{what}: expected {expected}, got {value!r}")
    return arr


def positive(value: float, what: str, expected: str = "a finite number > 0",
             error: type[ValueError] = GraspError) -> float:
    """``value`` as a float if finite and > 0; else ``error`` ``"<what>: expected <expected>, got <value>"``."""
    if not (math.isfinite(value) and value > 0.0):
        raise error(f"{what}: expected {expected}, got {value!r}")
    return float(value)


def _vec2(value: Sequence[float] | FloatArray, what: str) -> FloatArray:
    return finite_array(value, (2,), what, "2 finite numbers")


@dataclass(frozen=True)
class Disc:
    """A disc-shaped object of radius ``radius_m`` (m), centred on its frame's origin."""

    radius_m: float = 0.025

    def __post_init__(self) -> None:
        positive(self.radius_m, "Disc.radius_m")

    def inertia_kgm2(self, mass_kg: float) -> float:
        """Moment of inertia about the centre, kg*m^2 (uniform disc: m r^2 / 2)."""
        return 0.5 * mass_kg * self.radius_m**2

    def boundary_towards(self, angle_rad: float) -> tuple[FloatArray, FloatArray]:
        """The boundary point hit by the ray from the centre at polar angle ``angle_rad`` (CCW from +x),
        and the inward unit normal there, both in the object frame."""
        u = np.array([math.cos(angle_rad), math.sin(angle_rad)])
        return self.radius_m * u, -u


@dataclass(frozen=True)
class Box:
    """A rectangular object of half sizes ``half_width_m`` (along its x) and ``half_height_m`` (along its
    y), m, centred on its frame's origin."""

    half_width_m: float = 0.025
    half_height_m: float = 0.025

    def __post_init__(self) -> None:
        positive(self.half_width_m, "Box.half_width_m")
        positive(self.half_height_m, "Box.half_height_m")

    def inertia_kgm2(self, mass_kg: float) -> float:
        """Moment of inertia about the centre, kg*m^2 (uniform plate: m (w^2 + h^2) / 12, full sizes)."""
        return mass_kg * ((2 * self.half_width_m) ** 2 + (2 * self.half_height_m) ** 2) / 12.0

    def boundary_towards(self, angle_rad: float) -> tuple[FloatArray, FloatArray]:
        """The boundary point hit by the ray from the centre at polar angle ``angle_rad`` (CCW from +x),
        and the inward normal of the face it lies on (at a corner: the face the ray enters first)."""
        ux, uy = math.cos(angle_rad), math.sin(angle_rad)
        sx = self.half_width_m / abs(ux) if abs(ux) > 1e-15 else math.inf
        sy = self.half_height_m / abs(uy) if abs(uy) > 1e-15 else math.inf
        if sx <= sy:
            return np.array([math.copysign(self.half_width_m, ux), sx * uy]), np.array(
                [-math.copysign(1.0, ux), 0.0]
            )
        return np.array([sy * ux, math.copysign(self.half_height_m, uy)]), np.array(
            [0.0, -math.copysign(1.0, uy)]
        )


Shape = Disc | Box


@dataclass(frozen=True)
class Contact:
    """A contact in the object frame: ``point_m`` on the object's boundary and the inward unit
    ``normal``; ``mu`` is its Coulomb friction coefficient."""

    point_m: tuple[float, float]
    normal: tuple[float, float]
    mu: float = 0.8

    def __post_init__(self) -> None:
        _vec2(self.point_m, "Contact.point_m")
        n = _vec2(self.normal, "Contact.normal")
        if abs(float(np.hypot(*n)) - 1.0) > 1e-9:
            raise GraspError(f"Contact.normal: expected a unit vector, got {self.normal!r}")
        if not (math.isfinite(self.mu) and self.mu >= 0.0):
            raise GraspError(f"Contact.mu: expected a finite number >= 0, got {self.mu!r}")


@dataclass(frozen=True)
class FingerBase:
    """Where a finger is mounted: its base ``position_m`` in the world and the paper ``heading_rad`` of
    its +y axis (from world +y towards +x)."""

    position_m: tuple[float, float]
    heading_rad: float

    @classmethod
    def ccw(cls, x_m: float, y_m: float, angle_rad: float = 0.0) -> FingerBase:
        """The base at (``x_m``, ``y_m``) whose frame is rotated counter-clockwise by ``angle_rad`` (the
        plant's convention): ``heading_rad = -angle_rad``."""
        return cls((x_m, y_m), -angle_rad)

    @property
    def x_m(self) -> float:
        """World x of the base, m."""
        return self.position_m[0]

    @property
    def y_m(self) -> float:
        """World y of the base, m."""
        return self.position_m[1]

    @property
    def angle_rad(self) -> float:
        """The counter-clockwise rotation of the finger frame, rad (the plant's convention): -heading."""
        return -self.heading_rad

    def to_local(self, p_world: Sequence[float] | FloatArray) -> FloatArray:
        """World point(s) (..., 2) -> the same point(s) in this finger's base frame, m."""
        d = np.asarray(p_world, dtype=float) - np.asarray(self.position_m)
        return d @ base_matrix(self.heading_rad)  # row-vector form of B^T d

    def to_world(self, p_local: Sequence[float] | FloatArray) -> FloatArray:
        """Base-frame point(s) (..., 2) -> world point(s), m."""
        return np.asarray(self.position_m) + np.asarray(p_local, dtype=float) @ base_matrix(
            self.heading_rad
        ).T


def pose_array(pose: Sequence[float] | FloatArray, what: str = "pose") -> FloatArray:
    """Validate an object pose (x_m, y_m, theta_rad)."""
    return finite_array(pose, (3,), what, POSE_EXPECTED)


@dataclass(frozen=True)
class Grasp:
    """n fingers holding one rigid object: the object's shape, mass (kg) and inertia (kg*m^2), one base
    and one contact (object frame) per finger, and the finger's link length (m)."""

    shape: Shape
    bases: tuple[FingerBase, ...]
    contacts: tuple[Contact, ...]
    mass_kg: float = 0.1
    inertia_kgm2: float | None = None
    link_m: float = LINK_M

    def __post_init__(self) -> None:
        if not 1 <= len(self.bases) <= MAX_FINGERS:
            raise GraspError(f"Grasp.bases: expected 1..{MAX_FINGERS} fingers, got {len(self.bases)}")
        if len(self.contacts) != len(self.bases):
            raise GraspError(
                f"Grasp.contacts: expected one per finger ({len(self.bases)}), got {len(self.contacts)}"
            )
        positive(self.mass_kg, "Grasp.mass_kg")
        positive(self.link_m, "Grasp.link_m")
        if self.inertia_kgm2 is None:
            object.__setattr__(self, "inertia_kgm2", self.shape.inertia_kgm2(self.mass_kg))
        else:
            positive(self.inertia_kgm2, "Grasp.inertia_kgm2")

    @property
    def n_fingers(self) -> int:
        return len(self.bases)

    @property
    def inertia(self) -> float:
        """The object's moment of inertia about its centre, kg*m^2."""
        assert self.inertia_kgm2 is not None
        return self.inertia_kgm2

    @property
    def reach_m(self) -> float:
        """The reach of a finger (three equal links), m."""
        return N_LINKS * self.link_m

    def points_obj(self) -> FloatArray:
        """Contact points in the object frame, (n, 2), m."""
        return np.array([c.point_m for c in self.contacts], dtype=float)

    def normals_obj(self) -> FloatArray:
        """Inward contact normals in the object frame, (n, 2)."""
        return np.array([c.normal for c in self.contacts], dtype=float)

    def mu(self) -> FloatArray:
        """Friction coefficient per contact, (n,)."""
        return np.array([c.mu for c in self.contacts], dtype=float)

    def contact_points_world(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """Contact points in the world for object pose (x_m, y_m, theta_rad), (n, 2), m."""
        r = pose_array(pose)
        return r[:2] + self.points_obj() @ rot_ccw(r[2]).T

    def normals_world(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """Inward contact normals in the world for object pose (x_m, y_m, theta_rad), (n, 2)."""
        r = pose_array(pose)
        return self.normals_obj() @ rot_ccw(r[2]).T

    def tip_targets(self, pose: Sequence[float] | FloatArray) -> FloatArray:
        """Each finger's fingertip target in its own base frame for object pose r, (n, 2), m."""
        pw = self.contact_points_world(pose)
        return np.array([b.to_local(p) for b, p in zip(self.bases, pw, strict=True)])

    def vectors_to_local(self, v_world: Sequence[Sequence[float]] | FloatArray) -> FloatArray:
        """Per-finger world vectors (n, 2) (e.g. contact forces, N) -> each in its finger's base frame."""
        v = np.asarray(v_world, dtype=float)
        if v.shape != (self.n_fingers, 2):
            raise GraspError(f"vectors_to_local: expected shape ({self.n_fingers}, 2), got {v.shape}")
        return np.array([vi @ base_matrix(b.heading_rad) for b, vi in zip(self.bases, v, strict=True)])

    def check_reach(self, pose: Sequence[float] | FloatArray, margin: float = 0.9) -> None:
        """Raise GraspError if a tip target of pose r lies beyond ``margin`` times the finger's reach."""
        d = np.hypot(*self.tip_targets(pose).T)
        for i, di in enumerate(d):
            if di > margin * self.reach_m:
                raise GraspError(
                    f"finger {i + 1}: tip target at {di:.4f} m from its base is beyond {margin:g} x reach "
                    f"{self.reach_m:.4f} m"
                )


def knuckle_configuration(target_m: Sequence[float] | FloatArray, link_m: float = LINK_M) -> tuple[
        float, float, float]:
    """Joint angles (rad, paper convention) that put the tip of a three-equal-link finger on
    ``target_m`` (base frame, m) with its last link pointing along the target's direction: the symmetric
    ``(h + a, -2a, a)``, ``h = hd(target)``, ``l (2 cos a + 1) = |target|``. Needs
    ``l <= |target| <= 3l``; a good initial configuration for a finger touching its contact."""
    p = _vec2(target_m, "knuckle_configuration target_m")
    d = float(np.hypot(*p))
    if not link_m - 1e-12 <= d <= 3 * link_m + 1e-12:
        raise GraspError(f"knuckle_configuration target_m: distance {d:.4f} m is outside "
                         f"[{link_m:g}, {3 * link_m:g}] m")
    a = math.acos(min(1.0, max(-1.0, (d / link_m - 1.0) / 2.0)))
    h = heading(p)
    return (h + a, -2.0 * a, a)


def make_grasp(
    n_fingers: int = 3,
    shape: Shape | None = None,
    pose0: Sequence[float] = (0.0, 0.0, 0.0),
    standoff_m: float = 0.06,
    mass_kg: float = 0.1,
    mu: float = 0.8,
    link_m: float = LINK_M,
    first_angle_rad: float = math.pi,
) -> Grasp:
    """n fingers spaced evenly around the object at its initial pose ``pose0``.

    Finger i touches the object where the ray from its centre at polar angle
    ``first_angle_rad + 2*pi*i/n`` (CCW from world +x) meets the boundary. Its base sits ``standoff_m``
    from the contact along the outward normal, with its +y axis along the inward normal, so every
    nominal tip target is ``(0, standoff_m)`` in its base frame. For a disc this puts the bases on a
    circle of radius ``radius + standoff`` (0.085 m by default: the tip target at half the 0.12 m reach).
    The default first angle puts finger 0 on the left (2 fingers: left and right).
    """
    if not (isinstance(n_fingers, int) and 1 <= n_fingers <= MAX_FINGERS):
        raise GraspError(f"make_grasp n_fingers: expected an integer 1..{MAX_FINGERS}, got {n_fingers!r}")
    shape = Disc() if shape is None else shape
    r0 = pose_array(pose0, "make_grasp pose0")
    positive(standoff_m, "make_grasp standoff_m")
    rot0 = rot_ccw(r0[2])
    bases = []
    contacts = []
    for i in range(n_fingers):
        angle = first_angle_rad + 2.0 * math.pi * i / n_fingers
        p_obj, n_obj = shape.boundary_towards(angle - r0[2])
        p_w = r0[:2] + rot0 @ p_obj
        n_w = rot0 @ n_obj
        base = p_w - standoff_m * n_w
        bases.append(FingerBase((float(base[0]), float(base[1])), heading(n_w)))
        contacts.append(Contact((float(p_obj[0]), float(p_obj[1])), (float(n_obj[0]), float(n_obj[1])), mu))
    grasp = Grasp(shape, tuple(bases), tuple(contacts), mass_kg=mass_kg, link_m=link_m)
    grasp.check_reach(r0)
    return grasp


# ---- a scenario's geometry ---------------------------------------------------------------------


class ScenarioMapError(ValueError):
    """A scenario cannot be turned into a grasp / trajectory (the message names the field)."""


# ---- geometry -------------------------------------------------------------------------------------


def _shape(scenario: Scenario) -> Disc | Box:
    obj = scenario.object
    if obj.shape == "disc":
        return Disc(obj.radius_m)
    return Box(0.5 * float(obj.size_m[0]), 0.5 * float(obj.size_m[1]))


def _inscribed_m(scenario: Scenario) -> float:
    obj = scenario.object
    return obj.radius_m if obj.shape == "disc" else 0.5 * min(obj.size_m)


def grasp_from_scenario(scenario: Scenario) -> Grasp:
    """The grasp of the scenario: ``fingers.count`` fingers evenly around the object at the origin
    (pose (0, 0, 0)), finger 0 (the bus's finger 1) on the left, as :func:`make_grasp` places them.

    Each base stands ``fingers.base_radius_m - r`` out from its contact along the outward normal, with
    ``r`` the disc's radius (for a box: half its shorter side, so a base on a face's middle is at
    ``base_radius_m`` from the centre). Raises ScenarioMapError when that stand-off is not positive or a
    tip target is out of reach."""
    standoff = scenario.fingers.base_radius_m - _inscribed_m(scenario)
    if not standoff > 0.0:
        raise ScenarioMapError(
            f"fingers.base_radius_m: {scenario.fingers.base_radius_m} m leaves no stand-off outside the "
            f"object (inscribed radius {_inscribed_m(scenario)} m)"
        )
    try:
        return make_grasp(
            scenario.fingers.count,
            _shape(scenario),
            pose0=(0.0, 0.0, 0.0),
            standoff_m=standoff,
            mass_kg=scenario.object.mass_kg,
            mu=scenario.object.friction,
            link_m=scenario.fingers.link_length_m,
        )
    except ValueError as exc:
        raise ScenarioMapError(f"scenario {scenario.name!r} grasp: {exc}") from exc


def base_poses_ccw(grasp: Grasp) -> list[tuple[float, float, float]]:
    """Each finger base as (x_m, y_m, angle_rad) with the angle the COUNTER-CLOCKWISE rotation of the
    finger frame (the plant's ``FingerBase`` convention): ``angle = -heading_rad`` of the host's bases
    (whose heading is measured from +y towards +x, i.e. clockwise)."""
    return [(b.position_m[0], b.position_m[1], math.remainder(-b.heading_rad, 2 * math.pi))
            for b in grasp.bases]


def stops_from_scenario(scenario: Scenario) -> tuple[tuple[float, float], tuple[float, float],
                                                     tuple[float, float]]:
    """The joint stops (lo, hi) per joint, rad; a None bound becomes -/+ NO_STOP_RAD."""
    out = []
    for lo, hi in scenario.fingers.limits_rad:
        out.append((-NO_STOP_RAD if lo is None else float(lo), NO_STOP_RAD if hi is None else float(hi)))
    return (out[0], out[1], out[2])


def _two_link(w: FloatArray, link_m: float, elbow: float) -> tuple[float, float] | None:
    return _two_link_r2(float(w[0]), float(w[1]), float(w @ w), link_m, elbow)


def _two_link_r2(wx: float, wy: float, r2: float, link_m: float, elbow: float) -> tuple[float, float] | None:
    """``_two_link`` on the point's coordinates and its squared norm (``w @ w``), in floats."""
    c2 = (r2 - 2.0 * link_m**2) / (2.0 * link_m**2)
    if not -1.0 <= c2 <= 1.0:
        return None
    t2 = elbow * math.acos(c2)
    # tip of links 1+2 at angle t1 (+y towards +x): l(sin t1 + sin(t1+t2), cos t1 + cos(t1+t2))
    t1 = math.atan2(wx, wy) - t2 / 2.0
    return t1, t2


def initial_configuration(target_m: Sequence[float], link_m: float,
                          stops: Sequence[tuple[float, float]], n_headings: int = 721,
                          approach_rad: float | None = None) -> tuple[float, float, float]:
    """Joint angles (rad) putting the tip of a three-equal-link finger on ``target_m`` (base frame, m)
    that stay furthest inside the stops: a scan over the last link's heading (``n_headings`` values over
    the circle) and both elbows, with the closed-form two-link solution for the first two links.
    Raises ScenarioMapError when no configuration reaches the target inside the stops.

    With ``approach_rad`` (the heading of the inward surface normal at the contact, base frame) the last
    link must also come in at least ``APPROACH_MARGIN_RAD`` away from the tangent (its angle to the normal
    at most pi/2 - that); configurations nearer the tangent are taken only when no other one reaches the
    target inside the stops. A last link near the tangent lies along the surface: a small turn of the
    contact frame during the motion puts its body into the object while its tip is still on the contact
    (issue 18: the plant's link collision check; docs/ik.md, "Links that avoid the object").

    In floats (the same operations, in the same order, as the numpy form it replaced; ``w @ w`` is still
    numpy's, once per heading): a sixth of the time."""
    p = np.asarray(target_m, dtype=float)
    px, py = (float(v) for v in p)
    (lo0, hi0), (lo1, hi1), (lo2, hi2) = ((float(s[0]), float(s[1])) for s in stops)
    best: tuple[float, tuple[float, float, float]] | None = None
    fallback: tuple[float, tuple[float, float, float]] | None = None
    tau = 2 * math.pi
    for psi in np.linspace(-math.pi, math.pi, n_headings).tolist():
        wx, wy = px - link_m * math.sin(psi), py - link_m * math.cos(psi)
        r2 = float(np.array([wx, wy]) @ np.array([wx, wy]))
        for elbow in (1.0, -1.0):
            sol = _two_link_r2(wx, wy, r2, link_m, elbow)
            if sol is None:
                continue
            t1, t2 = sol
            t3 = math.remainder(psi - t1 - t2, tau)
            t1 = math.remainder(t1, tau)
            margin = min(t1 - lo0, t2 - lo1, t3 - lo2, hi0 - t1, hi1 - t2, hi2 - t3)
            if approach_rad is not None and (0.5 * math.pi - abs(math.remainder(psi - approach_rad, tau))
                                             < APPROACH_MARGIN_RAD):
                if fallback is None or margin > fallback[0] + 1e-12:  # near the tangent: only if nothing else
                    fallback = (margin, (t1, t2, t3))
                continue
            if best is None or margin > best[0] + 1e-12:
                best = (margin, (t1, t2, t3))
    if (best is None or best[0] < 0.0) and fallback is not None:
        best = fallback
    if best is None or best[0] < 0.0:
        raise ScenarioMapError(
            f"initial configuration: no joint angles reach the tip target {p.tolist()} m inside the stops "
            f"{[tuple(s) for s in stops]}"
        )
    return best[1]


#: the smallest angle (rad) between a finger's last link and the surface tangent at its contact that
#: ``initial_configuration`` takes when it can: 0.45 rad (26 deg) leaves room for the ~22 deg the default
#: scenario turns finger 3's last link against the disc (the max stop margin alone chose 14.5 deg, and
#: that link then went 0.22 mm into the disc); a larger one bends the fingers more and the tracking suffers
#: (docs/ik.md, "Links that avoid the object")
APPROACH_MARGIN_RAD = 0.45
#: the heading of the inward normal at a finger's contact in its base frame (``make_grasp``: +y)
APPROACH_RAD = 0.0


def initial_configurations(scenario: Scenario, grasp: Grasp | None = None) -> FloatArray:
    """(n, 3) joint angles, rad, that put every fingertip on its contact at the initial pose, as far
    inside the scenario's stops and as far from a tangent last link as possible (``initial_configuration``
    with the inward normal, the base frame's +y, as the approach)."""
    g = grasp_from_scenario(scenario) if grasp is None else grasp
    stops = stops_from_scenario(scenario)
    targets = g.tip_targets((0.0, 0.0, 0.0))
    out = []
    for i, t in enumerate(targets):
        try:
            out.append(initial_configuration(t, g.link_m, stops, approach_rad=APPROACH_RAD))
        except ScenarioMapError as exc:
            raise ScenarioMapError(f"finger {i + 1}: {exc}") from exc
    q = np.array(out, dtype=float)
    for i, (qi, t) in enumerate(zip(q, targets, strict=True)):
        if math.dist(tip(tuple(qi), g.link_m), tuple(t)) > 1e-9:  # the closed form must land on it
            raise ScenarioMapError(f"finger {i + 1}: initial configuration misses its contact")
    return q
