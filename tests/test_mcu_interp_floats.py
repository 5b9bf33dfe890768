"""The interpolator's float sampling against numpy's ``powers @ c`` form of the same polynomial sums.

``TargetInterpolator.sample`` sums c_i τ^i (and its two derivatives) on Python floats in i order; numpy's
matrix-vector product may sum in another order, so the two agree to rounding: 1e-12 relative to the size
of the terms, on thousands of random segments and instants.
"""

from __future__ import annotations

import numpy as np

from cangrip.firmware_py.interp import InterpMode, TargetInterpolator

RTOL = 1e-12


def _numpy_form(c: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sampling as it was written on numpy arrays (the reference)."""
    powers = tau ** np.arange(6)
    q = powers @ c
    qd = (np.arange(1, 6) * powers[:5]) @ c[1:]
    qdd = (np.array([2.0, 6.0, 12.0, 20.0]) * powers[:4]) @ c[2:]
    return q, qd, qdd


def test_float_sampling_equals_the_numpy_form_on_random_segments() -> None:
    rng = np.random.default_rng(11)
    n_checked = 0
    for mode in InterpMode:
        for _ in range(400):
            n = int(rng.integers(1, 6))
            period = float(rng.uniform(0.005, 0.05))
            it = TargetInterpolator(rng.uniform(-2.5, 2.5, n), period, mode)
            now = 0.0
            for _ in range(3):  # consecutive segments: non-zero start velocities and accelerations
                it.set_target(rng.uniform(-2.5, 2.5, n), now)
                c = it._coef
                assert c is not None
                for frac in rng.uniform(0.0, 1.0, 4):
                    tau = float(frac) * period
                    ref = it.sample(now + tau)
                    want = _numpy_form(c, now + tau - now if tau > 0 else 0.0)
                    for got, exp, k in zip((ref.q, ref.qd, ref.qdd), want, range(3), strict=True):
                        # scale: the largest term of the sum (what rounding is relative to)
                        terms = np.abs(c[k:]) * (float(period) ** np.arange(6 - k))[:, None] * 20.0
                        np.testing.assert_allclose(got, exp, rtol=RTOL, atol=RTOL * float(terms.max()))
                    n_checked += 1
                now += float(rng.uniform(0.5, 1.0)) * period
    assert n_checked >= 9000


def test_float_segment_coefficients_equal_the_numpy_form_bit_for_bit() -> None:
    # the segment's coefficients are quintic_coeffs' elementwise operations joint by joint on floats, in
    # its order: the same IEEE operations, so the same bits (quintic_coeffs stays the reference form)
    from cangrip.firmware_py.interp import _quintic_floats, quintic_coeffs

    rng = np.random.default_rng(5)
    for _ in range(2000):
        p0, v0, a0, p1, v1 = (rng.uniform(-3.0, 3.0, 3) * s for s in (1.0, 20.0, 500.0, 1.0, 20.0))
        a1 = rng.uniform(-1.0, 1.0, 3) if rng.random() < 0.5 else np.zeros(3)
        t = float(rng.uniform(0.002, 0.1))
        want = quintic_coeffs(p0, v0, a0, p1, v1, a1, t)
        for j in range(3):
            got = _quintic_floats(float(p0[j]), float(v0[j]), float(a0[j]), float(p1[j]), float(v1[j]),
                                  float(a1[j]), t)
            assert got == tuple(want[:, j].tolist())
