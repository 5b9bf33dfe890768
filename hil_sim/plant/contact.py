"""Fingertip-object contact: penetration geometry (circle, box) and the compliant contact force law."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cangrip.hil_sim.plant.config import ContactParams, ObjectParams

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def penetration(tip_w: Array, pos: Array, theta: float, obj: ObjectParams) -> tuple[Array, Array]:
    """Signed penetration depth (m, > 0 inside the object) and outward unit normal (world frame) of
    the object surface nearest to each fingertip point ``tip_w`` (shape (n, 2))."""
    c, s = np.cos(theta), np.sin(theta)
    d = tip_w - pos
    if obj.shape == "circle":
        r = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        safe = np.where(r > 0.0, r, 1.0)
        n = np.where((r > 0.0)[:, None], d / safe[:, None], np.array([1.0, 0.0]))
        return obj.size_m[0] - r, n
    # box: work in the body frame
    bx = c * d[:, 0] + s * d[:, 1]
    by = -s * d[:, 0] + c * d[:, 1]
    a, b = obj.size_m
    px = a - np.abs(bx)
    py = b - np.abs(by)
    inside = (px > 0.0) & (py > 0.0)
    use_x = px < py
    sx = np.where(bx >= 0.0, 1.0, -1.0)
    sy = np.where(by >= 0.0, 1.0, -1.0)
    # outside: distance to the box (negative depth) and the normal towards the point
    qx = np.clip(bx, -a, a)
    qy = np.clip(by, -b, b)
    ox, oy = bx - qx, by - qy
    dist = np.sqrt(ox * ox + oy * oy)
    safe = np.where(dist > 0.0, dist, 1.0)
    nbx = np.where(inside, np.where(use_x, sx, 0.0), ox / safe)
    nby = np.where(inside, np.where(use_x, 0.0, sy), oy / safe)
    depth = np.where(inside, np.minimum(px, py), -dist)
    n = np.stack([c * nbx - s * nby, s * nbx + c * nby], axis=-1)
    return depth, n


@dataclass
class ContactForces:
    """Result of :func:`contact_forces` for n fingertips (world frame)."""

    on_finger_N: Array
    """Force the object exerts on each fingertip, N, shape (n, 2) (the tip exerts the opposite)."""
    normal_N: Array
    """Normal force magnitude, N, shape (n,)."""
    tangential_N: Array
    """Tangential force on the finger, N, shape (n, 2)."""
    active: BoolArray
    """In contact (penetration > 0)."""
    slipping: BoolArray
    """Friction force capped at mu * F_n this step."""
    anchor_w: Array
    """Updated stick anchors (world frame), m, shape (n, 2)."""


def contact_forces(
    depth: Array,
    normal_w: Array,
    tip_w: Array,
    rel_vel_w: Array,
    anchor_w: Array,
    was_active: BoolArray,
    p: ContactParams,
) -> ContactForces:
    """Compliant contact law for each fingertip.

    Normal: F_n = max(0, k_n depth + c_n d(depth)/dt) while depth > 0. Tangential: a spring from the
    stick anchor to the tip plus a damper on the tangential slip velocity, capped at mu F_n; when capped
    the contact slips and the anchor is moved so that the spring alone gives the capped force.
    ``rel_vel_w`` is the tip velocity minus the velocity of the object's material point under the tip;
    ``anchor_w`` is only read where ``was_active``: a new contact anchors at the tip.
    """
    active = depth > 0.0
    vn = np.einsum("ij,ij->i", rel_vel_w, normal_w)
    fn = np.where(active, np.maximum(0.0, p.normal_stiffness_Npm * depth - p.normal_damping_Nspm * vn), 0.0)
    anchor = np.where((active & was_active)[:, None], anchor_w, tip_w)
    u = tip_w - anchor
    u_t = u - np.einsum("ij,ij->i", u, normal_w)[:, None] * normal_w
    v_t = rel_vel_w - vn[:, None] * normal_w
    ft = -p.tangential_stiffness_Npm * u_t - p.tangential_damping_Nspm * v_t
    ft_mag = np.sqrt(ft[:, 0] ** 2 + ft[:, 1] ** 2)
    cap = p.friction_coefficient * fn
    slipping = active & (ft_mag > cap)
    scale = np.where(slipping, cap / np.where(ft_mag > 0.0, ft_mag, 1.0), 1.0)
    ft = np.where(active[:, None], ft * scale[:, None], 0.0)
    # slipping: the spring alone must carry the capped force, so the anchor sits at tip + ft / k_t
    anchor = np.where(slipping[:, None], tip_w + ft / p.tangential_stiffness_Npm, anchor)
    on_finger = fn[:, None] * normal_w + ft
    return ContactForces(on_finger, fn, ft, active, slipping, anchor)
