"""Grasp set-up helpers: finger bases around the object and tip-on-contact configurations with a squeeze."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cangrip.hil_sim.geometry import FingerBase, GraspError
from cangrip.hil_sim.plant.config import DEFAULT_BASE_OFFSET_M, LinkParams, base_facing, ring_angles
from cangrip.hil_sim.plant.dynamics import FingerModel, gravity, jacobian, rotation, tip_position

Array = NDArray[np.float64]

__all__ = ["GraspError", "GraspStart", "grasp_at", "holding_torques", "ik_with_heading", "ring_grasp"]


def holding_torques(q: Array, f_obj_f: Array, g_f: Array, model: FingerModel) -> Array:
    """g(q) + J(q)^T F, N*m: the joint torques that hold the tip pushing ``f_obj_f`` (N, finger frame) on
    the object at rest, against the in-plane gravity ``g_f`` (m/s^2, finger frame; zeros: none)."""
    return gravity(q, g_f, model) + jacobian(q, model.link_length_m).T @ f_obj_f


def ik_with_heading(p_f: Array, heading_rad: float, link_m: float, elbow: int = 1) -> Array:
    """Joint angles (rad) putting the tip at ``p_f`` (finger frame) with the last link heading
    t1+t2+t3 = ``heading_rad`` (from +y towards +x). Raises GraspError when unreachable."""
    w = np.asarray(p_f, dtype=float) - link_m * np.array([math.sin(heading_rad), math.cos(heading_rad)])
    r2 = float(w @ w)
    c2 = (r2 - 2.0 * link_m * link_m) / (2.0 * link_m * link_m)
    if c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
        raise GraspError(
            f"tip {p_f.tolist()} with heading {heading_rad:.3f} rad: wrist at {math.sqrt(r2):.4f} m "
            f"is beyond 2 links ({2 * link_m:.4f} m)"
        )
    c2 = min(1.0, max(-1.0, c2))
    t2 = math.atan2((1 if elbow >= 0 else -1) * math.sqrt(1.0 - c2 * c2), c2)
    t1 = math.atan2(w[0], w[1]) - t2 / 2.0
    t3 = heading_rad - t1 - t2
    t3 = math.atan2(math.sin(t3), math.cos(t3))
    return np.array([t1, t2, t3])


@dataclass(frozen=True)
class GraspStart:
    """The plant's start in a grasp: bases, joint angles (rad), and the static torques (N*m) that hold the
    squeeze (the grasp's geometry itself is the shared :class:`hil_sim.geometry.Grasp`)."""

    bases: tuple[FingerBase, ...]
    q0: Array
    """(n, 3) initial joint angles, rad."""
    holding_torques: Array
    """(n, 3) torques g(q) + J^T F with F the squeeze along the inward normal, N*m."""
    contact_points_w: Array
    """(n, 2) contact points on the undeformed surface, m."""
    normals_w: Array
    """(n, 2) outward surface normals at the contacts."""
    squeeze_N: float


def grasp_at(
    points_w: Sequence[Sequence[float]],
    normals_w: Sequence[Sequence[float]],
    squeeze_N: float,
    links: LinkParams,
    normal_stiffness_Npm: float,
    offset_m: float = DEFAULT_BASE_OFFSET_M,
    tip_heading_rad: float = 0.0,
    elbow: int = 1,
    gravity_mps2: tuple[float, float] | None = None,
) -> GraspStart:
    """Place one finger per contact (its base ``offset_m`` out along the normal, facing the object) and
    solve the configuration whose tip presses ``squeeze_N / k_n`` into the surface (the spring then
    gives ``squeeze_N``). ``tip_heading_rad`` tilts the last link from the inward normal."""
    if not (math.isfinite(squeeze_N) and squeeze_N >= 0.0):
        raise GraspError(f"squeeze_N must be finite and >= 0, got {squeeze_N!r}")
    if len(points_w) != len(normals_w):
        raise GraspError(f"{len(points_w)} contact points but {len(normals_w)} normals")
    model = FingerModel.from_params(links)
    link_m = links.link_length_m
    depth = squeeze_N / normal_stiffness_Npm
    bases, qs, taus = [], [], []
    for i, (pt, nr) in enumerate(zip(points_w, normals_w, strict=True)):
        nrm = np.asarray(nr, dtype=float)
        nrm = nrm / np.linalg.norm(nrm)
        base = base_facing(pt, nrm, offset_m)
        target_w = np.asarray(pt, dtype=float) - depth * nrm
        target_f = base.to_local(target_w)
        try:
            q = ik_with_heading(target_f, tip_heading_rad, link_m, elbow)
        except GraspError as exc:
            raise GraspError(f"finger {i}: {exc}") from exc
        R = rotation(base.angle_rad)
        f_obj_f = R.T @ (-squeeze_N * nrm)  # the tip pushes into the object
        g_f = np.zeros(2) if gravity_mps2 is None else R.T @ np.asarray(gravity_mps2, dtype=float)
        tau = holding_torques(q, f_obj_f, g_f, model)
        if not np.allclose(tip_position(q, link_m), target_f, atol=1e-9):
            raise GraspError(f"finger {i}: the configuration misses the contact point")
        bases.append(base)
        qs.append(q)
        taus.append(tau)
    return GraspStart(
        tuple(bases),
        np.array(qs),
        np.array(taus),
        np.asarray(points_w, dtype=float),
        np.asarray(normals_w, dtype=float),
        squeeze_N,
    )


def ring_grasp(
    n: int,
    radius_m: float,
    squeeze_N: float,
    links: LinkParams,
    normal_stiffness_Npm: float,
    **placement: Any,
) -> GraspStart:
    """n fingers equally spaced around a disc of ``radius_m`` at the origin; ``placement``: the keyword
    options of :func:`grasp_at` (``offset_m``, ``tip_heading_rad``, ``elbow``, ``gravity_mps2``)."""
    normals = [(math.cos(a), math.sin(a)) for a in ring_angles(n)]
    points = [(radius_m * c, radius_m * s) for c, s in normals]
    return grasp_at(points, normals, squeeze_N, links, normal_stiffness_Npm, **placement)
