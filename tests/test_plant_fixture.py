"""The rig's boot fixture in the plant: a clamped object neither moves nor counts as dropped; released, it
falls freely. Truth: the pose it was clamped at, and free fall (the integrator's semi-implicit Euler sum
x_n = g h² n (n + 1) / 2 for n substeps of h from rest, the closed form ½ g t² within 1 %)."""

from __future__ import annotations

import numpy as np
import pytest
from oracles.plant_numpy import NumpyPlant

from cangrip.hil_sim.plant import FingerBase, Plant, PlantConfig
from cangrip.hil_sim.plant.plant import c_kernel_available

BACKENDS = ["numpy", "numba", "c"]  # the numpy oracle and the plant's compiled kernels


def far_plant(backend: str) -> Plant:
    """One finger 1 m away (no contact ever), the default disc, gravity along -y."""
    cfg = PlantConfig(bases=(FingerBase.ccw(1.0, 0.0, 0.0),), gravity_mps2=(0.0, -9.81))
    if backend == "numpy":
        return NumpyPlant(cfg, seed=0)
    if backend == "c" and not c_kernel_available():
        pytest.skip("the C kernel is not built (tools/build_ckernel.py)")
    return Plant(cfg, seed=0, kernel=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_clamped_object_stays_put_and_is_not_dropped_then_falls_freely(backend: str) -> None:
    p = far_plant(backend)
    p.fix_object(True)
    for _ in range(50):  # 0.2 s: twice the drop time
        p.step([np.zeros(3)])
    assert p.obj_pose.tolist() == [0.0, 0.0, 0.0] and p.obj_vel.tolist() == [0.0, 0.0, 0.0]
    assert not p.state.dropped and not [e for e in p.events if e.kind == "dropped"]
    p.fix_object(False)
    n_ticks = 30
    for _ in range(n_ticks):
        p.step([np.zeros(3)])
    h, n = p.config.dt_s / p.config.substeps, n_ticks * p.config.substeps
    t = n_ticks * p.config.dt_s
    assert p.obj_pose[1] == pytest.approx(-9.81 * h * h * n * (n + 1) / 2, rel=1e-9)
    assert p.obj_pose[1] == pytest.approx(-0.5 * 9.81 * t * t, rel=0.01)
    assert p.obj_pose[0] == 0.0
    assert p.state.dropped  # released and in no contact for longer than drop_after_s
