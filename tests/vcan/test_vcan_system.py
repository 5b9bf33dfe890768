"""The whole system on real SocketCAN: one process per node on vcan0, met by can-utils and cantools.

- the shipped ``quick`` scenario (the default one in 1 s: boot, grasp, carry, finger 2's joint 2 seizing at
  0.3 s, the coordinator's CONTINUE, every message kind of a run), ``cangrip run --processes --bus
  socketcan:vcan0`` while ``candump -L`` records, and in one process (on the virtual bus, in a forked child at
  the same time): both meet the README's figures for the default scenario and decode to the same signal
  values; ``cangrip decode`` and ``cantools decode`` read candump's log;
- ``canplayer`` replays the first 0.8 s of the recorded run's plant and host frames onto vcan0 (the seizure
  and the decision included) and a fresh MCU process answers them with exactly the torques of the
  recording;
- ``cansend`` with a command frame built by the codec: the MCU accepts it; the same frame with one bit
  flipped: it rejects it (e2e_crc).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import re
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from cantools.subparsers import decode as decode_subparser

from cangrip import dbc
from cangrip.dbc.candump import LogFrame, format_line, read_log
from cangrip.hil_sim import cli
from cangrip.hil_sim.multiproc import NodeProcess, node_summary, spawn_node, stop_nodes, wait_ready
from cangrip.hil_sim.vcan import receivers_on, vcan_skip_reason, wait_for_receivers

pytestmark = [pytest.mark.vcan, pytest.mark.usefixtures("can_utils")]

REPO = Path(__file__).resolve().parents[2]
#: the shipped quick scenario (1 s, 250 ticks; finger 2's joint 2 seizes at 0.3 s): the default scenario's
#: paths (boot, seizure, decision, all 46 message kinds of a 3-finger run) in a sixth of its ticks; the
#: default scenario itself takes the emulated guest 6-11 minutes per run
SCENARIO = "quick"
TICKS = 250
#: canplayer replays the first this many seconds of the recording (the MCU answers at the emulated pace)
REPLAY_S = 0.8
#: the figures the README states for the default scenario, which both runs of the quick one must meet too
#: (on the host: tips 0.12-0.16 mm, object pose 0.22 mm RMS)
MAX_TIP_RMS_M, MAX_POSE_RMS_M = 0.5e-3, 0.5e-3
#: every message kind a 3-finger run sends (all but FaultInject, which only a test harness or console sends,
#: and Auth, sent only with keys): 46, with the Obstacle frame of each finger and finger 2's FaultDetail
KINDS = 50
READY_S = 300.0  # s: imports under software emulation are slow
#: s to wait for candump to have written every frame of the run, or for the MCU's answer to a probe
#: (conditions, not pauses: the waits end as soon as they are met)
HEARD_S = 120.0
DEADLINE_S = "30"  # s: the plant's lockstep wait for a tick's frames (an emulated CPU is slow, not lossy)


def _lines(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for line in f if line.strip())


def _signals(path: Path) -> dict[str, list[Any]]:
    proto = dbc.load_protocol()
    out: dict[str, list[Any]] = defaultdict(list)
    for item in read_log(path):
        assert isinstance(item, LogFrame), item
        res = proto.decode(item.msg)
        assert isinstance(res, dbc.Accepted), res
        out[res.name].append(tuple(sorted(res.values.items())))
    return out


def _payloads(path: Path) -> dict[tuple[int, bool], list[bytes]]:
    """Every frame's bytes, per frame id, in the log's order (no decoding: cheap under emulation)."""
    out: dict[tuple[int, bool], list[bytes]] = defaultdict(list)
    for item in read_log(path):
        assert isinstance(item, LogFrame), item
        out[item.msg.arbitration_id, item.msg.is_extended_id].append(bytes(item.msg.data))
    return out


def _signal_differences(one: Path, one_payloads: dict[tuple[int, bool], list[bytes]], other: Path) -> list[str]:
    """How the log ``other`` differs from the log ``one`` (whose payloads are given) in decoded signal values,
    message by message.

    None when every frame id carries byte for byte the same payloads in the same order (the same bytes
    decode to the same values: no decoding needed, which takes tens of seconds per log under emulation);
    else both logs are decoded and compared value by value (bits outside every signal may differ without a
    signal value differing)."""
    if _payloads(other) == one_payloads:
        return []
    return _differences(_signals(one), _signals(other))


def _cantools_decode(dump: str, out: str) -> None:
    """`cantools decode dbc/gripper.dbc < dump > out`, run by cantools' own decode subcommand (its parser
    and function) in this (forked) process."""
    parser = argparse.ArgumentParser(prog="cantools")
    decode_subparser.add_subparser(parser.add_subparsers(dest="subcommand", required=True))
    args = parser.parse_args(["decode", str(REPO / "dbc" / "gripper.dbc")])
    with open(dump) as log, open(out, "w") as f, contextlib.redirect_stdout(f):
        sys.stdin = log  # what the subcommand reads
        args.func(args)


def _differences(a: dict[str, list[Any]], b: dict[str, list[Any]]) -> list[str]:
    """Per message whose values differ: the counts and the first differing frame (index, both values)."""
    out = []
    for name in sorted(set(a) | set(b)):
        xs, ys = a.get(name, []), b.get(name, [])
        if xs != ys:
            i = next((k for k, (x, y) in enumerate(zip(xs, ys, strict=False)) if x != y), min(len(xs), len(ys)))
            out.append(f"{name}: {len(xs)} vs {len(ys)} frames, first difference at #{i}: "
                       f"{xs[i] if i < len(xs) else None} vs {ys[i] if i < len(ys) else None}")
    return out


class Phases:
    """Wall seconds per phase of a test, written to the JUnit XML (``record_property("phase <name> s", ...)``,
    run-tests.sh's vcan.xml) and to stderr: where the guest's time goes, every run."""

    def __init__(self, record: Callable[[str, object], None]) -> None:
        self._record = record
        self._t = time.monotonic()

    def done(self, name: str) -> None:
        now = time.monotonic()
        self._record(f"phase {name} s", round(now - self._t, 2))
        print(f"phase {name}: {now - self._t:.2f} s", file=sys.stderr)
        self._t = now


def _run_in_process(out: str) -> None:
    os._exit(cli.main(["run", SCENARIO, "--out", out, "--no-progress", "--no-plot"]))


def _preload() -> None:
    """Import every node's code and load the plant's compiled kernel once, in this process, before the
    in-process run and the node processes are forked from it: each fork then starts with them (in the
    emulated guest an import of the lot, or numba loading the kernel, costs tens of seconds of CPU)."""
    import numpy as np

    from cangrip.hil_sim.multiproc import _preload as preload_nodes
    from cangrip.hil_sim.plant_map import build_plant
    from cangrip.hil_sim.scenario import load_scenario

    preload_nodes()
    plant = build_plant(load_scenario(SCENARIO))[0]
    plant.step([np.zeros(3)] * plant.n)  # numba: the first call compiles, or loads the cached kernel


class Runs:
    """The in-process run, made in a forked child while the multi-process run goes on (the guest has 2
    emulated CPUs and a lockstep run keeps about one busy): :meth:`one` waits for it."""

    def __init__(self, root: Path) -> None:
        self.root = root
        _preload()
        self._child = multiprocessing.get_context("fork").Process(
            target=_run_in_process, args=(str(root / "one"),), name="in-process-run")
        self._child.start()

    def one(self) -> Path:
        self._child.join(3600)
        assert self._child.exitcode == 0, f"the in-process run exited {self._child.exitcode}"
        return self.root / "one"

    def close(self) -> None:
        if self._child.is_alive():
            self._child.kill()
        self._child.join(10)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    reason = vcan_skip_reason("vcan0")  # before the runs: a module fixture is set up before the vcan0 one
    if reason is not None:
        pytest.skip(reason)
    r = Runs(tmp_path_factory.mktemp("vcan-system"))
    yield r
    r.close()


def test_processes_on_vcan0_match_in_process_and_third_party_tools_read_the_log(
    runs: Runs, vcan0: str, capsys: pytest.CaptureFixture[str], record_property: Callable[[str, object], None]
) -> None:
    phase = Phases(record_property)
    root = runs.root
    dump = root / "candump.log"
    with open(dump, "w") as out:
        before = receivers_on(vcan0)
        candump = subprocess.Popen(["candump", "-L", vcan0], stdout=out, stderr=subprocess.PIPE, text=True)
        try:
            assert wait_for_receivers(vcan0, before + 1, timeout_s=60), "candump never bound its socket"
            phase.done("candump bound")
            rc = cli.main(["run", SCENARIO, "--processes", "--bus", f"socketcan:{vcan0}",
                           "--deadline", DEADLINE_S, "--out", str(root / "many"), "--no-progress", "--no-plot"])
            phase.done("multi-process run")
            # candump may still be working through its socket's queue: wait until it has written as many
            # lines as the launcher's tap recorded (a shortfall or an excess shows in the comparison below)
            tapped = _lines(root / "many" / "run.log") if rc == 0 else 0
            deadline = time.monotonic() + HEARD_S
            while _lines(dump) < tapped and time.monotonic() < deadline and candump.poll() is None:
                time.sleep(0.05)
        finally:
            candump.terminate()
            candump.wait(10)
    assert rc == 0
    many = json.loads((root / "many" / "report.json").read_text())
    record_property("multi-process run: report wall_s", many["wall_s"])
    phase.done("candump caught up")
    runs.one()
    phase.done("in-process run (after the multi-process one)")
    for run_dir in (runs.one(), root / "many"):  # both runs meet the figures stated for the default scenario
        report = json.loads((run_dir / "report.json").read_text())
        assert report["ticks"] == TICKS and not report["object"]["dropped"]
        assert report["object"]["pose_rms_error_m"] < MAX_POSE_RMS_M, report["object"]
        assert all(f["tip_rms_error_m"] < MAX_TIP_RMS_M for f in report["fingers"]), report["fingers"]
        assert report["decisions"], "the coordinator decided on the seizure"
        # the seizure early in the run: finger 2's joint 2 reported blocked, then the host's CONTINUE on it
        assert {(f["finger"], f["fault"]) for f in report["faults_detected"]} >= {(2, "JOINT_BLOCKED")}
        assert [d["action"] for d in report["decisions"]] == ["continue"], report["decisions"]
        assert "finger 2" in report["decisions"][0]["trigger"], report["decisions"]
    # the real cantools reads candump's log, in a forked child while this process checks the rest (the guest
    # has 2 CPUs): `cantools decode dbc/gripper.dbc < candump.log` by cantools' own decode subcommand, without
    # the fresh interpreter `python -m cantools` costs there (it imports matplotlib too: a minute or more)
    ct_out = root / "cantools-decode.txt"
    cantools = multiprocessing.get_context("fork").Process(
        target=_cantools_decode, args=(str(dump), str(ct_out)), name="cantools-decode")
    cantools.start()
    try:
        one = runs.one() / "run.log"
        names = {info.frame_id: name for name, info in dbc.load_protocol().messages.items()}
        one_payloads = _payloads(one)
        kinds = {names.get(arb_id, hex(arb_id)) for arb_id, _ext in one_payloads}
        assert len(kinds) == KINDS, sorted(kinds)
        # the multi-process run gives the same signal values, message by message
        assert _signal_differences(one, one_payloads, root / "many" / "run.log") == []
        # candump heard the same frames as the launcher's own tap, in the same order per message
        assert _signal_differences(one, one_payloads, dump) == []
        phase.done("logs compared")
        # cangrip decode reads candump's log (in this process: a fresh interpreter costs a minute here) and
        # accepts every frame: so does it every frame of both runs, the same bytes
        assert cli.main(["decode", str(dump)]) == 0
        out_text = capsys.readouterr().out
        assert "TipTarget_F1" in out_text
        summary = re.search(r"-- (\d+) frames: \1 accepted, 0 rejected; 0 malformed lines", out_text)
        assert summary and int(summary[1]) == _lines(dump), out_text[-300:]
        phase.done("cangrip decode")
        cantools.join(600)
        assert cantools.exitcode == 0, f"cantools decode exited {cantools.exitcode}"
        phase.done("cantools decode (after cangrip decode)")
    finally:
        if cantools.is_alive():
            cantools.kill()
        cantools.join(10)
    decoded = re.findall(r"^\(\d+\.\d+\) vcan0 [0-9A-F]{3}#[0-9A-F]* ::\n([A-Za-z0-9_]+)\($", ct_out.read_text(),
                         re.M)
    assert len(decoded) == _lines(dump), "cantools decoded every frame of candump's log by name"
    assert set(decoded) == kinds and {"ActuatorTorque_F3", "Status_F2"} <= set(decoded)


def test_canplayer_replay_drives_a_fresh_mcu_to_the_recorded_torques(runs: Runs, vcan0: str) -> None:
    """Only the plant's and the host's frames for finger 1 are replayed; the MCU must answer as recorded."""
    proto = dbc.load_protocol()
    root = runs.root
    frames = [x.msg for x in read_log(runs.one() / "run.log") if isinstance(x, LogFrame)]
    frames = [m for m in frames if m.timestamp < frames[0].timestamp + REPLAY_S]
    keep, recorded = [], []
    for m in frames:
        res = proto.decode(m)
        assert isinstance(res, dbc.Accepted)
        if res.name == "ActuatorTorque_F1":
            recorded.append(bytes(m.data))
        if res.base in ("SYNC", "HostTick") or res.name in {
            "Encoders_F1", "TipForce_F1", "TipTarget_F1", "ForceSetpoint_F1", "NodeCommand_F1", "ConfigWrite_F1"
        }:
            keep.append(m)
    torque_id = proto.info("ActuatorTorque", 1).frame_id
    replay = root / "replay-f1.log"
    replay.write_text("".join(format_line(m, "vcan0") + "\n" for m in keep))
    mcu = spawn_node("finger1", ["mcu", "--finger", "1", "--bus", f"socketcan:{vcan0}"])
    got: list[bytes] = []
    try:
        wait_ready(mcu, time.monotonic() + READY_S)
        # the MCU's torques, heard on a kernel-filtered socket of this test's own
        with can.Bus(interface="socketcan", channel=vcan0,
                     can_filters=[{"can_id": torque_id, "can_mask": 0x7FF, "extended": False}]) as listen:
            # -t -g 2: a fixed 2 ms gap instead of the recorded times; the MCU works through its socket's
            # queue at its own pace (an emulated CPU is slow: the guest raises the socket buffers)
            player = subprocess.Popen(["canplayer", "-t", "-g", "2", "-I", str(replay), f"{vcan0}=vcan0"])
            try:
                deadline = time.monotonic() + 900
                while len(got) < len(recorded) and time.monotonic() < deadline:
                    msg = listen.recv(timeout=1.0)
                    if msg is not None:
                        got.append(bytes(msg.data))
                assert player.wait(60) == 0
            finally:
                if player.poll() is None:
                    player.kill()
                    player.wait(10)
    finally:
        stop_nodes([mcu])
    summary = node_summary(mcu)
    assert summary.get("rejected", {}) == {} or sum(summary["rejected"].values()) == 0, summary
    assert got == recorded, f"{len(got)} torque frames, {len(recorded)} recorded"


def _start_mcu(vcan0: str) -> NodeProcess:
    mcu = spawn_node("finger1", ["mcu", "--finger", "1", "--bus", f"socketcan:{vcan0}"])
    wait_ready(mcu, time.monotonic() + READY_S)
    return mcu


def test_cansend_command_accepted_and_its_corruption_rejected(runs: Runs, vcan0: str) -> None:
    proto = dbc.load_protocol()
    enc = proto.encoder("NodeCommand", 1)
    good = enc.encode({"Command": int(dbc.NodeCommand.STOP)})
    bad = enc.encode({"Command": int(dbc.NodeCommand.STOP)})
    data = bytearray(bad.data)
    data[2] ^= 0x04  # one bit of the command byte: the CRC must catch it
    # the probe after them: a SYNC and finger 1's Encoders make the MCU run a tick and answer with its
    # ActuatorTorque; it reads its socket in order, so by then it has handled both commands
    probe = [proto.encoder("SYNC").encode({"Tick": 1}),
             proto.encoder("Encoders", 1).encode({"Q1": 0.0, "Q2": 0.0, "Q3": 0.0, "Transducer1": 0,
                                                  "Transducer2": 0, "Transducer3": 0})]
    torque_id = proto.info("ActuatorTorque", 1).frame_id
    mcu = _start_mcu(vcan0)
    try:
        with can.Bus(interface="socketcan", channel=vcan0,
                     can_filters=[{"can_id": torque_id, "can_mask": 0x7FF, "extended": False}]) as bus:
            for frame in (good, None):
                if frame is None:
                    line = f"{bad.arbitration_id:03X}#{bytes(data).hex().upper()}"
                else:
                    line = f"{frame.arbitration_id:03X}#{bytes(frame.data).hex().upper()}"
                subprocess.run(["cansend", vcan0, line], check=True, timeout=60)
            for m in probe:
                bus.send(m)
            answer = bus.recv(timeout=HEARD_S)
    finally:
        stop_nodes([mcu])
    assert answer is not None and answer.arbitration_id == torque_id, "the MCU never answered the probe tick"
    summary = node_summary(mcu)
    assert summary.get("accepted", {}).get("NodeCommand") == 1, summary
    assert summary.get("rejected", {}).get("e2e_crc") == 1, summary
