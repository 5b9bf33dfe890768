"""Pure RRR finger mechanics (angles from +y towards +x): M(q), C(q,qd)qd, g(q); the tip and its Jacobian are
the shared kinematics' (:mod:`firmware_py.kinematics.geometry`, batch forms).

Every function accepts one finger (``q`` of shape (3,)) or a batch (shape (n, 3)); lengths in m,
angles in rad, masses in kg, torques in N*m. The equation of motion in the finger frame is

    M(q) qdd + C(q, qd) qd + g(q) + J(q)^T F = T

with F the force the fingertip exerts on the object (paper eq. 5, D(q) = J(q)^T).

Derivation (Lagrange, by hand). With absolute link headings phi_a = q_1 + ... + q_a and
e(phi) = (sin phi, cos phi), e'(phi) = (cos phi, -sin phi), the centre of link i is
p_i = sum_{a<i} l e(phi_a) + (l/2) e(phi_i), so its velocity is sum_a r_ia e'(phi_a) phid_a with
r_ia = l (a < i), l/2 (a = i), 0 (a > i). Since e'(a).e'(b) = cos(a - b), the kinetic energy is
T = 1/2 phid^T H(phi) phid, H_ab = h_ab cos(phi_a - phi_b), h_ab = sum_i m_i r_ia r_ib + delta_ab I_a.
Lagrange's equations in phi give H phidd + c_phi = Q_phi with c_phi_a = sum_b h_ab sin(phi_a - phi_b)
phid_b^2. With phi = S q (S lower-triangular ones) and the reflected rotor inertias J_r:
M(q) = S^T H S + diag(J_r), C(q, qd) qd = S^T c_phi. Gravity (a plane vector g): the potential is
-sum_i m_i g.p_i, so g(q) = -S^T G_phi with G_phi_a = (sum_i m_i r_ia) g.e'(phi_a).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cangrip.firmware_py.kinematics.geometry import fk_batch, jacobian_batch
from cangrip.hil_sim.plant.config import LinkParams

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FingerModel:
    """Constants of one finger model, precomputed from :class:`LinkParams`.

    ``h`` is the 3x3 matrix h_ab of the module docstring (kg*m^2), ``gcoef`` the first moments
    sum_i m_i r_ia (kg*m), ``rotor`` the reflected rotor inertias (kg*m^2).
    """

    link_length_m: float
    h: Array
    gcoef: Array
    rotor: Array

    @classmethod
    def from_params(cls, p: LinkParams) -> FingerModel:
        link_m, m = p.link_length_m, p.link_mass_kg
        r = np.array(
            [[link_m / 2, 0.0, 0.0], [link_m, link_m / 2, 0.0], [link_m, link_m, link_m / 2]]
        )  # r[i, a]
        masses = np.full(3, m)
        h = np.einsum("i,ia,ib->ab", masses, r, r) + np.eye(3) * (m * link_m * link_m / 12.0)
        gcoef = masses @ r
        return cls(link_m, h, gcoef, np.full(3, p.rotor_inertia_kgm2))


_DEFAULT_MODEL: FingerModel | None = None


def _default(model: FingerModel | None) -> FingerModel:
    """The given model, or the default finger's (``LinkParams()``)."""
    global _DEFAULT_MODEL
    if model is not None:
        return model
    if _DEFAULT_MODEL is None:
        _DEFAULT_MODEL = FingerModel.from_params(LinkParams())
    return _DEFAULT_MODEL


def _rsum_last(x: Array) -> Array:
    """(S^T x) along the last axis: y_i = sum_{a >= i} x_a."""
    return np.flip(np.cumsum(np.flip(x, -1), -1), -1)


def headings(q: Array) -> Array:
    """Absolute link headings phi_a = q_1 + ... + q_a, rad."""
    return np.cumsum(q, axis=-1)


def tip_position(q: Array, link_m: float) -> Array:
    """Fingertip position in the finger frame, m (paper eq. 3): shape (..., 2) (the shared kinematics)."""
    return fk_batch(q, link_m)


def jacobian(q: Array, link_m: float) -> Array:
    """Tip Jacobian d(tip)/dq in the finger frame, m/rad: shape (..., 2, 3) (the shared kinematics)."""
    return jacobian_batch(q, link_m)


def mass_matrix(q: Array, model: FingerModel | None = None) -> Array:
    """Rigid-body joint-space inertia M(q), kg*m^2: shape (..., 3, 3), symmetric positive definite."""
    model = _default(model)
    phi = headings(q)
    H = model.h * np.cos(phi[..., :, None] - phi[..., None, :])
    # S^T H S: reverse cumulative sums over both axes.
    M = np.flip(np.cumsum(np.cumsum(np.flip(H, (-1, -2)), -1), -2), (-1, -2))
    return M + np.diag(model.rotor)


def coriolis(q: Array, qd: Array, model: FingerModel | None = None) -> Array:
    """Coriolis/centrifugal torque vector C(q, qd) qd, N*m: shape (..., 3)."""
    model = _default(model)
    phi = headings(q)
    phid = headings(qd)
    sinm = np.sin(phi[..., :, None] - phi[..., None, :])
    c_phi = np.einsum("ab,...ab,...b->...a", model.h, sinm, phid * phid)
    return _rsum_last(c_phi)


def coriolis_matrix(q: Array, qd: Array, model: FingerModel | None = None) -> Array:
    """A Coriolis matrix C(q, qd) (N*m*s/rad, shape (..., 3, 3)) with C qd = :func:`coriolis` and
    dM/dt - 2C skew-symmetric: C = S^T C_phi S with C_phi_ab = h_ab sin(phi_a - phi_b) phid_b."""
    model = _default(model)
    phi = headings(q)
    phid = headings(qd)
    Cp = model.h * np.sin(phi[..., :, None] - phi[..., None, :]) * phid[..., None, :]
    return np.flip(np.cumsum(np.cumsum(np.flip(Cp, (-1, -2)), -1), -2), (-1, -2))


def gravity(q: Array, g_finger: Array, model: FingerModel | None = None) -> Array:
    """Gravity torque g(q), N*m, for the plane gravity vector ``g_finger`` (m/s^2, finger frame)."""
    model = _default(model)
    phi = headings(q)
    g = np.asarray(g_finger, dtype=float)
    g_phi = model.gcoef * (g[..., 0:1] * np.cos(phi) - g[..., 1:2] * np.sin(phi))
    return -_rsum_last(g_phi)


def kinetic_energy(q: Array, qd: Array, model: FingerModel | None = None) -> Array:
    """1/2 qd^T M(q) qd, J."""
    model = _default(model)
    M = mass_matrix(q, model)
    return 0.5 * np.einsum("...i,...ij,...j->...", qd, M, qd)


def potential_energy(q: Array, g_finger: Array, model: FingerModel | None = None) -> Array:
    """Gravity potential -sum m_i g.p_i (zero at the base), J."""
    model = _default(model)
    phi = headings(q)
    g = np.asarray(g_finger, dtype=float)
    # sum_i m_i p_i = sum_a gcoef_a e(phi_a)
    px = (model.gcoef * np.sin(phi)).sum(-1)
    py = (model.gcoef * np.cos(phi)).sum(-1)
    return -(g[..., 0] * px + g[..., 1] * py)


def rotation(angle_rad: float | Array) -> Array:
    """Counter-clockwise rotation matrix (or a stack of them), shape (..., 2, 2)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def model_terms(
    params: LinkParams, q: Array, qd: Array, g_finger: Array | None = None
) -> tuple[Array, Array, Array]:
    """The smooth terms of the plant's equation of motion for ``params.model``:
    ``(M, c, g)`` with M qdd + c + g + J^T F + (Coulomb friction) = T.

    "rigid": M(q), c = C(q, qd) qd + viscous * qd, g = g(q). "diagonal" (paper eq. 5 with constant
    diagonal M and C): M = diag(diag_inertia), c = diag(diag_damping) qd, g = g(q) of the rigid links
    (zero when ``g_finger`` is None, i.e. gravity off). This is what an inverse-model controller needs.
    """
    q = np.asarray(q, dtype=float)
    qd = np.asarray(qd, dtype=float)
    model = FingerModel.from_params(params)
    grav = np.zeros_like(q) if g_finger is None else gravity(q, np.asarray(g_finger, dtype=float), model)
    if params.model == "rigid":
        return mass_matrix(q, model), coriolis(q, qd, model) + params.viscous_Nms * qd, grav
    M = np.broadcast_to(np.diag(params.diag_inertia_kgm2), (*q.shape[:-1], 3, 3)).copy()
    return M, np.asarray(params.diag_damping_Nms) * qd, grav
