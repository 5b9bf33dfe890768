"""Attack rows (issue 19) on the CAN FD profile: the same attackers as tests/reliability/test_rows_secoc.py, against
a rig whose host commands carry their own Freshness and 64-bit MAC (gripper_fd.dbc, dbc/secoc.py seal_fd /
open_fd). The real rig (host, three MCUs, plant in lockstep on one FD virtual channel) with a second python-can
bus as the attacker, compared with the same rig unattacked (same keys, same epoch).

- replay with the counter advanced: Command_F1 frames (TipTarget + ForceSetpoint) of an earlier run's log, E2E
  re-protected with a counter just ahead of the host's (their Freshness and MAC as recorded);
- forgery with a valid CRC: Command_F1 frames with the attacker's target, the freshness the host would use
  next, a random MAC, valid E2E;
- cross-finger re-protection: every host Command_F1 copied onto Command_F2, re-protected with finger 2's data
  IDs;
- re-arm and stop: the earlier run's NodeCommand_F2 frames (clear_faults, start ..) to finger 2 latched in
  SENSOR_FAULT, and a stop to finger 3 carrying the Freshness and MAC of the host's last NodeCommand_F3.

Each: 0 attacker frames accepted, 0 fingers moved, 0 decisions caused, nothing latched, nothing of theirs
reached the E2E check. A control row runs the replay against the same FD rig without keys.
"""

from __future__ import annotations

import random
from typing import Any

import can
import pytest
from rel_helpers import SHORT, RowRecord, run, uncaught
from test_rows_secoc import START_TICK, Attack, judge

from cangrip import dbc
from cangrip.dbc import NodeCommand, NodeState
from cangrip.dbc.codec import load_profile
from cangrip.dbc.e2e import protect
from cangrip.dbc.secoc import KeyStore, Security
from cangrip.hil_sim.reliability import SystemRun
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import load_text

SEED = 19
OLD_EPOCH = 1_700_000_000
EPOCH = 1_800_000_000
LATCH = "[{at_s: 0.6, kind: encoder_nan, finger: 2, joint: 1, duration_s: 0.1}]"
FD_BUS = "bus: {protocol: fd, bitrate: 1000000, data_bitrate: 5000000}\n"
FD = load_profile("fd")


def fd_scenario(name: str, faults: str = "[]") -> Scenario:
    text = SHORT.format(name=name, duration=1.5, seed=1, faults=faults, end=1.4) + FD_BUS
    return load_text(Scenario, text, f"<row {name}>")


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyStore:
    return KeyStore.load(KeyStore.generate(tmp_path_factory.mktemp("secoc-fd") / "keys.json", 3))


def _run(keys: KeyStore | None, epoch: int, faults: str = "[]", attacker: Any = None) -> SystemRun:
    sec = None if keys is None else Security(keys, epoch)
    return run(fd_scenario("secoc-fd", faults), seed=SEED, proto=FD, security=sec, attacker=attacker)


@pytest.fixture(scope="module")
def old_log(keys: KeyStore) -> list[can.Message]:
    return [m for _t, m in _run(keys, OLD_EPOCH, LATCH).frames]


@pytest.fixture(scope="module")
def clean(keys: KeyStore) -> SystemRun:
    return _run(keys, EPOCH)


@pytest.fixture(scope="module")
def clean_latched(keys: KeyStore) -> SystemRun:
    return _run(keys, EPOCH, LATCH)


def reprotect(data: bytes | bytearray, base: str, finger: int, counter: int) -> can.Message:
    """``data`` as an FD frame of ``base`` of ``finger`` with a valid E2E CRC for ``counter``."""
    info = FD.info(base, finger)
    payload = bytearray(data)
    assert info.e2e_data_ids is not None and len(payload) == info.length
    protect(payload, counter & 0xFF, info.e2e_data_ids)
    return can.Message(arbitration_id=info.frame_id, data=bytes(payload), is_extended_id=False, is_fd=True,
                       bitrate_switch=True)


def fv_byte(base: str, finger: int) -> int:
    info = FD.info(base, finger)
    assert info.freshness is not None
    return info.freshness[0] // 8


def _row(row_record: RowRecord, name: str, r: SystemRun, clean: SystemRun, attack: Any) -> dict[str, Any]:
    v = judge(r, clean, FD)
    secoc_rejects = sum(n for k, n in v["rejected"].items() if k.startswith("secoc_"))
    row_record(name, SEED, injected=len(attack.sent), detected=secoc_rejects, wrongly_accepted=v["accepted"],
               uncaught=uncaught(r), fingers_moved=len(v["moved"]), decisions_caused=v["decisions"],
               **v["rejected"])
    assert v["accepted"] == 0, v
    assert v["moved"] == [], v
    assert v["decisions"] == 0 and v["host_same"], v
    assert v["latched_e2e"] == [], v
    assert not any(k.startswith("e2e_") for k in v["rejected"]), v
    assert uncaught(r) == 0
    return v


def test_clean_fd_run_authenticates_every_command(clean: SystemRun) -> None:
    """The unattacked rig: every host command frame to a finger was verified (the bus log is the truth)."""
    for f in (1, 2, 3):
        s = clean.summaries[f"finger{f}"]
        ids = {FD.info(b, f).frame_id for b in ("NodeCommand", "Command", "ConfigWrite", "Obstacle")}
        on_bus = sum(1 for _t, m in clean.frames if m.arbitration_id in ids)
        assert on_bus > 0 and s.accepted["Auth"] == on_bus, (f, on_bus, s.accepted)
        assert not any(k.startswith("secoc_") for k in s.rejected), s.rejected


def test_row_fd_replay_with_counter_advanced(keys: KeyStore, old_log: list[can.Message], clean: SystemRun,
                                             row_record: RowRecord) -> None:
    cmd = FD.info("Command", 1).frame_id
    old = ([m for m in old_log if m.arbitration_id == cmd] * 2)[:100]
    assert len(old) == 100

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if not old:
            return []
        return [reprotect(old.pop(0).data, "Command", 1, attack.advance(r, cmd))]

    attack = Attack(FD, make)
    r = _run(keys, EPOCH, attacker=attack)
    v = _row(row_record, "secoc fd: replay, counter advanced (Command_F1)", r, clean, attack)
    assert len(attack.sent) == 100
    assert v["rejected"].get("secoc_bad_mac", 0) + v["rejected"].get("secoc_stale_freshness", 0) >= 100


def test_row_fd_forgery_with_valid_crc(keys: KeyStore, clean: SystemRun, row_record: RowRecord) -> None:
    rnd = random.Random(SEED)
    cmd = FD.info("Command", 1).frame_id
    enc = FD.encoder("Command", 1)
    at = fv_byte("Command", 1)

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if tick % 5:
            return []
        body = bytearray(enc.encode({"X": 0.2, "Y": -0.1, "Phi": None, "Fx": 0.0, "Fy": 0.0}).data)
        last = next((m for _t, m in reversed(r.frames) if m.arbitration_id == cmd), None)
        fresh = 0 if last is None else (int.from_bytes(last.data[at:at + 4], "little") + 1) & 0xFFFF_FFFF
        body[at:at + 4] = fresh.to_bytes(4, "little")
        body[at + 4:at + 12] = rnd.getrandbits(64).to_bytes(8, "little")
        return [reprotect(body, "Command", 1, attack.advance(r, cmd))]

    attack = Attack(FD, make)
    r = _run(keys, EPOCH, attacker=attack)
    v = _row(row_record, "secoc fd: forgery, valid CRC (Command_F1)", r, clean, attack)
    assert attack.sent and v["rejected"].get("secoc_bad_mac", 0) >= len(attack.sent)
    assert all(st != NodeState.FAULT for _t, st in r.states(1, FD))


def test_row_fd_cross_finger_reprotection(keys: KeyStore, clean: SystemRun, row_record: RowRecord) -> None:
    cmd1, cmd2 = FD.info("Command", 1).frame_id, FD.info("Command", 2).frame_id
    done = [0]

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        frames = [m for _t, m in r.frames[done[0]:]]
        done[0] = len(r.frames)
        return [reprotect(m.data, "Command", 2, attack.advance(r, cmd2)) for m in frames
                if m.arbitration_id == cmd1]

    attack = Attack(FD, make)
    r = _run(keys, EPOCH, attacker=attack)
    _row(row_record, "secoc fd: cross-finger re-protection (F1 -> F2)", r, clean, attack)
    assert len(attack.sent) >= 50


def test_row_fd_rearm_and_stop_from_a_non_host_sender(keys: KeyStore, old_log: list[can.Message],
                                                      clean_latched: SystemRun, row_record: RowRecord) -> None:
    cmd2, cmd3 = FD.info("NodeCommand", 2).frame_id, FD.info("NodeCommand", 3).frame_id
    old2 = [m for m in old_log if m.arbitration_id == cmd2]
    assert any(m.data[2] == NodeCommand.START for m in old2)
    latched_at = next(t for t, st in clean_latched.states(2, FD) if st == NodeState.FAULT)
    at3 = fv_byte("NodeCommand", 3)

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        out: list[can.Message] = []
        if tick >= latched_at + 10 and tick % 10 == 0 and tick < latched_at + 100:
            for m in old2:  # re-arm finger 2: its clear_faults and start, replayed with counters advanced
                out.append(reprotect(m.data, "NodeCommand", 2, attack.advance(r, cmd2)))
            last3 = next((m for _t, m in reversed(r.frames) if m.arbitration_id == cmd3), None)
            if last3 is not None:  # stop finger 3, with the Freshness and MAC of the host's last NodeCommand_F3
                stop = bytearray(last3.data)
                stop[2] = int(NodeCommand.STOP)
                assert bytes(stop[at3:]) == bytes(last3.data[at3:])
                out.append(reprotect(stop, "NodeCommand", 3, attack.advance(r, cmd3)))
        return out

    attack = Attack(FD, make)
    r = _run(keys, EPOCH, LATCH, attacker=attack)
    _row(row_record, "secoc fd: re-arm F2 / stop F3 from a non-host sender", r, clean_latched, attack)
    assert attack.sent
    st2 = [st for t, st in r.states(2, FD) if t > latched_at]
    assert st2 and all(st == NodeState.FAULT for st in st2)
    assert all(st != NodeState.STOPPED for _t, st in r.states(3, FD))


def test_control_fd_replay_is_obeyed_without_authentication(old_log: list[can.Message]) -> None:
    """The attacker is real on FD too: the replay row's frames against the FD rig without keys are accepted."""
    cmd = FD.info("Command", 1).frame_id
    old = ([m for m in old_log if m.arbitration_id == cmd] * 2)[:100]

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if not old:
            return []
        return [reprotect(old.pop(0).data, "Command", 1, attack.advance(r, cmd))]

    attack = Attack(FD, make)
    r = _run(None, EPOCH, attacker=attack)
    theirs = {(m.arbitration_id, bytes(m.data)) for m in attack.sent}
    taken = sum(1 for rec in r.accepted[1] if rec.tick >= START_TICK and (rec.arbitration_id, rec.data) in theirs)
    print(f"FD without keys: {taken} of {len(attack.sent)} replayed frames accepted")
    assert len(attack.sent) == 100
    assert taken >= 90


def test_fd_profile_is_what_ran(clean: SystemRun, proto: dbc.Protocol) -> None:
    """The rows above ran on FD frames: every frame on the bus is CAN FD (no classic Auth frame anywhere)."""
    assert clean.frames and all(m.is_fd for _t, m in clean.frames)
    assert not proto.is_fd and "Auth_F1" in proto.messages and "Auth_F1" not in FD.messages
