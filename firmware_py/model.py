"""The finger MCU's own dynamic model: M(q), C(q,q̇)q̇, g(q) (SI units).

The finger's kinematics (headings, tip, Jacobian) are the shared ones of :mod:`firmware_py.kinematics`
(``jacobian`` and ``jacobian_rows`` are re-exported here for the control law); the MCU's model does not
know the world (no object, no contact), so its dynamics are its own, not the plant's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cangrip.firmware_py.kinematics.finger import FINGER
from cangrip.firmware_py.kinematics.geometry import Vec, headings, jacobian, jacobian_rows

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_LINK_M", "DiagonalModel", "DynamicModel", "RigidModel", "diagonal_from_rigid",
           "forward_dynamics", "jacobian", "jacobian_rows"]

#: Default link length of the three equal links, m (the shared ``FINGER``).
DEFAULT_LINK_M = FINGER.link_m

# Lower-triangular map from joint angles to absolute link headings: phi = S q.
_S = np.tril(np.ones((3, 3)))


def _vec3(v: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 joint values, got shape {a.shape}")
    return a


class DynamicModel(Protocol):
    """What the control law needs from a model (all SI: kg·m², N·m, rad, rad/s)."""

    @property
    def link_m(self) -> float:
        """Link length, m."""
        ...

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        """M(q), 3x3, kg·m²."""
        ...

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        """C(q, q̇)q̇ plus viscous joint friction, N·m."""
        ...

    def gravity(self, q: FloatArray) -> FloatArray:
        """g(q), N·m (joint torques that balance gravity)."""
        ...


@dataclass(frozen=True)
class DiagonalModel:
    """The paper's model (5): constant diagonal M and C, no gravity.

    :param inertia_kgm2: diagonal of M, kg·m² per joint.
    :param damping_nms: diagonal of C, N·m·s/rad per joint (C q̇ is a viscous term).
    :param link_m: link length, m (for the Jacobian).
    :param coulomb_nm: Coulomb joint friction, N·m per joint (the control law's compensation).
    """

    inertia_kgm2: tuple[float, float, float]
    damping_nms: tuple[float, float, float]
    link_m: float = DEFAULT_LINK_M
    coulomb_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        return np.diag(np.asarray(self.inertia_kgm2, dtype=float))

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        return np.asarray(self.damping_nms, dtype=float) * qd

    def gravity(self, q: FloatArray) -> FloatArray:
        return np.zeros(3)


@dataclass(frozen=True)
class RigidModel:
    """Planar rigid-body 3R finger: M(q), Coriolis/centrifugal C(q,q̇)q̇, viscous friction, gravity.

    Derived in absolute link headings phi = S q (phi_j = q_1 + ... + q_j): the kinetic energy is
    ½ φ̇ᵀ H(φ) φ̇ with H_jk = a_jk cos(φ_j - φ_k) + δ_jk I_j, a_jk = Σ_i m_i L_ij L_ik, where L_ij = l for
    j < i, the centre-of-mass distance r_i for j = i, and 0 otherwise. The Lagrange equations give the
    velocity terms h_j = Σ_k a_jk sin(φ_j - φ_k) φ̇_k²; joint space is M = Sᵀ H S, C q̇ = Sᵀ h.

    :param mass_kg: link masses, kg.
    :param com_m: distance of each link's centre of mass from its proximal joint, m.
    :param inertia_kgm2: each link's inertia about its centre of mass, kg·m².
    :param armature_kgm2: reflected rotor inertia per joint, kg·m² (added to M's diagonal).
    :param damping_nms: viscous joint friction, N·m·s/rad.
    :param gravity_mps2: gravity vector (g_x, g_y) in the finger's plane, m/s² ((0, 0): horizontal plane).
    :param link_m: link length, m.
    :param coulomb_nm: Coulomb joint friction, N·m per joint: not part of ``bias`` (it is set-valued at
        rest); the control law compensates it with a smooth sign (``firmware_py.control``).
    """

    mass_kg: tuple[float, float, float] = (0.02, 0.02, 0.02)
    com_m: tuple[float, float, float] = (0.02, 0.02, 0.02)
    inertia_kgm2: tuple[float, float, float] = (2.67e-6, 2.67e-6, 2.67e-6)
    armature_kgm2: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    damping_nms: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    gravity_mps2: tuple[float, float] = (0.0, 0.0)
    link_m: float = DEFAULT_LINK_M
    coulomb_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @cached_property
    def _lever(self) -> FloatArray:
        """L[i, j]: lever of heading j in the position of link i's centre of mass, m."""
        lev = np.zeros((3, 3))
        for i in range(3):
            lev[i, :i] = self.link_m
            lev[i, i] = self.com_m[i]
        return lev

    @cached_property
    def _a(self) -> FloatArray:
        """a_jk = Σ_i m_i L_ij L_ik, kg·m²."""
        lev = self._lever
        m = np.asarray(self.mass_kg, dtype=float)
        return np.asarray(lev.T @ (m[:, None] * lev), dtype=float)

    @cached_property
    def _diag_inertia(self) -> FloatArray:
        return np.diag(np.asarray(self.inertia_kgm2, dtype=float))

    @cached_property
    def _diag_armature(self) -> FloatArray:
        return np.diag(np.asarray(self.armature_kgm2, dtype=float))

    @cached_property
    def _damping(self) -> FloatArray:
        return np.asarray(self.damping_nms, dtype=float)

    @cached_property
    def _consts(self) -> tuple[tuple[float, ...], ...]:
        """(a row 0, a row 1, a row 2, inertia, armature, damping) as float tuples for the float paths."""
        a = self._a.tolist()
        return (tuple(a[0]), tuple(a[1]), tuple(a[2]), tuple(map(float, self.inertia_kgm2)),
                tuple(map(float, self.armature_kgm2)), tuple(map(float, self.damping_nms)))

    def mass_matrix(self, q: FloatArray) -> FloatArray:
        return np.array(self.mass_rows(q))

    def mass_rows(self, q: Vec) -> tuple[tuple[float, float, float], ...]:
        """M(q) as three rows of floats (``mass_matrix`` is this as an array)."""
        # M = Sᵀ H S with S lower-triangular ones: M_jk = Σ_{a>=j, b>=k} H_ab (suffix sums), in floats
        p0, p1, p2 = headings(q)
        a0, a1, a2, inert, arm, _ = self._consts
        c01, c02, c12 = math.cos(p0 - p1), math.cos(p0 - p2), math.cos(p1 - p2)
        h00, h01, h02 = a0[0] + inert[0], a0[1] * c01, a0[2] * c02
        h10, h11, h12 = a1[0] * c01, a1[1] + inert[1], a1[2] * c12
        h20, h21, h22 = a2[0] * c02, a2[1] * c12, a2[2] + inert[2]
        # column suffix sums over b >= k, then row suffix sums over a >= j
        r0 = (h00 + h01 + h02, h01 + h02, h02)
        r1 = (h10 + h11 + h12, h11 + h12, h12)
        r2 = (h20 + h21 + h22, h21 + h22, h22)
        m2 = r2
        m1 = (r1[0] + m2[0], r1[1] + m2[1], r1[2] + m2[2])
        m0 = (r0[0] + m1[0], r0[1] + m1[1], r0[2] + m1[2])
        return ((m0[0] + arm[0], m0[1], m0[2]),
                (m1[0], m1[1] + arm[1], m1[2]),
                (m2[0], m2[1], m2[2] + arm[2]))

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        return np.array(self.bias_floats(q, qd))

    def bias_floats(self, q: Vec, qd: Vec) -> tuple[float, float, float]:
        """``bias`` as three floats."""
        # h_j = Σ_k a_jk sin(φ_j - φ_k) φ̇_k², C q̇ = Sᵀ h (suffix sums) + viscous friction, in floats
        p0, p1, p2 = headings(q)
        w0, w1, w2 = headings(qd)
        a0, a1, a2, _, _, damp = self._consts
        s01, s02, s12 = math.sin(p0 - p1), math.sin(p0 - p2), math.sin(p1 - p2)
        v0, v1, v2 = w0 * w0, w1 * w1, w2 * w2
        h0 = a0[1] * s01 * v1 + a0[2] * s02 * v2
        h1 = -a1[0] * s01 * v0 + a1[2] * s12 * v2
        h2 = -a2[0] * s02 * v0 - a2[1] * s12 * v1
        d0, d1, d2 = w0, float(qd[1]), float(qd[2])  # w0 = float(qd[0])
        t2 = h2
        t1 = h1 + t2
        return h0 + t1 + damp[0] * d0, t1 + damp[1] * d1, t2 + damp[2] * d2

    def gravity(self, q: FloatArray) -> FloatArray:
        if self.gravity_mps2 == (0.0, 0.0):
            return np.zeros(3)
        gvec = np.asarray(self.gravity_mps2, dtype=float)
        phi = _S @ q
        # d p_i / d phi_j = L_ij (cos phi_j, -sin phi_j); V = -Σ m_i g·p_i
        dproj = gvec[0] * np.cos(phi) - gvec[1] * np.sin(phi)
        m = np.asarray(self.mass_kg, dtype=float)
        g_phi = -(m @ self._lever) * dproj
        return np.asarray(_S.T @ g_phi, dtype=float)

    def potential(self, q: FloatArray) -> float:
        """Gravitational potential energy, J (for energy checks)."""
        gvec = np.asarray(self.gravity_mps2, dtype=float)
        phi = _S @ q
        e = np.stack([np.sin(phi), np.cos(phi)], axis=1)  # 3x2, unit heading of each link
        pos = self._lever @ e  # centre-of-mass positions, 3x2
        return float(-(np.asarray(self.mass_kg) * (pos @ gvec)).sum())


def diagonal_from_rigid(rigid: RigidModel, q_ref: ArrayLike | None = None) -> DiagonalModel:
    """The constant-diagonal model that matches diag(M(q_ref)) of a rigid model (q_ref default: zero)."""
    q0 = np.zeros(3) if q_ref is None else _vec3(q_ref, "diagonal_from_rigid q_ref")
    d = np.diag(rigid.mass_matrix(q0))
    return DiagonalModel(
        inertia_kgm2=(float(d[0]), float(d[1]), float(d[2])),
        damping_nms=rigid.damping_nms,
        link_m=rigid.link_m,
        coulomb_nm=rigid.coulomb_nm,
    )


def forward_dynamics(
    model: DynamicModel, q: FloatArray, qd: FloatArray, torque_nm: FloatArray, tip_force_n: FloatArray
) -> FloatArray:
    """q̈ of M q̈ + C q̇ + g + Jᵀ F = T, where F (N) is the force the tip exerts on the object."""
    rhs = torque_nm - model.bias(q, qd) - model.gravity(q) - jacobian(q, model.link_m).T @ tip_force_n
    return np.asarray(np.linalg.solve(model.mass_matrix(q), rhs), dtype=float)
