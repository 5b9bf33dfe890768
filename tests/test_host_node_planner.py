"""The planner's HOLD without a finger that cannot stay on its contact (a small fix made for the bus
node), on a case whose answer follows from the two-contact squeeze condition written here."""

from __future__ import annotations

import math

import pytest

from cangrip.hil_sim.geometry import Disc, knuckle_configuration, make_grasp
from cangrip.host.forces import ForceDistributor
from cangrip.host.planner import Action, FingerState, FingerStatus, decide
from cangrip.host.trajectory import Hold, Line

L = 0.04


@pytest.mark.parametrize("mu", [0.8, 0.5])
def test_a_finger_short_of_its_contact_is_left_out_of_the_hold_if_the_others_can_squeeze(mu: float) -> None:
    """Finger 0 (left) has joints 2-3 seized with its tip 1 mm short of the contact: its tip can only move on
    the circle |tip| = 0.059 m about its base, the contact is at 0.06 m, so it can neither follow nor stay.
    Fingers 1 and 2 touch the disc at polar angles 300 and 60 degrees: the chord between them makes 30
    degrees with both inward normals, so they can squeeze the object in equilibrium iff tan 30 <= mu."""
    grasp = make_grasp(3, Disc(0.025), mass_kg=0.1, mu=mu)
    dist = ForceDistributor(grasp)
    nominal = FingerStatus(FingerState.OPERATIONAL, knuckle_configuration(grasp.tip_targets((0, 0, 0))[1]))
    short = FingerStatus(FingerState.OPERATIONAL, knuckle_configuration((0.0, 0.059)), (False, True, True))
    fingers = [short, nominal, FingerStatus(FingerState.OPERATIONAL,
                                            knuckle_configuration(grasp.tip_targets((0, 0, 0))[2]))]
    d = decide(grasp, fingers, Line((0, 0, 0), (0.02, 0, 0), 1.0), 0.0, dist, first_finger=1)
    if math.tan(math.radians(30)) <= mu:
        assert d.action is Action.HOLD, d.reason
        assert d.active == (False, True, True) and "finger(s) 1 cannot stay" in d.reason
        assert isinstance(d.trajectory, Hold) and d.forces is not None and d.forces.forces_n is not None
        f = d.forces.forces_n
        assert f[0] == pytest.approx([0.0, 0.0]) and f.sum(axis=0) == pytest.approx([0.0, 0.0], abs=1e-9)
    else:
        assert d.action is Action.RELEASE, d.reason
        assert "finger 1 cannot stay on its contact" in d.reason
