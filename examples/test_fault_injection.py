"""A fault injected by frame name, as a test bench's operator would: seize finger 1's joint 3 at 1 s."""

import pytest

import cangrip


@pytest.mark.cangrip_scenario("default", duration_s=2.0, faults=[])
def test_an_injected_seizure_is_applied_reported_and_decided(rig: cangrip.Rig) -> None:
    rig.run_for(1.0)
    rig.send("FaultInject", Finger=1, Joint=3, Kind="seize")  # CRC and alive counter filled in
    event = rig.expect("PlantEvent", Event="fault_applied", Finger=1, Kind="seize", within_s=0.05)
    assert event.t_s == 1.0  # the plant applies it at the start of the next tick
    status = rig.expect("Status_F1", BlockedMask="joint3", within_s=0.2)
    print(f"finger 1 reports joint 3 blocked {1e3 * (status.t_s - event.t_s):.0f} ms after the seizure")
    rig.run_for(2.0 - rig.t_s)
    rig.close()
    assert [d.trigger for d in rig.report.decisions] == ["finger 1: operational -> operational blocked 3"]
