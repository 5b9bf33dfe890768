"""Cost of one finger-MCU control step (estimator + control law) and its parts: a printed table, no asserts.

Run: .venv/bin/python benchmarks/bench_mcu.py [--repeat N]
Each row is the median over ``repeat`` interleaved batches of the per-call time (µs); filterpy and the
hand-written Kalman update are measured in the same rounds, so their ratio is comparable on a loaded
machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

from cangrip.firmware_py.blockdetect import BlockDetector
from cangrip.firmware_py.control import Controller
from cangrip.firmware_py.estimator import EstimatorConfig, JointEstimator, KalmanBackend
from cangrip.firmware_py.gains import GainSet
from cangrip.firmware_py.interp import TargetInterpolator
from cangrip.firmware_py.model import RigidModel, diagonal_from_rigid
from cangrip.firmware_py.statemachine import CommandKind, FingerCore

TICK_S = 0.004


def per_call_us(fns: list[Callable[[], object]], calls: int, repeat: int) -> list[float]:
    """Per function, the median over ``repeat`` batches of the mean time of one call, µs.

    The batches are interleaved (every function once per round), so a load change on the shared machine
    hits every row alike and the ratios stay comparable.
    """
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter_ns()
            for _ in range(calls):
                fn()
            times[i].append((time.perf_counter_ns() - t0) / calls / 1000.0)
    return [statistics.median(t) for t in times]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--calls", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cfg = EstimatorConfig()
    zs = [np.array([0.1, 0.2, 0.3]) + 1e-4 * rng.standard_normal(3) for _ in range(1024)]
    idx = [0]

    def reading() -> np.ndarray:
        idx[0] = (idx[0] + 1) % len(zs)
        return zs[idx[0]]

    est = JointEstimator(cfg=cfg)
    hand = JointEstimator(cfg=cfg, backend=KalmanBackend.SCALAR)

    rigid = RigidModel()
    ctl_r = Controller(rigid, GainSet())
    ctl_d = Controller(diagonal_from_rigid(rigid), GainSet())
    q = np.array([0.1, 0.2, 0.3])
    z3 = np.zeros(3)
    q_des = q + 0.01
    f2 = np.array([1.0, 0.5])
    it = TargetInterpolator(q)
    it.set_target(q_des, 0.0)
    det = BlockDetector()
    no_block = np.zeros(3, dtype=bool)

    def full_step(estimator: JointEstimator) -> None:
        e = estimator.step(reading())
        r = it.sample(0.008)
        out = ctl_r.step(e.q_rad, e.qd_rad_s, r.q, r.qd, r.qdd, f2, f2)
        det.update(no_block, r.q - e.q_rad, out.torque_nm, e.qd_rad_s)

    def started_core(backend: KalmanBackend) -> FingerCore:
        core = FingerCore(backend=backend)
        core.boot(0.0)
        core.tick(0.0, q, no_block)
        core.on_command(CommandKind.CONFIGURE, None, 0.0)
        core.on_command(CommandKind.START, None, 0.0)
        core.on_command(CommandKind.TARGET, q_des, 0.0)
        return core

    cores = {b: started_core(b) for b in KalmanBackend}

    def core_tick(core: FingerCore) -> None:
        core.on_command(CommandKind.KEEPALIVE, None, 0.004)  # keeps the watchdog fed at a fixed time
        core.tick(0.004, reading(), no_block, f2)

    rows = [
        ("estimator, filterpy KalmanFilter x3", lambda: est.step(reading())),
        ("estimator, hand-written 2-state x3", lambda: hand.step(reading())),
        ("control law, rigid model", lambda: ctl_r.step(q, z3, q_des, z3, z3, f2, f2)),
        ("control law, diagonal model", lambda: ctl_d.step(q, z3, q_des, z3, z3, f2, f2)),
        ("interpolator sample", lambda: it.sample(0.008)),
        ("block detector update", lambda: det.update(no_block, z3, z3, z3)),
        ("full step, hand-written estimator", lambda: full_step(hand)),
        ("full step: filterpy + interp + rigid law + detector", lambda: full_step(est)),
        ("FingerCore.tick, scalar estimator", lambda: core_tick(cores[KalmanBackend.SCALAR])),
        ("FingerCore.tick, filterpy estimator (default)", lambda: core_tick(cores[KalmanBackend.FILTERPY])),
    ]
    us = per_call_us([fn for _, fn in rows], args.calls, args.repeat)
    results = [(name, t) for (name, _), t in zip(rows, us, strict=True)]
    width = max(len(n) for n, _ in results)
    print(f"{'part':<{width}}  {'µs/call':>9}  {'% of 4 ms tick':>14}")
    for name, t in results:
        print(f"{name:<{width}}  {t:9.1f}  {100.0 * t * 1e-6 / TICK_S:13.2f}%")
    fp, hw, full = results[0][1], results[1][1], results[-3][1]
    print(f"\nfilterpy / hand-written estimator: {fp / hw:.1f}x")
    print(f"filterpy share of the full step: {fp / full:.0%}")
    print(f"FingerCore.tick filterpy / scalar: {results[-1][1] / results[-2][1]:.2f}x")


if __name__ == "__main__":
    main()
