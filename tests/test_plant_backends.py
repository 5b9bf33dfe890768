"""The plant's compiled (numba) substep loop against the numpy oracle built on the pure dynamics functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from oracles.plant_numpy import NumpyPlant

from cangrip.hil_sim.plant.config import LinkParams, ObjectParams, PlantConfig, SeizeParams
from cangrip.hil_sim.plant.faults import FaultEvent, FaultKind
from cangrip.hil_sim.plant.grasp import grasp_at, ring_grasp
from cangrip.hil_sim.plant.plant import Plant


def scenario(
    backend: str, shape: str
) -> tuple[list[tuple[np.ndarray, ...]], list[tuple[int, str, int, int]]]:
    gvec = (0.0, -9.81)
    if shape == "circle":
        obj = ObjectParams()
        g = ring_grasp(3, 0.025, 3.0, LinkParams(), 2e4, gravity_mps2=gvec)
    else:
        obj = ObjectParams(shape="box", size_m=(0.02, 0.015), mass_kg=0.05)
        g = grasp_at(
            [(0.02, 0.0), (-0.02, 0.0)], [(1, 0), (-1, 0)], 3.0, LinkParams(), 2e4, gravity_mps2=gvec
        )
    cfg = PlantConfig(
        bases=g.bases, obj=obj, gravity_mps2=gvec, seize=SeizeParams(breakaway_Nm=0.15, slip_Nm=0.1)
    )
    p = (NumpyPlant if backend == "numpy" else Plant)(cfg, seed=5, grasp=g)
    p.schedule(
        [
            FaultEvent(20, FaultKind.SEIZE, finger=1, joint=1),
            FaultEvent(60, FaultKind.RELEASE, finger=1, joint=1),
        ]
    )
    out: list[tuple[np.ndarray, ...]] = []
    for k in range(100):
        wobble = 0.1 * math.sin(0.15 * k) * np.array([1.0, -1.0, 0.5])
        p.step([t + wobble * (i + 1) for i, t in enumerate(g.holding_torques)])
        s = p.state
        out.append((s.q_rad, s.qd_radps, s.object_pose, s.force_on_object_w_N, s.stuck.astype(float)))
    return out, [(e.tick, e.kind, e.finger, e.joint) for e in p.events]


@pytest.mark.parametrize("shape", ["circle", "box"])
def test_numba_and_numpy_backends_agree(shape: str) -> None:
    (a, ev_a), (b, ev_b) = scenario("numpy", shape), scenario("numba", shape)
    assert ev_a == ev_b
    kinds = {e[1] for e in ev_a}
    assert {"seize", "release", "joint_breakaway", "slip_start", "contact_lost"} <= kinds  # all paths ran
    moved = False
    for ra, rb in zip(a, b, strict=True):
        for xa, xb in zip(ra, rb, strict=True):
            np.testing.assert_allclose(xa, xb, rtol=1e-7, atol=1e-9)
        moved = moved or abs(ra[2][1]) > 1e-4
    assert moved  # the scenario is not trivial: the object moved
