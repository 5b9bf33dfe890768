"""The plant's substep written on the pure functions of hil_sim/plant/dynamics.py: the oracle of the kernel.

This was ``Plant._substep_numpy`` (the plant's "numpy backend"): one linearly implicit Euler step of all
fingers with numpy arrays (``mass_matrix``, ``coriolis_matrix``, ``gravity``, ``jacobian`` and the contact
law of hil_sim/plant/contact.py), the stuck joints solved as constraints with ``np.linalg.solve``. The
plant runs the same algorithm per finger in scalars, compiled (hil_sim/plant/_kernel.py);
tests/test_plant_backends.py and tests/test_plant_fixture.py run both on the same scenarios.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cangrip.hil_sim.plant import Plant
from cangrip.hil_sim.plant.dynamics import coriolis_matrix, gravity, jacobian, mass_matrix, tip_position

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class NumpyPlant(Plant):
    """A :class:`Plant` whose substeps run on numpy arrays instead of the compiled kernel."""

    def _integrate(self) -> None:
        for _ in range(self.config.substeps):
            self._substep_numpy()

    def _substep_numpy(self) -> None:
        h, n = self._h, self.n
        cfg = self.config
        self.tau_act += (self.tau_cmd - self.tau_act) * self._lag
        q, qd = self.q, self.qd
        J = jacobian(q, self._l)  # (n, 2, 3) finger frame
        R = self._base_R
        if cfg.obj is not None:
            tip_f = tip_position(q, self._l)
            tip_w = self._base_pos + np.einsum("nij,nj->ni", R, tip_f)
            tipvel_w = np.einsum("nij,njk,nk->ni", R, J, qd)
            self._contact(tip_w, tipvel_w)
            f_obj_f = -np.einsum("nji,nj->ni", R, self._f_on_finger)  # tip on object, finger frame
            bias = np.einsum("nji,nj->ni", J, f_obj_f)  # J^T F
        else:
            bias = np.zeros((n, 3))
        if self._rigid:
            M = mass_matrix(q, self._model)
            A = M + h * coriolis_matrix(q, qd, self._model) + (h * self._viscous) * np.eye(3)
        else:
            M = np.broadcast_to(self._diag_M, (n, 3, 3))
            A = M + h * np.diag(self._diag_C)
        if self._g_f is not None:
            bias = bias + gravity(q, self._g_f, self._model)
        seize = cfg.seize
        coul = cfg.links.coulomb_Nm
        kin = np.where(self.seized, seize.slip_Nm, coul)
        limit = np.where(self.seized, seize.breakaway_Nm, coul)
        # linearly implicit Euler: A v' = M v + h (T - bias - friction), A = M + h (C(q, v) + b I)
        base_rhs = np.einsum("nij,nj->ni", M, qd) + h * (self.tau_act - bias)
        sgn = np.where(qd != 0.0, np.sign(qd), self._break_dir)
        qd_new, lam = _solve(A, base_rhs - (h * kin) * sgn, base_rhs, self.stuck)
        lam /= h
        breaking = self.stuck & (np.abs(lam) > limit)
        if breaking.any():
            self._break_dir = np.where(breaking, -np.sign(lam), self._break_dir)
            self.stuck = self.stuck & ~breaking
            sgn = np.where(qd != 0.0, np.sign(qd), self._break_dir)
            qd_new, lam = _solve(A, base_rhs - (h * kin) * sgn, base_rhs, self.stuck)
        crossed = ~self.stuck & (kin > 0.0) & (sgn * qd_new < 0.0)
        if crossed.any():
            qd_new = np.where(crossed, 0.0, qd_new)
            self.stuck = self.stuck | crossed
            self._break_dir = np.where(crossed, 0.0, self._break_dir)
        self.qd = qd_new
        self.q = q + h * qd_new
        if cfg.obj is not None and not self.object_fixed:
            f_obj_w = -self._f_on_finger
            r = tip_w - self.obj_pose[:2]
            force = f_obj_w.sum(0)
            torque = float((r[:, 0] * f_obj_w[:, 1] - r[:, 1] * f_obj_w[:, 0]).sum())
            acc = np.array([force[0] / cfg.obj.mass_kg, force[1] / cfg.obj.mass_kg, torque / cfg.obj.inertia])
            if self._g_w is not None:
                acc[:2] += self._g_w
            self.obj_vel = self.obj_vel + h * acc
            self.obj_pose = self.obj_pose + h * self.obj_vel


def _solve(M: Array, rhs_moving: Array, rhs_static: Array, stuck: BoolArray) -> tuple[Array, Array]:
    """Solve M x = rhs with x forced to zero on the stuck joints; also return lambda = M x - rhs on
    the stuck joints (zero elsewhere): the impulse the holding friction or seizure must supply."""
    if stuck.any():
        eye = np.eye(3, dtype=bool)
        Mm = np.where(stuck[:, :, None], eye, M)
        rhs = np.where(stuck, 0.0, rhs_moving)
        qdd = np.asarray(np.linalg.solve(Mm, rhs[..., None])[..., 0], dtype=float)
        lam = np.where(stuck, np.einsum("nij,nj->ni", M, qdd) - rhs_static, 0.0)
        return qdd, lam
    qdd = np.asarray(np.linalg.solve(M, rhs_moving[..., None])[..., 0], dtype=float)
    return qdd, np.zeros_like(rhs_moving)
