"""What a finger's control law is configured with: plain values, shared by the host (which writes them over
ConfigWrite) and the MCU (which checks and runs them). Units: 1/s, 1/s², s, N·m.

Pure data: no I/O, nothing of the MCU's runtime, so that the coordinator can know what it writes without
importing the firmware. The checks of a gain set are the firmware's (``cangrip.firmware_py.control``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from cangrip.firmware_py.kinematics.finger import FINGER

FloatArray = NDArray[np.float64]

#: Default actuator torque limit, N·m.
DEFAULT_TORQUE_LIMIT_NM = FINGER.torque_limit_nm
#: Default command timeout (the MCU's watchdog), s.
DEFAULT_WATCHDOG_S = 0.200

__all__ = [
    "DATASHEET",
    "DEFAULT_TORQUE_LIMIT_NM",
    "DEFAULT_WATCHDOG_S",
    "FingerDynamics",
    "ForceGains",
    "GainSet",
    "LawKind",
    "MotionGains",
    "RobustGains",
]


class LawKind(IntEnum):
    """Which control law the MCU runs."""

    # the laws of docs/explanation/algorithm.md ("The control law", "The two-phase sliding-mode scheme")
    COMPUTED_TORQUE = 0  # two-phase (or single-phase) inverse-model law
    ROBUST_SLIDING = 1  # T = M(q̈_d + pΔq̇ + η sat(s/φ)) + C q̇ + g + Jᵀ F_measured


@dataclass(frozen=True)
class MotionGains:
    """Gains of the joint error dynamics α Δq̈ + 2ξ Δq̇ + ω² Δq = 0.

    :param omega2: ω_j², 1/s², per joint.
    :param xi: ξ_j, 1/s (phase-1 ξ^(1) when ``p`` is given, else the single-phase ξ).
    :param alpha: α (dimensionless, 1 = no acceleration feedback).
    :param p: slopes p_j (1/s) of the switching lines s = Δq̇ + pΔq; None = no sliding-mode scheme.
    :param xi2: phase-2 ξ^(2) (1/s); None = computed as (α p² + ω²)/(2p), the value that makes the line
        invariant. When given it is checked against that value.
    :param ki: integral gains k_I,j (1/s²) on the switching variable: the law's acceleration gains
        k_I ∫ s dt, integrated in phase 2 only (on the line), so that -p stays a root of the phase-2 error
        dynamics (λ + p)(α λ² + (2ξ2 - αp) λ + k_I) = 0 (docs/explanation/algorithm.md, "No dead band");
        0 = no integral action.
        The default puts the other two phase-2 roots at λ² + (ω²/p) λ + k_I = 0 near critical damping.
    :param i_limit: anti-windup clamp of |k_I ∫ s dt|, rad/s² per joint.
    :param i_band: the integrator runs only while |Δq_j| <= i_band, rad (conditional integration: the
        transient of a step, where s is not yet 0 on a discrete tick, does not wind it up).
    :param friction_eps: width of the smooth sign tanh(v_r/ε) of the Coulomb-friction compensation, rad/s
        (v_r = q̇_d + pΔq, the velocity the switching line asks for).
    """

    omega2: tuple[float, float, float] = (900.0, 900.0, 900.0)
    xi: tuple[float, float, float] = (9.0, 9.0, 9.0)
    alpha: float = 1.0
    p: tuple[float, float, float] | None = (40.0, 40.0, 40.0)
    xi2: tuple[float, float, float] | None = None
    ki: tuple[float, float, float] = (120.0, 120.0, 120.0)
    i_limit: float = 50.0
    i_band: float = 2e-3
    friction_eps: float = 0.005

    def xi_phase2(self) -> FloatArray:
        """ξ^(2)_j, 1/s: the given one, or (α p_j² + ω_j²)/(2 p_j)."""
        if self.xi2 is not None:
            return np.asarray(self.xi2, dtype=float)
        if self.p is None:
            return np.asarray(self.xi, dtype=float)
        p = np.asarray(self.p, dtype=float)
        return (self.alpha * p**2 + np.asarray(self.omega2, dtype=float)) / (2.0 * p)


@dataclass(frozen=True)
class ForceGains:
    """Force correction F̃ = F_d + K_F1 ΔF + K_F2 ΔḞ + K_F3 ΔF̈ (same gains for x and y).

    The closed force loop this specifies is K_F3 ΔF̈ + K_F2 ΔḞ + (1 + K_F1) ΔF = 0, i.e. the paper's
    k3 = K_f3, k2 = K_f2, k1 = 1 - K_f1 with K_F1 = -K_f1.

    :param kf1: K_F1 (dimensionless).
    :param kf2: K_F2, s (phase-1 value when ``p_f`` is given).
    :param kf3: K_F3, s² (0: no ΔF̈ term).
    :param p_f: slope (1/s) of the force switching line ΔḞ + p_F ΔF = 0; None = single phase.
    :param kf2_phase2: phase-2 K_F2 (s); None = (K_F3 p_F² + 1 + K_F1)/p_F (35b).
    :param tau_s: time constant of the first-order filter on the force differences, s.
    """

    kf1: float = 0.0
    kf2: float = 0.0
    kf3: float = 0.0
    p_f: float | None = None
    kf2_phase2: float | None = None
    tau_s: float = 0.02

    def kf2_sliding(self) -> float:
        """Phase-2 K_F2, s."""
        if self.kf2_phase2 is not None:
            return self.kf2_phase2
        if self.p_f is None:
            return self.kf2
        return (self.kf3 * self.p_f**2 + 1.0 + self.kf1) / self.p_f


@dataclass(frozen=True)
class RobustGains:
    """Robust variant: η_j (rad/s²) and boundary-layer width φ_j (rad/s) of η sat(s/φ), and the bound ρ
    (N, per force component) of the force uncertainty |F^M - F| <= ρ (paper eq. 7) that η must dominate:
    η_j > Σ_m |[M⁻¹ D(q)]_jm| ρ_m over the stops (checked by the MCU, ``control.check_robust``)."""

    eta: tuple[float, float, float] = (50.0, 50.0, 50.0)
    phi: tuple[float, float, float] = (0.5, 0.5, 0.5)
    rho: tuple[float, float] = (0.2, 0.2)


@dataclass(frozen=True)
class FingerDynamics:
    """The finger's rigid-body and friction parameters as the host knows them (its datasheet, or a
    calibration), written to the MCU's model at boot (ConfigWrite link_mass .. coulomb_friction), per joint.

    :param mass_kg: link masses, kg. :param com_m: centre of mass from the proximal joint, m.
    :param inertia_kgm2: link inertia about its centre of mass, kg·m². :param rotor_inertia_kgm2: reflected
    rotor inertia, kg·m². :param viscous_nms: viscous friction, N·m·s/rad. :param coulomb_nm: Coulomb
    friction, N·m.
    """

    mass_kg: tuple[float, float, float] = (0.03, 0.03, 0.03)
    com_m: tuple[float, float, float] = (FINGER.link_m / 2, FINGER.link_m / 2, FINGER.link_m / 2)
    inertia_kgm2: tuple[float, float, float] = (4.0e-6, 4.0e-6, 4.0e-6)  # 0.03 kg (0.04 m)² / 12
    rotor_inertia_kgm2: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    viscous_nms: tuple[float, float, float] = (1.0e-3, 1.0e-3, 1.0e-3)
    coulomb_nm: tuple[float, float, float] = (5.0e-3, 5.0e-3, 5.0e-3)


#: the gripper's finger: uniform 30 g links of ``FINGER.link_m``, its motors' rotor inertia and friction
DATASHEET = FingerDynamics()


@dataclass(frozen=True)
class GainSet:
    """Everything the control law is configured with."""

    motion: MotionGains = field(default_factory=MotionGains)
    force: ForceGains = field(default_factory=ForceGains)
    law: LawKind = LawKind.COMPUTED_TORQUE
    robust: RobustGains = field(default_factory=RobustGains)
    torque_limit_nm: tuple[float, float, float] = (
        DEFAULT_TORQUE_LIMIT_NM,
        DEFAULT_TORQUE_LIMIT_NM,
        DEFAULT_TORQUE_LIMIT_NM,
    )
