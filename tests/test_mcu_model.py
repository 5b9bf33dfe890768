"""MCU dynamic model checked against independent truths: finite differences, Lagrange terms, energy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cangrip.firmware_py.kinematics import tip
from cangrip.firmware_py.model import DiagonalModel, RigidModel, diagonal_from_rigid, forward_dynamics, jacobian

L = 0.04
RNG = np.random.default_rng(5)
QS = [RNG.uniform(-2.5, 2.5, 3) for _ in range(6)]


def com_positions(model: RigidModel, q: np.ndarray) -> np.ndarray:
    """Centre-of-mass positions (3x2, m), built link by link from the geometry (angles from +y)."""
    out = []
    base = np.zeros(2)
    heading = 0.0
    for i in range(3):
        heading += q[i]
        u = np.array([math.sin(heading), math.cos(heading)])
        out.append(base + model.com_m[i] * u)
        base = base + model.link_m * u
    return np.array(out)


def num_jac(f, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(len(q)):
        dq = np.zeros_like(q)
        dq[k] = h
        cols.append((np.asarray(f(q + dq)) - np.asarray(f(q - dq))) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("q", QS)
def test_fk_matches_link_chain_and_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    x = L * (math.sin(q[0]) + math.sin(q[0] + q[1]) + math.sin(q.sum()))
    y = L * (math.cos(q[0]) + math.cos(q[0] + q[1]) + math.cos(q.sum()))
    assert np.allclose(np.array(tip(q, L)), [x, y], atol=1e-15)
    assert np.allclose(jacobian(q, L), num_jac(lambda v: tip(v, L), q), atol=1e-9)


@pytest.mark.parametrize("q", QS)
def test_rigid_mass_matrix_is_sum_of_link_jacobians(q: np.ndarray) -> None:
    m = RigidModel()
    ref = np.diag(m.armature_kgm2).astype(float)
    jc = num_jac(lambda v: com_positions(m, v), q)  # 3 x 2 x 3
    for i in range(3):
        jv = jc[i]
        jw = np.array([[1.0 if k <= i else 0.0 for k in range(3)]])
        ref += m.mass_kg[i] * jv.T @ jv + m.inertia_kgm2[i] * jw.T @ jw
    assert np.allclose(m.mass_matrix(q), ref, rtol=1e-7, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(m.mass_matrix(q)) > 0)


@pytest.mark.parametrize("q", QS)
def test_rigid_coriolis_matches_christoffel_symbols_of_mass_matrix(q: np.ndarray) -> None:
    m = RigidModel(damping_nms=(0.0, 0.0, 0.0))
    qd = RNG.uniform(-5, 5, 3)
    dm = num_jac(m.mass_matrix, q)  # dM_ij / dq_k
    c = np.zeros(3)
    for i in range(3):
        for j in range(3):
            for k in range(3):
                c[i] += (dm[i, j, k] - 0.5 * dm[j, k, i]) * qd[j] * qd[k]
    assert np.allclose(m.bias(q, qd), c, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("q", QS)
def test_rigid_gravity_is_gradient_of_potential(q: np.ndarray) -> None:
    g = np.array([3.0, -9.81])
    m = RigidModel(gravity_mps2=(float(g[0]), float(g[1])))

    def potential(v: np.ndarray) -> float:
        return float(-(np.asarray(m.mass_kg) * (com_positions(m, v) @ g)).sum())

    grad = num_jac(lambda v: np.array([potential(v)]), q)[0]
    assert np.allclose(m.gravity(q), grad, rtol=1e-6, atol=1e-10)


def test_free_motion_conserves_energy() -> None:
    """No friction, no torque: kinetic + potential energy is constant along a solve_ivp trajectory."""
    m = RigidModel(damping_nms=(0.0, 0.0, 0.0), gravity_mps2=(0.0, -9.81))

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        return np.concatenate([y[3:], forward_dynamics(m, y[:3], y[3:], np.zeros(3), np.zeros(2))])

    def energy(y: np.ndarray) -> float:
        return 0.5 * y[3:] @ m.mass_matrix(y[:3]) @ y[3:] + m.potential(y[:3])

    y0 = np.array([0.4, -0.7, 1.1, 2.0, -3.0, 4.0])
    sol = solve_ivp(rhs, (0.0, 0.5), y0, rtol=1e-10, atol=1e-12, dense_output=False)
    e = [energy(sol.y[:, k]) for k in range(sol.y.shape[1])]
    scale = 0.5 * y0[3:] @ m.mass_matrix(y0[:3]) @ y0[3:]
    assert max(abs(v - e[0]) for v in e) < 1e-6 * scale
    assert np.ptp(sol.y[0]) > 0.1  # it did move


def test_tip_force_balanced_by_jacobian_transpose_virtual_work() -> None:
    """Static equilibrium: T = Jᵀ F gives q̈ = 0; the work T·δq equals F·δx for a small displacement."""
    m = RigidModel()
    q = np.array([0.3, 0.8, 0.6])
    f = np.array([1.5, -2.0])
    tau = jacobian(q, L).T @ f
    assert np.allclose(forward_dynamics(m, q, np.zeros(3), tau, f), 0.0, atol=1e-9)
    dq = np.array([1e-6, -2e-6, 1.5e-6])
    assert tau @ dq == pytest.approx(f @ (np.array(tip(q + dq, L)) - np.array(tip(q, L))), rel=1e-4)


def test_diagonal_model_is_constant_and_matches_rigid_diagonal_at_reference() -> None:
    r = RigidModel()
    d = diagonal_from_rigid(r)
    assert np.allclose(np.diag(d.mass_matrix(np.ones(3))), np.diag(r.mass_matrix(np.zeros(3))))
    assert np.allclose(d.mass_matrix(np.zeros(3)), d.mass_matrix(np.array([1.0, -2.0, 0.5])))
    dm = DiagonalModel((1e-4, 2e-4, 3e-4), (1e-3, 2e-3, 3e-3))
    assert np.allclose(dm.bias(np.zeros(3), np.array([1.0, 1.0, -2.0])), [1e-3, 2e-3, -6e-3])


def test_bad_shape_is_a_one_line_error() -> None:
    with pytest.raises(ValueError, match="q_ref: expected 3 joint values"):
        diagonal_from_rigid(RigidModel(), [0.1, 0.2])
