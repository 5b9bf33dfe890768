"""A scenario's bus_faults: the plan they map to, and `cangrip run` applying them (judged from the log)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, read_log
from cangrip.dbc.faultbus import BitFlip, Delay, Drop, Duplicate, Foreign, WrongLength
from cangrip.hil_sim import cli
from cangrip.hil_sim.busfaults import bus_fault_plan
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import SchemaError, load_text


def _sc(text: str) -> Scenario:
    return load_text(Scenario, text, "bf.yaml")


def test_plan_maps_each_kind_to_its_rule_and_window() -> None:
    sc = _sc("""\
duration_s: 2.0
bus_faults:
  - {kind: drop, rate: 0.1}
  - {kind: duplicate, node: host, rate: 0.2, count: 2, at_s: 0.5, duration_s: 0.5}
  - {kind: delay, node: plant, rate: 0.3, count: 16}
  - {kind: bitflip, node: finger1, rate: 0.01, count: 3}
  - {kind: length, node: finger2, rate: 0.01, at_s: 1.0}
  - {kind: foreign, node: finger3, rate: 0.01, count: 5}
  - {kind: burst, node: host, at_s: 1.0, count: 4}
  - {kind: busoff, node: finger1, at_s: 0.4, duration_s: 0.2}
  - {kind: crash, node: finger2, at_s: 0.8, duration_s: 0.4}
  - {kind: flood, node: plant, at_s: 1.2, count: 300}
""")
    rules, actions = bus_fault_plan(sc)
    assert set(rules) == {"host", "plant", "finger1", "finger2", "finger3"}
    # node "" puts the drop on every node's sends
    assert all(isinstance(rs[0], Drop) and rs[0].p == 0.1 and rs[0].window is None for rs in rules.values())
    dup = rules["host"][1]
    assert isinstance(dup, Duplicate) and dup.copies == 2 and dup.window == (0.5, 1.0)
    assert isinstance(rules["plant"][1], Delay) and rules["plant"][1].frames == 16
    assert isinstance(rules["finger1"][1], BitFlip) and rules["finger1"][1].max_bits == 3
    length = rules["finger2"][1]
    assert isinstance(length, WrongLength) and length.window is not None and length.window[0] == 1.0
    assert length.window[1] > 2.0  # from at_s to the end
    assert isinstance(rules["finger3"][1], Foreign) and rules["finger3"][1].count == 5
    burst = rules["host"][2]
    assert isinstance(burst, Drop) and burst.burst == 4 and burst.p == 1.0
    assert burst.window == pytest.approx((1.0, 1.004))  # one burst, started in the tick of at_s
    assert [(a.tick, a.kind, a.node) for a in actions] == [
        (100, "bus_off", "finger1"), (200, "crash", "finger2"), (300, "restart", "finger2"),
        (300, "flood", "plant")]
    assert actions[0].param == pytest.approx(0.2)


@pytest.mark.parametrize(("text", "words"), [
    ("bus_faults:\n  - {kind: drop, node: finger9, rate: 0.1}\n", "finger9' is not one of"),
    ("bus_faults:\n  - {kind: crash, at_s: 1}\n", "(crash) needs a node"),
])
def test_bad_bus_fault_stops_at_load(text: str, words: str) -> None:
    with pytest.raises(SchemaError, match=r"^bf\.yaml:1: <top>: bus_faults\[0\]") as info:
        _sc(text)
    assert words in str(info.value)


def test_run_applies_the_faults_and_the_fingers_reject_what_was_corrupted(tmp_path: Path) -> None:
    sc = Path(__file__).parent / "scenarios" / "bus_faults.yaml"
    out = tmp_path / "out"
    rc = cli.main(["run", str(sc), "--out", str(out), "--no-progress", "--no-plot"])
    report = json.loads((out / "report.json").read_text())
    # the run is complete; it exits 3 when the object was lost meanwhile (finger 2 down for 0.2 s drops it)
    assert rc == (0 if report["outcome"] in ("carried", "held") else 3)
    injected = report["bus"]["faults_injected_by_node"]
    flips = injected["host"]["bitflip"]
    assert flips > 0
    kinds = [(e["kind"], e["node"], e["tick"]) for e in report["faults_injected"]]
    assert ("crash", "finger2", 125) in kinds and ("restart", "finger2", 175) in kinds
    # independent of the report: decode the log and count the host frames that fail their CRC
    # (every host frame is E2E-protected, HostTick included: a flipped HostTick must fail its CRC, never
    # pass with a Tick that no longer matches the SYNC it closes)
    proto = dbc.load_protocol()
    bad_crc = bad_hosttick = 0
    tick = -1
    for item in read_log(out / "run.log"):
        assert isinstance(item, LogFrame)
        res = proto.decode(item.msg)
        if isinstance(res, dbc.Rejected):
            assert res.reason == dbc.RejectReason.E2E_CRC, res
            bad_crc += 1
        elif res.base == "SYNC":
            tick = int(res.values["Tick"] or 0)
        elif res.base == "HostTick" and res.values["Tick"] != tick:
            bad_hosttick += 1
    assert bad_crc == flips and bad_hosttick == 0  # every 1-2 bit flip of a host frame is caught by the CRC
    # the restarted finger booted again: a second boot-up heartbeat on the bus
    boots = [x for x in read_log(out / "run.log") if isinstance(x, LogFrame)
             and (r := proto.decode(x.msg)) and isinstance(r, dbc.Accepted) and r.name == "Heartbeat_F2"
             and r.values["State"] == dbc.NodeState.BOOT]
    assert len(boots) == 2
    host = report["nodes"]["host"]
    assert host, "the host's summary is in the report"
