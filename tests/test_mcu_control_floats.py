"""The control law's float path (``Controller.step``) against its numpy array form (tests/oracles).

The oracle ``ArrayController`` is the law as written on numpy vectors and matrices (``mass @ acc +
nonmodel + jt @ f_cmd``, ``np.clip``, ``np.linalg.solve``); the float path does the same element-wise
operations in the same order and sums the matrix-vector products left to right, so only those sums (and
the solve) may differ, in the last bits. Both run the same random sequences of ticks (phase switches,
force filters, saturation, NaN inputs, resets) for every law the firmware offers (the inverse-model law
with α = 1 and with acceleration feedback α != 1, single- and two-phase force schemes, the robust sliding
law) and must agree to 1e-12 relative.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import numpy as np
import pytest
from oracles.control_array import ArrayController

from cangrip.firmware_py.control import Controller, ControlOutput
from cangrip.firmware_py.gains import ForceGains, GainSet, LawKind, MotionGains, RobustGains
from cangrip.firmware_py.model import DiagonalModel, RigidModel, diagonal_from_rigid

RTOL = 1e-12

GAINS = {
    "default": GainSet(),
    "force two-phase": replace(GainSet(), force=ForceGains(kf1=0.5, kf2=0.01, kf3=1e-4, p_f=30.0, tau_s=0.02)),
    "force single-phase": replace(GainSet(), force=ForceGains(kf1=0.2, kf2=0.005, tau_s=0.01)),
    "low limit": replace(GainSet(), torque_limit_nm=(0.05, 0.08, 0.03)),
    "single-phase motion": replace(GainSet(), motion=MotionGains(p=None, xi=(30.0, 25.0, 40.0))),
    "alpha 0.5": replace(GainSet(), motion=MotionGains(alpha=0.5),
                         force=ForceGains(kf1=0.5, kf2=0.01, kf3=1e-4, p_f=30.0, tau_s=0.02)),
    "robust": GainSet(law=LawKind.ROBUST_SLIDING, robust=RobustGains(eta=(150.0, 80.0, 40.0), phi=(1.0, 0.3, 2.0))),
}
MODELS: dict[str, RigidModel | DiagonalModel] = {
    "rigid": RigidModel(),
    "rigid gravity": RigidModel(gravity_mps2=(0.0, -9.81)),
    "rigid friction": RigidModel(coulomb_nm=(5e-3, 4e-3, 6e-3), mass_kg=(0.03, 0.03, 0.03)),
    "diagonal": diagonal_from_rigid(RigidModel()),
}


def _close(a: np.ndarray, b: np.ndarray, what: str, scale: float) -> None:
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * scale, err_msg=what)


def _pair(model: RigidModel | DiagonalModel, gains: GainSet) -> tuple[Controller, ArrayController]:
    """The firmware's controller and the array oracle with the same gains."""
    return Controller(model, gains), ArrayController(model, gains)


def _agree(fl: ControlOutput, ar: ControlOutput, limit: np.ndarray) -> None:
    assert fl.nonfinite == ar.nonfinite
    assert fl.phase == ar.phase
    np.testing.assert_array_equal(fl.s, ar.s)  # element-wise, the same operations: bit for bit
    np.testing.assert_array_equal(fl.force_cmd_n, ar.force_cmd_n)
    if ar.nonfinite:
        np.testing.assert_array_equal(fl.torque_nm, ar.torque_nm)
        return
    raw_scale = float(np.abs(ar.raw_torque_nm).max()) + 1e-3
    _close(fl.raw_torque_nm, ar.raw_torque_nm, "raw torque", raw_scale)
    _close(fl.torque_nm, ar.torque_nm, "torque", raw_scale)
    edge = np.abs(np.abs(ar.raw_torque_nm) - limit) <= 1e-11 * raw_scale  # a sum at the limit may clip either way
    np.testing.assert_array_equal(fl.saturated[~edge], ar.saturated[~edge])
    acc_scale = float(np.abs(ar.model_accel_rad_s2).max()) + 1e-3
    _close(fl.model_accel_rad_s2, ar.model_accel_rad_s2, "model acceleration", acc_scale)


@pytest.mark.parametrize("model_name", list(MODELS))
@pytest.mark.parametrize("gains_name", list(GAINS))
def test_float_path_equals_the_array_form_on_random_sequences(model_name: str, gains_name: str) -> None:
    model, gains = MODELS[model_name], GAINS[gains_name]
    # a constant seed per case (zlib.crc32, not hash(): str hashing changes with PYTHONHASHSEED)
    rng = np.random.default_rng(zlib.crc32(f"{model_name}/{gains_name}".encode()))
    limit = np.asarray(gains.torque_limit_nm, dtype=float)
    for _ in range(10):  # 10 sequences of 300 ticks per case: 3000 ticks
        fl, ar = _pair(model, gains)
        q = rng.uniform(-2.5, 2.5, 3)
        for k in range(300):
            q = q + rng.normal(0.0, 0.01, 3)
            qd = rng.normal(0.0, 1.0, 3)
            q_des = q + rng.normal(0.0, 10.0 ** rng.uniform(-5, -1), 3)
            qd_des = rng.normal(0.0, 0.5, 3)
            qdd_des = rng.normal(0.0, 5.0, 3)
            fd = rng.normal(0.0, 2.0, 2)
            fm = fd + rng.normal(0.0, 0.5, 2)
            if k % 97 == 50:  # a NaN input: never reaches the actuator, never enters the memory
                qd = qd.copy()
                qd[k % 3] = np.nan
            qdd_meas = qdd_des + rng.normal(0.0, 2.0, 3)
            args = (q, qd, q_des, qd_des, qdd_des, fd, fm, qdd_meas)
            _agree(fl.step(*args), ar.step(*args), limit)
            if k == 200:
                fl.reset()
                ar.reset()


def test_float_path_without_force_arguments_equals_the_array_form() -> None:
    rng = np.random.default_rng(7)
    fl, ar = _pair(RigidModel(), GainSet())
    for _ in range(1000):
        q, qd, qdes = rng.uniform(-2, 2, 3), rng.normal(0, 1, 3), rng.uniform(-2, 2, 3)
        z = np.zeros(3)
        _agree(fl.step(q, qd, qdes, z, z), ar.step(q, qd, qdes, z, z), np.full(3, 0.5))


def test_the_comparison_sees_a_changed_law() -> None:
    """The comparison is not vacuous: a sign or a term changed in the law makes the two disagree."""
    rng = np.random.default_rng(3)
    q, qd, qdes = rng.uniform(-2, 2, 3), rng.normal(0, 1, 3), rng.uniform(-2, 2, 3)
    z = np.zeros(3)
    for gains in (GainSet(), GAINS["robust"], GAINS["alpha 0.5"]):
        fl, ar = _pair(RigidModel(), gains)
        ar.gains = replace(gains, motion=replace(gains.motion, omega2=(901.0, 900.0, 900.0)),
                           robust=RobustGains(eta=tuple(1.01 * e for e in gains.robust.eta),  # type: ignore[arg-type]
                                              phi=gains.robust.phi))
        with pytest.raises(AssertionError):
            _agree(fl.step(q, qd, qdes, z, z, None, None, z), ar.step(q, qd, qdes, z, z, None, None, z),
                   np.full(3, 1e9))


def test_alpha_below_one_needs_the_measured_acceleration_and_changes_nothing_without_it() -> None:
    ctl = Controller(RigidModel(), GAINS["alpha 0.5"])
    z = np.zeros(3)
    with pytest.raises(ValueError, match="qdd_meas"):
        ctl.step(z, z, np.full(3, 0.1), z, z)
    assert ctl._s_prev is None  # nothing half-done: the phase memory did not move
