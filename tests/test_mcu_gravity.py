"""Gravity in the finger MCU's model: the torque g(q), its ConfigWrite (ParamId gravity, Index 1 = g_x,
2 = g_y in the finger's base frame), the host's items, and the gravity campaign without false seizures.

Truths: the potential energy of the link masses computed here from the finger's geometry (link i's centre
of mass at the sum of the earlier links plus r_i along link i, headings summed from +y towards +x) and
differentiated by central differences; the world positions of the links through ``hil_sim.geometry``'s own
base placement (``FingerBase.to_world``) with world gravity (0, -9.81); the seized joint each campaign
case injects.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, NodeCommand, ParamId
from cangrip.firmware_py.model import DiagonalModel, RigidModel
from cangrip.firmware_py.node import McuProgram
from cangrip.firmware_py.statemachine import MAX_GRAVITY_MPS2, McuConfig, check_config
from cangrip.firmware_py.wire import apply_param, default_settings, param_value
from cangrip.hil_sim.geometry import FingerBase, grasp_from_scenario
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import load_text
from cangrip.host.scenario_map import gravity_in_base, host_setup, mcu_config_items

DT = 0.004
S0 = default_settings(DT, 0.02, 0.1)
PROTO = dbc.load_protocol()
G_WORLD = np.array([0.0, -9.81])


def com_points(q: np.ndarray, link_m: float, com_m: tuple[float, float, float]) -> list[np.ndarray]:
    """Centre of mass of each link in the finger's base frame, m (angles from +y towards +x)."""
    pts, joint, heading = [], np.zeros(2), 0.0
    for i in range(3):
        heading += q[i]
        along = np.array([math.sin(heading), math.cos(heading)])
        pts.append(joint + com_m[i] * along)
        joint = joint + link_m * along
    return pts


def potential(q: np.ndarray, g: np.ndarray, masses: tuple[float, float, float], link_m: float,
              com_m: tuple[float, float, float]) -> float:
    """V = sum m_i * (height of link i's centre of mass against g) = -sum m_i g . p_i, J."""
    return -sum(m * float(g @ p) for m, p in zip(masses, com_points(q, link_m, com_m), strict=True))


def fd_gradient(f: object, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.zeros(3)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        out[j] = (f(q + e) - f(q - e)) / (2 * h)  # type: ignore[operator]
    return out


@pytest.mark.parametrize("seed", range(6))
def test_model_gravity_torque_is_the_gradient_of_the_link_masses_heights(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.0, 2.0, 3)
    g = rng.uniform(-10.0, 10.0, 2)
    masses = (0.02, 0.035, 0.011) if seed % 2 else (0.02, 0.02, 0.02)
    com = (0.017, 0.021, 0.025) if seed % 2 else (0.02, 0.02, 0.02)
    model = RigidModel(mass_kg=masses, com_m=com, gravity_mps2=(float(g[0]), float(g[1])), link_m=0.04)
    truth = fd_gradient(lambda v: potential(v, g, masses, 0.04, com), q)
    assert np.allclose(model.gravity(q), truth, rtol=1e-6, atol=1e-9)
    assert np.abs(truth).max() > 1e-4  # not a trivial zero


def test_upright_finger_feels_no_torque_and_a_horizontal_one_holds_its_whole_weight() -> None:
    """Hand-checkable poses: gravity -y on a finger standing along +y gives no torque; laid along +x,
    joint 1 holds every link's weight at its centre's lever (0.02 + 0.06 + 0.10 m) * 0.02 kg * 9.81, with a
    negative torque (a positive angle turns towards +x, i.e. further down: the weight pulls that way)."""
    model = RigidModel(gravity_mps2=(0.0, -9.81))
    assert np.allclose(model.gravity(np.zeros(3)), 0.0, atol=1e-15)
    tau = model.gravity(np.array([math.pi / 2, 0.0, 0.0]))
    assert tau[0] == pytest.approx(-0.02 * 9.81 * (0.02 + 0.06 + 0.10), rel=1e-12)
    assert tau[2] == pytest.approx(-0.02 * 9.81 * 0.02, rel=1e-12)


# ---- ConfigWrite ----------------------------------------------------------------------------------


def test_gravity_write_lands_in_the_model_and_reads_back() -> None:
    out = apply_param(S0, ParamId.GRAVITY, 1, 3.5, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.OK
    out = apply_param(out.settings, ParamId.GRAVITY, 2, -8.0, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.OK
    model = out.settings.mcu.model
    assert isinstance(model, RigidModel) and model.gravity_mps2 == (3.5, -8.0)
    assert (param_value(out.settings, ParamId.GRAVITY, 1), param_value(out.settings, ParamId.GRAVITY, 2)) == (3.5, -8.0)
    assert check_config(out.settings.mcu, DT) == ""
    assert S0.mcu.model.gravity_mps2 == (0.0, 0.0)  # type: ignore[union-attr]  # the default: none


@pytest.mark.parametrize(("first", "index", "value", "needle"), [
    (None, 1, math.nan, "not finite"),
    (None, 2, math.inf, "not finite"),
    (None, 2, -20.5, "above 20"),
    ((1, 15.0), 2, -15.0, "above 20"),  # each component below 20, the vector |(15, -15)| = 21.2 above
    (None, 0, -9.81, "Index 0"),
    (None, 3, -9.81, "Index 3"),
])
def test_bad_gravity_is_refused_with_one_line_and_changes_nothing(first: tuple[int, float] | None, index: int,
                                                                  value: float, needle: str) -> None:
    s = S0
    if first is not None:
        ok = apply_param(s, ParamId.GRAVITY, first[0], first[1], dt_s=DT, torque_max_nm=0.5)
        assert ok.result == ConfigResult.OK
        s = ok.settings
    out = apply_param(s, ParamId.GRAVITY, index, value, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.OUT_OF_RANGE and out.settings is s
    assert "gravity" in out.reason and needle in out.reason and "\n" not in out.reason


def test_diagonal_model_refuses_a_nonzero_gravity_and_the_core_check_refuses_a_bad_vector() -> None:
    diag = type(S0)(mcu=McuConfig(model=DiagonalModel((1e-3,) * 3, (1e-3,) * 3)))
    out = apply_param(diag, ParamId.GRAVITY, 2, -9.81, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.OUT_OF_RANGE and "diagonal" in out.reason
    assert apply_param(diag, ParamId.GRAVITY, 2, 0.0, dt_s=DT, torque_max_nm=0.5).result == ConfigResult.OK
    too_big = McuConfig(model=RigidModel(gravity_mps2=(0.0, -(MAX_GRAVITY_MPS2 + 1.0))))
    assert "gravity" in check_config(too_big, DT)


def test_the_mcu_program_acks_gravity_and_its_controller_uses_it() -> None:
    """Over the real codec: ConfigWrite gravity in PREOP is acked ok with the value in effect, an oversize
    one is acked out_of_range, and after START the control law's model carries the written vector."""
    prog = McuProgram(PROTO, 1)
    enc: dict[str, dbc.Encoder] = {}

    def frame(base: str, values: dict[str, float | None]) -> Accepted:
        e = enc.setdefault(base, PROTO.encoder(base, None if base == "SYNC" else 1))
        res = PROTO.decode(e.encode(values))
        assert isinstance(res, Accepted)
        return res

    q: dict[str, float | None] = {"Q1": 0.3, "Q2": 0.6, "Q3": 0.5, "Transducer1": 0, "Transducer2": 0,
                                  "Transducer3": 0}
    acks: list[dict[str, float | None]] = []
    prog.boot()
    schedule: list[list[tuple[str, dict[str, float | None]]]] = [
        [], [("ConfigWrite", {"ParamId": 18, "Index": 1, "Value": 2.0}),
             ("ConfigWrite", {"ParamId": 18, "Index": 2, "Value": -9.0}),
             ("ConfigWrite", {"ParamId": 18, "Index": 1, "Value": 25.0})],  # |(25, -9)| > 20: refused
        [("NodeCommand", {"Command": int(NodeCommand.START)})], [], []]
    for k, cmds in enumerate(schedule):
        out = prog.on_accepted(frame("SYNC", {"Tick": k}))
        for base, v in cmds:
            out += prog.on_accepted(frame(base, v))
        out += prog.on_accepted(frame("Encoders", q))
        acks += [v for b, v in out if b == "ConfigAck"]
    got = [(int(a["Index"] or 0), ConfigResult(int(a["Result"] or 0)), a["Value"]) for a in acks]
    assert got == [(1, ConfigResult.OK, 2.0), (2, ConfigResult.OK, -9.0), (1, ConfigResult.OUT_OF_RANGE, 2.0)]
    assert prog.state.name == "OPERATIONAL"
    ctrl = prog.core.controller
    assert ctrl is not None and isinstance(ctrl.model, RigidModel) and ctrl.model.gravity_mps2 == (2.0, -9.0)


# ---- host: the items of a scenario ----------------------------------------------------------------


def scenario(text: str) -> Scenario:
    return load_text(Scenario, text, "<test>")


def test_host_writes_each_fingers_gravity_in_its_base_frame_only_when_vertical() -> None:
    sc = scenario("gravity: true\n")
    grasp = grasp_from_scenario(sc)
    setup = host_setup(sc)
    q = np.array([0.4, -0.7, 0.9])
    for f in range(1, grasp.n_fingers + 1):
        items = [it for it in setup.finger_config[f] if it.param == ParamId.GRAVITY]
        assert [it.index for it in items] == [1, 2]
        g_b = (items[0].value, items[1].value)
        assert math.hypot(*g_b) == pytest.approx(9.81, rel=1e-12)
        # the torque the MCU's model computes with it is the gradient of the world heights of the links
        base = grasp.bases[f - 1]

        def v_world(qq: np.ndarray, base: FingerBase = base) -> float:
            pts = com_points(qq, 0.04, (0.02, 0.02, 0.02))
            return -sum(0.02 * float(G_WORLD @ (base.to_world(p) - base.to_world(np.zeros(2)))) for p in pts)

        assert np.allclose(RigidModel(gravity_mps2=g_b).gravity(q), fd_gradient(v_world, q), rtol=1e-6, atol=1e-9)
        assert g_b == gravity_in_base(sc, f, grasp)
        assert setup.finger_config[f][:-2] == setup.config
    flat = scenario("{}\n")
    plain = host_setup(flat)
    assert all(items == plain.config for items in plain.finger_config.values())
    assert not any(it.param == ParamId.GRAVITY for it in mcu_config_items(flat, finger=1))


def test_gravity_for_a_finger_the_scenario_lacks_is_one_line() -> None:
    with pytest.raises(ValueError, match=r"^finger 4: not a finger of this scenario \(1..3\)$"):
        gravity_in_base(scenario("gravity: true\n"), 4)


# ---- the campaign under gravity -------------------------------------------------------------------


def test_gravity_campaign_reports_only_the_seized_joints() -> None:
    """`cangrip campaign --gravity` (one seizure time per joint, the bus rows at 10 %): the finger's weight is
    explained by its model, so each seizure case reports exactly its seized joint and a bus fault none."""
    from cangrip.hil_sim.campaign import default_grid, run_case

    # every joint of the middle finger and two bus kinds: the whole grid is `cangrip campaign --gravity`
    grid = [c for c in default_grid(1, rates=(0.1,), gravity=True) if c.finger == 2 or c.kind in ("bitflip", "delay16")]
    assert [c.joint for c in grid if c.kind == "seize"] == [1, 2, 3] and len(grid) == 5
    rows = [run_case(c) for c in grid]  # in this process: the pool itself is tested in test_campaign.py
    for case, row in zip(grid, rows, strict=True):
        want = str(case.joint) if case.kind == "seize" else ""
        assert row["blocked_reported"] == want, (case.name, row)
        assert row["outcome"] == "carried" and not row["dropped"], (case.name, row)
