"""The control law's float path (``Controller.step``) against its numpy array form (``_step_array``).

The array form is the law as it was written on numpy vectors and matrices (``mass @ acc + nonmodel +
jt @ f_cmd``, ``np.minimum(np.maximum(...))``, ``solve_spd3``); the float path does the same element-wise
operations in the same order and sums the matrix-vector products left to right, so only those sums may
differ, in the last bits. Two controllers with the same gains run the same random sequences of ticks
(phase switches, force filters, saturation, NaN inputs, resets) and must agree to 1e-12 relative.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import numpy as np
import pytest

from cangrip.firmware_py.control import Controller, ControlOutput
from cangrip.firmware_py.gains import ForceGains, GainSet
from cangrip.firmware_py.model import DiagonalModel, RigidModel, diagonal_from_rigid

RTOL = 1e-12

GAINS = {
    "default": GainSet(),
    "force two-phase": replace(GainSet(), force=ForceGains(kf1=0.5, kf2=0.01, kf3=1e-4, p_f=30.0, tau_s=0.02)),
    "force single-phase": replace(GainSet(), force=ForceGains(kf1=0.2, kf2=0.005, tau_s=0.01)),
    "low limit": replace(GainSet(), torque_limit_nm=(0.05, 0.08, 0.03)),
}
MODELS: dict[str, RigidModel | DiagonalModel] = {
    "rigid": RigidModel(),
    "rigid gravity": RigidModel(gravity_mps2=(0.0, -9.81)),
    "diagonal": diagonal_from_rigid(RigidModel()),
}


def _close(a: np.ndarray, b: np.ndarray, what: str, scale: float) -> None:
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * scale, err_msg=what)


def _pair(model: RigidModel | DiagonalModel, gains: GainSet) -> tuple[Controller, Controller]:
    """A controller on the float path and one kept on the array form (its memory in arrays)."""
    fl, ar = Controller(model, gains), Controller(model, gains)
    assert fl._float_path
    ar._float_path = False
    ar.reset()
    return fl, ar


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
            args = (q, qd, q_des, qd_des, qdd_des, fd, fm)
            _agree(fl.step(*args), ar._step_array(*args), limit)
            if k == 200:
                fl.reset()
                ar.reset()


def test_float_path_without_force_arguments_equals_the_array_form() -> None:
    rng = np.random.default_rng(7)
    fl, ar = _pair(RigidModel(), GainSet())
    for _ in range(1000):
        q, qd, qdes = rng.uniform(-2, 2, 3), rng.normal(0, 1, 3), rng.uniform(-2, 2, 3)
        z = np.zeros(3)
        _agree(fl.step(q, qd, qdes, z, z), ar._step_array(q, qd, qdes, z, z), np.full(3, 0.5))


def test_other_laws_run_the_array_form() -> None:
    alpha = replace(GainSet(), motion=replace(GainSet().motion, alpha=0.5))
    assert not Controller(RigidModel(), alpha)._float_path
