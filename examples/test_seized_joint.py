"""A seized joint is detected, the host decides, and the object is still held.

The built-in default scenario seizes joint 2 of finger 2 at 3 s (the scenario's ``faults``).
"""

import pytest

import cangrip


@pytest.mark.cangrip_scenario("default", duration_s=4.0)
def test_a_seized_joint_is_detected_and_the_object_still_held(rig: cangrip.Rig) -> None:
    rig.run_for(3.0)
    status = rig.expect("Status_F2", Faults="JOINT_BLOCKED", within_s=0.1)
    assert status["BlockedMask"] == {"joint2"}  # the joint the scenario seized
    rig.run_for(4.0 - rig.t_s)  # to the end of the scenario
    rig.close()
    report = rig.report
    assert report.actions == ["continue"]  # the other joints take over the motion
    assert not report.object.dropped
    assert report.object.pose_max_error_m < 1e-3
