"""A deliberately faulty MCU in place of finger 2's firmware, and what the host decides about it.

``QuietMcu`` is the shipped firmware (``cangrip.McuProgram``) with one fault: from 1 s on it stops
sending its Heartbeat and Status frames, while it still drives its joints. The host's supervisor
declares a finger lost after three heartbeat periods without a heartbeat, and the planner then carries
the object with the other fingers.
"""

import pytest

import cangrip


class QuietMcu(cangrip.McuProgram):
    def on_accepted(self, frame):
        out = super().on_accepted(frame)
        if self.now_s >= 1.0:  # keep only the torques: no more Heartbeat or Status
            out = [(name, values) for name, values in out if name == "ActuatorTorque"]
        return out


@pytest.mark.cangrip_scenario("default", duration_s=2.0, faults=[])
@pytest.mark.cangrip_rig(programs={2: QuietMcu})
def test_a_finger_that_goes_quiet_is_declared_lost(rig: cangrip.Rig) -> None:
    rig.run_for(2.0)
    rig.close()  # the report is built when the rig closes
    (decision,) = rig.report.decisions
    print(f"t={decision.t_s:.3f} s {decision.action}: {decision.trigger}: {decision.reason}")
    assert decision.trigger == "finger 2: operational -> lost"
    last_heartbeat = rig.history("Heartbeat_F2")[-1].t_s  # 0.9 s: one every 0.1 s until it went quiet
    assert last_heartbeat + 0.3 < decision.t_s <= last_heartbeat + 0.3 + 0.02  # the next host tick
    assert decision.active == [True, False, True]  # finger 2 carries no load from then on
    assert not rig.report.object.dropped
