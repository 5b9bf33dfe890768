"""Contact-force distribution: the fingertip forces (world frame, N) that realise the object's motion.

The problem (paper eqs. 9-13, as corrected in docs/explanation/algorithm.md, "The force distribution"):
find the forces ``F_i`` that finger i exerts ON the object at contact point ``p_i`` (object centre to contact,
m) such that

    sum_i F_i = m * a - m * g          (force balance, N; g only when gravity is enabled)
    sum_i p_i x F_i = I0 * alpha        (moment about the centre, N*m; p x F = p_x F_y - p_y F_x)

inside each contact's friction cone and force limits (eq. 12, exact in the plane):

    n_i.F_i >= f_min,   |t_i.F_i| <= (1 - margin) mu_i n_i.F_i,   n_i.F_i <= F_max_i

minimising either the paper's linear cost ``sum n_i.F_i`` (the total squeeze, an LP solved by
``scipy.optimize.linprog(method="highs")``) or ``sum |F_i|^2`` (a strictly convex QP solved by
``quadprog``'s dual active-set method: unique, so the set-points are continuous in time, and faster
than linprog here; the default, as that section recommends).

The unknowns are each force's normal and tangential components in the OBJECT frame, where contact points
and normals are constant: the constraint matrices are built once per grasp (and per set of active
fingers) and only the right-hand side changes per tick (the desired wrench rotated into the object
frame, and the per-finger force limits).

The squeeze ``f_min`` and the friction-cone safety margin keep every set-point inside the cones with room to
spare, as a real grasp planner does: the fingers realise the set-points only approximately (the MCUs feed
them forward through J^T under a stiff position loop, on compliant contacts), and a set-point ON the
cone's edge (where ``min sum |F|^2`` puts every contact that carries a tangential load) slips at the
first deviation. docs/host.md, "Squeeze and friction margin", gives the measurements behind the defaults.

When no distribution exists the result says INFEASIBLE and carries a certificate from a phase-1 LP
(HiGHS): the minimal total constraint violation and a separating direction ``y`` in wrench space such
that every wrench the contacts can produce within their cones and limits has ``y.W >= bound`` while the
required wrench has ``y.w < bound`` (a Farkas-type dual certificate). No forces are returned then.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import quadprog
from numpy.typing import NDArray

from cangrip.firmware_py.kinematics import jacobian
from cangrip.hil_sim.geometry import Grasp, base_matrix, rot_ccw

FloatArray = NDArray[np.float64]

F_MAX_N = 10.0
"""Default upper bound of each contact's normal force, N."""
F_MIN_N = 0.5
"""Default internal squeeze: the smallest normal force that keeps each contact loaded, N."""
CONE_MARGIN = 0.3
"""Default friction-cone safety margin: the fraction of each contact's friction coefficient held in
reserve, so that every set-point has |t.F| <= (1 - CONE_MARGIN) mu n.F."""
CONSTRAINT_TOL_N = 1e-7
"""Slack allowed on every cone and limit check of a returned distribution, N (N*m for torques)."""
TAU_MAX_NM = 0.5
"""Default actuator torque limit per joint, N*m (used when joint angles are given to ``solve``)."""
RESULT_CACHE = 32
"""How many of its latest results a distributor keeps, keyed on the exact bits of every input of ``solve``
(the same inputs give the same result: a hold repeats them host tick after host tick)."""


class ForceStatus(enum.Enum):
    """Outcome of one force-distribution solve."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


class Method(enum.Enum):
    """Which cost is minimised."""

    QP = "qp"  # sum |F_i|^2 (quadprog), the default
    LP = "lp"  # sum n_i.F_i, the paper's eq. 13 (linprog / HiGHS)


@dataclass(frozen=True)
class Certificate:
    """Why no distribution exists, from a phase-1 LP (HiGHS).

    ``violation``: the smallest total violation of the equilibrium rows and the cone/limit rows (N; the
    moment row is divided by the grasp's largest contact radius so it counts in N too).
    ``direction``: a unit vector y over world wrench components (f_x, f_y, m_z) such that every wrench W
    the active contacts can produce inside their cones and limits has ``y.W >= bound``, while the
    required wrench w has ``y.w = required < bound`` (a separating hyperplane: a Farkas certificate).
    """

    violation: float
    direction: tuple[float, float, float]
    bound: float
    required: float
    highs_status: int
    highs_message: str


@dataclass(frozen=True)
class ForceResult:
    """One solve. ``forces_n``: (n, 2) world-frame forces each fingertip exerts on the object, N (zero
    rows for inactive fingers), or None unless status is OPTIMAL. ``cost``: the minimised cost (LP: total
    squeeze sum n.F in N; QP: sum |F|^2 in N^2). ``residual_n`` / ``residual_nm``: the largest error of
    the force / moment balance, N and N*m. ``wrench_required``: (f_x, f_y, m_z), N and N*m.
    ``solve_time_s``: wall time of the solve (diagnostic only)."""

    status: ForceStatus
    method: Method
    forces_n: FloatArray | None
    cost: float
    residual_n: float
    residual_nm: float
    wrench_required: tuple[float, float, float]
    active: tuple[bool, ...]
    solve_time_s: float
    message: str
    certificate: Certificate | None = None
    cone_margin: float = 0.0
    """The friction-cone margin this distribution keeps: the distributor's, or 0 when no distribution
    exists inside the reduced cones and the full cones were used (see ``ForceDistributor.solve``)."""

    @property
    def ok(self) -> bool:
        return self.status is ForceStatus.OPTIMAL


def _linprog() -> Any:
    """scipy's ``linprog``, imported on the first LP: scipy.optimize is most of the host's import time (about
    a minute in the emulated vcan guest) and the default QP method and a feasible grasp never need it."""
    from scipy.optimize import linprog

    return linprog


def _cross(p: FloatArray, f: FloatArray) -> FloatArray:
    """Planar cross product p x f (row-wise), the z component."""
    return p[..., 0] * f[..., 1] - p[..., 1] * f[..., 0]


@dataclass(frozen=True)
class _Matrices:
    """The per-active-set constant matrices (unknowns: (a_i, b_i) per active contact, object frame)."""

    idx: NDArray[np.intp]  # indices of the active contacts
    a_eq: FloatArray  # (3, 2k): rows f_x, f_y, m_z / L
    a_ub: FloatArray  # (4k, 2k): rows -a <= -f_min, a <= F_max, b - mu a <= 0, -b - mu a <= 0
    qp_c: FloatArray  # (2k, 3 + 4k): quadprog's C (C^T x >= b): equalities then -a_ub
    lp_c: FloatArray  # (2k,): cost sum a_i
    lp_a_ub: FloatArray  # (2k, 2k): friction rows only (the normal bounds are variable bounds)
    mu: FloatArray  # (k,): the friction coefficients of these cones (reduced by the margin, or the full ones)
    margin: float  # the margin these cones keep


class ForceDistributor:
    """Solves the force distribution of one grasp, tick after tick.

    ``f_min_n``: internal squeeze per contact, N. ``cone_margin``: fraction of each friction coefficient
    held in reserve, in [0, 1): the cones used are |t.F| <= (1 - cone_margin) mu n.F (the full cones only
    when no distribution exists inside these). ``f_max_n``: normal force limit, N (per finger or one
    number). ``gravity_mps2``: the gravity vector in the world frame (None: a horizontal plane, the
    paper's eq. 10). ``method``: QP (default) or LP. ``tau_max_nm``: actuator torque limit per joint,
    N*m, enforced when ``solve`` is given the fingers' joint angles.
    """

    def __init__(
        self,
        grasp: Grasp,
        f_min_n: float = F_MIN_N,
        f_max_n: float | Sequence[float] = F_MAX_N,
        gravity_mps2: Sequence[float] | None = None,
        method: Method | str = Method.QP,
        tau_max_nm: float = TAU_MAX_NM,
        cone_margin: float = CONE_MARGIN,
    ) -> None:
        self.grasp = grasp
        if not (math.isfinite(tau_max_nm) and tau_max_nm > 0.0):
            raise ValueError(f"ForceDistributor tau_max_nm: expected a finite number > 0, got {tau_max_nm!r}")
        self.tau_max_nm = float(tau_max_nm)
        self.n = grasp.n_fingers
        self.method = Method(method)
        if not (math.isfinite(f_min_n) and f_min_n >= 0.0):
            raise ValueError(f"ForceDistributor f_min_n: expected a finite number >= 0, got {f_min_n!r}")
        self.f_min_n = float(f_min_n)
        if not (math.isfinite(cone_margin) and 0.0 <= cone_margin < 1.0):
            raise ValueError(
                f"ForceDistributor cone_margin: expected a finite number in [0, 1), got {cone_margin!r}"
            )
        self.cone_margin = float(cone_margin)
        self.f_max_n = self._f_max(f_max_n, "ForceDistributor f_max_n")
        if gravity_mps2 is None:
            self.gravity = np.zeros(2)
        else:
            g = np.asarray(gravity_mps2, dtype=float)
            if g.shape != (2,) or not np.all(np.isfinite(g)):
                raise ValueError(
                    f"ForceDistributor gravity_mps2: expected 2 finite numbers, got {gravity_mps2!r}"
                )
            self.gravity = g
        self.p = grasp.points_obj()
        self.nrm = grasp.normals_obj()
        self.tng = np.stack([-self.nrm[:, 1], self.nrm[:, 0]], axis=1)  # n rotated +90 deg
        self.mu_contact = grasp.mu()  # the contacts' friction coefficients
        self.mu = self.mu_contact * (1.0 - self.cone_margin)  # the cones the set-points keep inside
        self.length_m = max(float(np.max(np.hypot(*self.p.T))), 1e-6)  # scale of the moment row
        self._cache: dict[tuple[tuple[bool, ...], bool], _Matrices] = {}
        # per finger, the constant factors of its torque rows: [n t] (object frame) and B(h)^T (the same
        # arrays, and views, that were built per call before: the products are bit for bit the same)
        self._n_t = [np.stack([self.nrm[i], self.tng[i]], axis=1) for i in range(self.n)]
        self._base_t = [base_matrix(b.heading_rad).T for b in grasp.bases[: self.n]]
        #: the last per-finger force limits given as a tuple, as the array ``solve`` uses (read only)
        self._f_max_last: tuple[tuple[float, ...], FloatArray] | None = None
        #: per problem size 2k: quadprog's G (identity) and a (zeros); quadprog copies its inputs
        self._qp_ga: dict[int, tuple[FloatArray, FloatArray]] = {}
        #: the latest results by the exact bits of their inputs (see ``RESULT_CACHE``), oldest first
        self._results: dict[tuple[object, ...], ForceResult] = {}

    def _f_max(self, f_max_n: float | Sequence[float] | FloatArray, what: str) -> FloatArray:
        arr = np.asarray(f_max_n, dtype=float)
        if arr.shape not in ((), (self.n,)) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise ValueError(f"{what}: expected finite numbers >= 0 (one or {self.n}), got {f_max_n!r}")
        return np.broadcast_to(arr, (self.n,)).copy()

    def _matrices(self, active: tuple[bool, ...], full_cone: bool = False) -> _Matrices:
        key = (active, full_cone)
        mats = self._cache.get(key)
        if mats is not None:
            return mats
        idx = np.flatnonzero(np.array(active))
        k = len(idx)
        mu = (self.mu_contact if full_cone else self.mu)[idx]
        n_, t_, p_ = self.nrm[idx], self.tng[idx], self.p[idx]
        a_eq = np.zeros((3, 2 * k))
        a_eq[0:2, 0::2] = n_.T
        a_eq[0:2, 1::2] = t_.T
        a_eq[2, 0::2] = _cross(p_, n_) / self.length_m
        a_eq[2, 1::2] = _cross(p_, t_) / self.length_m
        a_ub = np.zeros((4 * k, 2 * k))
        rows = np.arange(k)
        a_ub[rows, 2 * rows] = -1.0
        a_ub[k + rows, 2 * rows] = 1.0
        a_ub[2 * k + rows, 2 * rows] = -mu
        a_ub[2 * k + rows, 2 * rows + 1] = 1.0
        a_ub[3 * k + rows, 2 * rows] = -mu
        a_ub[3 * k + rows, 2 * rows + 1] = -1.0
        lp_c = np.zeros(2 * k)
        lp_c[0::2] = 1.0
        mats = _Matrices(
            idx=idx,
            a_eq=a_eq,
            a_ub=a_ub,
            qp_c=np.ascontiguousarray(np.hstack([a_eq.T, -a_ub.T])),
            lp_c=lp_c,
            lp_a_ub=a_ub[2 * k :],
            mu=mu,
            margin=0.0 if full_cone else self.cone_margin,
        )
        self._cache[key] = mats
        return mats

    def required_wrench(self, accel: Sequence[float] | FloatArray) -> FloatArray:
        """The world wrench (f_x, f_y, m_z) the fingers must apply for object acceleration
        (x_ddot, y_ddot in m/s^2, theta_ddot in rad/s^2): M0 r_ddot - m g."""
        acc = np.asarray(accel, dtype=float)
        if acc.shape != (3,):
            raise ValueError(f"ForceDistributor accel: expected 3 finite numbers, got {accel!r}")
        a0, a1, a2 = acc.tolist()  # floats: the same IEEE operations as on the array's scalars
        if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"ForceDistributor accel: expected 3 finite numbers, got {accel!r}")
        g0, g1 = self.gravity.tolist()
        m = self.grasp.mass_kg
        return np.array([m * (a0 - g0), m * (a1 - g1), self.grasp.inertia * a2])

    def solve(
        self,
        accel: Sequence[float] | FloatArray,
        theta_rad: float = 0.0,
        f_max_n: float | Sequence[float] | FloatArray | None = None,
        active: Sequence[bool] | None = None,
        method: Method | str | None = None,
        joint_angles_rad: Sequence[Sequence[float] | None] | None = None,
        blocked: Sequence[Sequence[bool]] | None = None,
    ) -> ForceResult:
        """Distribute the wrench for object acceleration ``accel`` = (x_ddot, y_ddot, theta_ddot) at object
        orientation ``theta_rad`` (CCW). ``f_max_n`` overrides the normal-force limit (one or per finger,
        N); ``active`` masks the fingers that may carry load (default: all).

        ``joint_angles_rad`` (per finger 3 angles, or None): adds the actuator limits
        ``|tau_j| <= tau_max_nm`` with ``tau = J(q)^T F`` (F in the finger's base frame) for every joint
        that is not ``blocked`` (a seized joint carries its load itself). These rows change with q, so
        they are built per call.

        The cones keep the distributor's ``cone_margin``; when no distribution exists inside them the solve
        is repeated on the full cones (``result.cone_margin`` = 0, the message says so): a grasp that can
        still hold the object is used at its friction limit rather than given up. INFEASIBLE, and its
        certificate, are about the full cones."""
        t0 = time.perf_counter()
        meth = self.method if method is None else Method(method)
        key = self._key(meth, accel, theta_rad, f_max_n, active, joint_angles_rad, blocked)
        if key is not None:
            hit = self._results.get(key)
            if hit is not None:  # the same inputs, bit for bit: the same result (only its time is new)
                return dataclasses.replace(hit, solve_time_s=time.perf_counter() - t0)
        res = self._solve(t0, meth, accel, theta_rad, f_max_n, active, joint_angles_rad, blocked)
        if key is not None and res.status is not ForceStatus.FAILED:
            if len(self._results) >= RESULT_CACHE:
                del self._results[next(iter(self._results))]
            if res.forces_n is not None:
                res.forces_n.setflags(write=False)  # shared by every caller of these inputs
            self._results[key] = res
        return res

    def _key(self, meth: Method, accel: Sequence[float] | FloatArray, theta_rad: float,
             f_max_n: float | Sequence[float] | FloatArray | None, active: Sequence[bool] | None,
             joint_angles_rad: Sequence[Sequence[float] | None] | None,
             blocked: Sequence[Sequence[bool]] | None) -> tuple[object, ...] | None:
        """The exact bits of every input, the distributor's settings included (floats by their IEEE bytes: 0.0
        and -0.0 differ), or None when an input is not of the usual shape (then it is solved, and checked, as
        given)."""
        try:
            own = (struct.pack("<3d", self.f_min_n, self.tau_max_nm, self.cone_margin)
                   + self.gravity.tobytes() + self.f_max_n.tobytes())
            acc = struct.pack("<3d", *accel)
            th = struct.pack("<d", theta_rad)
            fm = None if f_max_n is None else (struct.pack("<d", f_max_n) if isinstance(f_max_n, float)
                                               else struct.pack(f"<{len(f_max_n)}d", *f_max_n))
            act = None if active is None else tuple(bool(a) for a in active)
            qs = None if joint_angles_rad is None else tuple(
                None if q is None else struct.pack("<3d", *q) for q in joint_angles_rad)
            bl = None if blocked is None else tuple(tuple(bool(b) for b in row) for row in blocked)
        except (TypeError, struct.error, ValueError):
            return None
        return (own, meth, acc, th, fm, act, qs, bl)

    def _solve(self, t0: float, meth: Method, accel: Sequence[float] | FloatArray, theta_rad: float,
               f_max_n: float | Sequence[float] | FloatArray | None, active: Sequence[bool] | None,
               joint_angles_rad: Sequence[Sequence[float] | None] | None,
               blocked: Sequence[Sequence[bool]] | None) -> ForceResult:
        if not math.isfinite(theta_rad):
            raise ValueError(f"ForceDistributor theta_rad: expected a finite number, got {theta_rad!r}")
        act = tuple(True for _ in range(self.n)) if active is None else tuple(bool(a) for a in active)
        if len(act) != self.n:
            raise ValueError(f"ForceDistributor active: expected {self.n} flags, got {len(act)}")
        if f_max_n is None:
            fmax = self.f_max_n
        elif self._f_max_last is not None and self._f_max_last[0] is f_max_n:
            fmax = self._f_max_last[1]  # the course's limits, the same tuple host tick after host tick
        else:
            fmax = self._f_max(f_max_n, "ForceDistributor f_max_n")
            if type(f_max_n) is tuple:
                fmax.setflags(write=False)
                self._f_max_last = (f_max_n, fmax)
        w_world = self.required_wrench(accel)
        rot = rot_ccw(theta_rad)
        w_obj = np.empty(3)
        w_obj[:2] = rot.T @ w_world[:2]
        w0, w1, w2 = w_world.tolist()
        w_obj[2] = w2 / self.length_m
        wrench = (w0, w1, w2)

        def fail(status: ForceStatus, message: str, cert: Certificate | None = None) -> ForceResult:
            return ForceResult(status, meth, None, math.nan, math.nan, math.nan, wrench, act,
                               time.perf_counter() - t0, message, cert)

        if not any(act):
            return fail(ForceStatus.INFEASIBLE, "no active finger")
        margin = self.cone_margin > 0.0
        res = self._solve_cones(self._matrices(act), meth, act, fmax, w_obj, w_world, rot, joint_angles_rad,
                                blocked, t0, fail, certify=not margin)
        if res.ok or not margin:
            return res
        full = self._solve_cones(self._matrices(act, full_cone=True), meth, act, fmax, w_obj, w_world, rot,
                                 joint_angles_rad, blocked, t0, fail, certify=True)
        note = f"no distribution inside the {self.cone_margin:g} friction margin ({res.message}); full cones: "
        return dataclasses.replace(full, message=note + full.message)

    def _solve_cones(self, mats: _Matrices, meth: Method, act: tuple[bool, ...], fmax: FloatArray,
                     w_obj: FloatArray, w_world: FloatArray, rot: FloatArray,
                     joint_angles_rad: Sequence[Sequence[float] | None] | None,
                     blocked: Sequence[Sequence[bool]] | None, t0: float,
                     fail: Callable[[ForceStatus, str, Certificate | None], ForceResult], *,
                     certify: bool) -> ForceResult:
        """One solve on the cones of ``mats``; without ``certify`` an infeasible one carries no certificate
        (status INFEASIBLE: the caller tries the full cones next)."""
        k = len(mats.idx)
        fmax_k = fmax[mats.idx]
        torque = self._torque_rows(mats, rot, joint_angles_rad, blocked)
        r = 0 if torque is None else len(torque)

        def b_ub_rows() -> tuple[FloatArray, FloatArray]:
            """b of the cone/limit rows, and with the torque rows' (the LP's and the certificate's)."""
            b_ub = np.concatenate([np.full(k, -self.f_min_n), fmax_k, np.zeros(2 * k)])
            return b_ub, (b_ub if torque is None else np.concatenate([b_ub, np.full(2 * r, self.tau_max_nm)]))

        x: FloatArray | None = None
        message = ""
        if any(v < self.f_min_n for v in fmax_k.tolist()):
            message = "a force limit is below the internal squeeze f_min"
        elif meth is Method.QP:
            qp_c = mats.qp_c
            if torque is not None:  # [C, -rows^T] with rows = [T; -T], as hstack gave it (C order)
                c0 = mats.qp_c.shape[1]
                qp_c = np.empty((2 * k, c0 + 2 * r))
                qp_c[:, :c0] = mats.qp_c
                np.negative(torque.T, out=qp_c[:, c0 : c0 + r])
                qp_c[:, c0 + r :] = torque.T  # -(-T), exactly T
            # quadprog's b: [w, -b_ub, -tau], element for element what concatenating the negated rows gave
            bq = np.empty(3 + 4 * k + 2 * r)
            bq[:3] = w_obj
            bq[3 : 3 + k] = self.f_min_n  # -(-f_min)
            np.negative(fmax_k, out=bq[3 + k : 3 + 2 * k])
            bq[3 + 2 * k : 3 + 4 * k] = -0.0
            bq[3 + 4 * k :] = -self.tau_max_nm
            ga = self._qp_ga.get(k)
            if ga is None:
                ga = self._qp_ga[k] = (np.eye(2 * k), np.zeros(2 * k))
            try:
                sol = quadprog.solve_qp(ga[0], ga[1], qp_c, bq, 3)
                x = np.asarray(sol[0], dtype=float)
                message = "quadprog: optimal"
            except ValueError as exc:  # quadprog's only report of an empty feasible set
                message = f"quadprog: {exc}"
        else:
            lp_a_ub, lp_b_ub = mats.lp_a_ub, np.zeros(2 * k)
            if torque is not None:
                tau = np.full(2 * r, self.tau_max_nm)
                lp_a_ub, lp_b_ub = np.vstack([mats.lp_a_ub, torque, -torque]), np.concatenate([lp_b_ub, tau])
            bounds = [(self.f_min_n, fmax_k[j // 2]) if j % 2 == 0 else (None, None) for j in range(2 * k)]
            res = _linprog()(mats.lp_c, A_ub=lp_a_ub, b_ub=lp_b_ub, A_eq=mats.a_eq, b_eq=w_obj,
                             bounds=bounds, method="highs")
            message = f"HiGHS status {res.status}: {res.message}"
            if res.status == 0:
                x = np.asarray(res.x, dtype=float)
        if x is not None:
            tau_tol = self.tau_max_nm + CONSTRAINT_TOL_N
            torque_ok = torque is None or all(abs(v) <= tau_tol for v in (torque @ x).tolist())
            result = self._result(x, mats, rot, fmax, w_world, meth, act, t0, message) if torque_ok else None
            if result is not None:
                return result
            message += "; the solution failed the cone/limit check"
        if not certify:
            return fail(ForceStatus.INFEASIBLE, message, None)
        a_ub_full = mats.a_ub if torque is None else np.vstack([mats.a_ub, torque, -torque])
        cert = self.certificate(mats, w_obj, b_ub_rows()[1], rot, a_ub_full)
        if cert.violation <= 1e-9:
            status = ForceStatus.FAILED  # feasible after all: a numerical failure of the main solve
            message += f"; phase-1 violation {cert.violation:.3g} (feasible): solver failure"
        else:
            status = ForceStatus.INFEASIBLE
            message += f"; phase-1 minimal violation {cert.violation:.4g} N"
        return fail(status, message, cert)

    def _torque_rows(self, mats: _Matrices, rot: FloatArray,
                     joint_angles_rad: Sequence[Sequence[float] | None] | None,
                     blocked: Sequence[Sequence[bool]] | None) -> FloatArray | None:
        """Rows T with tau = T x (N*m) for every free joint of the active fingers whose angles are given."""
        if joint_angles_rad is None:
            return None
        if len(joint_angles_rad) != self.n or (blocked is not None and len(blocked) != self.n):
            raise ValueError(f"ForceDistributor joint_angles_rad / blocked: expected {self.n} entries")
        k = len(mats.idx)
        out = np.zeros((3 * k, 2 * k))
        r = 0
        link = self.grasp.link_m
        for j, i in enumerate(mats.idx.tolist()):
            q = joint_angles_rad[i]
            if q is None:
                continue
            try:
                q0, q1, q2 = float(q[0]), float(q[1]), float(q[2])
                ok = len(q) == 3 and math.isfinite(q0) and math.isfinite(q1) and math.isfinite(q2)
            except (TypeError, ValueError, IndexError):
                ok = False
            if not ok:
                raise ValueError(
                    f"ForceDistributor joint_angles_rad[{i}]: expected 3 finite angles, got {q!r}"
                )
            # F_local = B^T R [n t] (a, b); tau = J^T F_local
            t_i = jacobian((q0, q1, q2), link).T @ self._base_t[i] @ rot @ self._n_t[i]
            bl = None if blocked is None else blocked[i]
            if bl is None or not (bl[0] or bl[1] or bl[2]):
                out[r : r + 3, 2 * j : 2 * j + 2] = t_i
                r += 3
                continue
            for joint in range(3):
                if bl[joint]:
                    continue
                out[r, 2 * j : 2 * j + 2] = t_i[joint]
                r += 1
        return out[:r] if r else None

    def _result(self, x: FloatArray, mats: _Matrices, rot: FloatArray, fmax: FloatArray, w_world: FloatArray,
                meth: Method, act: tuple[bool, ...], t0: float, message: str) -> ForceResult | None:
        """World forces from the solution, checked against the cones and limits (None if one fails)."""
        idx = mats.idx
        tol = CONSTRAINT_TOL_N
        xs = x.tolist()  # the checks on floats: the same IEEE operations as on the arrays, one by one
        lo = self.f_min_n - tol
        for ai, bi, fi, mi in zip(xs[0::2], xs[1::2], fmax[idx].tolist(), mats.mu.tolist(), strict=True):
            if ai < lo or ai > fi + tol or abs(bi) > mi * ai + tol:  # (a NaN passes, as it did on the arrays)
                return None
        a, b = x[0::2], x[1::2]
        f_obj = a[:, None] * self.nrm[idx] + b[:, None] * self.tng[idx]
        forces = np.zeros((self.n, 2))
        forces[idx] = f_obj @ rot.T
        p_world = self.p @ rot.T
        res_f = float(np.max(np.abs(forces.sum(axis=0) - w_world[:2])))
        res_m = float(abs(_cross(p_world, forces).sum() - w_world[2]))
        cost = float(np.sum(a)) if meth is Method.LP else float(np.sum(a**2 + b**2))
        return ForceResult(ForceStatus.OPTIMAL, meth, forces, cost, res_f, res_m,
                           (float(w_world[0]), float(w_world[1]), float(w_world[2])), act,
                           time.perf_counter() - t0, message, cone_margin=mats.margin)

    def certificate(
        self, mats: _Matrices, w_obj: FloatArray, b_ub: FloatArray, rot: FloatArray,
        a_ub_rows: FloatArray | None = None,
    ) -> Certificate:
        """Phase-1 LP: minimise the total violation of A_eq x = w, A_ub x <= b_ub (``a_ub_rows``: the cone
        and limit rows, plus any torque rows); its duals give a Farkas certificate (see Certificate)."""
        a_ub_m = mats.a_ub if a_ub_rows is None else a_ub_rows
        m_eq, m_ub = mats.a_eq.shape[0], a_ub_m.shape[0]
        nx = mats.a_eq.shape[1]
        a_eq = np.hstack([mats.a_eq, np.eye(m_eq), -np.eye(m_eq), np.zeros((m_eq, m_ub))])
        a_ub = np.hstack([a_ub_m, np.zeros((m_ub, 2 * m_eq)), -np.eye(m_ub)])
        c = np.concatenate([np.zeros(nx), np.ones(2 * m_eq + m_ub)])
        bounds = [(None, None)] * nx + [(0.0, None)] * (2 * m_eq + m_ub)
        res = _linprog()(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=w_obj, bounds=bounds, method="highs")
        if res.status != 0:
            nan = math.nan
            return Certificate(nan, (nan, nan, nan), nan, nan, int(res.status), str(res.message))
        # HiGHS marginals are d(objective)/d(rhs): y_eq free, z_ub <= 0. With y = -y_eq, z = -z_ub >= 0:
        # A_eq^T y + A_ub^T z = 0, and every x with A_ub x <= b_ub has y.(A_eq x) >= -z.b_ub = bound,
        # while y.w = bound - violation.
        y = -np.asarray(res.eqlin.marginals, dtype=float)
        z = -np.asarray(res.ineqlin.marginals, dtype=float)
        bound = float(-z @ b_ub)
        # back to world wrench components: y.w_obj = (R y_f).f_world + (y_m / L) m_z
        d = np.concatenate([rot @ y[:2], [y[2] / self.length_m]])
        scale = float(np.linalg.norm(d)) or 1.0
        return Certificate(float(res.fun), (float(d[0] / scale), float(d[1] / scale), float(d[2] / scale)),
                           bound / scale, float(y @ w_obj) / scale, int(res.status), str(res.message))
