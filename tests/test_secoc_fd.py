"""Authenticated commands on the CAN FD profile (gripper_fd.dbc): the host's Outbox seals each command frame's
own Freshness and 64-bit MAC before its E2E CRC, the MCU opens it before E2E. Checked against independent
truths: the AES-CMAC recomputed here with ``cryptography`` over the bytes docs/security.md names, the E2E CRC,
the frame's values as the codec encoded them, and what the MCU did with a frame nobody signed."""

from __future__ import annotations

import random

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from cangrip.dbc import Fault, NodeCommand
from cangrip.dbc.codec import load_profile
from cangrip.dbc.e2e import crc_ok, protect
from cangrip.dbc.secoc import SENDER_CONSOLE, KeyStore, Security, fv_base
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode
from cangrip.host.outbox import Outbox

FD = load_profile("fd")
EPOCH = 1_800_000_000
FINGER = 2


@pytest.fixture
def keys(tmp_path) -> KeyStore:
    return KeyStore.load(KeyStore.generate(tmp_path / "keys.json", 3))


def _host_frames(keys: KeyStore, ticks: int = 5, slot: int = 0) -> tuple[list[can.Message], Security]:
    sec = Security(keys, EPOCH).for_sender(slot)
    ob = Outbox(FD, [1, 2, 3], sec)
    frames: list[can.Message] = []
    for tick in range(ticks):
        b = ob.batch(tick, tick * 0.02)
        b.command(FINGER, NodeCommand.START)
        b.put("TipTarget", FINGER, {"X": 0.01 * tick, "Y": 0.05, "Phi": None})
        b.put("ForceSetpoint", FINGER, {"Fx": 0.5, "Fy": -1.0})
        b.put("HostTick", None, {"Tick": tick})
        frames += b.frames
    return frames, sec


def _fd(frame_id: int, data: bytes | bytearray) -> can.Message:
    """An FD frame with bit-rate switching on an 11-bit id, as an attacker on the bus sends it."""
    return can.Message(arbitration_id=frame_id, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False)


def _cmac_field(keys: KeyStore, msg: can.Message, fv: int) -> int:
    """The leftmost 64 bits of AES-CMAC(key of FINGER, id (2 BE) || data[1:fv_byte] || fv (8 BE)), computed here."""
    info = FD.by_id(msg.arbitration_id)
    assert info is not None and info.freshness is not None
    fv_byte = info.freshness[0] // 8
    c = CMAC(algorithms.AES(keys.key(f"finger{FINGER}")))
    c.update(msg.arbitration_id.to_bytes(2, "big") + bytes(msg.data[1:fv_byte]) + fv.to_bytes(8, "big"))
    return int.from_bytes(c.finalize()[:8], "big")


def test_outbox_seals_every_command_frame_in_frame_and_leaves_the_plant_frames(keys: KeyStore) -> None:
    frames, _sec = _host_frames(keys)
    base = fv_base(EPOCH, 0)
    n = 0
    for msg in frames:
        info = FD.by_id(msg.arbitration_id)
        assert info is not None and msg.is_fd
        assert info.base != "Auth"  # no companion frame on FD
        assert info.freshness is not None and info.mac is not None and info.e2e_data_ids is not None
        fv_byte, mac_byte = info.freshness[0] // 8, info.mac[0] // 8
        assert crc_ok(msg.data, info.e2e_data_ids)  # the CRC was written after sealing, over the MAC
        fresh = int.from_bytes(msg.data[fv_byte:fv_byte + 4], "little")
        mac = int.from_bytes(msg.data[mac_byte:mac_byte + 8], "little")
        if info.finger is None:  # HostTick: to the plant, not authenticated (docs/security.md): fields left 0
            assert (fresh, mac) == (0, 0), info.name
            continue
        n += 1
        assert fresh == (base + n) & 0xFFFF_FFFF  # the host's per-node counter, one per frame
        assert mac == _cmac_field(keys, msg, base + n), info.name
        assert FD.decode(msg).values  # type: ignore[union-attr]  # the codec still takes it
    assert n == 10  # NodeCommand + Command per tick


def _mcu(keys: KeyStore, sec: Security, name: str) -> tuple[McuNode, can.BusABC]:
    bus = make_bus(f"virtual:secoc-fd-{name}")
    return McuNode(bus, FINGER, proto=FD, security=Security(keys.only([f"finger{FINGER}"]), EPOCH, nvm=sec.nvm)), bus


@pytest.mark.parametrize("slot", [0, SENDER_CONSOLE])
def test_mcu_verifies_the_senders_frames_and_refuses_replays_and_forgeries(keys: KeyStore, slot: int,
                                                                            request: pytest.FixtureRequest) -> None:
    frames, _sec = _host_frames(keys, slot=slot)
    node, bus = _mcu(keys, Security(keys, EPOCH), f"{request.node.name}")
    try:
        mine = [m for m in frames if (m.arbitration_id >> 5) == FINGER]
        for m in mine:
            node._handle(m)
        s = node.program.summary
        assert s.accepted["Auth"] == len(mine) == 10 and s.rejected == {}
        assert s.accepted["TipTarget"] == s.accepted["ForceSetpoint"] == s.accepted["NodeCommand"] == 5
        # a replay of each: stale; re-protected with its E2E counter moved ahead (the MAC covers the counter):
        # a bad MAC; nothing reaches E2E
        for m in mine:
            node._handle(m)
        assert s.rejected == {"secoc_stale_freshness": 10}
        for i, m in enumerate(mine):
            data = bytearray(m.data)
            info = FD.by_id(m.arbitration_id)
            assert info is not None and info.e2e_data_ids is not None
            protect(data, (data[1] + 1 + i) & 0xFF, info.e2e_data_ids)
            node._handle(_fd(m.arbitration_id, data))
        assert s.rejected == {"secoc_stale_freshness": 10, "secoc_bad_mac": 10}
        # forgeries with a valid CRC: the next freshness, a random MAC
        rng = random.Random(19)
        cmd = mine[-1]
        info = FD.by_id(cmd.arbitration_id)
        assert info is not None and info.freshness is not None and info.e2e_data_ids is not None
        fv_byte = info.freshness[0] // 8
        for k in range(20):
            data = bytearray(cmd.data)
            data[fv_byte:fv_byte + 4] = ((fv_base(EPOCH, slot) + 11 + k) & 0xFFFF_FFFF).to_bytes(4, "little")
            data[fv_byte + 4:fv_byte + 12] = rng.getrandbits(64).to_bytes(8, "little")
            protect(data, (data[1] + 20 + k) & 0xFF, info.e2e_data_ids)
            node._handle(_fd(cmd.arbitration_id, data))
        assert s.rejected == {"secoc_stale_freshness": 10, "secoc_bad_mac": 30}
        # a frame of the wrong length and one with an unknown sender slot
        node._handle(_fd(cmd.arbitration_id, bytes(cmd.data[:16])))
        data = bytearray(cmd.data)
        data[fv_byte + 3] |= 0x70  # slot 7
        node._handle(_fd(cmd.arbitration_id, data))
        assert s.rejected["secoc_wrong_length"] == 1 and s.rejected["secoc_unknown_sender"] == 1
        assert not any(k.startswith("e2e") for k in s.rejected)
        assert not node.program.faults & Fault.E2E_ERRORS
        assert s.accepted["Auth"] == 10 and s.accepted["NodeCommand"] == 5  # nothing more obeyed
        # the host's next frame still goes through: no counter reference was moved by the attacker's frames
        more, _ = _host_frames(keys, ticks=6, slot=slot)
        for m in more[-3:]:
            if (m.arbitration_id >> 5) == FINGER:
                node._handle(m)
        assert s.accepted["Auth"] == 12 and len(s.rejected) == 4
    finally:
        bus.shutdown()


@pytest.mark.parametrize("base", ["NodeCommand", "Command"])
@pytest.mark.parametrize("secured", [False, True])
def test_a_bad_crc_frame_latches_e2e_errors_only_without_keys(keys: KeyStore, secured: bool, base: str,
                                                            request: pytest.FixtureRequest) -> None:
    """On FD too the MAC comes before E2E: a frame with a wrong CRC (anyone can send one) latches E2E_ERRORS
    without keys, and is a bad MAC with keys; the bundle of TipTarget and ForceSetpoint (Command) as the
    NodeCommand."""
    bus = make_bus(f"virtual:secoc-fd-crc-{request.node.name}")
    try:
        sec = Security(keys.only([f"finger{FINGER}"]), EPOCH) if secured else None
        node = McuNode(bus, FINGER, proto=FD, security=sec)
        info = FD.messages[f"{base}_F{FINGER}"]
        node._handle(can.Message(arbitration_id=info.frame_id, data=bytes([0, 1, 2]) + bytes(info.length - 3),
                                 is_fd=True, bitrate_switch=True, is_extended_id=False))
        s = node.program.summary
        if secured:
            assert s.rejected == {"secoc_bad_mac": 1} and not node.program.faults & Fault.E2E_ERRORS
        else:
            assert s.rejected == {"e2e_crc": 1} and node.program.faults & Fault.E2E_ERRORS
    finally:
        bus.shutdown()


def test_a_frame_for_another_finger_re_protected_with_its_ids_is_refused(keys: KeyStore) -> None:
    """Finger 2's sealed frames copied onto finger 3's ids and E2E re-protected with finger 3's data IDs (public
    in the DBC): finger 3 refuses every one (its own key, its own id in the MAC) and latches nothing."""
    frames, _sec = _host_frames(keys)
    bus = make_bus("virtual:secoc-fd-cross")
    try:
        node = McuNode(bus, 3, proto=FD, security=Security(keys.only(["finger3"]), EPOCH))
        n = 0
        for m in frames:
            if (m.arbitration_id >> 5) != FINGER:
                continue
            src = FD.by_id(m.arbitration_id)
            assert src is not None
            dst = FD.info(src.base, 3)
            assert dst.e2e_data_ids is not None
            data = bytearray(m.data)
            protect(data, data[1], dst.e2e_data_ids)
            node._handle(_fd(dst.frame_id, data))
            n += 1
        s = node.program.summary
        assert n == 10 and s.rejected == {"secoc_bad_mac": 10}
        assert "Auth" not in s.accepted and not node.program.faults & Fault.E2E_ERRORS
    finally:
        bus.shutdown()
