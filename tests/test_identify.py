"""Identification of the finger's dynamics (issue #18, point 1), against independent truths: the plant's own
dynamics (hil_sim.plant.dynamics, its M, C, g) and its true parameters (hil_sim.plant.config.LinkParams)."""

from __future__ import annotations

import numpy as np
import pytest

from cangrip.dbc.enums import NodeState
from cangrip.firmware_py import identify
from cangrip.firmware_py.model import RigidModel
from cangrip.firmware_py.statemachine import Calibrated, CommandKind, McuConfig
from cangrip.hil_sim.finger_loop import FingerLoop
from cangrip.hil_sim.plant import dynamics as plant_dyn
from cangrip.hil_sim.plant.config import LinkParams

TRUE = LinkParams()
L = TRUE.link_length_m


def true_theta() -> np.ndarray:
    m, r, inertia, rot = TRUE.link_mass_kg, L / 2, TRUE.link_mass_kg * L**2 / 12, TRUE.rotor_inertia_kgm2
    return np.array([m * r * r + 2 * m * L * L + inertia + rot, m * r * r + m * L * L + inertia, m * r * r + inertia,
                     rot, rot, m * r + 2 * m * L, m * r + m * L, m * r, *(TRUE.viscous_Nms,) * 3,
                     *(TRUE.coulomb_Nm,) * 3])


def test_regressor_times_true_parameters_is_the_plants_dynamics_at_random_states() -> None:
    rng = np.random.default_rng(7)
    model = plant_dyn.FingerModel.from_params(TRUE)
    theta = true_theta()
    worst = 0.0
    for _ in range(300):
        q, qd, qdd = rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 3), rng.uniform(-60, 60, 3)
        g = rng.uniform(-10, 10, 2)
        tau = (plant_dyn.mass_matrix(q, model) @ qdd + plant_dyn.coriolis(q, qd, model)
               + plant_dyn.gravity(q, g, model) + TRUE.viscous_Nms * qd + TRUE.coulomb_Nm * np.sign(qd))
        y = identify.regressor(q, qd, qdd, L, (float(g[0]), float(g[1])))
        worst = max(worst, float(np.abs(y @ theta - tau).max() / np.abs(tau).max()))
    assert worst < 1e-12


def test_theta_of_a_rigid_model_matches_its_own_dynamics() -> None:
    """theta_of reads a RigidModel's base parameters: Y θ equals the model's M q̈ + C q̇ + g (+ viscous)."""
    m = RigidModel(mass_kg=(0.02, 0.035, 0.027), com_m=(0.018, 0.021, 0.015), inertia_kgm2=(3e-6, 5e-6, 2e-6),
                   armature_kgm2=(1.1e-3, 0.9e-3, 1.0e-3), damping_nms=(1e-3, 2e-3, 3e-3), gravity_mps2=(1.0, -9.0))
    rng = np.random.default_rng(1)
    for _ in range(50):
        q, qd, qdd = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3), rng.uniform(-30, 30, 3)
        tau = m.mass_matrix(q) @ qdd + m.bias(q, qd) + m.gravity(q)
        assert np.allclose(identify.regressor(q, qd, qdd, m.link_m, m.gravity_mps2) @ identify.theta_of(m), tau,
                           rtol=1e-12, atol=1e-15)


def calibrate(gravity: tuple[float, float] | None, seed: int = 0) -> tuple[FingerLoop, list[Calibrated]]:
    """The MCU's calibrate command on the plant (encoder noise on), from a nominal model (20 g links)."""
    cfg = McuConfig(model=RigidModel(gravity_mps2=gravity or (0.0, 0.0)))
    loop = FingerLoop(cfg, gravity_mps2=gravity, q0=(0.0, 0.5, 0.5), seed=seed)
    loop.run(25)
    loop.core.on_command(CommandKind.CALIBRATE, None, loop.now_s)
    assert loop.core.calibration is not None
    done: list[Calibrated] = []
    for _ in range(round((identify.EXCITATION_S + 0.2) / loop.dt_s)):
        r = loop.plant.sensors(0)
        if loop.tick % 5 == 0:
            loop.keepalive()
        out = loop.core.tick(loop.now_s, r.angles_rad, r.blocked, r.tip_force_N)
        done += [e for e in out.events if isinstance(e, Calibrated)]
        loop.plant.step([out.torque_nm])
        loop.tick += 1
        lo, hi = np.asarray(cfg.q_min_rad), np.asarray(cfg.q_max_rad)
        assert np.all(loop.plant.q[0] > lo) and np.all(loop.plant.q[0] < hi)  # within the stops
    return loop, done


@pytest.mark.parametrize("seed", [0, 1])
def test_calibration_in_a_vertical_plane_finds_masses_and_friction_within_2_percent(seed: int) -> None:
    loop, done = calibrate((0.0, -9.81), seed)
    assert len(done) == 1 and done[0].applied, done
    est = done[0].estimate
    assert est is not None
    print(f"seed {seed}: masses {est.mass_kg}, viscous {est.viscous_nms}, coulomb {est.coulomb_nm}")
    assert np.allclose(est.mass_kg, TRUE.link_mass_kg, rtol=0.02)
    assert np.allclose(est.viscous_nms, TRUE.viscous_Nms, rtol=0.02)
    assert np.allclose(est.coulomb_nm, TRUE.coulomb_Nm, rtol=0.02)
    assert np.allclose(est.rotor_kgm2, TRUE.rotor_inertia_kgm2, rtol=0.02)
    # written into the model the control law runs on
    model = loop.core.cfg.model
    assert isinstance(model, RigidModel) and model.mass_kg == est.mass_kg and model.coulomb_nm == est.coulomb_nm
    assert loop.core.controller is not None and loop.core.controller.model is model
    assert loop.core.sm.state == NodeState.OPERATIONAL and loop.core.calibration is None


def test_calibration_in_the_horizontal_plane_finds_friction_and_leaves_the_first_mass() -> None:
    """Without gravity the first link's mass does not appear apart from its rotor: not identified (kept)."""
    loop, done = calibrate(None)
    est = done[0].estimate
    assert est is not None and done[0].applied
    assert np.isnan(est.mass_kg[0])
    # only the couplings carry the masses here (2-3 % of the torque, the rotors' inertia dominates): the last
    # link's within 3 %, the middle one's within 15 % (measured 6-10 %)
    assert abs(est.mass_kg[2] / TRUE.link_mass_kg - 1) <= 0.03 and abs(est.mass_kg[1] / TRUE.link_mass_kg - 1) <= 0.15
    assert np.allclose(est.viscous_nms, TRUE.viscous_Nms, rtol=0.02)
    assert np.allclose(est.coulomb_nm, TRUE.coulomb_Nm, rtol=0.02)
    model = loop.core.cfg.model
    assert isinstance(model, RigidModel) and model.mass_kg[0] == RigidModel().mass_kg[0]


def test_calibrate_is_refused_outside_operational() -> None:
    from cangrip.firmware_py.statemachine import McuStateMachine, Refused

    sm = McuStateMachine()
    sm.boot(0.0)
    tr = sm.on_command(CommandKind.CALIBRATE, None, 0.0)
    assert any(isinstance(a, Refused) and "calibrate" in a.reason for a in tr.actions)


def test_excitation_without_room_is_refused_with_a_reason() -> None:
    with pytest.raises(ValueError, match="joint 2"):
        identify.excitation(np.array([0.0, 2.58, 0.0]), (-1.0, -2.6, -2.6), (1.0, 2.6, 2.6))


@pytest.mark.slow
def test_scenario_calibrate_makes_every_finger_identify_itself_at_boot(tmp_path) -> None:
    """``calibrate: true``: the host sends NodeCommand calibrate once each finger runs; every MCU logs its
    estimate and writes it (the fixture holds the disc; the tips' contacts are taken off through Jᵀ F)."""
    import json

    import cangrip
    from cangrip.hil_sim.api import replace_scenario

    sc = replace_scenario(cangrip.load_scenario("gravity"), calibrate=True, duration_s=13.5,
                          object={"shape": "disc", "radius_m": 0.025, "mass_kg": 0.1, "friction": 0.8,
                                  "fixture": "time", "fixture_s": 13.0},
                          trajectory={"kind": "hold"})
    cangrip.run(sc, tmp_path / "out")
    rep = json.loads((tmp_path / "out" / "report.json").read_text(encoding="utf-8"))
    for f in (1, 2, 3):
        lines = rep["nodes"][f"finger{f}"]["calibrations"]
        assert len(lines) == 1 and "not applied" not in lines[0] and "masses" in lines[0], lines
        assert rep["nodes"][f"finger{f}"]["fault_events"] == []
