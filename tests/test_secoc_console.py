"""The console signs what it sends (its own freshness slot): a console script arms and moves a finger of a bench
rig whose MCUs require authenticated commands; the same script from a console without the keys is obeyed in
nothing. The effects are read from the MCUs' own summaries and the Status frames on the bus (cantools)."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from cangrip import dbc
from cangrip.dbc.secoc import KeyStore, Security
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.bench_rig import BenchRig
from cangrip.hil_sim.console import Console
from cangrip.hil_sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("no_leaks")

DB: Any = cantools.database.load_file(str(dbc.DEFAULT_DBC))
SCRIPT = """\
log start {log}
arm all
wait 0.2
move 1 10 45
wait 0.5
log stop
"""


async def _session(tmp: Path, keys: KeyStore, signed: bool) -> dict[str, Any]:
    channel = f"secoc-console-{tmp.name}-{signed}"
    scenario = load_scenario("default")
    rig = BenchRig(lambda: make_bus(f"virtual:{channel}"), scenario, security=Security(keys, 1_900_000_000))
    bus = make_bus(f"virtual:{channel}")
    out, err = io.StringIO(), io.StringIO()
    log = tmp / f"session-{signed}.log"
    try:
        async with Console(bus, scenario=scenario, host=True, out=out, err=err,
                           security=rig.security if signed else None) as c:
            await rig.start()
            status = await c.run_lines(SCRIPT.format(log=log).splitlines(), "s.txt")
            summaries = await rig.stop()
    finally:
        for b in [*rig.buses, bus]:
            b.shutdown()
    with can.CanutilsLogReader(log) as reader:
        states = [DB.decode_message(m.arbitration_id, bytes(m.data))["State"] for m in reader
                  if m.arbitration_id == DB.get_message_by_name("Status_F1").frame_id]
    return {"status": status, "err": err.getvalue(), "summaries": summaries, "states": states}


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyStore:
    return KeyStore.load(KeyStore.generate(tmp_path_factory.mktemp("k") / "keys.json", 3))


def test_signed_console_arms_and_moves(tmp_path: Path, keys: KeyStore) -> None:
    s = asyncio.run(_session(tmp_path, keys, signed=True))
    assert s["status"] == 0, s["err"]
    f1 = s["summaries"]["finger1"]
    assert f1["rejected"] == {}
    assert f1["accepted"]["Auth"] == sum(f1["accepted"][b] for b in ("NodeCommand", "ConfigWrite", "TipTarget"))
    assert f1["ik_status"].get("ok", 0) > 0  # it solved the console's targets
    assert s["states"] and s["states"][-1] == "operational"


def test_console_without_keys_is_obeyed_in_nothing(tmp_path: Path, keys: KeyStore) -> None:
    s = asyncio.run(_session(tmp_path, keys, signed=False))
    for f in (1, 2, 3):
        fs = s["summaries"][f"finger{f}"]
        assert not any(fs["accepted"].get(b) for b in ("NodeCommand", "ConfigWrite", "TipTarget", "Auth")), fs
        assert fs["rejected"].get("secoc_unauthenticated", 0) > 0
        assert fs["faults"] == 0  # nothing latched
    assert s["states"] and all(st == "preop" for st in s["states"])


def test_console_on_an_fd_scenario_is_refused_in_one_line(tmp_path: Path, keys: KeyStore,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """The console's encoders and its rig are classic only: an FD scenario (with keys or not) is one line, exit 2,
    not a classic rig that ignores the scenario's bus."""
    from cangrip.hil_sim import cli

    sc = tmp_path / "fd.yaml"
    sc.write_text("name: fd-console\nbus: {protocol: fd, bitrate: 1000000, data_bitrate: 5000000}\n")
    script = tmp_path / "s.txt"
    script.write_text("status\n")
    assert cli.main(["console", "--rig", "--scenario", str(sc), "--script", str(script)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "classic profile only" in err[0] and str(sc) in err[0], err
