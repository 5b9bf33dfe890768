"""Cost of the host node per tick in the default closed-loop run, with its force distribution timed inside.

    .venv/bin/python benchmarks/bench_host_node.py

The peer measured in the same ticks is `planner.setpoints` (the QP with the actuator-torque rows): the
node's own work (supervision, management, encoding the frames) is the difference.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import cangrip.host.node as hn
import cangrip.host.stream as hs
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import load_scenario


def main() -> None:
    tick_t: list[float] = []
    sp_t: list[float] = []
    other_t: list[float] = []
    orig_sync, orig_sp = hn.HostCore._on_sync, hs.setpoints  # the set-point stream's planner.setpoints

    def on_sync(self: Any, tick: int) -> Any:
        t0 = time.perf_counter()
        out = orig_sync(self, tick)
        (tick_t if tick % self.host_every == 0 else other_t).append(time.perf_counter() - t0)
        return out

    def sp(*a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        r = orig_sp(*a, **k)
        sp_t.append(time.perf_counter() - t0)
        return r

    hn.HostCore._on_sync, hs.setpoints = on_sync, sp  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as out:
        asyncio.run(run_inprocess(load_scenario("default"), Path(out), progress=False))
    print(f"{'per tick (µs)':<48} {'n':>6} {'median':>8} {'p99':>9} {'max':>9}")
    for name, xs in [("HostCore host tick (incl. the decision tick)", tick_t),
                     ("  of which planner.setpoints (QP + torque rows)", sp_t),
                     ("HostCore non-host tick (supervision only)", other_t)]:
        a = np.array(xs) * 1e6
        print(f"{name:<48} {len(a):>6} {np.median(a):>8.0f} {np.percentile(a, 99):>9.0f} {a.max():>9.0f}")


if __name__ == "__main__":
    main()
