"""Identification of the finger's dynamics: an excitation within the stops, then least squares on the
linear-in-parameters regressor Y(q, q̇, q̈) θ = τ (issue #18, point 1).

The planar 3R finger (angles from +y, absolute headings φ_a = q_1 + ... + q_a, unit heading e(φ) =
(sin φ, cos φ)): link i's centre of mass is p_i = Σ_{a<i} l e(φ_a) + r_i e(φ_i). With
G_a = Σ_i m_i r_ia (r_ia = l for a < i, r_i for a = i: the first moments) and
h_aa = Σ_i m_i r_ia² + I_a, the Lagrange equations in φ are Q_φ = H(φ) φ̈ + c_φ + grav_φ with
H_ab = h_ab cos(φ_a - φ_b), c_φa = Σ_b h_ab sin(φ_a - φ_b) φ̇_b², grav_φa = -G_a (g_x cos φ_a - g_y sin φ_a),
and the off-diagonal h_01 = l G_1, h_02 = h_12 = l G_2. Joint torques: τ = Sᵀ Q_φ (suffix sums) + J_r q̈
(rotor inertias) + b q̇ + c sign(q̇). The base parameters (what the torques can tell apart):

    θ = (h_00 + J_r0, h_11, h_22, J_r1, J_r2, G_0, G_1, G_2, b_0, b_1, b_2, c_0, c_1, c_2)

In a horizontal plane (no gravity) G_0 does not appear at all and is reported as not identified. The link
masses follow from the first moments for links whose centre of mass is known (``com_m``, by default the
uniform link's l/2): m_2 = G_2/r_2, m_1 = (G_1 - m_2 l)/r_1, m_0 = (G_0 - (m_1 + m_2) l)/r_0; the link
inertias from h_11 and h_22; the first link's inertia is not separable from its rotor's (h_00 + J_r0), so
the rotor inertia of joint 1 is the estimate minus m_0 (r_0² + l²/12) - (m_1 + m_2) l².

Everything here is pure (numpy / scipy, no I/O); the MCU runs :class:`Calibration` on command
(``firmware_py.statemachine``), SI units throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cangrip.firmware_py.kinematics.geometry import jacobian_batch
from cangrip.firmware_py.model import RigidModel

FloatArray = NDArray[np.float64]

#: the base parameters, in the regressor's column order
PARAMS = ("J0", "h11", "h22", "Jr1", "Jr2", "G0", "G1", "G2", "b0", "b1", "b2", "c0", "c1", "c2")
#: samples slower than this (rad/s) are left out of the fit: Coulomb friction is set-valued at rest
MIN_SPEED_RAD_S = 0.1
#: default excitation: duration, s; amplitude as a fraction of the half-range between the stops (at most
#: ``MAX_AMPLITUDE_RAD``); base frequency, Hz (harmonics 1, 2, 3 with per-joint phases)
EXCITATION_S = 12.0
AMPLITUDE_FRACTION = 0.35
MAX_AMPLITUDE_RAD = 0.9
BASE_HZ = 0.5
#: tip forces below this read as no contact (the force sensor's noise), N
FORCE_DEADBAND_N = 0.1
#: span of the zero-phase window applied to both sides of the regression, s
FILTER_S = 0.07


def regressor(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, link_m: float,
              gravity_mps2: tuple[float, float] = (0.0, 0.0)) -> FloatArray:
    """Y of τ = Y θ for one state (shape (3,)) or a batch (shape (n, 3)): shape (3, 14) or (n, 3, 14),
    columns in :data:`PARAMS` order (``link_m`` m, gravity (g_x, g_y) m/s² in the finger's frame)."""
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q2 = np.atleast_2d(q)
    w = np.atleast_2d(np.asarray(qd, dtype=float))
    a = np.atleast_2d(np.asarray(qdd, dtype=float))
    n = q2.shape[0]
    phi, phid, phidd = np.cumsum(q2, 1), np.cumsum(w, 1), np.cumsum(a, 1)
    gx, gy = gravity_mps2
    # Q_φ per parameter: (n, 3 headings, 14)
    Q = np.zeros((n, 3, len(PARAMS)))
    Q[:, 0, 0] = phidd[:, 0]  # h_00 (+ J_r0, since φ_0 = q_0)
    Q[:, 1, 1] = phidd[:, 1]
    Q[:, 2, 2] = phidd[:, 2]

    def couple(col: int, a_: int, b_: int) -> None:
        """h_ab = h_ba = l·θ_col: its terms in Q_φa and Q_φb."""
        d = phi[:, a_] - phi[:, b_]
        Q[:, a_, col] += link_m * (np.cos(d) * phidd[:, b_] + np.sin(d) * phid[:, b_] ** 2)
        Q[:, b_, col] += link_m * (np.cos(d) * phidd[:, a_] - np.sin(d) * phid[:, a_] ** 2)

    couple(6, 0, 1)  # h_01 = l G_1
    couple(7, 0, 2)  # h_02 = l G_2
    couple(7, 1, 2)  # h_12 = l G_2
    for k, col in enumerate((5, 6, 7)):  # gravity: grav_φk = -G_k (g_x cos φ_k - g_y sin φ_k)
        Q[:, k, col] += -(gx * np.cos(phi[:, k]) - gy * np.sin(phi[:, k]))
    Y = np.flip(np.cumsum(np.flip(Q, 1), 1), 1)  # τ = Sᵀ Q_φ: suffix sums over the headings
    Y[:, 1, 3] += a[:, 1]
    Y[:, 2, 4] += a[:, 2]
    for j in range(3):
        Y[:, j, 8 + j] += w[:, j]
        Y[:, j, 11 + j] += np.sign(w[:, j])
    return Y[0] if single else Y


def theta_of(model: RigidModel, coulomb_nm: ArrayLike = (0.0, 0.0, 0.0)) -> FloatArray:
    """The base parameters of a rigid model (the regressor's truth for that model), :data:`PARAMS` order."""
    m = np.asarray(model.mass_kg, dtype=float)
    r = np.asarray(model.com_m, dtype=float)
    inertia = np.asarray(model.inertia_kgm2, dtype=float)
    arm = np.asarray(model.armature_kgm2, dtype=float)
    el = model.link_m
    g = (m[0] * r[0] + (m[1] + m[2]) * el, m[1] * r[1] + m[2] * el, m[2] * r[2])
    h = (m[0] * r[0] ** 2 + (m[1] + m[2]) * el**2 + inertia[0], m[1] * r[1] ** 2 + m[2] * el**2 + inertia[1],
         m[2] * r[2] ** 2 + inertia[2])
    return np.array([h[0] + arm[0], h[1], h[2], arm[1], arm[2], *g, *model.damping_nms,
                     *np.asarray(coulomb_nm, dtype=float)])


@dataclass(frozen=True)
class Estimate:
    """The outcome of an identification: base parameters, their identified flags, the physical values.

    :param theta: base parameters (:data:`PARAMS`), the unidentified ones NaN.
    :param mass_kg / inertia_kgm2 / rotor_kgm2 / viscous_nms / coulomb_nm: per joint (NaN: not identified).
    :param residual_rms_nm: RMS of τ - Y θ over the samples used, N·m.
    :param samples: samples used in the fit (of the 3 joints' equations, each counted once).
    """

    theta: FloatArray
    mass_kg: tuple[float, float, float]
    inertia_kgm2: tuple[float, float, float]
    rotor_kgm2: tuple[float, float, float]
    viscous_nms: tuple[float, float, float]
    coulomb_nm: tuple[float, float, float]
    residual_rms_nm: float
    samples: int

    def apply(self, model: RigidModel) -> RigidModel:
        """``model`` with every identified value written in (the others kept)."""
        def pick(new: tuple[float, float, float], old: tuple[float, float, float]) -> tuple[float, float, float]:
            v = [n if math.isfinite(n) else o for n, o in zip(new, old, strict=True)]
            return (v[0], v[1], v[2])

        return replace(model, mass_kg=pick(self.mass_kg, model.mass_kg),
                       inertia_kgm2=pick(self.inertia_kgm2, model.inertia_kgm2),
                       armature_kgm2=pick(self.rotor_kgm2, model.armature_kgm2),
                       damping_nms=pick(self.viscous_nms, model.damping_nms),
                       coulomb_nm=pick(self.coulomb_nm, model.coulomb_nm))


def physical(theta: FloatArray, link_m: float, com_m: tuple[float, float, float]) -> dict[str, tuple[float, ...]]:
    """Masses, inertias, rotor inertias from the base parameters, given the centres of mass (m)."""
    el = link_m
    r0, r1, r2 = com_m
    j0, h11, h22, jr1, jr2, g0, g1, g2 = (float(x) for x in theta[:8])
    m2 = g2 / r2
    m1 = (g1 - m2 * el) / r1
    m0 = (g0 - (m1 + m2) * el) / r0 if math.isfinite(g0) else math.nan
    i1 = h11 - m1 * r1**2 - m2 * el**2
    i2 = h22 - m2 * r2**2
    i0 = m0 * el**2 / 12.0 if math.isfinite(m0) else math.nan  # not separable from the rotor: the uniform link's
    jr0 = j0 - m0 * r0**2 - (m1 + m2) * el**2 - i0 if math.isfinite(m0) else math.nan
    return {"mass_kg": (m0, m1, m2), "inertia_kgm2": (i0, i1, i2), "rotor_kgm2": (jr0, jr1, jr2)}


def estimate(q: FloatArray, qd: FloatArray, qdd: FloatArray, tau: FloatArray, link_m: float,
             gravity_mps2: tuple[float, float] = (0.0, 0.0),
             com_m: tuple[float, float, float] | None = None,
             min_speed: float = MIN_SPEED_RAD_S) -> Estimate:
    """Least squares (numpy lstsq) of Y(q, q̇, q̈) θ = τ over the samples (shape (n, 3) each) where every
    joint moves faster than ``min_speed`` (rad/s); columns scaled to unit norm, G_0 left out without gravity."""
    keep = np.all(np.abs(qd) > min_speed, axis=1)
    Y = regressor(q, qd, qdd, link_m, gravity_mps2)
    return solve(Y, np.asarray(tau, dtype=float), keep, link_m, gravity_mps2, com_m)


def solve(Y: FloatArray, tau: FloatArray, keep: NDArray[np.bool_], link_m: float,
          gravity_mps2: tuple[float, float] = (0.0, 0.0),
          com_m: tuple[float, float, float] | None = None) -> Estimate:
    """Least squares of Y θ = τ (shapes (n, 3, 14) and (n, 3)) over the samples ``keep``."""
    if keep.sum() < 3 * len(PARAMS):
        raise ValueError(f"identify: only {int(keep.sum())} samples move on every joint (need "
                         f"{3 * len(PARAMS)}): the excitation is too small")
    Y = Y[keep].reshape(-1, len(PARAMS))
    b = tau[keep].reshape(-1)
    cols = np.ones(len(PARAMS), dtype=bool)
    if gravity_mps2 == (0.0, 0.0):
        cols[5] = False
    A = Y[:, cols]
    scale = np.linalg.norm(A, axis=0)
    sol, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
    theta = np.full(len(PARAMS), np.nan)
    theta[cols] = sol / scale
    resid = float(np.sqrt(np.mean((A @ (sol / scale) - b) ** 2)))
    r = com_m if com_m is not None else (link_m / 2, link_m / 2, link_m / 2)
    ph = physical(np.where(np.isnan(theta), np.nan, theta), link_m, r)

    def t3(v: tuple[float, ...] | FloatArray) -> tuple[float, float, float]:
        return (float(v[0]), float(v[1]), float(v[2]))

    return Estimate(theta, t3(ph["mass_kg"]), t3(ph["inertia_kgm2"]), t3(ph["rotor_kgm2"]), t3(theta[8:11]),
                    t3(theta[11:14]), resid, int(keep.sum()))


def excitation(q_center: ArrayLike, q_min: ArrayLike, q_max: ArrayLike, duration_s: float | None = None,
               base_hz: float = BASE_HZ) -> tuple[FloatArray, float, float]:
    """The excitation's per-joint amplitudes (rad, so that the motion stays within the stops with a margin),
    its base angular frequency (rad/s) and duration (s): q_d(t) = q_c + Σ_k A_j/k' sin(k ω t + ψ_jk) ramped
    in and out (:func:`excitation_ref`)."""
    c = np.asarray(q_center, dtype=float)
    lo, hi = np.asarray(q_min, dtype=float), np.asarray(q_max, dtype=float)
    room = np.minimum(c - lo, hi - c)
    if np.any(room <= 0.05):
        j = int(np.argmin(room))
        raise ValueError(f"identify: joint {j + 1} at {c[j]:.3f} rad has no room within its stops [{lo[j]}, {hi[j]}]")
    amp = np.minimum(AMPLITUDE_FRACTION * (hi - lo) / 2.0, np.minimum(MAX_AMPLITUDE_RAD, 0.8 * room))
    return amp, 2.0 * math.pi * base_hz, EXCITATION_S if duration_s is None else duration_s


#: (harmonic, weight) of the excitation and the per-joint phases (rad): three harmonics, distinct per joint
HARMONICS = ((1, 0.6), (2, 0.3), (3, 0.15))
PHASES = ((0.0, 1.1, 2.3), (0.7, 2.9, 0.4), (1.9, 0.3, 3.7))
#: ramp in and out, s (a C¹ cosine window: the reference starts and ends at rest at the centre)
RAMP_S = 0.5


def excitation_ref(t: float, center: FloatArray, amp: FloatArray, w: float, duration_s: float
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """q_d, q̇_d, q̈_d of the excitation at time t (s) from its start (held at the centre outside it)."""
    if t <= 0.0 or t >= duration_s:
        z = np.zeros(3)
        return center.copy(), z, z.copy()
    # window u(t): 0 -> 1 over RAMP_S, 1, 1 -> 0 over the last RAMP_S (raised cosine)
    ramp = min(RAMP_S, duration_s / 2)
    if t < ramp:
        x = t / ramp
        u, ud, udd = 0.5 - 0.5 * math.cos(math.pi * x), 0.5 * math.pi / ramp * math.sin(math.pi * x), \
            0.5 * (math.pi / ramp) ** 2 * math.cos(math.pi * x)
    elif t > duration_s - ramp:
        x = (duration_s - t) / ramp
        u, ud, udd = 0.5 - 0.5 * math.cos(math.pi * x), -0.5 * math.pi / ramp * math.sin(math.pi * x), \
            0.5 * (math.pi / ramp) ** 2 * math.cos(math.pi * x)
    else:
        u, ud, udd = 1.0, 0.0, 0.0
    s = np.zeros(3)
    sd = np.zeros(3)
    sdd = np.zeros(3)
    for j in range(3):
        for (k, wt), ph in zip(HARMONICS, PHASES[j], strict=True):
            arg = k * w * t + ph
            s[j] += wt * math.sin(arg)
            sd[j] += wt * k * w * math.cos(arg)
            sdd[j] -= wt * (k * w) ** 2 * math.sin(arg)
    # normalise so that |Σ| <= 1 (the weights sum to 1.05)
    norm = 1.0 / sum(wt for _, wt in HARMONICS)
    s, sd, sdd = s * norm, sd * norm, sdd * norm
    q = center + amp * u * s
    qd = amp * (ud * s + u * sd)
    qdd = amp * (udd * s + 2.0 * ud * sd + u * sdd)
    return q, qd, qdd


@dataclass
class Recording:
    """The samples an identification run records, one per control tick (SI units)."""

    enc: list[FloatArray]  # encoder angles, rad
    torque: list[FloatArray]  # torques sent, N·m (held over the tick)
    force: list[FloatArray]  # measured tip force, N (finger frame; zeros without a sensor)

    @classmethod
    def empty(cls) -> Recording:
        return cls([], [], [])


def estimate_from_recording(rec: Recording, dt_s: float, link_m: float,
                            gravity_mps2: tuple[float, float] = (0.0, 0.0),
                            actuator_tau_s: float = 1.0e-3, com_m: tuple[float, float, float] | None = None,
                            substeps: int = 16) -> Estimate:
    """The estimate from a recorded run. One linear zero-phase smoother (a Hann window of ``FILTER_S``)
    is applied to the encoder angles and to the torques alike, so that both sides of τ = Y θ see the same
    filter (the torque's tick-to-tick noise, the encoder noise through the control law, is real torque
    whose accelerations the smoothed angles must show as well): q̇ and q̈ at tick k are the central first
    and second differences of the smoothed angles, and the torque at tick k the weighted sum over the ticks
    k-1 and k that a second difference of the angles integrates, each the held command through the actuator's
    first-order lag ``actuator_tau_s`` (over ``substeps`` steps of the tick, as the actuator's current loop
    runs). The tip force's Jᵀ F is taken off (the contact is not the finger). Only samples whose whole
    window moves on every joint are used: near a velocity reversal a joint may stick, and its friction is
    then not c sign(q̇)."""
    enc = np.asarray(rec.enc, dtype=float)
    tau_cmd = np.asarray(rec.torque, dtype=float)
    force = np.asarray(rec.force, dtype=float)
    n = enc.shape[0]
    if n < 50 or not np.all(np.isfinite(enc)):
        raise ValueError(f"identify: {n} samples, {int((~np.isfinite(enc)).sum())} not finite: nothing to fit")
    # mean actuator torque over tick k (the lag stepped as the current loop does)
    h = dt_s / substeps
    decay = math.exp(-h / actuator_tau_s) if actuator_tau_s > 0.0 else 0.0
    # the second difference (q_{k+1} - 2 q_k + q_{k-1})/dt² of a semi-implicit Euler integration in S
    # substeps weighs the acceleration of substep r by (r - 1)/S² in tick k-1 and (S - r + 1)/S² in tick k:
    # the torque side gets the same weights (the actuator torque of each substep through the lag)
    act = tau_cmd[0].copy()
    rise = np.empty_like(tau_cmd)
    fall = np.empty_like(tau_cmd)
    s2 = float(substeps * substeps)
    for k in range(n):
        u = tau_cmd[k]
        a_k = np.zeros(3)
        b_k = np.zeros(3)
        for r in range(1, substeps + 1):
            act = u + (act - u) * decay
            a_k += (r - 1) * act
            b_k += (substeps - r + 1) * act
        rise[k] = a_k / s2
        fall[k] = b_k / s2
    half = max(1, round(FILTER_S / dt_s / 2))
    win = np.hanning(2 * half + 3)[1:-1]
    win /= win.sum()

    def smooth(x: FloatArray) -> FloatArray:
        return np.asarray(np.apply_along_axis(lambda c: np.convolve(c, win, mode="same"), 0, x), dtype=float)

    qf = smooth(enc)
    q = qf[1:-1]
    qd = (qf[2:] - qf[:-2]) / (2.0 * dt_s)
    qdd = (qf[2:] - 2.0 * qf[1:-1] + qf[:-2]) / dt_s**2
    # the contact's Jᵀ F, only where the sensor reads a contact (its noise alone would be 0.1 m x 0.02 N)
    f_k = np.where(np.linalg.norm(force, axis=1, keepdims=True) > FORCE_DEADBAND_N, force, 0.0)
    jt = np.einsum("nij,ni->nj", jacobian_batch(qf, link_m), f_k)
    tau = smooth(rise[:-1] + fall[1:] - jt[1:])[:-1]  # ticks k-1 and k, for k = 1 .. n-2
    Y = regressor(q, qd, qdd, link_m, gravity_mps2)
    moving = np.all(np.abs(qd) > MIN_SPEED_RAD_S, axis=1).astype(float)
    keep = np.convolve(moving, np.ones(2 * half + 1), mode="same") >= 2 * half + 1 - 0.5
    edge = max(2 * half, round(RAMP_S / dt_s))  # the window's start-up and the ramps
    keep[:edge] = False
    keep[-edge:] = False
    return solve(Y, tau, keep, link_m, gravity_mps2, com_m)


__all__ = ["PARAMS", "Estimate", "Recording", "estimate", "estimate_from_recording", "excitation",
           "excitation_ref", "physical", "regressor", "theta_of"]
