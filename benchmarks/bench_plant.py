"""Plant emulator timings and the integrator study behind its substep choice (tables, no asserts).

The plant's two compiled kernels (``c``: hil_sim/plant/_ckernel.c built at install; ``numba``: the
fallback) are timed in the same run, alternating, the least CPU of several rounds each; the C rows are
left out where the extension is not built.

Run: .venv/bin/python benchmarks/bench_plant.py [--ticks N] [--skip-study]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cangrip.hil_sim.plant import (
    CollisionParams,
    ContactParams,
    FingerBase,
    FingerModel,
    LinkParams,
    ObjectParams,
    Plant,
    PlantConfig,
    coriolis,
    kinetic_energy,
    mass_matrix,
    ring_grasp,
)
from cangrip.hil_sim.plant import plant as plant_mod

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
# the numpy peer of the kernel: the tests' oracle
from oracles.plant_numpy import NumpyPlant

K = ContactParams().normal_stiffness_Npm
KERNELS = [k for k in ("c", "numba") if k != "c" or plant_mod.c_kernel_available()]
"""The compiled kernels timed here (both give the same bits: tests/test_plant_backends.py)."""


KP_NMPRAD, KD_NMSPRAD = 2.0, 0.005
"""Joint PD around the grasp pose (true state, 250 Hz): constant torques alone let the fingers buckle."""


#: make_plant's plants check link collisions (collision_table switches it off for its comparison)
_COLLISION = [True]


def _set_collision(on: bool) -> None:
    _COLLISION[0] = on


def make_plant(n: int, backend: str, substeps: int = 16) -> tuple[Plant, np.ndarray, np.ndarray]:
    g = ring_grasp(n, 0.025, 2.0, LinkParams(), K)
    # one finger alone would push the disc away: give it an immovable one
    obj = ObjectParams(mass_kg=1e9, inertia_kgm2=1e9) if n == 1 else ObjectParams()
    cfg = PlantConfig(bases=g.bases, obj=obj, substeps=substeps, collision=CollisionParams(enabled=_COLLISION[0]))
    p = NumpyPlant(cfg, seed=1, grasp=g) if backend == "numpy" else Plant(cfg, seed=1, grasp=g, kernel=backend)
    return p, g.holding_torques, g.q0


def hold(p: Plant, tau: np.ndarray, q0: np.ndarray, k: int) -> list[np.ndarray]:
    wobble = 0.01 * math.sin(0.05 * k)
    return list(tau + wobble + KP_NMPRAD * (q0 - p.q) - KD_NMSPRAD * p.qd)


def time_ticks(n: int, backend: str, ticks: int) -> tuple[float, float, int]:
    """Best of 3 runs: wall s and CPU s (this process) per tick, step + reading every finger's sensors
    (the PD outside the timing); and how many contacts are active at the end. CPU time is the figure
    that does not depend on what the other engineers run on the shared cores."""
    best_wall = best_cpu = math.inf
    active = 0
    for _ in range(3):
        p, tau, q0 = make_plant(n, backend)
        p.step(list(tau))  # warm-up (the kernel's load: numba's cache)
        wall = cpu = 0.0
        for k in range(ticks):
            c = hold(p, tau, q0, k)
            t0, c0 = time.perf_counter(), time.process_time()
            p.step(c)
            for i in range(n):
                p.sensors(i)
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
        best_wall = min(best_wall, wall / ticks)
        best_cpu = min(best_cpu, cpu / ticks)
        active = int(p.state.contact.sum())
    return best_wall, best_cpu, active


def cost_table(ticks: int) -> None:
    print(f"\nPlant cost per 4 ms control tick (16 substeps, object + contacts, best of 3 x {ticks} ticks)")
    print(
        f"{'fingers':>7} | {'backend':>7} | {'wall us':>8} | {'CPU us':>8} | {'sim s/wall s':>12} | contacts"
    )
    print("-" * 70)
    for n in (1, 3, 8):
        for backend in (*KERNELS, "numpy"):
            nt = ticks if backend != "numpy" else max(20, ticks // 20)
            wall, cpu, active = time_ticks(n, backend, nt)
            print(
                f"{n:>7} | {backend:>7} | {wall * 1e6:>8.1f} | {cpu * 1e6:>8.1f} | {0.004 / wall:>12.1f} |"
                f" {active:>3}/{n}"
            )


def kernel_call_table(calls: int, rounds: int = 7) -> None:
    """Each kernel function called alone on a 3-finger grasp's state (``integrate``: one tick's 16
    substeps, and with 0 substeps: the call's own cost, arguments and dispatch; ``link_depths``), the
    compiled kernels alternating round by round, the least CPU per call of ``rounds`` rounds each."""
    print(f"\nKernel calls alone, C vs numba (alternating, least of {rounds} rounds x {calls} calls), CPU us per call")
    print(f"{'fingers':>7} | {'call':>24} | " + " | ".join(f"{k:>8}" for k in KERNELS)
          + (" | numba / c" if len(KERNELS) == 2 else ""))
    print("-" * 75)
    for n in (1, 3, 8):
        p, tau, _ = make_plant(n, KERNELS[0])
        p.step(list(tau))
        args = _integrate_args(p)
        obj = p.config.obj
        assert obj is not None
        link_args = (p.q, p._base_pos, p._base_R, p._l, True, float(p.obj_pose[0]), float(p.obj_pose[1]),
                     obj.size_m[0], p.config.collision.link_radius_m, p._coll_pts, p._coll_out)
        rows: list[tuple[str, int, tuple[Any, ...]]] = [
            ("integrate, 16 substeps", 0, args), ("integrate, 0 substeps", 0, (0, *args[1:])),
            ("link_depths", 1, link_args)]
        for label, which, a in rows:
            best = {k: math.inf for k in KERNELS}
            for _ in range(rounds):
                for k in KERNELS:
                    fn = plant_mod.kernel_functions(k)[which]
                    fn(*a)  # warm (numba: its cache load)
                    c0 = time.process_time()
                    for _ in range(calls):
                        fn(*a)
                    best[k] = min(best[k], (time.process_time() - c0) / calls)
            ratio = f" | {best['numba'] / best['c']:>9.2f}" if len(KERNELS) == 2 else ""
            print(f"{n:>7} | {label:>24} | " + " | ".join(f"{best[k] * 1e6:>8.2f}" for k in KERNELS) + ratio)


def _integrate_args(p: Plant) -> tuple[Any, ...]:
    """The arguments ``Plant._integrate`` gives the kernel (captured from one call)."""
    got: list[tuple[Any, ...]] = []
    k = p.kernel
    saved = plant_mod._kernel_fns.get(k)
    plant_mod._kernel_fns[k] = (lambda *a: got.append(a), plant_mod.kernel_functions(k)[1])
    try:
        p._integrate()
    finally:
        if saved is None:
            del plant_mod._kernel_fns[k]
        else:
            plant_mod._kernel_fns[k] = saved
    return got[0]


def collision_table(ticks: int) -> None:
    """The per-tick link collision check (every link a capsule against the disc and the other fingers'
    links, hil_sim.plant.collision) on its own, and the whole tick with it switched off, CPU us."""
    print(f"\nLink collision check per tick (best of 3 x {ticks} calls), CPU us")
    print(f"{'fingers':>7} | {'kernel':>6} | {'link pairs':>10} | {'check us':>8} | {'tick us, check on':>17} |"
          f" {'tick us, off':>12}")
    print("-" * 78)
    for n in (1, 3, 8):
        for kernel in KERNELS:
            p, tau, _ = make_plant(n, kernel)
            p.step(list(tau))  # warm-up: the kernel's load
            best = math.inf
            for _ in range(3):
                c0 = time.process_time()
                for _ in range(ticks):
                    p._check_collisions()
                best = min(best, (time.process_time() - c0) / ticks)
            _, on, _ = time_ticks(n, kernel, ticks)
            _set_collision(False)
            try:
                _, off, _ = time_ticks(n, kernel, ticks)
            finally:
                _set_collision(True)
            pairs = 3 * n + 9 * n * (n - 1) // 2
            print(f"{n:>7} | {kernel:>6} | {pairs:>10} | {best * 1e6:>8.2f} | {on * 1e6:>17.1f} | {off * 1e6:>12.1f}")


def energy_study(rotor_kgm2: float) -> None:
    """Free finger, zero torque, no friction, 2 s from q=(0.3, 0.8, -0.5), qd=(6, -4, 8) rad/s."""
    links = LinkParams(viscous_Nms=0.0, coulomb_Nm=0.0, rotor_inertia_kgm2=rotor_kgm2)
    model = FingerModel.from_params(links)
    q0, v0 = np.array([0.3, 0.8, -0.5]), np.array([6.0, -4.0, 8.0])
    e0 = float(kinetic_energy(q0, v0, model))
    print(
        f"\nIntegrator energy error, free finger (rotor {rotor_kgm2:g} kg m^2) over 2 s: max |E/E0 - 1| "
        "(and E/E0 - 1 at the end)"
    )
    print(f"{'substeps':>8} | {'h ms':>6} | {'linearly implicit (used)':>26} | {'semi-implicit Euler':>24}")
    print("-" * 75)
    for sub in (1, 4, 16, 32):
        cfg = PlantConfig(bases=(FingerBase.ccw(0, 0, 0),), links=links, obj=None, substeps=sub)
        p = Plant(cfg, 0, q0=q0[None, :])
        p.qd[:] = v0
        devs = []
        for _ in range(500):
            p.step([np.zeros(3)])
            devs.append(float(kinetic_energy(p.q[0], p.qd[0], model)) / e0 - 1)
        # the textbook alternative: qd += h M^-1 (-C qd); q += h qd
        h = 0.004 / sub
        q, v = q0.copy(), v0.copy()
        devs_e = []
        for k in range(500 * sub):
            v = v + h * np.linalg.solve(mass_matrix(q, model), -coriolis(q, v, model))
            q = q + h * v
            if (k + 1) % sub == 0:
                devs_e.append(float(kinetic_energy(q, v, model)) / e0 - 1)
        a = f"{max(map(abs, devs)):.1e} ({devs[-1]:+.1e})"
        b = f"{max(map(abs, devs_e)):.1e} ({devs_e[-1]:+.1e})"
        print(f"{sub:>8} | {h * 1e3:>6.3f} | {a:>26} | {b:>24}")
    if rotor_kgm2 != LinkParams().rotor_inertia_kgm2:
        return
    cfg = PlantConfig(bases=(FingerBase.ccw(0, 0, 0),), links=links, obj=None)
    p = Plant(cfg, 0, q0=q0[None, :])
    p.qd[:] = v0
    devs = []
    for _ in range(5000):
        p.step([np.zeros(3)])
        devs.append(float(kinetic_energy(p.q[0], p.qd[0], model)) / e0 - 1)
    print(
        f"linearly implicit, 16 substeps, 20 s: E/E0 - 1 within [{min(devs):+.1e}, {max(devs):+.1e}], "
        f"last 2 s within [{min(devs[-500:]):+.1e}, {max(devs[-500:]):+.1e}]"
    )


def contact_study() -> None:
    """3-finger grasp (2 N squeeze, PD hold), the disc kicked to 0.05 m/s and 2 rad/s: error of its path
    over 0.2 s against a 256-substep reference, and whether the run stayed bounded."""

    def run(sub: int) -> np.ndarray:
        p, tau, q0 = make_plant(3, KERNELS[0], substeps=sub)
        p.obj_vel[:] = [0.05, 0.0, 2.0]
        xs = []
        for k in range(50):
            p.step(hold(p, tau, q0, k))
            xs.append(p.obj_pose.copy())
        if sub == 256:
            print(
                f"(reference run: contacts at the end {int(p.state.contact.sum())}/3, "
                f"peak |x| {np.abs(np.array(xs)[:, 0]).max() * 1e3:.2f} mm, "
                f"peak |theta| {np.abs(np.array(xs)[:, 2]).max():.3f} rad)"
            )
        return np.array(xs)

    ref = run(256)
    print("\nContact stiffness vs substeps: kicked grasp, max |pose - pose_256| over 0.2 s")
    print(f"{'substeps':>8} | {'h ms':>6} | {'x error m':>10} | {'theta err rad':>13} | bounded")
    print("-" * 55)
    for sub in (1, 2, 4, 8, 16, 32, 64):
        xs = run(sub)
        ok = bool(np.all(np.isfinite(xs)) and np.abs(xs[:, :2]).max() < 0.05)
        ex = float(np.abs(xs[:, 0] - ref[:, 0]).max()) if ok else math.nan
        et = float(np.abs(xs[:, 2] - ref[:, 2]).max()) if ok else math.nan
        print(f"{sub:>8} | {4.0 / sub:>6.3f} | {ex:>10.2e} | {et:>13.2e} | {'yes' if ok else 'NO'}")


def buckling_study() -> None:
    """Constant holding torques, frictionless joints: the kicked grasp's rotation grows exponentially."""
    print("\nConstant-torque grasp (3 fingers, 3 N, frictionless joints), disc kicked to 1e-6 rad/s")
    print(f"{'substeps':>8} | {'theta(0.1 s)':>12} | {'theta(0.2 s)':>12} | growth rate 1/s")
    print("-" * 58)
    links = LinkParams(coulomb_Nm=0.0)
    for sub in (16, 64):
        g = ring_grasp(3, 0.025, 3.0, links, K)
        p = Plant(PlantConfig(bases=g.bases, links=links, substeps=sub), seed=0, grasp=g)
        p.obj_vel[2] = 1e-6
        th = []
        for _ in range(50):
            p.step(list(g.holding_torques))
            th.append(abs(p.obj_pose[2]))
        rate = math.log(th[49] / th[24]) / 0.1
        print(f"{sub:>8} | {th[24]:>12.2e} | {th[49]:>12.2e} | {rate:>8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=2000, help="ticks (calls) per timing run (compiled; numpy gets 1/20)")
    ap.add_argument("--skip-study", action="store_true", help="only the cost table")
    args = ap.parse_args()
    cost_table(args.ticks)
    kernel_call_table(args.ticks)
    collision_table(args.ticks)
    if not args.skip_study:
        energy_study(LinkParams().rotor_inertia_kgm2)
        energy_study(1e-5)  # light rotors: M(q) varies strongly
        contact_study()
        buckling_study()


if __name__ == "__main__":
    main()
