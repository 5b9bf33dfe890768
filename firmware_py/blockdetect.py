"""Blocked-joint detection from the transducer and from the motion residual, and their disagreement.

A joint is marked blocked when its transducer says so, or when the motion residual says so for
``detect_ticks`` consecutive ticks: the controller demands motion (|Δq| >= ``err_rad``), the torque is
high (|T| >= ``torque_nm``) and the estimated velocity is near zero (|q̇| <= ``still_rad_s``).
A TRANSDUCER_FAULT is raised for a joint when the transducer says blocked while the joint moves
(|q̇| >= ``moving_rad_s`` for ``moving_ticks`` ticks), or when the residual has said blocked for
``disagree_ticks`` ticks while the transducer says free. Marks are latched: ``clear`` (on the host's
clear) unmarks only joints whose transducer is clear and whose residual is quiet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class BlockConfig:
    """Thresholds (SI) and detection times (control ticks, 4 ms each by default).

    The torque threshold is low because the default finger is light (M ~ 1.1e-3..1.3e-3 kg·m², mostly
    the reflected rotor inertia): a 0.02 rad error on a seized joint asks for about 0.02 N·m with the
    default gains. ``still_rad_s`` is about 6 σ of the Kalman velocity noise (0.024 rad/s rms), so the
    count is not reset by noise.
    """

    err_rad: float = 0.02  # |q_d - q| that counts as "the controller demands motion", rad
    torque_nm: float = 0.005  # |T| that counts as "pushing", N·m
    still_rad_s: float = 0.15  # |q̇ estimate| that counts as "not moving", rad/s
    detect_ticks: int = 25  # consecutive ticks of all three: 100 ms at 250 Hz
    moving_rad_s: float = 0.3  # |q̇| that counts as "moving" against a transducer saying blocked, rad/s
    moving_ticks: int = 10  # 40 ms
    disagree_ticks: int = 75  # 300 ms of residual "blocked" with the transducer saying free


@dataclass(frozen=True)
class BlockReport:
    """Per-joint result of one tick (tuples of 3 bools), plus which joints were newly marked."""

    blocked: tuple[bool, ...]
    transducer_fault: tuple[bool, ...]
    residual_blocked: tuple[bool, ...]
    newly_blocked: tuple[bool, ...]
    newly_transducer_fault: tuple[bool, ...]


class BlockDetector:
    """Latched blocked-joint marks and transducer-fault marks for n joints.

    The per-joint state is kept in plain lists: a tick is a handful of comparisons per joint, which
    Python does several times faster than numpy does on 3-element arrays.
    """

    def __init__(self, n_joints: int = 3, cfg: BlockConfig | None = None) -> None:
        self.cfg = cfg or BlockConfig()
        self.n = n_joints
        self._blocked = [False] * n_joints
        self._tfault = [False] * n_joints
        self._resid_count = [0] * n_joints
        self._moving_count = [0] * n_joints
        self._last_transducer = [False] * n_joints

    def _arr(self, v: ArrayLike, name: str) -> list[float]:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (self.n,):
            raise ValueError(f"BlockDetector.update: {name} needs {self.n} values, got shape {a.shape}")
        return [abs(x) for x in a.tolist()]

    def update(
        self, transducer: ArrayLike, err_rad: ArrayLike, torque_nm: ArrayLike, qd_est_rad_s: ArrayLike
    ) -> BlockReport:
        """One tick: transducer flags, position error q_d - q (rad), applied torque (N·m), q̇ estimate."""
        tr_a = np.asarray(transducer, dtype=bool).reshape(-1)
        if tr_a.shape != (self.n,):
            raise ValueError(f"BlockDetector.update: transducer needs {self.n} flags, got shape {tr_a.shape}")
        tr: list[bool] = tr_a.tolist()
        err = self._arr(err_rad, "err_rad")
        tau = self._arr(torque_nm, "torque_nm")
        vel = self._arr(qd_est_rad_s, "qd_est_rad_s")
        c = self.cfg
        resid = [False] * self.n
        newly_b = [False] * self.n
        newly_f = [False] * self.n
        for j in range(self.n):
            resid_now = err[j] >= c.err_rad and tau[j] >= c.torque_nm and vel[j] <= c.still_rad_s
            count = self._resid_count[j] + 1 if resid_now else 0
            self._resid_count[j] = count
            resid[j] = count >= c.detect_ticks
            moving = self._moving_count[j] + 1 if tr[j] and vel[j] >= c.moving_rad_s else 0
            self._moving_count[j] = moving
            if not self._blocked[j] and (tr[j] or resid[j]):
                self._blocked[j] = newly_b[j] = True
            if not self._tfault[j] and (moving >= c.moving_ticks or (count >= c.disagree_ticks and not tr[j])):
                self._tfault[j] = newly_f[j] = True
        self._last_transducer = tr
        return BlockReport(
            blocked=tuple(self._blocked),
            transducer_fault=tuple(self._tfault),
            residual_blocked=tuple(resid),
            newly_blocked=tuple(newly_b),
            newly_transducer_fault=tuple(newly_f),
        )

    @property
    def blocked(self) -> tuple[bool, ...]:
        return tuple(self._blocked)

    @property
    def transducer_fault(self) -> tuple[bool, ...]:
        return tuple(self._tfault)

    def clear(self) -> tuple[bool, ...]:
        """Host clear: unmark joints whose last transducer reading is clear and whose residual is quiet.

        Returns the joints that stay blocked. Transducer-fault marks are cleared on every joint that is
        unmarked (a joint still marked keeps its transducer-fault mark).
        """
        for j in range(self.n):
            if not self._last_transducer[j] and self._resid_count[j] == 0:
                self._blocked[j] = False
                self._tfault[j] = False
                self._moving_count[j] = 0
        return self.blocked
