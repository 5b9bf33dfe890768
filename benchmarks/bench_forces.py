"""Benchmark: force-distribution solve time per host tick for 2, 3, 5 and 8 fingers, LP vs QP (a table).

Run: .venv/bin/python benchmarks/bench_forces.py [--ticks 2000]

Each tick solves one distribution for a disc held against gravity while it follows a circle (so the
acceleration and orientation change every tick), through ``ForceDistributor.solve`` (the whole call as
the coordinator makes it: right-hand side, solve, cone check, world forces). Peers measured in the same
run: the QP through scipy's ``minimize(method="trust-constr")`` on the same constant matrices (fewer
ticks: it is slow), and the phase-1 certificate LP that runs only when a distribution is infeasible.
Anchor: Cheng and Orin's compact-dual LP took 1.47 ms for 2 fingers on 1990 hardware.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, minimize

from cangrip.hil_sim.geometry import GRAVITY_MPS2, knuckle_configuration, make_grasp
from cangrip.host.forces import ForceDistributor, ForceResult, Method
from cangrip.host.planner import FingerState, FingerStatus, decide
from cangrip.host.trajectory import Circle, Line


def stats(samples: list[float]) -> tuple[float, float]:
    arr = np.array(samples) * 1e6
    return float(np.median(arr)), float(np.percentile(arr, 99))


def time_per_tick(solve: Callable[[np.ndarray, float], Any], poses: np.ndarray, accs: np.ndarray,
                  check: Callable[[Any], None] | None = None) -> tuple[float, float]:
    """Median and p99 (us) of ``solve(acc, theta)``, one call a tick; ``check(result)`` after each (not timed)."""
    spent = []
    for p, a in zip(poses, accs, strict=True):
        t0 = time.perf_counter()
        res = solve(a, float(p[2]))
        spent.append(time.perf_counter() - t0)
        if check is not None:
            check(res)
    return stats(spent)


def _feasible(res: ForceResult) -> None:
    assert res.ok, res.message


def _infeasible_certified(res: ForceResult) -> None:
    assert not res.ok and res.certificate is not None


def trust_constr_qp(dist: ForceDistributor, acc: np.ndarray, theta: float) -> np.ndarray:
    """The same QP (min sum |F|^2 on the same constraint rows) through scipy's trust-constr."""
    active = tuple([True] * dist.n)
    mats = dist._matrices(active)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    w = dist.required_wrench(acc)
    w_obj = np.concatenate([rot.T @ w[:2], [w[2] / dist.length_m]])
    k = dist.n
    b_ub = np.concatenate([np.full(k, -dist.f_min_n), dist.f_max_n, np.zeros(2 * k)])
    x0 = np.zeros(2 * k)
    x0[0::2] = dist.f_min_n
    res = minimize(lambda x: 0.5 * x @ x, x0, jac=lambda x: x, hess=lambda x: np.eye(2 * k),
                   method="trust-constr", bounds=Bounds(-np.inf, np.inf),
                   constraints=[LinearConstraint(mats.a_eq, w_obj, w_obj),
                                LinearConstraint(mats.a_ub, -np.inf, b_ub)],
                   options={"gtol": 1e-9, "xtol": 1e-12})
    return np.asarray(res.x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000, help="solves per row (default 2000)")
    parser.add_argument("--tc-ticks", type=int, default=40, help="solves per trust-constr row (default 40)")
    args = parser.parse_args()
    traj = Circle((0.0, 0.0), 0.01, 0.0, 2 * np.pi, 2.0, 0.0, 0.5)
    times = np.linspace(0.0, 2.0, args.ticks)
    poses, _, accs = traj.evaluate(times)
    rows = []
    for n in (2, 3, 5, 8):
        grasp = make_grasp(n, mass_kg=0.1, mu=0.8)
        dist = ForceDistributor(grasp, gravity_mps2=GRAVITY_MPS2)
        row: dict[str, tuple[float, float]] = {}
        for method in (Method.QP, Method.LP):
            dist.solve(accs[0], float(poses[0, 2]), method=method)  # warm the matrix cache
            row[method.value] = time_per_tick(partial(dist.solve, method=method), poses, accs, check=_feasible)
        # the QP with the actuator torque rows |J^T F| <= tau_max, rebuilt every call from the joint angles
        qs = [knuckle_configuration(t) for t in grasp.tip_targets((0.0, 0.0, 0.0))]
        row["qp_tau"] = time_per_tick(partial(dist.solve, joint_angles_rad=qs), poses, accs, check=_feasible)
        tc = args.tc_ticks
        row["tc"] = time_per_tick(partial(trust_constr_qp, dist), poses[:tc], accs[:tc])
        # the infeasible path: force limits too low to hold the weight (solve + phase-1 certificate)
        weak = ForceDistributor(grasp, f_min_n=0.01, f_max_n=0.05, gravity_mps2=GRAVITY_MPS2)
        row["infeasible"] = time_per_tick(weak.solve, poses[:200], accs[:200], check=_infeasible_certified)
        rows.append((n, row))

    print(f"force distribution per tick, {args.ticks} ticks of a disc on a circle against gravity "
          f"(median / p99, us)")
    print(f"{'fingers':>7} | {'QP quadprog':>17} | {'QP + torque rows':>17} | {'LP linprog HiGHS':>17} | "
          f"{'QP trust-constr':>17} | {'infeasible+cert':>17}")
    print("-" * 110)
    for n, row in rows:
        keys = ("qp", "qp_tau", "lp", "tc", "infeasible")
        cells = " | ".join(f"{row[k][0]:8.0f} / {row[k][1]:6.0f}" for k in keys)
        print(f"{n:>7} | {cells}")
    print("anchor: Cheng and Orin's compact-dual LP, 2 fingers, 1990 hardware: 1470 us")
    bench_decide()


def bench_decide(repeats: int = 5) -> None:
    """Time of one planner decision (1 s of trajectory left, 51 host ticks) on the constructed cases."""
    grasp = make_grasp(3)
    dist = ForceDistributor(grasp, gravity_mps2=GRAVITY_MPS2)
    qs = [knuckle_configuration(t) for t in grasp.tip_targets((0.0, 0.0, 0.0))]
    cases = {
        "CONTINUE (joint 1 of finger 0 blocked, 1 cm)": ((True, False, False), 0.01),
        "REPLAN (joint 1 blocked, 3 cm)": ((True, False, False), 0.03),
        "HOLD (joints 2-3 blocked, 2 cm)": ((False, True, True), 0.02),
    }
    print(f"\nplanner decide(), 3 fingers, 1 s left (51 ticks), median of {repeats} (ms)")
    for name, (blocked, dx) in cases.items():
        fingers = [FingerStatus(FingerState.OPERATIONAL, qs[0], blocked)] + [
            FingerStatus(FingerState.OPERATIONAL, q) for q in qs[1:]]
        traj = Line((0.0, 0.0, 0.0), (dx, 0.0, 0.0), 1.0)
        spent = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            d = decide(grasp, fingers, traj, 0.0, dist)
            spent.append(time.perf_counter() - t0)
        print(f"  {name:<46} -> {d.action.value:<8} {np.median(spent) * 1e3:7.1f} ms")


if __name__ == "__main__":
    main()
