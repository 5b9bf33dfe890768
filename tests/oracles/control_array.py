"""The control law of firmware_py/control.py written on numpy arrays: the oracle of ``Controller.step``.

This was ``Controller._step_array``: the law of
docs/explanation/algorithm.md ("The control law", "No dead band") as vectors and matrices
(``mass @ acc + nonmodel + jt @ f_cmd``, ``np.clip``, ``np.linalg.solve``), every law the firmware offers
(the inverse-model law with α = 1 or α != 1 and acceleration feedback, the two-phase schemes, the robust
sliding law). ``Controller.step`` runs the same law on floats; tests/test_mcu_control_floats.py runs both
on the same random tick sequences.
"""

from __future__ import annotations

import numpy as np

from cangrip.firmware_py.control import ControlOutput, Phase
from cangrip.firmware_py.gains import GainSet, LawKind
from cangrip.firmware_py.model import DynamicModel, jacobian

DT_S = 0.004


class ArrayController:
    """The law with its memory (phases, previous s, force filters) in numpy arrays."""

    def __init__(self, model: DynamicModel, gains: GainSet, dt_s: float = DT_S) -> None:
        self.model, self.gains, self.dt_s = model, gains, dt_s
        self.reset()

    def reset(self) -> None:
        self._phase = [Phase.REACHING] * 3
        self._s_prev: np.ndarray | None = None
        self._fphase = [Phase.REACHING] * 2
        self._sf_prev: np.ndarray | None = None
        self._df_prev: np.ndarray | None = None
        self._dfd = np.zeros(2)
        self._dfd_prev = np.zeros(2)
        self._dfdd = np.zeros(2)
        self._z = np.zeros(3)

    def new_segment(self) -> None:
        self._phase = [Phase.REACHING] * 3
        self._s_prev = None

    @property
    def phase(self) -> tuple[Phase, Phase, Phase]:
        return (self._phase[0], self._phase[1], self._phase[2])

    def _force_command(self, f_d: np.ndarray, f_meas: np.ndarray) -> np.ndarray:
        fg = self.gains.force
        df = f_d - f_meas
        a = self.dt_s / (fg.tau_s + self.dt_s)  # first-order low-pass on the difference quotient
        if self._df_prev is not None:
            raw = (df - self._df_prev) / self.dt_s
            self._dfd_prev = self._dfd
            self._dfd = self._dfd + a * (raw - self._dfd)
            self._dfdd = self._dfdd + a * ((self._dfd - self._dfd_prev) / self.dt_s - self._dfdd)
        self._df_prev = df
        kf2 = np.full(2, fg.kf2)
        if fg.p_f is not None:
            sf = self._dfd + fg.p_f * df
            if self._sf_prev is not None:
                for i in range(2):
                    if self._fphase[i] == Phase.REACHING and self._sf_prev[i] * sf[i] <= 0.0:
                        self._fphase[i] = Phase.SLIDING
            self._sf_prev = sf
            for i in range(2):
                if self._fphase[i] == Phase.SLIDING:
                    kf2[i] = fg.kf2_sliding()
        return np.asarray(f_d + fg.kf1 * df + kf2 * self._dfd + fg.kf3 * self._dfdd, dtype=float)

    def step(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        q_des: np.ndarray,
        qd_des: np.ndarray,
        qdd_des: np.ndarray,
        force_des_n: np.ndarray | None = None,
        force_meas_n: np.ndarray | None = None,
        qdd_meas: np.ndarray | None = None,
    ) -> ControlOutput:
        mg, rg = self.gains.motion, self.gains.robust
        limit = np.asarray(self.gains.torque_limit_nm, dtype=float)
        p = None if mg.p is None else np.asarray(mg.p, dtype=float)
        inputs = [q, qd, q_des, qd_des, qdd_des]
        inputs += [v for v in (force_des_n, force_meas_n, qdd_meas) if v is not None]
        if not np.isfinite(np.concatenate(inputs)).all():
            z = np.zeros(3)
            return ControlOutput(z, np.full(3, np.nan), np.zeros(3, dtype=bool), True, self.phase, z, np.zeros(2))
        if mg.alpha != 1.0 and self.gains.law == LawKind.COMPUTED_TORQUE and qdd_meas is None:
            raise ValueError("Controller.step: alpha != 1 needs qdd_meas (rad/s^2)")
        e = q_des - q
        ed = qd_des - qd
        fd = np.zeros(2) if force_des_n is None else force_des_n
        fm = fd if force_meas_n is None else force_meas_n
        s = np.zeros(3)
        xi = np.asarray(mg.xi, dtype=float)
        if p is not None:
            s = ed + p * e
            if self._s_prev is not None:
                for j in range(3):
                    if self._phase[j] == Phase.REACHING and self._s_prev[j] * s[j] <= 0.0:
                        self._phase[j] = Phase.SLIDING
            self._s_prev = s
            if Phase.SLIDING in self._phase:
                xi = np.where(np.array(self._phase) == Phase.SLIDING, mg.xi_phase2(), xi)
        mass = self.model.mass_matrix(q)
        lam = p if p is not None else np.asarray(mg.omega2, dtype=float) / (2.0 * np.asarray(mg.xi, dtype=float))
        # Coulomb compensation at v_r = q̇_d + λΔq (the velocity on the switching line)
        tc = np.asarray(getattr(self.model, "coulomb_nm", (0.0, 0.0, 0.0)), dtype=float)
        friction = tc * np.tanh((qd_des + lam * e) / mg.friction_eps)
        nonmodel = self.model.bias(q, qd) + self.model.gravity(q) + friction
        jt = jacobian(q, self.model.link_m).T
        ki = np.asarray(mg.ki, dtype=float)
        if self.gains.law == LawKind.ROBUST_SLIDING:
            assert p is not None
            sat = np.clip(s / np.asarray(rg.phi, dtype=float), -1.0, 1.0)
            acc = qdd_des + p * ed + np.asarray(rg.eta, dtype=float) * sat
            f_cmd = np.asarray(fm, dtype=float)
        else:
            acc = qdd_des + 2.0 * xi * ed + np.asarray(mg.omega2, dtype=float) * e + ki * self._z
            if mg.alpha != 1.0:
                assert qdd_meas is not None
                acc = acc - (1.0 - mg.alpha) * (qdd_des - qdd_meas)
            f_cmd = self._force_command(np.asarray(fd, dtype=float), np.asarray(fm, dtype=float))
        raw = mass @ acc + nonmodel + jt @ f_cmd
        if not np.isfinite(raw).all():
            return ControlOutput(np.zeros(3), raw, np.zeros(3, dtype=bool), True, self.phase, s, f_cmd)
        torque = np.clip(raw, -limit, limit)
        sat_j = np.abs(raw) > limit
        if self.gains.law != LawKind.ROBUST_SLIDING:  # the integral of s: phase 2, band, clamp, saturation
            sv = s if p is not None else ed + lam * e
            run = (ki > 0.0) & (np.abs(e) <= mg.i_band) & ~(sat_j & (raw * sv > 0.0))
            if p is not None:
                run &= np.array(self._phase) == Phase.SLIDING
            zmax = np.where(ki > 0.0, mg.i_limit / np.where(ki > 0.0, ki, 1.0), 0.0)
            self._z = np.where(run, np.clip(self._z + sv * self.dt_s, -zmax, zmax), self._z)
        accel = np.linalg.solve(mass, torque - nonmodel - jt @ np.asarray(fm, dtype=float))
        return ControlOutput(
            torque_nm=torque,
            raw_torque_nm=np.asarray(raw, dtype=float),
            saturated=np.abs(raw) > limit,
            nonfinite=False,
            phase=self.phase,
            s=s,
            force_cmd_n=f_cmd,
            model_accel_rad_s2=np.asarray(accel, dtype=float),
        )
