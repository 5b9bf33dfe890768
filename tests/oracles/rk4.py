"""Classic fourth-order Runge-Kutta, the tests' own integrator (independent of the plant's semi-implicit Euler)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def rk4(f: Callable[[np.ndarray], np.ndarray], y: np.ndarray, h: float, steps: int) -> np.ndarray:
    """``steps`` RK4 steps of size ``h`` of ``y' = f(y)`` from ``y``; returns the final state."""
    for _ in range(steps):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y
