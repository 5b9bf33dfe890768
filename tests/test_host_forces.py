"""Force distribution checked against the object's equilibrium equations, the friction cones and an
exact reference optimum (the test's own world-frame formulation, solved by a finite enumeration of
vertices / active sets, not by a search), plus infeasible cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cangrip.hil_sim.geometry import Box, Contact, Disc, FingerBase, Grasp, knuckle_configuration, make_grasp
from cangrip.host.forces import ForceDistributor, ForceStatus, Method

G = np.array([0.0, -9.81])
R = 0.025
M = 0.1
TOL = 1e-6


def rot(th: float) -> np.ndarray:
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def known_contacts(n: int, shape: str, theta: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Contact offsets from the centre and inward normals in the world, written out by hand for the
    make_grasp placement (finger i at polar angle pi + 2 pi i / n), and the object's inertia."""
    if shape == "disc":
        ang = math.pi + 2 * math.pi * np.arange(n) / n + theta
        u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return R * u, -u, 0.5 * M * R**2
    h = 0.025  # the default Box(): a 5 cm square
    if n == 2:
        p = np.array([[-h, 0.0], [h, 0.0]])
        nrm = np.array([[1.0, 0.0], [-1.0, 0.0]])
    else:  # rays at 180, 300 and 60 degrees: left face, bottom face, top face
        off = h * math.cos(math.radians(60)) / math.sin(math.radians(60))
        p = np.array([[-h, 0.0], [off, -h], [off, h]])
        nrm = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    inertia = M * ((2 * h) ** 2 + (2 * h) ** 2) / 12
    return p @ rot(theta).T, nrm @ rot(theta).T, inertia


def check_equilibrium_and_cones(forces: np.ndarray, p: np.ndarray, nrm: np.ndarray, acc: np.ndarray,
                                inertia: float, mu: float, f_min: float, f_max: float) -> None:
    total_f = forces.sum(axis=0)
    total_m = float(np.sum(p[:, 0] * forces[:, 1] - p[:, 1] * forces[:, 0]))
    np.testing.assert_allclose(total_f, M * acc[:2] - M * G, atol=TOL)  # sum F = m a - m g
    assert total_m == pytest.approx(inertia * acc[2], abs=1e-8)  # sum p x F = I alpha
    for f, nv in zip(forces, nrm, strict=True):
        fn = float(f @ nv)
        ft = float(f @ np.array([-nv[1], nv[0]]))
        assert fn >= f_min - TOL
        assert fn <= f_max + TOL
        assert abs(ft) <= mu * fn + TOL


CASES = [
    (np.array([0.0, 0.0, 0.0]), 0.0),
    (np.array([0.3, -0.5, 2.0]), 0.4),
    (np.array([-1.0, 2.0, -5.0]), -1.2),
]


@pytest.mark.parametrize("method", [Method.QP, Method.LP])
@pytest.mark.parametrize("shape", ["disc", "box"])
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize(("acc", "theta"), CASES)
def test_holds_against_gravity(method: Method, shape: str, n: int, acc: np.ndarray, theta: float) -> None:
    grasp = make_grasp(n, Disc(R) if shape == "disc" else Box(), mass_kg=M, mu=0.8)
    dist = ForceDistributor(grasp, f_min_n=0.2, f_max_n=10.0, gravity_mps2=(0.0, -9.81), method=method)
    res = dist.solve(acc, theta_rad=theta)
    assert res.status is ForceStatus.OPTIMAL, res.message
    assert res.forces_n is not None
    p, nrm, inertia = known_contacts(n, shape, theta)
    check_equilibrium_and_cones(res.forces_n, p, nrm, acc, inertia, 0.8, 0.2, 10.0)


def reference_optimum(p: np.ndarray, nrm: np.ndarray, wrench: np.ndarray, mu: float, f_min: float,
                      f_max: float, quadratic: bool) -> float:
    """The same problem written in world-frame forces x = (F_1, ..., F_n), solved exactly by enumeration.

    A x = wrench (3 rows), G x <= h (per contact: f_min <= n.F <= f_max, |t.F| <= mu n.F), a bounded set.
    LP (sum n.F): the optimum is attained at a vertex, where 2n - 3 inequalities with A make a regular
    system: every choice is solved and the feasible ones compared. QP (sum |F|^2, strictly convex): the
    optimum is the minimum-norm point of the affine set of its active constraints (KKT: x is a combination
    of their rows), reducible to a linearly independent subset of at most 2n - 3 of them: every subset's
    minimum-norm point is computed and the feasible ones compared. Either way the minimum over the feasible
    candidates is the optimum (each is a feasible point, and the optimum is one of them).
    """
    n = len(p)
    tng = np.stack([-nrm[:, 1], nrm[:, 0]], axis=1)
    a = np.zeros((3, 2 * n))
    g = np.zeros((4 * n, 2 * n))
    h = np.zeros(4 * n)
    for i in range(n):
        sl = slice(2 * i, 2 * i + 2)
        a[0, 2 * i] = a[1, 2 * i + 1] = 1.0
        a[2, sl] = [-p[i, 1], p[i, 0]]  # p x F
        g[4 * i, sl], h[4 * i] = -nrm[i], -f_min
        g[4 * i + 1, sl], h[4 * i + 1] = nrm[i], f_max
        g[4 * i + 2, sl] = tng[i] - mu * nrm[i]
        g[4 * i + 3, sl] = -tng[i] - mu * nrm[i]
    cost_lp = nrm.ravel()
    sizes = [2 * n - 3] if not quadratic else range(2 * n - 2)
    best = math.inf
    for k in sizes:
        for w_set in itertools.combinations(range(4 * n), k):
            m = np.vstack([a, g[list(w_set)]])
            rhs = np.concatenate([wrench, h[list(w_set)]])
            if np.linalg.matrix_rank(m, tol=1e-9) < len(m):
                continue
            x = m.T @ np.linalg.solve(m @ m.T, rhs)  # the minimum-norm point (the vertex when m is square)
            if np.max(g @ x - h) > 1e-9 or np.max(np.abs(a @ x - wrench)) > 1e-9:
                continue
            best = min(best, float(x @ x) if quadratic else float(cost_lp @ x))
    assert math.isfinite(best), "no feasible candidate: the case has no distribution"
    return best


@pytest.mark.parametrize("method", [Method.QP, Method.LP])
@pytest.mark.parametrize(("n", "shape"), [(2, "disc"), (3, "disc"), (3, "box")])
def test_cost_is_optimal_against_an_exact_enumeration(method: Method, n: int, shape: str) -> None:
    grasp = make_grasp(n, Disc(R) if shape == "disc" else Box(), mass_kg=M)
    dist = ForceDistributor(grasp, gravity_mps2=(0.0, -9.81), method=method)
    acc, theta = np.array([0.5, 1.0, 3.0]), 0.3
    res = dist.solve(acc, theta_rad=theta)
    assert res.ok and res.forces_n is not None
    p, nrm, inertia = known_contacts(n, shape, theta)
    assert res.cone_margin == dist.cone_margin == 0.3  # feasible inside the reduced cones
    mu = 0.8 * (1.0 - dist.cone_margin)  # the cone the set-points keep inside
    check_equilibrium_and_cones(res.forces_n, p, nrm, acc, inertia, mu, dist.f_min_n, 10.0)
    wrench = np.array([M * acc[0] - M * G[0], M * acc[1] - M * G[1], inertia * acc[2]])
    ref = reference_optimum(p, nrm, wrench, mu, dist.f_min_n, 10.0, method is Method.QP)
    f = res.forces_n
    mine = float(np.sum(f * f)) if method is Method.QP else float(np.sum(f * nrm))
    assert mine == pytest.approx(ref, rel=1e-6, abs=1e-7)  # two-sided: the reference is exact
    assert res.cost == pytest.approx(mine, rel=1e-9)


def test_qp_setpoints_are_continuous_in_time() -> None:
    """A small change of the demanded acceleration moves the QP's forces by a proportionally small
    amount (the QP optimum is unique and Lipschitz in the right-hand side)."""
    dist = ForceDistributor(make_grasp(3), gravity_mps2=(0.0, -9.81))
    acc = np.array([0.2, 0.1, 1.0])
    base = dist.solve(acc, 0.1).forces_n
    step = dist.solve(acc + np.array([1e-3, 0.0, 0.0]), 0.1).forces_n
    assert base is not None and step is not None
    assert float(np.max(np.abs(step - base))) < 1e-3  # a 1e-4 N change in m*a_x


def vertex_min(direction: np.ndarray, p: np.ndarray, nrm: np.ndarray, mu: float, f_min: float,
               f_max: float) -> float:
    """min of direction . W(F) over every force inside the cones and limits: the feasible set of each
    contact is the quadrilateral a n + b t, a in [f_min, f_max], |b| <= mu a, so the min is attained at
    one of its 4 vertices, contact by contact."""
    total = 0.0
    for pi, ni in zip(p, nrm, strict=True):
        ti = np.array([-ni[1], ni[0]])
        vals = []
        for a in (f_min, f_max):
            for b in (-mu * a, mu * a):
                f = a * ni + b * ti
                vals.append(direction @ np.array([f[0], f[1], pi[0] * f[1] - pi[1] * f[0]]))
        total += min(vals)
    return total


@pytest.mark.parametrize("method", [Method.QP, Method.LP])
@pytest.mark.parametrize(("mu", "margin", "feasible", "kept"), [
    (0.048, 0.0, False, 0.0), (0.020, 0.0, False, 0.0), (0.050, 0.0, True, 0.0),
    (0.048, 0.3, False, 0.0), (0.069, 0.3, True, 0.0), (0.050, 0.3, True, 0.0), (0.071, 0.3, True, 0.3),
])
def test_friction_threshold_two_fingers(method: Method, mu: float, margin: float, feasible: bool,
                                        kept: float) -> None:
    """Two horizontal fingers hold a disc against gravity iff 2 mu F_max >= m g (mu >= 0.04905); inside a
    30 % safety margin iff 2 (1 - 0.3) mu F_max >= m g (mu >= 0.04905 / 0.7 = 0.07007). Between the two
    the distributor falls back to the full cones (cone_margin 0 in the result)."""
    grasp = make_grasp(2, Disc(R), mass_kg=M, mu=mu)
    dist = ForceDistributor(grasp, f_min_n=0.2, f_max_n=10.0, gravity_mps2=(0.0, -9.81), method=method,
                            cone_margin=margin)
    res = dist.solve((0.0, 0.0, 0.0))
    p, nrm, inertia = known_contacts(2, "disc", 0.0)
    mu_eff = (1.0 - kept) * mu
    if feasible:
        assert res.ok and res.forces_n is not None, res.message
        assert res.cone_margin == kept
        check_equilibrium_and_cones(res.forces_n, p, nrm, np.zeros(3), inertia, mu_eff, 0.2, 10.0)
        return
    assert res.status is ForceStatus.INFEASIBLE
    assert res.forces_n is None
    assert "infeasible" in res.message.lower() or "inconsistent" in res.message
    cert = res.certificate
    assert cert is not None and cert.violation > 1e-3
    d = np.array(cert.direction)
    required = d @ np.array([0.0, M * 9.81, 0.0])
    assert cert.required == pytest.approx(required, abs=1e-9)
    # every achievable wrench lies on the far side of the hyperplane; the required one does not
    achievable = vertex_min(d, p, nrm, mu_eff, 0.2, 10.0)
    assert achievable >= cert.bound - 1e-9
    assert required < cert.bound - 1e-6


def test_lowered_force_limit_of_one_finger_is_respected() -> None:
    dist = ForceDistributor(make_grasp(3), gravity_mps2=(0.0, -9.81), f_min_n=0.2, cone_margin=0.0)
    res = dist.solve((0.0, 0.5, 0.0), f_max_n=[10.0, 0.5, 10.0])
    assert res.ok and res.forces_n is not None
    p, nrm, inertia = known_contacts(3, "disc", 0.0)
    assert float(res.forces_n[1] @ nrm[1]) <= 0.5 + TOL
    check_equilibrium_and_cones(res.forces_n, p, nrm, np.array([0.0, 0.5, 0.0]), inertia, 0.8, 0.2, 10.0)


def test_inactive_finger_carries_nothing_and_single_finger_cannot_hold() -> None:
    grasp = make_grasp(3, Disc(R))
    dist = ForceDistributor(grasp, gravity_mps2=(0.0, -9.81))
    for keep in range(3):
        active = [i == keep for i in range(3)]
        res = dist.solve((0.0, 0.0, 0.0), active=active)
        # one disc contact: its force must pass through the centre (zero moment), i.e. be purely
        # normal, and no normal of this grasp is vertical: no distribution exists
        assert res.status is ForceStatus.INFEASIBLE, res.message
        assert res.certificate is not None and res.certificate.violation > 0
    # a finger under the disc alone can: its pure normal force is vertical
    under = Grasp(Disc(R), (FingerBase((0.0, -0.085), 0.0),),
                  (Contact((0.0, -R), (0.0, 1.0)),), mass_kg=M)
    res = ForceDistributor(under, gravity_mps2=(0.0, -9.81)).solve((0.0, 0.0, 0.0))
    assert res.ok and res.forces_n is not None
    np.testing.assert_allclose(res.forces_n[0], [0.0, M * 9.81], atol=1e-9)


def test_two_of_three_fingers_with_one_lost() -> None:
    dist = ForceDistributor(make_grasp(3), gravity_mps2=None, f_min_n=0.2, cone_margin=0.0)
    res = dist.solve((0.2, 0.0, 0.0), active=[True, True, False])
    assert res.ok and res.forces_n is not None
    np.testing.assert_array_equal(res.forces_n[2], [0.0, 0.0])
    p, nrm, _ = known_contacts(3, "disc", 0.0)
    f = res.forces_n
    np.testing.assert_allclose(f.sum(axis=0), [M * 0.2, 0.0], atol=TOL)  # no gravity: sum F = m a
    assert float(np.sum(p[:, 0] * f[:, 1] - p[:, 1] * f[:, 0])) == pytest.approx(0.0, abs=1e-9)
    for fi, ni in zip(f[:2], nrm[:2], strict=True):
        ti = np.array([-ni[1], ni[0]])
        assert fi @ ni >= 0.2 - TOL and abs(fi @ ti) <= 0.8 * (fi @ ni) + TOL


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"f_min_n": -1.0}, "f_min_n"),
    ({"f_max_n": [1.0, 2.0]}, "f_max_n"),
    ({"gravity_mps2": (0.0, math.nan)}, "gravity_mps2"),
    ({"cone_margin": 1.0}, "cone_margin"),
    ({"cone_margin": -0.1}, "cone_margin"),
])
def test_bad_arguments_name_the_field(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ForceDistributor(make_grasp(3), **kwargs)  # type: ignore[arg-type]


def test_bad_solve_input_names_the_field() -> None:
    dist = ForceDistributor(make_grasp(3))
    with pytest.raises(ValueError, match="accel"):
        dist.solve((0.0, math.inf, 0.0))
    with pytest.raises(ValueError, match="active"):
        dist.solve((0.0, 0.0, 0.0), active=[True])


def jac_notes(q: tuple[float, float, float], link: float = 0.04) -> np.ndarray:
    """The tip Jacobian as docs/explanation/algorithm.md writes it (angles from +y)."""
    a1, a2, a3 = q[0], q[0] + q[1], q[0] + q[1] + q[2]
    c1, c12, c123 = math.cos(a1), math.cos(a2), math.cos(a3)
    s1, s12, s123 = math.sin(a1), math.sin(a2), math.sin(a3)
    return link * np.array([[c1 + c12 + c123, c12 + c123, c123],
                            [-(s1 + s12 + s123), -(s12 + s123), -s123]])


def joint_torques(grasp: Grasp, qs: list[tuple[float, float, float]], forces: np.ndarray) -> np.ndarray:
    """tau_i = J_i^T F_i, with F_i taken into finger i's base frame (+y axis at heading h)."""
    out = []
    for b, q, f in zip(grasp.bases, qs, forces, strict=True):
        h = b.heading_rad
        x_axis, y_axis = np.array([math.cos(h), -math.sin(h)]), np.array([math.sin(h), math.cos(h)])
        out.append(jac_notes(q).T @ np.array([f @ x_axis, f @ y_axis]))
    return np.array(out)


@pytest.mark.parametrize("method", [Method.QP, Method.LP])
def test_actuator_torque_limit_binds_and_keeps_equilibrium(method: Method) -> None:
    """A fast spin (300 rad/s^2) needs about 0.053 N*m at some joint when unconstrained; with a
    0.05 N*m limit every free joint stays within it and the object still gets its wrench; with
    0.02 N*m no distribution exists."""
    grasp = make_grasp(3, Disc(R), mass_kg=M)
    qs = [knuckle_configuration(t) for t in grasp.tip_targets((0.0, 0.0, 0.0))]
    acc = np.array([2.0, 1.0, 300.0])
    p, nrm, inertia = known_contacts(3, "disc", 0.0)
    paper = {"f_min_n": 0.2, "cone_margin": 0.0}  # the figures above are for the paper's cone and squeeze
    free = ForceDistributor(grasp, gravity_mps2=(0.0, -9.81), method=method, **paper).solve(acc)
    assert free.ok and free.forces_n is not None
    assert np.max(np.abs(joint_torques(grasp, qs, free.forces_n))) > 0.052
    limited = ForceDistributor(grasp, gravity_mps2=(0.0, -9.81), method=method, tau_max_nm=0.05, **paper)
    res = limited.solve(acc, joint_angles_rad=qs)
    assert res.ok and res.forces_n is not None, res.message
    assert np.max(np.abs(joint_torques(grasp, qs, res.forces_n))) <= 0.05 + 1e-9
    check_equilibrium_and_cones(res.forces_n, p, nrm, acc, inertia, 0.8, limited.f_min_n, 10.0)
    tight = ForceDistributor(grasp, gravity_mps2=(0.0, -9.81), method=method, tau_max_nm=0.02, **paper)
    bad = tight.solve(acc, joint_angles_rad=qs)
    assert bad.status is ForceStatus.INFEASIBLE and bad.forces_n is None
    assert bad.certificate is not None and bad.certificate.violation > 0
    # a seized joint carries its own load: blocking every joint lifts the torque rows
    all_blocked = [(True, True, True)] * 3
    res = tight.solve(acc, joint_angles_rad=qs, blocked=all_blocked)
    assert res.ok


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    n=st.integers(2, 8),
    shape_is_disc=st.booleans(),
    mu=st.floats(0.05, 1.2),
    first=st.floats(-math.pi, math.pi),
    acc=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-2000, 2000)),
    theta=st.floats(-math.pi, math.pi),
    f_max=st.floats(0.5, 10.0),
)
def test_any_grasp_either_balances_inside_the_cones_or_proves_it_cannot(
        n: int, shape_is_disc: bool, mu: float, first: float, acc: tuple[float, float, float], theta: float,
        f_max: float) -> None:
    """Random grasps and demands: an OPTIMAL answer meets the equilibrium equations and every cone and
    limit (checked with the test's own rotation of the object-frame contacts); an INFEASIBLE one carries
    a separating hyperplane that the cone vertices confirm; QP and LP agree on which it is."""
    grasp = make_grasp(n, Disc(R) if shape_is_disc else Box(0.03, 0.02), mass_kg=M, mu=mu,
                       first_angle_rad=first)
    rot_t = rot(theta)
    p = np.array([rot_t @ np.asarray(c.point_m) for c in grasp.contacts])
    nrm = np.array([rot_t @ np.asarray(c.normal) for c in grasp.contacts])
    accel = np.array(acc)
    wrench = np.array([M * accel[0] - M * G[0], M * accel[1] - M * G[1], grasp.inertia * accel[2]])
    statuses = []
    for method in (Method.QP, Method.LP):
        dist = ForceDistributor(grasp, f_min_n=0.2, f_max_n=f_max, gravity_mps2=(0.0, -9.81), method=method)
        res = dist.solve(accel, theta_rad=theta)
        statuses.append(res.status)
        mu_eff = (1.0 - res.cone_margin) * mu  # the cones the result keeps inside (full ones if infeasible)
        if res.ok:
            assert res.forces_n is not None
            check_equilibrium_and_cones(res.forces_n, p, nrm, accel, grasp.inertia, mu_eff, 0.2, f_max)
        else:
            assert res.status is ForceStatus.INFEASIBLE, res.message
            assert res.forces_n is None and res.certificate is not None
            d = np.array(res.certificate.direction)
            assert vertex_min(d, p, nrm, mu_eff, 0.2, f_max) >= res.certificate.bound - 1e-7
            assert d @ wrench < res.certificate.bound
    assert statuses[0] is statuses[1]


@pytest.mark.parametrize("method", [Method.QP, Method.LP])
def test_two_fingers_120_degrees_apart_fall_back_to_the_full_cone(method: Method) -> None:
    """Two contacts of a disc 120 degrees apart hold it at rest (no gravity) only with F_1 = -F_3 along
    the chord between them, which makes 30 degrees with each normal: |t.F| / n.F = tan 30 = 0.577. That
    is inside mu = 0.8 but outside the 30 % margin's 0.56: the distributor uses the full cones and says so;
    with a 25 % margin (0.6) the reduced cones suffice."""
    grasp = make_grasp(3, Disc(R), mass_kg=M, mu=0.8)
    p, nrm, _ = known_contacts(3, "disc", 0.0)
    for margin, kept in ((0.3, 0.0), (0.25, 0.25)):
        dist = ForceDistributor(grasp, gravity_mps2=None, method=method, cone_margin=margin)
        res = dist.solve((0.0, 0.0, 0.0), active=[False, True, True])
        assert res.ok and res.forces_n is not None, res.message
        assert res.cone_margin == kept
        assert ("full cones" in res.message) is (kept == 0.0)
        f = res.forces_n
        np.testing.assert_allclose(f[1] + f[2], [0.0, 0.0], atol=1e-9)
        chord = (p[2] - p[1]) / np.linalg.norm(p[2] - p[1])
        assert abs(float(f[1] @ np.array([-chord[1], chord[0]]))) < 1e-9  # along the chord
        for i in (1, 2):
            t = np.array([-nrm[i][1], nrm[i][0]])
            assert abs(f[i] @ t) / (f[i] @ nrm[i]) == pytest.approx(math.tan(math.radians(30)), abs=1e-7)
    tight = ForceDistributor(make_grasp(3, Disc(R), mass_kg=M, mu=0.5), gravity_mps2=None, method=method)
    bad = tight.solve((0.0, 0.0, 0.0), active=[False, True, True])  # tan 30 > 0.5: no cone holds it
    assert bad.status is ForceStatus.INFEASIBLE and bad.certificate is not None
