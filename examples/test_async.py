"""The same rig from asyncio code: ``async with cangrip.Rig(...)`` and the ``a``-methods."""

import cangrip


async def test_the_fingers_arm_within_half_a_second() -> None:
    scenario = cangrip.load_scenario("default")
    async with cangrip.Rig(scenario) as rig:
        for finger in (1, 2, 3):
            status = await rig.aexpect(f"Status_F{finger}", State="operational", within_s=0.5)
            assert status.t_s <= 0.5
        await rig.arun_for(0.2)
        assert rig.last("Heartbeat_F3")["State"] == "operational"
