"""One finger specification (firmware_py.kinematics.finger.FINGER): every default of the rig is its number,
and the DBC's actuator-torque range (a file, which cannot import it) says the same limit.

Truths: the DBC file as cantools reads it; the argparse defaults as the parsers give them.
"""

from __future__ import annotations

import argparse

import cantools
import pytest

from cangrip.dbc.codec import DEFAULT_DBC
from cangrip.firmware_py import ik_cli, workspace_cli
from cangrip.firmware_py.gains import DEFAULT_TORQUE_LIMIT_NM, GainSet
from cangrip.firmware_py.kinematics import FINGER
from cangrip.firmware_py.model import DEFAULT_LINK_M, RigidModel
from cangrip.hil_sim import geometry
from cangrip.hil_sim.plant import ActuatorParams, LinkParams
from cangrip.hil_sim.scenario import FingerSetup


def test_the_finger_numbers() -> None:
    assert (FINGER.link_m, FINGER.n_links, FINGER.torque_limit_nm) == (0.04, 3, 0.5)
    assert FINGER.reach_m == pytest.approx(0.12)


def test_every_default_is_the_shared_finger() -> None:
    links = {
        "scenario": FingerSetup().link_length_m,
        "host geometry": geometry.LINK_M,
        "host grasp": geometry.make_grasp().link_m,
        "mcu model": DEFAULT_LINK_M,
        "mcu rigid model": RigidModel().link_m,
        "plant": LinkParams().link_length_m,
    }
    assert links == dict.fromkeys(links, FINGER.link_m)
    assert FINGER.n_links == geometry.N_LINKS
    limits = {"gains": DEFAULT_TORQUE_LIMIT_NM, "plant": ActuatorParams().torque_limit_Nm}
    assert limits == dict.fromkeys(limits, FINGER.torque_limit_nm)
    assert GainSet().torque_limit_nm == (FINGER.torque_limit_nm,) * 3


@pytest.mark.parametrize("cli", [ik_cli, workspace_cli])
def test_the_tools_default_link_is_the_shared_finger(cli: object) -> None:
    parser = argparse.ArgumentParser()
    cli.configure(parser)  # type: ignore[attr-defined]
    assert parser.parse_args([]).l == FINGER.link_m


def test_the_dbc_torque_range_is_the_finger_limit() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    frames = [m for m in db.messages if m.name.startswith("ActuatorTorque_F")]
    assert len(frames) == 8
    for m in frames:
        for name in ("T1", "T2", "T3"):
            sig = m.get_signal_by_name(name)
            assert (sig.minimum, sig.maximum) == (-FINGER.torque_limit_nm, FINGER.torque_limit_nm), m.name
