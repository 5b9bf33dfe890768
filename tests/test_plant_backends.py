"""The plant's compiled kernels against the numpy oracle built on the pure dynamics functions, and against each
other: the C kernel (hil_sim/plant/_ckernel.c) must give the numba kernel's bits, the numba kernel is its
fallback (``CANGRIP_KERNEL``, or the extension not built)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from oracles.plant_numpy import NumpyPlant

from cangrip.hil_sim.plant import plant as plant_mod
from cangrip.hil_sim.plant.collision import link_depths as numba_link_depths
from cangrip.hil_sim.plant.config import CollisionParams, LinkParams, ObjectParams, PlantConfig, SeizeParams
from cangrip.hil_sim.plant.dynamics import rotation
from cangrip.hil_sim.plant.faults import FaultEvent, FaultKind
from cangrip.hil_sim.plant.grasp import grasp_at, ring_grasp
from cangrip.hil_sim.plant.plant import Plant, c_kernel_available, choose_kernel

needs_c = pytest.mark.skipif(not c_kernel_available(), reason="the C kernel is not built (tools/build_ckernel.py)")
CKERNEL = "cangrip.hil_sim.plant._ckernel"


def scenario(
    backend: str, shape: str, rigid: bool = True
) -> tuple[list[tuple[np.ndarray, ...]], list[tuple[int, str, int, int]], list[dict[str, object]]]:
    """100 ticks of a grasp with a seizure and its release, wobbling torques (slips, a contact lost), link
    collisions checked with thick links (the box: finger against finger), on ``backend``: numpy (the
    oracle), numba, c or auto (the plant's choice). Per tick the state, the forces and the link depths;
    the events; the collisions."""
    gvec = (0.0, -9.81)
    links = LinkParams() if rigid else LinkParams(model="diagonal")
    if shape == "circle":
        obj = ObjectParams()
        g = ring_grasp(3, 0.025, 3.0, links, 2e4, gravity_mps2=gvec)
    else:
        obj = ObjectParams(shape="box", size_m=(0.02, 0.015), mass_kg=0.05)
        g = grasp_at([(0.02, 0.0), (-0.02, 0.0)], [(1, 0), (-1, 0)], 3.0, links, 2e4, gravity_mps2=gvec)
    cfg = PlantConfig(
        bases=g.bases, obj=obj, gravity_mps2=gvec, links=links,
        seize=SeizeParams(breakaway_Nm=0.15, slip_Nm=0.1),
        collision=CollisionParams(link_radius_m=0.012 if shape == "circle" else 0.025),
    )  # fmt: skip
    kernel = None if backend == "auto" else backend  # auto: as $CANGRIP_KERNEL or the build says
    p = NumpyPlant(cfg, seed=5, grasp=g) if backend == "numpy" else Plant(cfg, seed=5, grasp=g, kernel=kernel)
    assert backend in ("numpy", "auto") or p.kernel == backend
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
        out.append((s.q_rad, s.qd_radps, s.object_pose, s.force_on_object_w_N, s.stuck.astype(float),
                    p.obj_vel.copy(), p.tau_act.copy(), p._anchor_b.copy(), p._fn.copy(), p._ft.copy(),
                    p.link_depths().copy()))  # fmt: skip
    return out, [(e.tick, e.kind, e.finger, e.joint) for e in p.events], p.collisions


ALL_PATHS = {"seize", "release", "joint_breakaway", "slip_start", "contact_lost", "collision"}


@pytest.mark.parametrize("backend", ["numba", pytest.param("c", marks=needs_c)])
@pytest.mark.parametrize("shape", ["circle", "box"])
def test_compiled_and_numpy_backends_agree(shape: str, backend: str) -> None:
    (a, ev_a, col_a), (b, ev_b, col_b) = scenario("numpy", shape), scenario(backend, shape)
    assert ev_a == ev_b
    assert {e[1] for e in ev_a} >= ALL_PATHS  # all paths ran
    assert len(col_a) == len(col_b) > 0
    moved = False
    for ra, rb in zip(a, b, strict=True):
        for xa, xb in zip(ra, rb, strict=True):
            np.testing.assert_allclose(xa, xb, rtol=1e-7, atol=1e-9)
        moved = moved or abs(ra[2][1]) > 1e-4
    assert moved  # the scenario is not trivial: the object moved


@needs_c
@pytest.mark.parametrize("rigid", [True, False])
@pytest.mark.parametrize("shape", ["circle", "box"])
def test_the_c_kernel_gives_the_numba_kernels_bits(shape: str, rigid: bool) -> None:
    (a, ev_a, col_a), (b, ev_b, col_b) = scenario("numba", shape, rigid), scenario("c", shape, rigid)
    assert ev_a == ev_b and col_a == col_b
    assert {e[1] for e in ev_a} >= ALL_PATHS
    for ra, rb in zip(a, b, strict=True):
        for xa, xb in zip(ra, rb, strict=True):
            assert xa.tobytes() == xb.tobytes()  # bit for bit (NaN-safe, -0.0 distinct)


@needs_c
def test_the_c_link_depths_give_the_numba_bits_on_random_configurations() -> None:
    """Random poses of 2 to 4 fingers, links crossing and not, discs anywhere and on a tip, zero-length
    links (q of any value, link length 0 for some): every depth and joint point bit for bit."""
    from cangrip.hil_sim.plant import _ckernel

    rng = np.random.default_rng(11)
    cases = 0
    for case in range(400):
        n = int(rng.integers(2, 5))
        q = rng.uniform(-math.pi, math.pi, (n, 3))
        pos = rng.uniform(-0.05, 0.05, (n, 2))
        R = rotation(rng.uniform(-math.pi, math.pi, n))
        link = 0.0 if case % 50 == 0 else 0.04
        disc = bool(case % 3)
        c = rng.uniform(-0.04, 0.04, 2)
        radius, rho = float(rng.uniform(0.005, 0.03)), float(rng.choice([0.0, 0.003]))
        res = []
        for fn in (numba_link_depths, _ckernel.link_depths):
            out, pts = np.full((n, 3, n + 1), np.nan), np.full((n, 4, 2), np.nan)
            fn(q, pos, R, link, disc, float(c[0]), float(c[1]), radius, rho, pts, out)
            res.append((out.tobytes(), pts.tobytes()))
        assert res[0] == res[1], f"case {case}"
        cases += 1
    assert cases == 400


@needs_c
def test_the_c_kernel_refuses_wrong_arrays_with_one_clear_error() -> None:
    from cangrip.hil_sim.plant import _ckernel

    q, pos, R = np.zeros((2, 3)), np.zeros((2, 2)), rotation(np.zeros(2))
    pts, out = np.zeros((2, 4, 2)), np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="argument out must have 18 items, got 12"):
        _ckernel.link_depths(q, pos, R, 0.04, True, 0.0, 0.0, 0.02, 0.0, pts, np.zeros((2, 3, 2)))
    with pytest.raises(TypeError, match="argument pts must hold float64"):
        _ckernel.link_depths(q, pos, R, 0.04, True, 0.0, 0.0, 0.02, 0.0, pts.astype(np.float32), out)
    with pytest.raises(TypeError, match="argument base_pos must be a C-contiguous array"):
        _ckernel.link_depths(q, np.zeros((2, 4))[:, ::2], R, 0.04, True, 0.0, 0.0, 0.02, 0.0, pts, out)
    with pytest.raises(TypeError, match="argument out must be a C-contiguous writable array"):
        ro = out.copy()
        ro.flags.writeable = False
        _ckernel.link_depths(q, pos, R, 0.04, True, 0.0, 0.0, 0.02, 0.0, pts, ro)
    with pytest.raises(TypeError, match="takes 44 arguments, got 3"):
        _ckernel.integrate(1, 2, 3)


def test_without_the_extension_the_plant_falls_back_to_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    """The extension absent (its import fails, as where no compiler built it): auto is numba, the run the
    same as with CANGRIP_KERNEL=numba; asking for c is then one clear error."""
    want, ev_want, _ = scenario("numba", "circle")
    monkeypatch.setitem(sys.modules, CKERNEL, None)  # import fails
    monkeypatch.setattr(plant_mod, "_kernel_fns", {})
    monkeypatch.delenv("CANGRIP_KERNEL", raising=False)
    assert not c_kernel_available() and choose_kernel() == "numba"
    got, ev_got, _ = scenario("auto", "circle")
    assert "numba" in plant_mod._kernel_fns and "c" not in plant_mod._kernel_fns
    assert ev_got == ev_want
    for rx, ry in zip(got, want, strict=True):
        assert [x.tobytes() for x in rx] == [y.tobytes() for y in ry]
    monkeypatch.setenv("CANGRIP_KERNEL", "c")
    with pytest.raises(ValueError, match=r"\$CANGRIP_KERNEL is 'c' but the C kernel .* is not built"):
        choose_kernel()


def test_cangrip_kernel_picks_the_kernel_and_a_bad_value_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CANGRIP_KERNEL", "numba")
    assert Plant.with_ring_grasp()[0].kernel == "numba"
    monkeypatch.setenv("CANGRIP_KERNEL", "auto")
    assert Plant.with_ring_grasp()[0].kernel == ("c" if c_kernel_available() else "numba")
    monkeypatch.setenv("CANGRIP_KERNEL", "fortran")
    with pytest.raises(ValueError, match=r"\$CANGRIP_KERNEL must be one of auto, c, numba, got 'fortran'"):
        Plant.with_ring_grasp()
    with pytest.raises(ValueError, match="kernel must be one of auto, c, numba, got 'C'"):
        choose_kernel("C")


@pytest.mark.parametrize("asked", ["numba", "c"])
def test_the_run_report_names_the_kernel_that_ran(asked: str, monkeypatch: pytest.MonkeyPatch,
                                                   tmp_path: Path) -> None:
    """report.json's plant summary says which kernel integrated the run: the one CANGRIP_KERNEL asked for."""
    if asked == "c" and not c_kernel_available():
        pytest.skip("the C kernel is not built (tools/build_ckernel.py)")
    import json

    from cangrip.hil_sim import cli

    monkeypatch.setenv("CANGRIP_KERNEL", asked)
    assert cli.main(["run", "quick", "--out", str(tmp_path / "o"), "--no-plot", "--no-progress"]) == 0
    assert json.loads((tmp_path / "o" / "report.json").read_text())["nodes"]["plant"]["kernel"] == asked
