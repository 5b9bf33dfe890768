"""One finger MCU core (``FingerCore``) in closed loop with the plant, no bus and no object: the step
responses and the identification runs of the control law's figures (tests/test_mcu_steps.py,
benchmarks/bench_tracking.py).

Per tick, as on the rig: the commands of the tick, the core's tick on this tick's sensor reading, the
plant's step with the torques sent. SI units (rad, s, N·m).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from cangrip.dbc.enums import NodeState
from cangrip.firmware_py.estimator import KalmanBackend
from cangrip.firmware_py.statemachine import CommandKind, FingerCore, McuConfig
from cangrip.hil_sim.geometry import FingerBase
from cangrip.hil_sim.plant import Plant, PlantConfig

FloatArray = NDArray[np.float64]

#: where the step responses start, rad (inside every stop, links not folded)
Q_START = (0.3, 0.5, 0.4)


@dataclass(frozen=True)
class StepFigures:
    """The figures of one joint-step response (per joint)."""

    settle_s: tuple[float, ...]  # after the target: the last time |q - θ| exceeded 2 % of the step, s
    final_err_rad: tuple[float, ...]  # |q - θ| (the plant's true angles) at the end of the window, rad
    overshoot: tuple[float, ...]  # largest excursion past the target, fraction of the step


class FingerLoop:
    """A configured, started finger core on a one-finger plant (``plant_config`` without an object)."""

    def __init__(self, cfg: McuConfig | None = None, *, plant_config: PlantConfig | None = None,
                 q0: Sequence[float] = Q_START, seed: int = 0, gravity_mps2: tuple[float, float] | None = None,
                 dt_s: float | None = None) -> None:
        pc = plant_config or PlantConfig(bases=(FingerBase.ccw(0.0, 0.0),), obj=None)
        if dt_s is not None:
            pc = replace(pc, dt_s=dt_s)
        if gravity_mps2 is not None:
            pc = replace(pc, gravity_mps2=gravity_mps2)
        self.dt_s = pc.dt_s
        self.plant = Plant(pc, seed=seed, q0=np.array([q0], dtype=float))
        base = cfg or McuConfig()
        self.cfg = replace(base, estimator=replace(base.estimator, dt_s=self.dt_s))
        self.core = FingerCore(self.dt_s, KalmanBackend.SCALAR)
        self.tick = 0
        self.torques: list[FloatArray] = []
        self.core.boot(0.0)
        self.run(2)  # a first estimate
        for kind, val in ((CommandKind.CONFIGURE, self.cfg), (CommandKind.START, None)):
            self.core.on_command(kind, val, self.now_s)
        if self.core.sm.state != NodeState.OPERATIONAL:
            raise ValueError(f"FingerLoop: the core did not start: {self.core.sm.refused_reason}")

    @property
    def now_s(self) -> float:
        return self.tick * self.dt_s

    def target(self, theta: Sequence[float]) -> None:
        """A TipTarget's joint target θ_k (rad), now."""
        self.core.on_command(CommandKind.TARGET, np.asarray(theta, dtype=float), self.now_s)

    def keepalive(self) -> None:
        self.core.on_command(CommandKind.KEEPALIVE, None, self.now_s)

    def run(self, ticks: int, keepalive_every: int = 5) -> FloatArray:
        """Run ``ticks`` control ticks (a keep-alive every ``keepalive_every`` ticks); the plant's true q
        after each, shape (ticks, 3)."""
        out = np.empty((ticks, 3))
        for k in range(ticks):
            if keepalive_every and self.tick % keepalive_every == 0 and self.core.sm.config is not None:
                self.keepalive()
            r = self.plant.sensors(0)
            t = self.core.tick(self.now_s, r.angles_rad, r.blocked, r.tip_force_N)
            self.torques.append(t.torque_nm)
            self.plant.step([t.torque_nm])
            self.tick += 1
            out[k] = self.plant.q[0]
        return out

    @property
    def q(self) -> FloatArray:
        """The plant's true joint angles, rad."""
        return np.asarray(self.plant.q[0].copy(), dtype=float)


def step_figures(q: FloatArray, theta: FloatArray, q_from: FloatArray, dt_s: float,
                 band: float = 0.02) -> StepFigures:
    """Settling time (within ``band`` of the step, measured from the target), final error and overshoot of
    the samples ``q`` (shape (n, 3), the first one tick after the target) for a step q_from -> theta."""
    step = np.abs(theta - q_from)
    err = np.abs(q - theta)
    settle = []
    over = []
    for j in range(3):
        outside = np.nonzero(err[:, j] > band * step[j])[0]
        settle.append(float((outside[-1] + 1) * dt_s) if outside.size else 0.0)
        sgn = np.sign(theta[j] - q_from[j])
        over.append(float(max(0.0, np.max(sgn * (q[:, j] - theta[j]))) / step[j]) if step[j] > 0 else 0.0)
    return StepFigures(tuple(settle), tuple(float(e) for e in err[-1]), tuple(over))


def double_step(cfg: McuConfig | None = None, step_rad: float = 0.1, window_s: float = 0.6,
                seed: int = 0, **kw: object) -> tuple[StepFigures, StepFigures]:
    """Two successive joint steps of ``step_rad`` on every joint, each followed for ``window_s``: the
    figures of the first and of the second."""
    loop = FingerLoop(cfg, seed=seed, **kw)  # type: ignore[arg-type]
    loop.run(25)
    n = round(window_s / loop.dt_s)
    figs = []
    q_from = np.asarray(Q_START, dtype=float)
    for _ in range(2):
        theta = q_from + step_rad
        loop.target(theta)
        q = loop.run(n)
        figs.append(step_figures(q, theta, q_from, loop.dt_s))
        q_from = theta
    return figs[0], figs[1]


__all__ = ["Q_START", "FingerLoop", "StepFigures", "double_step", "step_figures"]
