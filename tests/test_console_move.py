"""`cangrip console` move, in script mode on a bus without a plant: a reachable target is streamed (the TipTarget on
the bus, decoded with cantools from dbc/gripper.dbc, is the target in m); an out-of-reach target is refused with the
IK's nearest point, checked here by forward kinematics of the IK's joint answer; a target inside the disc (its
geometry from the scenario) is refused; 'force' sends either anyway."""

from __future__ import annotations

import io
import math
import re
from typing import Any

import cantools
import pytest
from console_harness import mini_plant

from cangrip import dbc
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.kinematics import fk, solve
from cangrip.hil_sim.console import Console, parse_line
from cangrip.hil_sim.geometry import grasp_from_scenario, initial_configurations, stops_from_scenario
from cangrip.hil_sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))
SCEN = load_scenario("default")


async def _run(vchannel: str, script: str) -> tuple[int, str, str, list[dict[str, float]]]:
    """Run ``script`` as the host on SYNC ticks; status, stdout, stderr, every TipTarget_F2 on the bus."""
    import asyncio

    bus, peer = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    out, err = io.StringIO(), io.StringIO()
    got: list[dict[str, float]] = []
    try:
        async with Console(bus, out=out, err=err, host=True) as c:
            plant = asyncio.create_task(mini_plant(peer, 21, lambda _k, name, m: got.append(
                DB.decode_message(m.arbitration_id, bytes(m.data))) if name == "TipTarget_F2" else None))
            status = await c.run_lines([*script.splitlines(), "wait 0.02"], "s.txt")
            await plant
        return status, out.getvalue(), err.getvalue(), got
    finally:
        bus.shutdown()
        peer.shutdown()


def test_units_and_force_word_parse() -> None:
    for line, want in [("move 2 10 45", (0.010, 0.045, False)), ("move 2 0.01 0.045 m", (0.010, 0.045, False)),
                       ("move 2 10 45 mm force", (0.010, 0.045, True)), ("move 2 1cm 45", None)]:
        if want is None:
            with pytest.raises(ValueError):
                parse_line(line, 1)
            continue
        cmd = parse_line(line, 1)
        assert cmd is not None
        assert (cmd.args["x_m"], cmd.args["y_m"], cmd.args["force"]) == pytest.approx(want)


async def test_a_reachable_target_is_sent(vchannel: str) -> None:
    status, out, err, got = await _run(vchannel, "move 2 10 45")
    assert status == 0, err
    assert got, "no TipTarget_F2 on the bus"
    assert got[-1]["X"] == pytest.approx(0.010, abs=1e-5) and got[-1]["Y"] == pytest.approx(0.045, abs=1e-5)
    assert "(+0.01000, +0.04500) m" in out


async def test_an_out_of_reach_target_is_refused_with_the_nearest_point(vchannel: str) -> None:
    status, _, err, got = await _run(vchannel, "move 2 0 200")  # 3 links of 40 mm reach 120 mm
    assert status == 1 and got == []
    m = re.search(r"nearest reachable point \(([-+.\d]+), ([-+.\d]+)\) mm", err)
    assert m is not None, err
    assert "not sent" in err and "force" in err
    # independently: the IK's joint answer from the finger's boot angles, through forward kinematics
    q0 = initial_configurations(SCEN)[1]
    res = solve(q0, SCEN.fingers.link_length_m, (0.0, 0.2), limits=stops_from_scenario(SCEN))
    tip = fk(res.q, SCEN.fingers.link_length_m)[2]
    assert (float(m.group(1)), float(m.group(2))) == pytest.approx((tip[0] * 1e3, tip[1] * 1e3), abs=0.006)
    assert math.hypot(*tip) == pytest.approx(3 * SCEN.fingers.link_length_m, abs=1e-6)  # stretched out


async def test_a_target_inside_the_disc_is_refused_and_force_sends_it(vchannel: str) -> None:
    g = grasp_from_scenario(SCEN)
    centre = g.bases[1].to_local((0.0, 0.0))  # the object at its start pose, in finger 2's base frame
    assert SCEN.object.shape == "disc"
    inside = (centre[0] * 1e3, (centre[1] - 0.5 * SCEN.object.radius_m) * 1e3)
    status, out, err, got = await _run(vchannel, f"move 2 {inside[0]:.3f} {inside[1]:.3f}")
    assert status == 1 and got == [], out
    assert "inside the object" in err and "not sent" in err
    status, out, err, got = await _run(vchannel + "b", f"move 2 {inside[0]:.3f} {inside[1]:.3f} force")
    assert status == 0, err
    assert "warning:" in out and "sent anyway" in out
    assert got and got[-1]["Y"] == pytest.approx(inside[1] * 1e-3, abs=1e-5)
