"""ConfigWrite parameters 20-31 (issue #18): the finger's dynamics, the robust variant and its condition,
the integral gain, the encoder noise; and the host's boot list (the finger's datasheet)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip.dbc import ConfigResult, ParamId
from cangrip.firmware_py.control import ROBUST_MARGIN, check_robust, robust_margin
from cangrip.firmware_py.gains import DATASHEET, GainSet, LawKind, RobustGains
from cangrip.firmware_py.model import RigidModel, jacobian
from cangrip.firmware_py.statemachine import McuConfig, check_config
from cangrip.firmware_py.wire import Settings, apply_param, param_value
from cangrip.hil_sim.plant import dynamics as plant_dyn
from cangrip.hil_sim.plant.config import LinkParams

DT = 0.004


def write(s: Settings, pid: ParamId, index: int, value: float):
    return apply_param(s, int(pid), index, value, dt_s=DT, torque_max_nm=0.5)


@pytest.mark.parametrize(("pid", "field", "value"), [
    (ParamId.LINK_MASS, "mass_kg", 0.03), (ParamId.LINK_COM, "com_m", 0.021),
    (ParamId.LINK_INERTIA, "inertia_kgm2", 4e-6), (ParamId.ROTOR_INERTIA, "armature_kgm2", 1.1e-3),
    (ParamId.VISCOUS_FRICTION, "damping_nms", 2e-3), (ParamId.COULOMB_FRICTION, "coulomb_nm", 5e-3)])
def test_dynamics_params_set_the_model_per_joint(pid: ParamId, field: str, value: float) -> None:
    s = Settings()
    out = write(s, pid, 2, value)
    assert out.result == ConfigResult.OK
    vals = getattr(out.settings.mcu.model, field)
    assert vals[1] == value and vals[0] == getattr(s.mcu.model, field)[0]
    assert param_value(out.settings, int(pid), 2) == value
    assert check_config(out.settings.mcu, DT) == ""


@pytest.mark.parametrize(("pid", "value", "needle"), [
    (ParamId.LINK_MASS, 0.0, "link_mass"), (ParamId.LINK_MASS, 11.0, "link_mass"),
    (ParamId.LINK_COM, 0.05, "link_com"), (ParamId.COULOMB_FRICTION, -1e-3, "coulomb_friction"),
    (ParamId.CONTROL_LAW, 2.0, "control_law"), (ParamId.ROBUST_ETA, 0.0, "robust_eta"),
    (ParamId.INTEGRAL_GAIN, -1.0, "integral_gain"), (ParamId.ENCODER_NOISE, 0.5, "encoder_noise")])
def test_out_of_range_values_are_refused_with_a_reason(pid: ParamId, value: float, needle: str) -> None:
    out = write(Settings(), pid, 1 if pid not in (ParamId.CONTROL_LAW, ParamId.ENCODER_NOISE) else 0, value)
    assert out.result == ConfigResult.OUT_OF_RANGE and needle in out.reason and "\n" not in out.reason


def test_force_bound_is_per_component() -> None:
    out = write(Settings(), ParamId.FORCE_BOUND, 2, 0.3)
    assert out.result == ConfigResult.OK and out.settings.mcu.gains.robust.rho == (0.2, 0.3)
    assert write(Settings(), ParamId.FORCE_BOUND, 3, 0.3).result == ConfigResult.OUT_OF_RANGE


def brute_need(gains: GainSet, lo, hi, n: int = 2000, seed: int = 0) -> np.ndarray:
    """Σ_m |[M⁻¹D]_jm| ρ_m at random configurations within the stops, with the PLANT's mass matrix."""
    rng = np.random.default_rng(seed)
    p = LinkParams(link_mass_kg=0.02)  # the MCU's default model: 20 g rods, the same rotors
    fm = plant_dyn.FingerModel.from_params(p)
    rho = np.asarray(gains.robust.rho)
    need = np.zeros(3)
    for _ in range(n):
        q = rng.uniform(lo, hi)
        md = np.linalg.solve(plant_dyn.mass_matrix(q, fm), jacobian(q, p.link_length_m).T)
        need = np.maximum(need, np.abs(md) @ rho)
    return need


def test_robust_condition_agrees_with_random_configurations_of_the_plants_model() -> None:
    """The grid's bound with the check's 10 % margin covers a random search's (with the plant's own M, an
    independent code; the MCU's default model has the uniform rods' inertia, as 20 g rods of 4 cm)."""
    lo, hi = np.array([-math.pi / 2, -2.6, -2.6]), np.array([math.pi / 2, 2.6, 2.6])
    g = GainSet(law=LawKind.ROBUST_SLIDING)
    model = RigidModel(inertia_kgm2=(0.02 * 0.04**2 / 12,) * 3)
    _, need = robust_margin(g, model, tuple(lo), tuple(hi))
    brute = brute_need(g, lo, hi)
    print("grid", need, "random", brute)
    assert np.all(need * (1 + ROBUST_MARGIN) >= brute) and np.all(need <= 1.03 * brute)


def test_robust_law_with_a_too_large_force_bound_is_refused_unstable() -> None:
    cfg = McuConfig(gains=GainSet(law=LawKind.ROBUST_SLIDING, robust=RobustGains(rho=(1.0, 1.0))))
    reason = check_config(cfg, DT)
    assert reason.startswith("robust.eta[") and "rho" in reason
    ok = McuConfig(gains=GainSet(law=LawKind.ROBUST_SLIDING))
    assert check_config(ok, DT) == ""
    assert check_robust(GainSet(robust=RobustGains(rho=(9.0, 9.0))), ok.model, ok.q_min_rad, ok.q_max_rad).ok


def test_the_host_writes_the_datasheet_at_boot() -> None:
    from cangrip.hil_sim.scenario import Scenario
    from cangrip.host.scenario_map import mcu_config_items

    items = {(it.param, it.index): it.value for it in mcu_config_items(Scenario(), finger=1)}
    for j in range(3):
        assert items[(ParamId.LINK_MASS, j + 1)] == DATASHEET.mass_kg[j]
        assert items[(ParamId.COULOMB_FRICTION, j + 1)] == DATASHEET.coulomb_nm[j]
        assert items[(ParamId.ROTOR_INERTIA, j + 1)] == DATASHEET.rotor_inertia_kgm2[j]
