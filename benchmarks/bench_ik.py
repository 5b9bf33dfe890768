"""IK timings: kinematics.solve vs scipy least_squares, ikpy and robotics-toolbox ik_LM (printed tables).

Run: .venv/bin/python benchmarks/bench_ik.py [--n 2000] [--seed 1]

Same targets for every solver, in one run. "reachable": all joints free, no stops, targets = FK of random
configurations. "mixed": random masks, stops and targets (some unreachable) as in the property tests. A peer
"succeeds" when its tip error exceeds the true nearest distance (0 when reachable; solve's nearest otherwise,
checked against brute force by the tests) by at most 1e-6·l and it keeps the stops and the blocked joints.
Also: the 3-joint refinement (golden section vs scipy minimize_scalar) and workspace grid points/s.
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cangrip.firmware_py.kinematics import Obstacles, family_refiner, solve
from cangrip.firmware_py.kinematics.workspace import MASKS, grid, mask_blocked, reachable_mask

L = 0.04
Case = dict[str, object]


def tip_of(q: np.ndarray, l: float) -> np.ndarray:
    a1 = q[0]
    a2 = a1 + q[1]
    a3 = a2 + q[2]
    return np.array(
        [l * (math.sin(a1) + math.sin(a2) + math.sin(a3)), l * (math.cos(a1) + math.cos(a2) + math.cos(a3))]
    )


def make_reachable(n: int, rng: np.random.Generator) -> list[Case]:
    out: list[Case] = []
    for _ in range(n):
        q = rng.uniform(-math.pi, math.pi, 3)
        qt = rng.uniform(-math.pi, math.pi, 3)
        out.append(
            {
                "q": q,
                "P": tip_of(qt, L),
                "lo": np.full(3, -np.inf),
                "hi": np.full(3, np.inf),
                "bl": np.zeros(3, bool),
            }
        )
    return out


def make_mixed(n: int, rng: np.random.Generator) -> list[Case]:
    out: list[Case] = []
    for _ in range(n):
        q = rng.uniform(-math.pi, math.pi, 3)
        has = rng.uniform(size=3) < 0.5
        lo = np.where(has, q - rng.uniform(0, 2.5, 3), -np.inf)
        hi = np.where(has, q + rng.uniform(0, 2.5, 3), np.inf)
        bl = rng.uniform(size=3) < 0.35
        if rng.uniform() < 0.5:
            r = 3.3 * L * math.sqrt(rng.uniform())
            a = rng.uniform(-math.pi, math.pi)
            p = np.array([r * math.sin(a), r * math.cos(a)])
        else:
            qq = q + np.where(~bl & (rng.uniform(size=3) < 0.6), rng.uniform(-math.pi, math.pi, 3), 0.0)
            p = tip_of(qq, L)
        out.append({"q": q, "P": p, "lo": lo, "hi": hi, "bl": bl})
    return out


def limits(c: Case) -> list[tuple[float | None, float | None]]:
    lo, hi = c["lo"], c["hi"]
    assert isinstance(lo, np.ndarray) and isinstance(hi, np.ndarray)
    return [
        (float(a) if math.isfinite(a) else None, float(b) if math.isfinite(b) else None)
        for a, b in zip(lo, hi, strict=True)
    ]


# ---- solvers: each returns q (rad, 3) for one case ------------------------------------------------------


def run_solve(c: Case) -> np.ndarray:
    r = solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"]))  # type: ignore[arg-type]
    return np.array(r.q)


def run_least_squares(c: Case) -> np.ndarray:
    q0 = np.array(c["q"], float)
    bl = np.asarray(c["bl"])
    free = np.flatnonzero(~bl)
    p = np.asarray(c["P"])
    if len(free) == 0:
        return q0
    lo = np.asarray(c["lo"])[free]
    hi = np.asarray(c["hi"])[free]

    def resid(x: np.ndarray) -> np.ndarray:
        q = q0.copy()
        q[free] = x
        return (tip_of(q, L) - p) / L

    x0 = np.clip(q0[free], lo, hi)
    res = least_squares(resid, x0, bounds=(lo, hi), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    q = q0.copy()
    q[free] = res.x
    return q


def make_ikpy() -> Callable[[Case], np.ndarray] | str:
    try:
        from ikpy.chain import Chain
        from ikpy.link import OriginLink, URDFLink
    except Exception as exc:  # reported in the table
        return f"ikpy unavailable: {exc}"

    def chain(active: list[bool]) -> Chain:
        links = [OriginLink()]
        for k in range(3):
            links.append(
                URDFLink(
                    name=f"j{k + 1}",
                    origin_translation=np.array([0.0, 0.0 if k == 0 else L, 0.0]),
                    origin_orientation=np.zeros(3),
                    rotation=np.array([0.0, 0.0, 1.0]),
                )
            )
        links.append(
            URDFLink(
                name="tip",
                origin_translation=np.array([0.0, L, 0.0]),
                origin_orientation=np.zeros(3),
                joint_type="fixed",
            )
        )
        return Chain(links, active_links_mask=[False, *active, False])

    chains = {}
    for bits in range(8):
        active = [not bool(bits >> (2 - j) & 1) for j in range(3)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chains[bits] = chain(active)

    def run(c: Case) -> np.ndarray:
        bl = np.asarray(c["bl"])
        ch = chains[int(bl[0]) * 4 + int(bl[1]) * 2 + int(bl[2])]
        lo, hi = np.asarray(c["lo"]), np.asarray(c["hi"])
        for k in range(3):  # ikpy angle = -θ (rotation about +z; θ is measured from +y towards +x)
            ch.links[k + 1].bounds = (float(-hi[k]), float(-lo[k]))  # ±inf when there is no stop
        q0 = np.array(c["q"], float)
        p = np.asarray(c["P"])
        init = np.array([0.0, *(-q0), 0.0])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = ch.inverse_kinematics(target_position=[p[0], p[1], 0.0], initial_position=init)
        return -np.asarray(sol[1:4])

    return run


def make_rtb() -> Callable[[Case], np.ndarray] | str:
    try:
        import roboticstoolbox as rtb
        from roboticstoolbox import ET
        from spatialmath import SE3
    except Exception as exc:  # reported in the table
        return f"roboticstoolbox unavailable: {type(exc).__name__}: {exc}"
    robot = rtb.Robot(ET.Rz() * ET.ty(L) * ET.Rz() * ET.ty(L) * ET.Rz() * ET.ty(L))
    cache: dict[int, np.ndarray] = {}

    def run(c: Case) -> np.ndarray:
        key = id(c)
        if key not in cache:
            p = np.asarray(c["P"])
            cache[key] = SE3(p[0], p[1], 0.0).A
        lo, hi = np.asarray(c["lo"]), np.asarray(c["hi"])
        limited = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
        if limited:  # rtb angle = -θ; a missing stop as a far one
            robot.qlim = np.array([np.clip(-hi, -1e6, 1e6), np.clip(-lo, -1e6, 1e6)])
        q0 = -np.array(c["q"], float)
        # tol is on 0.5|e|^2 (m^2): 1e-16 asks for |e| <= ~1.4e-8 m, inside the 1e-6·l success bar
        sol = robot.ik_LM(
            cache[key], q0=q0, mask=np.array([1, 1, 0, 0, 0, 0]), joint_limits=limited, tol=1e-16
        )
        return -np.asarray(sol[0])

    return run


# ---- measurement -----------------------------------------------------------------------------------------


def measure(fn: Callable[[Case], np.ndarray], cases: list[Case], truth: list[float]) -> dict[str, float]:
    times = []
    errs = []
    ok = 0
    for c, d0 in zip(cases, truth, strict=True):
        t0 = time.perf_counter_ns()
        q = fn(c)
        times.append((time.perf_counter_ns() - t0) / 1e3)
        err = float(np.hypot(*(tip_of(q, L) - np.asarray(c["P"]))))
        excess = max(0.0, err - d0)
        errs.append(excess)
        bl = np.asarray(c["bl"])
        lo, hi = np.asarray(c["lo"]), np.asarray(c["hi"])
        q0 = np.asarray(c["q"])
        keeps = (
            np.all(q[bl] == q0[bl]) and np.all(q[~bl] >= lo[~bl] - 1e-9) and np.all(q[~bl] <= hi[~bl] + 1e-9)
        )
        ok += excess <= 1e-6 * L and bool(keeps)
    times.sort()
    return {
        "median_us": statistics.median(times),
        "p99_us": times[min(len(times) - 1, int(0.99 * len(times)))],
        "success": ok / len(cases),
        "med_err": statistics.median(errs),
        "max_err": max(errs),
    }


def table(title: str, rows: list[tuple[str, dict[str, float] | str]]) -> None:
    print(f"\n{title}:\n")
    print(
        "| solver | median µs | p99 µs | success | median excess tip error (m) | max excess tip error (m) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, r in rows:
        if isinstance(r, str):
            print(f"| {name} | {r} | | | | |")
        else:
            print(
                f"| {name} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {100 * r['success']:.1f} % | "
                f"{r['med_err']:.2e} | {r['max_err']:.2e} |"
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="targets per set (default 2000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--peer-n", type=int, default=500, help="targets per set for the slow peers (default 500)"
    )
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    sets = {"reachable": make_reachable(a.n, rng), "mixed": make_mixed(a.n, rng)}
    ikpy_run = make_ikpy()
    rtb_run = make_rtb()
    for name, cases in sets.items():
        truth = [solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"])).distance for c in cases]  # type: ignore[arg-type]
        for _ in range(2):  # warm-up
            run_solve(cases[0])
        rows: list[tuple[str, dict[str, float] | str]] = [("cangrip solve", measure(run_solve, cases, truth))]
        few, tfew = cases[: a.peer_n], truth[: a.peer_n]
        rows.append((f"scipy least_squares trf (first {len(few)})", measure(run_least_squares, few, tfew)))
        rows.append(
            (f"ikpy {len(few)}", ikpy_run if isinstance(ikpy_run, str) else measure(ikpy_run, few, tfew))
        )
        if isinstance(rtb_run, str):
            rows.append(("rtb ik_LM", rtb_run))
        else:
            sub = [i for i, c in enumerate(few) if not np.asarray(c["bl"]).any()]
            if name == "reachable":
                rows.append((f"rtb ik_LM (C++) {len(few)}", measure(rtb_run, few, tfew)))
            else:  # rtb cannot freeze joints: its share is the cases with no blocked joint (stops as qlim)
                sc, st = [few[i] for i in sub], [tfew[i] for i in sub]
                rows.append(
                    (f"rtb ik_LM (C++), the {len(sub)} cases with no blocked joint", measure(rtb_run, sc, st))
                )
                rows.append((f"cangrip solve, the same {len(sub)} cases", measure(run_solve, sc, st)))
        statuses: dict[str, int] = {}
        for c in cases:
            s = solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"])).status  # type: ignore[arg-type]
            statuses[s] = statuses.get(s, 0) + 1
        table(f"{name} targets ({len(cases)}; statuses {statuses})", rows)

    # obstacles (issue 18): a disc far away (every candidate clear: the answer without obstacles, at the cost
    # of the candidates' clearances) and a 4 mm disc on the plain answer's M2 (the others are looked at)
    cases = sets["mixed"]
    truth = [solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"])).distance for c in cases]  # type: ignore[arg-type]
    far = Obstacles.of(discs=[(1.0, 1.0, 0.01)])
    on_m2 = []
    for c in cases:
        m2 = solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"])).m2  # type: ignore[arg-type]
        on_m2.append(Obstacles.of(discs=[(m2[0], m2[1], 0.004)]))

    def with_obs(obs_of: Callable[[Case], Obstacles]) -> Callable[[Case], np.ndarray]:
        def run(c: Case) -> np.ndarray:
            r = solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"]), obstacles=obs_of(c))  # type: ignore[arg-type]
            return np.array(r.q)
        return run

    index = {id(c): k for k, c in enumerate(cases)}
    clear = sum(solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"]),  # type: ignore[arg-type]
                      obstacles=on_m2[index[id(c)]]).collision_free for c in cases)
    table(f"obstacles, mixed targets ({len(cases)}; with the disc on M2, {clear} answers collision free)", [
        ("cangrip solve, no obstacles", measure(run_solve, cases, truth)),
        ("cangrip solve, a disc 1 m away", measure(with_obs(lambda c: far), cases, truth)),
        ("cangrip solve, a 4 mm disc on the plain answer's M2", measure(with_obs(lambda c: on_m2[index[id(c)]]),
                                                                        cases, truth)),
    ])

    # 3-joint refinement: golden section, parabolic, scipy minimize_scalar (bounded), cases needing 111
    three = []
    for c in sets["reachable"] + sets["mixed"]:
        r = solve(c["q"], L, c["P"], limits=limits(c), blocked=tuple(c["bl"]))  # type: ignore[arg-type]
        if r.status == "ok" and r.pattern == "111":
            three.append(c)
    three = three[:300]
    rows = []
    for ref in ("golden", "parabolic", "scipy"):
        family_refiner(ref)
        tr = [0.0] * len(three)
        rows.append((f"solve, 111 cases, refiner={ref}", measure(run_solve, three, tr)))
    family_refiner("golden")
    table(f"3-joint family refinement ({len(three)} cases needing 111)", rows)

    # workspace grid points per second
    q = (0.3, 0.8, 0.6)
    lims = [(-0.5, 1.2), (0.0, 1.5), (-1.0, 1.0)]
    xg, yg, _ = grid(L, 500)
    print("\nworkspace grid (500 x 500 = 250,000 points), q = (0.3, 0.8, 0.6) rad:\n")
    print("| mask | no stops Mpoints/s | with stops Mpoints/s |")
    print("|---|---:|---:|")
    for m in MASKS:
        speeds = []
        for lim in (None, lims):
            best = math.inf
            for _ in range(7):  # best of 7: the machine is shared
                t0 = time.perf_counter()
                reachable_mask(q, L, mask_blocked(m), xg, yg, limits=lim)
                best = min(best, time.perf_counter() - t0)
            speeds.append(xg.size / best / 1e6)
        if m.count("A") <= 1:  # a circle or a point: nothing to evaluate on the grid
            print(f"| {m} | (curve/point, no grid work) | |")
        else:
            print(f"| {m} | {speeds[0]:.1f} | {speeds[1]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
