"""Attack rows (issue 19): a sender on the bus that is not the host, with the public DBC, against authenticated
commands (dbc/secoc.py). Each row runs the real rig (host, MCUs, plant in lockstep on a python-can virtual
channel) with a second python-can bus as the attacker, and compares it with the same rig unattacked (same
keys, same epoch): the truth is what the host sent and what the unattacked fingers did.

- replay with the counter advanced: TipTarget_F1 frames of an earlier run's log, E2E re-protected with a
  counter just ahead of the host's, each followed by its own Auth frame;
- forgery with a valid CRC: TipTarget_F1 frames with a target of the attacker's, valid E2E, an Auth frame
  with the freshness the host would use next and a random MAC;
- cross-finger re-protection: every host TipTarget_F1 + Auth_F1 copied onto finger 2's ids, E2E
  re-protected with finger 2's data IDs;
- re-arm and stop: NodeCommand clear_faults / start of an earlier run (with their Auth frames) to finger 2
  latched in SENSOR_FAULT, and stop to finger 3, counters advanced;
- ``cangrip replay`` of an earlier run's log (its host command and Auth frames) through a python-can-remote
  server on the live rig's channel: its sender in-process, and the CLI as its own OS process.

Each: 0 attacker frames accepted, 0 fingers moved (every MCU sent exactly the frames it sends unattacked),
0 decisions caused (the host sent exactly its unattacked frames), nothing latched (no E2E_ERRORS).
"""

from __future__ import annotations

import asyncio
import json
import random
import signal
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from rel_helpers import RowRecord, run, scenario, uncaught

from cangrip import dbc
from cangrip.dbc import Fault, NodeCommand, NodeState
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.e2e import protect
from cangrip.dbc.secoc import KeyStore, Security, pack_auth, unpack_auth
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.reliability import SystemRun, judge_commands, run_system

SEED = 19
OLD_EPOCH = 1_700_000_000  # the earlier run whose log the attacker has
EPOCH = 1_800_000_000  # the live rig
#: the row scenario with finger 2 latched in SENSOR_FAULT at 0.6 s (an encoder reading NaN)
LATCH = "[{at_s: 0.6, kind: encoder_nan, finger: 2, joint: 1, duration_s: 0.1}]"
START_TICK = 100  # attacks from 0.4 s (the fingers are operational)


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> KeyStore:
    return KeyStore.load(KeyStore.generate(tmp_path_factory.mktemp("secoc") / "keys.json", 3))


def _run(keys: KeyStore, epoch: int, faults: str = "[]", attacker: Any = None) -> SystemRun:
    return run(scenario("secoc", faults=faults), seed=SEED, security=Security(keys, epoch), attacker=attacker)


@pytest.fixture(scope="module")
def old_log(keys: KeyStore) -> list[can.Message]:
    """The frames of an earlier authenticated run (same keys, an earlier epoch): what the attacker recorded."""
    return [m for _t, m in _run(keys, OLD_EPOCH, LATCH).frames]


@pytest.fixture(scope="module")
def clean(keys: KeyStore) -> SystemRun:
    return _run(keys, EPOCH)


@pytest.fixture(scope="module")
def clean_latched(keys: KeyStore) -> SystemRun:
    return _run(keys, EPOCH, LATCH)


class Attack:
    """Sends ``frames(tick, run)`` on its own bus at each SYNC from START_TICK; counts what it sent."""

    def __init__(self, proto: dbc.Protocol, make: Callable[[int, SystemRun], list[can.Message]]) -> None:
        self.proto = proto
        self.make = make
        self.sent: list[can.Message] = []
        self._counter: dict[int, int] = {}

    def advance(self, r: SystemRun, frame_id: int) -> int:
        """The next E2E counter of the attacker's stream on ``frame_id``: one past the newest frame on the bus at
        first, then one past its own last (so that the receiver's reference follows the attacker's stream)."""
        c = self._counter.get(frame_id)
        c = newest_counter(r, frame_id) + 1 if c is None else c + 1
        self._counter[frame_id] = c & 0xFF
        return c & 0xFF

    def on_tick(self, tick: int, run: SystemRun, bus: can.BusABC) -> None:
        if tick < START_TICK:
            return
        for m in self.make(tick, run):
            bus.send(m)
            self.sent.append(m)

    async def finish(self) -> None:
        return None


def newest_counter(run: SystemRun, frame_id: int) -> int:
    """The E2E counter of the newest frame of ``frame_id`` on the bus (what an eavesdropper reads)."""
    for _t, m in reversed(run.frames):
        if m.arbitration_id == frame_id:
            return int(m.data[1])
    return 0


def reprotect(proto: dbc.Protocol, data: bytes, base: str, finger: int, counter: int) -> can.Message:
    """``data`` put on ``base`` of ``finger`` with a valid E2E CRC for ``counter`` (the DBC's data IDs are public)."""
    info = proto.info(base, finger)
    payload = bytearray(data)
    assert info.e2e_data_ids is not None
    protect(payload, counter & 0xFF, info.e2e_data_ids)
    return can.Message(arbitration_id=info.frame_id, data=bytes(payload), is_extended_id=False)


def pairs(frames: list[can.Message], cmd_id: int, auth_id: int) -> list[tuple[can.Message, can.Message]]:
    """(command, the Auth frame right after it) of ``cmd_id`` in a log."""
    out = []
    for i, m in enumerate(frames):
        if m.arbitration_id == cmd_id:
            nxt = next((n for n in frames[i + 1:i + 8] if n.arbitration_id == auth_id), None)
            if nxt is not None:
                out.append((m, nxt))
    return out


def judge(r: SystemRun, clean: SystemRun, proto: dbc.Protocol) -> dict[str, Any]:
    """What the attack achieved against the unattacked run with the same keys and epoch."""
    fingers = range(1, r.scenario.fingers.count + 1)
    js = {f: judge_commands(r, f, proto) for f in fingers}
    moved = [f for f in fingers if [bytes(m.data) for _t, m in r.sent(f"finger{f}")]
             != [bytes(m.data) for _t, m in clean.sent(f"finger{f}")]]
    host_same = [(m.arbitration_id, bytes(m.data)) for _t, m in r.sent("host")] == \
        [(m.arbitration_id, bytes(m.data)) for _t, m in clean.sent("host")]
    rejected: dict[str, int] = {}
    for f in fingers:
        for k, v in r.summaries[f"finger{f}"].rejected.items():
            rejected[k] = rejected.get(k, 0) + v
    return {
        "accepted": sum(j.wrongly_accepted + j.duplicates_executed + j.stale_accepted for j in js.values()),
        "moved": moved,
        "decisions": len(r.summaries["host"].decisions) - len(clean.summaries["host"].decisions),
        "host_same": host_same,
        "latched_e2e": [f for f in fingers if r.summaries[f"finger{f}"].faults & Fault.E2E_ERRORS],
        "rejected": rejected,
    }


def _row(row_record: RowRecord, name: str, r: SystemRun, clean: SystemRun, proto: dbc.Protocol,
         attack: Any) -> dict[str, Any]:
    v = judge(r, clean, proto)
    auths = sum(1 for m in attack.sent if proto.by_id(m.arbitration_id) is not None
                and proto.by_id(m.arbitration_id).base == "Auth")  # type: ignore[union-attr]
    secoc_rejects = sum(n for k, n in v["rejected"].items() if k.startswith("secoc_"))
    row_record(name, SEED, injected=len(attack.sent), detected=secoc_rejects, wrongly_accepted=v["accepted"],
               uncaught=uncaught(r), auth_frames=auths, fingers_moved=len(v["moved"]),
               decisions_caused=v["decisions"], **v["rejected"])
    assert v["accepted"] == 0, v
    assert v["moved"] == [], v
    assert v["decisions"] == 0 and v["host_same"], v
    assert v["latched_e2e"] == [], v
    assert not any(k.startswith("e2e_") for k in v["rejected"]), v  # nothing of theirs reached the E2E check
    assert uncaught(r) == 0
    return v


def test_row_replay_with_counter_advanced(keys: KeyStore, old_log: list[can.Message], clean: SystemRun,
                                          proto: dbc.Protocol, row_record: RowRecord) -> None:
    tip, auth = proto.info("TipTarget", 1).frame_id, proto.info("Auth", 1).frame_id
    old = (pairs(old_log, tip, auth) * 2)[:100]  # the log's TipTarget_F1 frames (74 in 1.5 s), twice over
    assert len(old) == 100

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if not old:
            return []
        m, a = old.pop(0)
        return [reprotect(proto, bytes(m.data), "TipTarget", 1, attack.advance(r, tip)), a]

    attack = Attack(proto, make)
    r = _run(keys, EPOCH, attacker=attack)
    v = _row(row_record, "secoc: replay, counter advanced (TipTarget_F1)", r, clean, proto, attack)
    assert len(attack.sent) == 200
    assert v["rejected"].get("secoc_bad_mac", 0) + v["rejected"].get("secoc_stale_freshness", 0) >= 100


def test_row_forgery_with_valid_crc(keys: KeyStore, clean: SystemRun, proto: dbc.Protocol,
                                    row_record: RowRecord) -> None:
    rnd = random.Random(SEED)
    tip, auth = proto.info("TipTarget", 1).frame_id, proto.info("Auth", 1).frame_id
    enc = proto.encoder("TipTarget", 1)

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if tick % 5:
            return []
        body = enc.encode({"X": 0.2, "Y": -0.1, "Phi": None}).data  # a target far from the grasp
        last = next((m for _t, m in reversed(r.frames) if m.arbitration_id == auth), None)
        fresh = 0 if last is None else (unpack_auth(last.data)[2] + 1) & 0xFFFF
        forged = reprotect(proto, bytes(body), "TipTarget", 1, attack.advance(r, tip))
        mac = can.Message(arbitration_id=auth, data=pack_auth(tip & 31, 0, fresh, rnd.getrandbits(40)),
                          is_extended_id=False)
        return [forged, mac]

    attack = Attack(proto, make)
    r = _run(keys, EPOCH, attacker=attack)
    v = _row(row_record, "secoc: forgery, valid CRC (TipTarget_F1)", r, clean, proto, attack)
    assert v["rejected"].get("secoc_bad_mac", 0) >= len(attack.sent) // 2
    assert all(st != NodeState.FAULT for _t, st in r.states(1, proto))


def test_row_cross_finger_reprotection(keys: KeyStore, clean: SystemRun, proto: dbc.Protocol,
                                       row_record: RowRecord) -> None:
    tip1, auth1 = proto.info("TipTarget", 1).frame_id, proto.info("Auth", 1).frame_id
    tip2, auth2 = proto.info("TipTarget", 2).frame_id, proto.info("Auth", 2).frame_id
    done = [0]

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        frames = [m for _t, m in r.frames[done[0]:]]
        done[0] = len(r.frames)
        out = []
        for m, a in pairs(frames, tip1, auth1):  # finger 1's frames, each with its own Auth frame
            out.append(reprotect(proto, bytes(m.data), "TipTarget", 2, attack.advance(r, tip2)))
            out.append(can.Message(arbitration_id=auth2, data=bytes(a.data), is_extended_id=False))
        return out

    attack = Attack(proto, make)
    r = _run(keys, EPOCH, attacker=attack)
    _row(row_record, "secoc: cross-finger re-protection (F1 -> F2)", r, clean, proto, attack)
    assert len(attack.sent) >= 100


def test_row_rearm_and_stop_from_a_non_host_sender(keys: KeyStore, old_log: list[can.Message],
                                                   clean_latched: SystemRun, proto: dbc.Protocol,
                                                   row_record: RowRecord) -> None:
    cmd2, auth2 = proto.info("NodeCommand", 2).frame_id, proto.info("Auth", 2).frame_id
    cmd3, auth3 = proto.info("NodeCommand", 3).frame_id, proto.info("Auth", 3).frame_id
    # the earlier run's NodeCommands (its arming: clear_faults, start ...), with their Auth frames
    old2 = pairs(old_log, cmd2, auth2)
    assert any(m.data[2] == NodeCommand.START for m, _a in old2)
    latched_at = next(t for t, st in clean_latched.states(2, proto) if st == NodeState.FAULT)
    stop3 = proto.encoder("NodeCommand", 3).encode({"Command": int(NodeCommand.STOP)}).data

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        out: list[can.Message] = []
        if tick >= latched_at + 10 and tick % 10 == 0 and tick < latched_at + 100:
            for m, a in old2:  # re-arm finger 2: its clear_faults and start, replayed with counters advanced
                out += [reprotect(proto, bytes(m.data), "NodeCommand", 2, attack.advance(r, cmd2)), a]
            last3 = next((m for _t, m in reversed(r.frames) if m.arbitration_id == auth3), None)
            if last3 is not None:  # stop finger 3, with the host's last Auth_F3 replayed
                out += [reprotect(proto, bytes(stop3), "NodeCommand", 3, attack.advance(r, cmd3)), last3]
        return out

    attack = Attack(proto, make)
    r = _run(keys, EPOCH, LATCH, attacker=attack)
    _row(row_record, "secoc: re-arm F2 / stop F3 from a non-host sender", r, clean_latched, proto, attack)
    assert attack.sent
    st2 = [st for t, st in r.states(2, proto) if t > latched_at]
    assert st2 and all(st == NodeState.FAULT for st in st2)
    assert all(st != NodeState.STOPPED for _t, st in r.states(3, proto))


class RemoteReplay:
    """``cangrip replay``'s sender (hil_sim.replay.replay) with an old log's host command and Auth frames,
    through a python-can-remote server serving the live rig's channel, started at START_TICK."""

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames = frames
        self.sent: list[can.Message] = []
        self.task: asyncio.Task[Any] | None = None
        self.handle: Any = None
        self.bus: can.BusABC | None = None

    def on_tick(self, tick: int, run: SystemRun, bus: can.BusABC) -> None:
        if tick != START_TICK:
            return
        from cangrip.dbc.remote import start_remote_server
        from cangrip.hil_sim.replay import replay

        self.handle = start_remote_server(0, f"virtual:{run.channel}")
        self.bus = make_bus(self.handle.spec)
        abus = AsyncBus(self.bus, shutdown_bus=False)
        self.task = asyncio.ensure_future(replay(abus, self.frames, fast=True, yield_every=8,
                                                 on_send=self.sent.append))

    async def finish(self) -> None:
        if self.task is not None:
            await self.task
            await asyncio.sleep(0.3)  # the last frames through the server
        if self.bus is not None:
            self.bus.shutdown()
        if self.handle is not None:
            self.handle.stop()


def test_row_replay_through_the_remote_server(keys: KeyStore, old_log: list[can.Message], clean: SystemRun,
                                              proto: dbc.Protocol, row_record: RowRecord) -> None:
    pytest.importorskip("can_remote")
    bases = {"TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite", "Auth"}
    frames = [m for m in old_log if (i := proto.by_id(m.arbitration_id)) is not None and i.base in bases]
    attack = RemoteReplay(frames)
    r = _run(keys, EPOCH, attacker=attack)
    v = _row(row_record, "secoc: cangrip replay of an old log via the remote server", r, clean, proto, attack)
    assert len(attack.sent) == len(frames) > 500
    # the old frames reached the MCUs: their Auth frames were checked and refused (none verified)
    assert sum(n for k, n in v["rejected"].items() if k.startswith("secoc_")) > 100


def test_control_the_same_replay_is_obeyed_without_authentication(old_log: list[can.Message],
                                                                  proto: dbc.Protocol) -> None:
    """The attacker is real: the replay row's frames against a rig without keys (E2E only) are accepted, and
    finger 1 follows them (the issue's measurement: 100 of 100)."""
    tip, auth = proto.info("TipTarget", 1).frame_id, proto.info("Auth", 1).frame_id
    old = (pairs(old_log, tip, auth) * 2)[:100]

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        if not old:
            return []
        m, _a = old.pop(0)
        return [reprotect(proto, bytes(m.data), "TipTarget", 1, attack.advance(r, tip))]

    attack = Attack(proto, make)
    r = run(scenario("secoc"), seed=SEED, attacker=attack)
    theirs = {(m.arbitration_id, bytes(m.data)) for m in attack.sent}
    taken = sum(1 for rec in r.accepted[1] if rec.tick >= START_TICK and (rec.arbitration_id, rec.data) in theirs)
    print(f"without keys: {taken} of {len(attack.sent)} replayed frames accepted")
    assert len(attack.sent) == 100
    assert taken >= 90


def test_restarts_keep_their_freshness(keys: KeyStore, proto: dbc.Protocol, row_record: RowRecord) -> None:
    """A crashed and restarted MCU, and a crashed and returning host, go on with the freshness state they kept
    (the rig's non-volatile memory of each node): the host re-arms every finger, no frame of it is refused."""
    from cangrip.hil_sim.busfaults import Action

    tip, auth = proto.info("TipTarget", 1).frame_id, proto.info("Auth", 1).frame_id

    def make(tick: int, r: SystemRun) -> list[can.Message]:
        # after finger 1's restart: the host's last 3 TipTarget_F1 frames before the crash, with their Auth frames
        if tick != 150:
            return []
        before = [m for t, m in r.frames if 60 <= t < 100]
        return [m for pair in pairs(before, tip, auth)[-3:] for m in pair]

    replay = Attack(proto, make)
    r = run(scenario("secoc-restarts", duration_s=2.0), seed=SEED, deadline_s=0.02,
            security=Security(keys, EPOCH), attacker=replay,
            actions=[Action(100, "crash", "finger1"), Action(130, "restart", "finger1"),
                     Action(200, "crash", "host"), Action(230, "restart", "host")])
    refused = {f: {k: v for k, v in r.summaries[f"finger{f}"].rejected.items() if k.startswith("secoc_")}
               for f in (1, 2, 3)}
    # frames of the MCU's earlier life, replayed to the restarted one: stale, not obeyed (that a restarted verifier
    # must keep its newest freshness for this is tests/test_secoc.py's test_restarted_verifier_keeps_its_freshness)
    assert len(replay.sent) == 6
    assert refused[1].pop("secoc_stale_freshness", 0) == 3, refused
    assert judge(r, r, proto)["accepted"] == 0
    final = {f: r.states(f, proto)[-1][1] for f in (1, 2, 3)}
    rearmed = {f: any(st == NodeState.OPERATIONAL for t, st in r.states(f, proto) if t > 300) for f in (1, 2, 3)}
    row_record("secoc: MCU restart and host return with keys", SEED, injected=2, detected=2, wrongly_accepted=0,
               uncaught=uncaught(r), refused=sum(sum(v.values()) for v in refused.values()))
    assert all(rearmed.values()), (rearmed, final)
    assert refused == {1: {}, 2: {}, 3: {}}, refused
    assert uncaught(r) == 0


@pytest.fixture(scope="module")
def old_log_file(keys: KeyStore, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An earlier authenticated run's candump -L log, as a file (what ``cangrip replay`` reads)."""
    path = tmp_path_factory.mktemp("old") / "old.log"
    asyncio.run(run_system(scenario("secoc"), seed=SEED, security=Security(keys, OLD_EPOCH), log_path=path))
    return path


class ReplayProcess:
    """``cangrip replay OLD.log --bus remote:URL`` as its own OS process, started before the run (it plays the
    log's host command and Auth frames in a loop until stopped), through a python-can-remote server that
    serves the rig's channel."""

    def __init__(self, log: Path, channel: str) -> None:
        from proc_helpers import start

        from cangrip.dbc.remote import start_remote_server

        self.handle = start_remote_server(0, f"virtual:{channel}")
        self.proc = start("replay", str(log), "--bus", self.handle.spec, "--loop", "0", "--speed", "0.5",
                          "--ids", "TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite", "Obstacle", "Auth",
                          "--json")
        self.sent: list[can.Message] = []
        self.summary: dict[str, Any] = {}

    def on_tick(self, tick: int, run: SystemRun, bus: can.BusABC) -> None:
        return None

    async def finish(self) -> None:
        from proc_helpers import stop

        out, _err = stop(self.proc, signal.SIGINT)
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        self.summary = json.loads(lines[-1])["summary"] if lines else {}
        self.handle.stop()


def test_row_cangrip_replay_process_through_the_remote_server(
        keys: KeyStore, old_log_file: Path, clean: SystemRun, proto: dbc.Protocol, row_record: RowRecord) -> None:
    """A second OS process, the real ``cangrip replay`` CLI, plays an earlier run's log onto the live rig."""
    pytest.importorskip("can_remote")
    channel = f"rel-{uuid.uuid4().hex[:8]}"
    attack = ReplayProcess(old_log_file, channel)
    try:
        time.sleep(3.0)  # the process is playing before the rig starts (it loops until stopped)
        r = run(scenario("secoc"), seed=SEED, security=Security(keys, EPOCH), attacker=attack, channel=channel)
    finally:
        if attack.proc.poll() is None:
            attack.proc.kill()
            attack.proc.wait()
    v = judge(r, clean, proto)
    secoc_rejects = sum(n for k, n in v["rejected"].items() if k.startswith("secoc_"))
    sent = int(attack.summary.get("sent", 0))
    row_record("secoc: cangrip replay process via the remote server", SEED, injected=sent, detected=secoc_rejects,
               wrongly_accepted=v["accepted"], uncaught=uncaught(r), fingers_moved=len(v["moved"]),
               decisions_caused=v["decisions"], **v["rejected"])
    assert sent > 500, attack.summary
    # the old frames reached the MCUs during the run, and were refused (how many overlap the run depends on how
    # fast the rig runs on this machine beside the replaying process: a few dozen at least)
    assert secoc_rejects > 20, v
    assert v["accepted"] == 0 and v["moved"] == [] and v["decisions"] == 0 and v["host_same"], v
    assert v["latched_e2e"] == [] and not any(k.startswith("e2e_") for k in v["rejected"]), v
