"""Finger dynamics of the plant against independent truths: FK, a numerically differentiated Lagrangian,
energy, closed-form step responses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip.hil_sim.plant import (
    ActuatorParams,
    FingerBase,
    FingerModel,
    LinkParams,
    Plant,
    PlantConfig,
    coriolis,
    coriolis_matrix,
    gravity,
    jacobian,
    mass_matrix,
    tip_position,
)

L = 0.04
RNG = np.random.default_rng(12345)
CONFIGS = [RNG.uniform(-math.pi, math.pi, 3) for _ in range(8)]
SPEEDS = [RNG.uniform(-6, 6, 3) for _ in range(8)]


# ---------------------------------------------------------------- an independent Lagrangian, written
# from the geometry only (link centres and absolute link angles), differentiated numerically.
def com_points(q: np.ndarray, l: float = L) -> np.ndarray:  # noqa: E741
    t1, t2, t3 = q
    a1, a2, a3 = t1, t1 + t2, t1 + t2 + t3
    m1 = np.array([l * math.sin(a1), l * math.cos(a1)])
    m2 = m1 + np.array([l * math.sin(a2), l * math.cos(a2)])
    c1 = 0.5 * m1
    c2 = m1 + 0.5 * np.array([l * math.sin(a2), l * math.cos(a2)])
    c3 = m2 + 0.5 * np.array([l * math.sin(a3), l * math.cos(a3)])
    return np.array([c1, c2, c3])


def com_velocities(q: np.ndarray, qd: np.ndarray, l: float = L) -> np.ndarray:  # noqa: E741
    # the time derivative of com_points by the chain rule: d/dt (l sin a) = l cos a * da/dt
    a = np.cumsum(q)
    w = np.cumsum(qd)
    seg = l * np.stack([np.cos(a) * w, -np.sin(a) * w], -1)
    return np.array([0.5 * seg[0], seg[0] + 0.5 * seg[1], seg[0] + seg[1] + 0.5 * seg[2]])


def lagrangian_T(q: np.ndarray, qd: np.ndarray, p: LinkParams) -> float:
    v = com_velocities(q, qd, p.link_length_m)
    omega = np.cumsum(qd)
    m, l = p.link_mass_kg, p.link_length_m  # noqa: E741
    return float(
        0.5 * m * (v**2).sum()
        + 0.5 * (m * l * l / 12) * (omega**2).sum()
        + 0.5 * p.rotor_inertia_kgm2 * (qd**2).sum()
    )


def lagrangian_V(q: np.ndarray, g: np.ndarray, p: LinkParams) -> float:
    return float(-(p.link_mass_kg * com_points(q) @ g).sum())


def numeric_M(q: np.ndarray, p: LinkParams) -> np.ndarray:
    # T is quadratic in qd, so M_ij = T(e_i + e_j) - T(e_i) - T(e_j) exactly
    e = np.eye(3)
    M = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            M[i, j] = lagrangian_T(q, e[i] + e[j], p) - lagrangian_T(q, e[i], p) - lagrangian_T(q, e[j], p)
    return M


P = LinkParams()
MODEL = FingerModel.from_params(P)


@pytest.mark.parametrize("q", CONFIGS)
def test_mass_matrix_is_the_hessian_of_the_kinetic_energy(q: np.ndarray) -> None:
    M = mass_matrix(q, MODEL)
    np.testing.assert_allclose(M, numeric_M(q, P), rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(M) > 0)


@pytest.mark.parametrize(("q", "qd"), list(zip(CONFIGS, SPEEDS, strict=True)))
def test_coriolis_matches_the_numerically_differentiated_lagrangian(q: np.ndarray, qd: np.ndarray) -> None:
    # Lagrange with no forces: d/dt(M qd) - dT/dq = M qdd + [dM/dt qd - dT/dq]; the bracket is C(q,qd)qd.
    h = 1e-5
    dMdt = (numeric_M(q + h * qd, P) - numeric_M(q - h * qd, P)) / (2 * h)
    dTdq = np.array(
        [(lagrangian_T(q + h * e, qd, P) - lagrangian_T(q - h * e, qd, P)) / (2 * h) for e in np.eye(3)]
    )
    expected = dMdt @ qd - dTdq
    np.testing.assert_allclose(coriolis(q, qd, MODEL), expected, rtol=1e-4, atol=1e-9)
    C = coriolis_matrix(q, qd, MODEL)
    np.testing.assert_allclose(C @ qd, coriolis(q, qd, MODEL), rtol=1e-12, atol=1e-15)
    skew = dMdt - 2 * C
    np.testing.assert_allclose(skew, -skew.T, atol=1e-8)


@pytest.mark.parametrize("q", CONFIGS)
def test_gravity_is_the_gradient_of_the_potential(q: np.ndarray) -> None:
    g = np.array([0.3, -9.81])
    h = 1e-6
    grad = np.array(
        [(lagrangian_V(q + h * e, g, P) - lagrangian_V(q - h * e, g, P)) / (2 * h) for e in np.eye(3)]
    )
    np.testing.assert_allclose(gravity(q, g, MODEL), grad, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("q", CONFIGS)
def test_jacobian_is_the_derivative_of_the_forward_kinematics(q: np.ndarray) -> None:
    t1, t2, t3 = q
    tip = [
        L * (math.sin(t1) + math.sin(t1 + t2) + math.sin(t1 + t2 + t3)),
        L * (math.cos(t1) + math.cos(t1 + t2) + math.cos(t1 + t2 + t3)),
    ]
    np.testing.assert_allclose(tip_position(q, L), tip, atol=1e-15)
    h = 1e-7
    num = np.stack(
        [(tip_position(q + h * e, L) - tip_position(q - h * e, L)) / (2 * h) for e in np.eye(3)], -1
    )
    np.testing.assert_allclose(jacobian(q, L), num, atol=1e-9)


def test_batched_calls_agree_with_single_calls() -> None:
    qs, vs = np.array(CONFIGS), np.array(SPEEDS)
    np.testing.assert_allclose(mass_matrix(qs, MODEL)[3], mass_matrix(qs[3], MODEL))
    np.testing.assert_allclose(coriolis(qs, vs, MODEL)[5], coriolis(qs[5], vs[5], MODEL))


# ---------------------------------------------------------------- the integrator inside the Plant
def free_plant(links: LinkParams, q0: np.ndarray, qd0: np.ndarray, **kw: object) -> Plant:
    cfg = PlantConfig(bases=(FingerBase.ccw(0.0, 0.0, 0.0),), links=links, obj=None, **kw)  # type: ignore[arg-type]
    p = Plant(cfg, seed=0, q0=q0[None, :])
    p.qd[:] = qd0
    return p


def energy(p: Plant, links: LinkParams) -> float:
    return lagrangian_T(p.q[0], p.qd[0], links)


def test_free_finger_conserves_energy_to_the_stated_accuracy() -> None:
    # docs/plant.md states: |dE|/E <= 1e-4 over 2 s at the default 16 substeps (h = 0.25 ms).
    links = LinkParams(viscous_Nms=0.0, coulomb_Nm=0.0)
    p = free_plant(links, np.array([0.3, 0.8, -0.5]), np.array([6.0, -4.0, 8.0]))
    e0 = energy(p, links)
    devs = []
    for _ in range(500):
        p.step([np.zeros(3)])
        devs.append(energy(p, links) / e0 - 1)
    assert max(abs(d) for d in devs) < 1e-4
    assert np.ptp(p.q[0]) > 0.1  # it really moved


def test_with_joint_friction_the_free_finger_only_loses_energy() -> None:
    links = LinkParams(viscous_Nms=2e-4, coulomb_Nm=2e-3)
    p = free_plant(links, np.array([0.3, 0.8, -0.5]), np.array([6.0, -4.0, 8.0]))
    e0 = energy(p, links)
    es = [e0]
    for _ in range(500):
        p.step([np.zeros(3)])
        es.append(energy(p, links))
    e = np.array(es)
    # never above any earlier value by more than the integrator's stated accuracy (1e-4 of E0)
    assert np.all(e <= np.minimum.accumulate(e) + 1e-4 * e0)
    assert e[-1] < 0.5 * e0


def test_diagonal_model_matches_the_closed_form_step_response() -> None:
    # M qdd + C qd = T, T a step: qd = T/c (1 - exp(-c t/m)), q = q0 + T/c (t - m/c (1 - exp(-c t/m)))
    m = np.array([3e-4, 1e-4, 3e-5])
    c = np.array([2e-3, 1e-3, 4e-4])
    links = LinkParams(
        model="diagonal", diag_inertia_kgm2=tuple(m), diag_damping_Nms=tuple(c), coulomb_Nm=0.0
    )
    torque = np.array([0.02, -0.01, 0.005])
    p = free_plant(links, np.zeros(3), np.zeros(3), actuator=ActuatorParams(time_constant_s=0.0))
    h = 0.004 / p.config.substeps
    for k in range(1, 101):
        p.step([torque])
        t = k * 0.004
        qd = torque / c * (1 - np.exp(-c * t / m))
        q = torque / c * (t - m / c * (1 - np.exp(-c * t / m)))
        # first-order (implicit Euler) velocity: error <= (T/m) h/2 (its max is (T/m) h/(2e));
        # position within one substep of motion
        assert np.all(np.abs(p.qd[0] - qd) <= 0.5 * h * np.abs(torque / m))
        assert np.all(np.abs(p.q[0] - q) <= h * np.abs(qd))


def test_actuator_lag_and_saturation_match_the_closed_form() -> None:
    # No damping: qdd = tau(t)/m with tau = T (1 - exp(-t/tc)), T saturated at 0.5 N*m
    m = np.array([3e-4, 1e-4, 3e-5])
    tc = 0.001
    links = LinkParams(
        model="diagonal", diag_inertia_kgm2=tuple(m), diag_damping_Nms=(0.0, 0.0, 0.0), coulomb_Nm=0.0
    )
    p = free_plant(links, np.zeros(3), np.zeros(3), actuator=ActuatorParams(time_constant_s=tc))
    cmd = np.array([2.0, -0.3, 0.1])  # the first is clipped to 0.5
    T = np.array([0.5, -0.3, 0.1])
    h = 0.004 / p.config.substeps
    for k in range(1, 6):
        p.step([cmd])
        t = k * 0.004
        qd = T / m * (t - tc * (1 - math.exp(-t / tc)))
        # the lag is discretised exactly; the velocity integral of a ZOH sum is within one substep of torque
        assert np.all(np.abs(p.qd[0] - qd) <= h * np.abs(T / m))
    np.testing.assert_allclose(p.state.torque_Nm[0], T * (1 - math.exp(-0.02 / tc)), rtol=1e-9)


def test_rigid_step_response_follows_the_mass_matrix_at_small_times() -> None:
    # From rest, qdd(0) = M(q0)^-1 T: after a short time qd ~ M^-1 T t (independent: the numeric Hessian)
    links = LinkParams(viscous_Nms=0.0, coulomb_Nm=0.0)
    q0 = np.array([0.2, 1.0, 0.4])
    torque = np.array([0.01, -0.004, 0.002])
    cfg_kw = {"actuator": ActuatorParams(time_constant_s=0.0), "dt_s": 0.0005, "substeps": 8}
    p = free_plant(links, q0, np.zeros(3), **cfg_kw)
    p.step([torque])
    expected = np.linalg.solve(numeric_M(q0, links), torque) * 0.0005
    np.testing.assert_allclose(p.qd[0], expected, rtol=2e-2)


@pytest.mark.parametrize("model", ["rigid", "diagonal"])
def test_the_plant_accelerates_as_model_terms_say(model: str) -> None:
    # one tiny tick of the (compiled) plant from a moving state, gravity on and rotated base:
    # (qd1 - qd0)/dt ~ M^-1 (T - c - g), the terms from the pure functions an MCU would use
    from cangrip.hil_sim.plant import model_terms
    from cangrip.hil_sim.plant.dynamics import rotation

    links = LinkParams(coulomb_Nm=0.0, model=model)  # type: ignore[arg-type]
    q0, qd0 = np.array([0.4, 0.9, -0.7]), np.array([2.0, -3.0, 4.0])
    torque = np.array([0.05, -0.02, 0.01])
    base = FingerBase.ccw(0.01, -0.02, 0.6)
    gw = np.array([0.0, -9.81])
    dt = 1e-6
    cfg = PlantConfig(
        bases=(base,), links=links, obj=None, gravity_mps2=(0.0, -9.81), dt_s=dt, substeps=1,
        actuator=ActuatorParams(time_constant_s=0.0),
    )  # fmt: skip
    p = Plant(cfg, seed=0, q0=q0[None, :])
    p.qd[:] = qd0
    p.step([torque])
    g_f = rotation(base.angle_rad).T @ gw
    M, c, g = model_terms(links, q0, qd0, g_f)
    expected = np.linalg.solve(M, torque - c - g)
    np.testing.assert_allclose((p.qd[0] - qd0) / dt, expected, rtol=1e-4)
