"""Blocked-joint detection from the transducer and from the motion residual, and their disagreement.

A joint is marked blocked when its transducer says so, or when the motion residual says so for ``detect_s``
(``detect_ticks`` consecutive ticks of the control period): the controller demands motion (|Δq| >=
``err_rad``), the torque is high (|T| >= ``torque_nm``) and the estimated velocity is near zero (|q̇| <=
``still_rad_s``), and over those ticks the demand has grown by at least ``grow_rad`` (the reference moved on
and the joint did not follow). A joint held still by a steady load — the finger pushing on the object, or
its own weight against a model without gravity — sits at a steady error, which is an equilibrium of the
servo, not a seizure; a seized joint's error grows as long as its reference moves.

A TRANSDUCER_FAULT is raised for a joint when the transducer says blocked while the joint moves
(|q̇| >= ``moving_rad_s`` for ``moving_ticks`` ticks, or the probe below), or when the residual has said
blocked for ``disagree_ticks - detect_ticks`` ticks more (``disagree_ticks`` from the start of its count for a
seizure under a moving reference) while the transducer says free.

The probe: a joint marked by its transducer alone (the residual had not seen it) is marked on the same
tick (so the IK re-solves at once, as for a real seizure) and then probed: for ``probe_ticks`` ticks its
reference gets a smooth bump of ``probe_rad`` (``probe_offset``, added by the MCU to the re-solved
target, position and velocity). A free joint follows about 60 % of it (5.8 mrad of 10 in the reliability
row). A seized joint does not move; a free one follows the bump, and when the encoder moved by at
least ``probe_moved_frac`` of it the transducer is disproved: TRANSDUCER_FAULT, and the joint's blocked
mark is withdrawn (the encoder showed it free). Without the probe a false alarm is never disproved: the
re-solved IK stops driving the joint, so the motion that would contradict the transducer never comes.

Marks are latched: ``clear`` (on the host's clear) unmarks only joints whose transducer is clear and
whose residual is quiet.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from cangrip.firmware_py.control import DEFAULT_DT_S


@dataclass(frozen=True)
class BlockConfig:
    """Thresholds (SI) and detection times (s: the detector counts them in ticks of its control period,
    :meth:`ticks`, so that they mean the same at any control rate).

    The torque threshold is low because the default finger is light (M ~ 1.1e-3..1.3e-3 kg·m², mostly
    the reflected rotor inertia): a 0.02 rad error on a seized joint asks for about 0.02 N·m with the
    default gains. ``still_rad_s`` is about 6 σ of the Kalman velocity noise (0.024 rad/s rms), so the
    count is not reset by noise.
    """

    err_rad: float = 0.02  # |q_d - q| that counts as "the controller demands motion", rad
    torque_nm: float = 0.005  # |T| that counts as "pushing", N·m
    still_rad_s: float = 0.15  # |q̇ estimate| that counts as "not moving", rad/s
    detect_s: float = 0.1  # how long all three must hold (25 ticks at 250 Hz)
    moving_rad_s: float = 0.3  # |q̇| that counts as "moving" against a transducer saying blocked, rad/s
    moving_s: float = 0.04  # how long the joint must move against its transducer
    disagree_s: float = 0.3  # residual "blocked" with the transducer saying free for this long: TRANSDUCER_FAULT
    grow_rad: float = 0.005  # growth of |Δq| over the detect_s window (13 encoder LSB; 0.05 rad/s)
    grow_nm: float = 0.003  # growth of the unexplained torque T - load towards the error over the window
    grow_avg_s: float = 0.02  # the window's first and last this long are averaged (force-sensor noise)
    probe_rad: float = 0.01  # the probe's bump on a joint marked by its transducer alone, rad
    probe_s: float = 0.06  # its length (15 ticks at 250 Hz; 0: no probe); the verdict comes at its last tick
    probe_moved_frac: float = 0.3  # encoder motion, as a fraction of probe_rad, that disproves the transducer

    def ticks(self, dt_s: float) -> BlockTicks:
        """The same configuration with its times as whole ticks of ``dt_s`` (rounded; at least one tick,
        the probe's 0 s excepted)."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"BlockConfig.ticks: dt_s must be > 0 s, got {dt_s}")

        def n(t_s: float, least: int = 1) -> int:
            return max(least, round(t_s / dt_s))

        detect = n(self.detect_s)
        return BlockTicks(
            err_rad=self.err_rad, torque_nm=self.torque_nm, still_rad_s=self.still_rad_s, detect_ticks=detect,
            moving_rad_s=self.moving_rad_s, moving_ticks=n(self.moving_s),
            disagree_ticks=max(detect, n(self.disagree_s)), grow_rad=self.grow_rad, grow_nm=self.grow_nm,
            grow_avg_ticks=n(self.grow_avg_s), probe_rad=self.probe_rad, probe_ticks=n(self.probe_s, 0),
            probe_moved_frac=self.probe_moved_frac)


@dataclass(frozen=True)
class BlockTicks:
    """A :class:`BlockConfig` as the detector runs it: its times in control ticks."""

    err_rad: float
    torque_nm: float
    still_rad_s: float
    detect_ticks: int
    moving_rad_s: float
    moving_ticks: int
    disagree_ticks: int
    grow_rad: float
    grow_nm: float
    grow_avg_ticks: int
    probe_rad: float
    probe_ticks: int
    probe_moved_frac: float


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

    def __init__(self, n_joints: int = 3, cfg: BlockConfig | None = None, dt_s: float = DEFAULT_DT_S) -> None:
        #: the configuration as given (times in s)
        self.config = cfg or BlockConfig()
        #: the configuration the detector runs: its times in ticks of ``dt_s``
        self.cfg = self.config.ticks(dt_s)
        self.n = n_joints
        self._blocked = [False] * n_joints
        self._tfault = [False] * n_joints
        self._resid_count = [0] * n_joints
        self._moving_count = [0] * n_joints
        self._last_transducer = [False] * n_joints
        self._resid_seen = [0] * n_joints  # ticks the residual has said blocked in this run of its count
        self._err_hist: list[deque[float]] = [deque(maxlen=self.cfg.detect_ticks) for _ in range(n_joints)]
        self._tau_hist: list[deque[float]] = [deque(maxlen=self.cfg.detect_ticks) for _ in range(n_joints)]
        self._probe_k = [-1] * n_joints  # ticks into the probe (-1: none)
        self._probe_q0 = [0.0] * n_joints  # the joint's angle when its probe started, rad
        self._probe_moved = [0.0] * n_joints  # the largest |q - q0| seen during the probe, rad

    def _floats(self, v: ArrayLike, name: str) -> list[float]:
        """v as n Python floats (signed); a list of n floats or a float64 n-vector is taken as it is."""
        if type(v) is list and len(v) == self.n and all(type(x) is float for x in v):
            return v
        if type(v) is np.ndarray and v.shape == (self.n,) and v.dtype == np.float64:
            return v.tolist()
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (self.n,):
            raise ValueError(f"BlockDetector.update: {name} needs {self.n} values, got shape {a.shape}")
        return a.tolist()

    def probe_offset(self) -> tuple[list[float], list[float]]:
        """The probe's reference offset for the coming tick: (Δq rad, dΔq/dk rad per tick) per joint.

        A raised cosine bump ``probe_rad (1 - cos 2πs) / 2`` with s = (k + 1) / probe_ticks (the MCU
        divides the derivative by its tick); zero on joints not being probed.
        """
        c = self.cfg
        off, vel = [0.0] * self.n, [0.0] * self.n
        w = 2.0 * math.pi / c.probe_ticks
        for j in range(self.n):
            k = self._probe_k[j]
            if k >= 0:
                x = w * (k + 1)
                off[j] = 0.5 * c.probe_rad * (1.0 - math.cos(x))
                vel[j] = 0.5 * c.probe_rad * w * math.sin(x)
        return off, vel

    @property
    def probing(self) -> tuple[bool, ...]:
        return tuple(k >= 0 for k in self._probe_k)

    @property
    def probing_any(self) -> bool:
        """any(probing), without the tuple."""
        return max(self._probe_k) >= 0

    def update(
        self,
        transducer: ArrayLike,
        err_rad: ArrayLike,
        torque_nm: ArrayLike,
        qd_est_rad_s: ArrayLike,
        q_rad: ArrayLike | None = None,
        load_nm: ArrayLike | None = None,
    ) -> BlockReport:
        """One tick: transducer flags, position error q_d - q (rad), applied torque (N·m), q̇ estimate,
        the measured angles (rad; without them no probe runs) and the joint torques the MCU's model
        explains by the load (N·m: Jᵀ F of the measured tip force, + g(q); None: no load known)."""
        if type(transducer) is np.ndarray and transducer.shape == (self.n,) and transducer.dtype == np.bool_:
            tr: list[bool] = transducer.tolist()
        else:
            tr_a = np.asarray(transducer, dtype=bool).reshape(-1)
            if tr_a.shape != (self.n,):
                raise ValueError(f"BlockDetector.update: transducer needs {self.n} flags, got shape {tr_a.shape}")
            tr = tr_a.tolist()
        err_signed = self._floats(err_rad, "err_rad")
        tau_signed = self._floats(torque_nm, "torque_nm")
        if load_nm is not None:
            ld = np.asarray(load_nm, dtype=float).reshape(-1).tolist()
            if len(ld) != self.n:
                raise ValueError(f"BlockDetector.update: load_nm needs {self.n} values, got {len(ld)}")
            tau_signed = [t - x if math.isfinite(x) else t for t, x in zip(tau_signed, ld, strict=True)]
        q = None if q_rad is None else np.asarray(q_rad, dtype=float).reshape(-1).tolist()
        if q is not None and len(q) != self.n:
            raise ValueError(f"BlockDetector.update: q_rad needs {self.n} values, got {len(q)}")
        resid, newly_b, newly_f = self.update_floats(tr, err_signed, tau_signed,
                                                     self._floats(qd_est_rad_s, "qd_est_rad_s"), q)
        return BlockReport(
            blocked=tuple(self._blocked),
            transducer_fault=tuple(self._tfault),
            residual_blocked=tuple(resid),
            newly_blocked=tuple(newly_b),
            newly_transducer_fault=tuple(newly_f),
        )

    def update_floats(self, tr: list[bool], err_signed: list[float], tau_signed: list[float],
                      qd_est_rad_s: list[float], q: list[float] | None) -> tuple[list[bool], list[bool], list[bool]]:
        """:meth:`update` on n-lists of Python bools and floats, the load already taken off the torque
        (the node's tick calls this); returns (residual_blocked, newly_blocked, newly_transducer_fault)."""
        err = [abs(x) for x in err_signed]
        vel = [abs(x) for x in qd_est_rad_s]
        c = self.cfg
        resid = [False] * self.n
        newly_b = [False] * self.n
        newly_f = [False] * self.n
        for j in range(self.n):
            # "pushing": the torque the load does not explain (with no load known: the torque itself)
            resid_now = err[j] >= c.err_rad and abs(tau_signed[j]) >= c.torque_nm and vel[j] <= c.still_rad_s
            hist, thist = self._err_hist[j], self._tau_hist[j]
            if resid_now:
                hist.append(err_signed[j])
                thist.append(tau_signed[j])
            else:
                hist.clear()
                thist.clear()
            count = self._resid_count[j] + 1 if resid_now else 0
            self._resid_count[j] = count
            # the window's demand grew: the reference went on and the joint stayed (not a steady load)
            grew = len(hist) == c.detect_ticks and abs(hist[-1]) - abs(hist[0]) >= c.grow_rad
            if grew:  # ... and the torque the load does not explain rose with it (nothing takes it: seized)
                m = min(c.grow_avg_ticks, c.detect_ticks)
                rise = (sum(list(thist)[-m:]) - sum(list(thist)[:m])) / m
                grew = math.copysign(1.0, hist[-1]) * rise >= c.grow_nm
            seen = count > 0 and (self._resid_seen[j] > 0 or (count >= c.detect_ticks and grew))
            self._resid_seen[j] = self._resid_seen[j] + 1 if seen else 0
            resid[j] = seen
            moving = self._moving_count[j] + 1 if tr[j] and vel[j] >= c.moving_rad_s else 0
            self._moving_count[j] = moving
            probe_disproves = False
            if self._probe_k[j] >= 0 and q is not None:
                self._probe_k[j] += 1
                if math.isfinite(q[j]):
                    self._probe_moved[j] = max(self._probe_moved[j], abs(q[j] - self._probe_q0[j]))
                if self._probe_k[j] >= c.probe_ticks:
                    self._probe_k[j] = -1
                    probe_disproves = self._probe_moved[j] >= c.probe_moved_frac * c.probe_rad
            trusted = tr[j] and not self._tfault[j]  # a transducer found wrong no longer marks its joint
            if not self._blocked[j] and (trusted or resid[j]):
                self._blocked[j] = newly_b[j] = True
                if trusted and not resid[j] and q is not None and math.isfinite(q[j]) and c.probe_ticks > 0:
                    self._probe_k[j], self._probe_q0[j], self._probe_moved[j] = 0, q[j], 0.0
            if not self._tfault[j] and (moving >= c.moving_ticks or probe_disproves
                                        or (self._resid_seen[j] > c.disagree_ticks - c.detect_ticks
                                            and not tr[j])):
                self._tfault[j] = newly_f[j] = True
            if probe_disproves and not resid[j]:
                self._blocked[j] = False  # the encoder showed the joint free: only the transducer is wrong
        self._last_transducer = tr
        return resid, newly_b, newly_f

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
                self._probe_k[j] = -1
        return self.blocked
