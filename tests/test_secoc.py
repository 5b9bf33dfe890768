"""dbc/secoc.py against independent truths: the RFC 4493 AES-CMAC vectors, the SecOC freshness rule checked by
brute force over every (newest, received) pair of a small width, and the verifier's decisions."""

from __future__ import annotations

import json
import stat

import pytest

from cangrip import dbc
from cangrip.dbc import secoc
from cangrip.dbc.secoc import (
    CLASSIC,
    AuthReason,
    KeyStore,
    Security,
    Signer,
    Verifier,
    aes_cmac,
    authenticator,
    fv_base,
    mac_input,
    pack_auth,
    reconstruct,
    unpack_auth,
)

# RFC 4493 section 4: key, then (message, AES-CMAC) for the four example lengths
RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC4493_MSG = bytes.fromhex(
    "6bc1bee22e409f96e93d7e117393172a"
    "ae2d8a571e03ac9c9eb76fac45af8e51"
    "30c81c46a35ce411e5fbc1191a0a52ef"
    "f69f2445df4f9b17ad2b417be66c3710")
RFC4493 = [
    (0, "bb1d6929e95937287fa37d129b756746"),
    (16, "070a16b46b4d4144f79bdd9dd04a287c"),
    (40, "dfa66747de9ae63030ca32611497c827"),
    (64, "51f0bebf7e3b9d92fc49741779363cfe"),
]


@pytest.mark.parametrize(("length", "mac"), RFC4493)
def test_aes_cmac_rfc4493(length: int, mac: str) -> None:
    assert aes_cmac(RFC4493_KEY, RFC4493_MSG[:length]).hex() == mac


def test_authenticator_is_the_leftmost_bits_of_the_cmac_of_id_payload_freshness() -> None:
    # the RFC's 40-byte message read as data ID (2 bytes) || payload (30 bytes) || freshness (8 bytes)
    msg = RFC4493_MSG[:40]
    data_id, payload, fv = int.from_bytes(msg[:2], "big"), msg[2:32], int.from_bytes(msg[32:], "big")
    assert mac_input(data_id, payload, fv) == msg
    full = int("dfa66747de9ae63030ca32611497c827", 16)
    for bits in (24, 32, 40, 64, 128):
        assert authenticator(RFC4493_KEY, data_id, payload, fv, bits) == full >> (128 - bits)


def test_reconstruct_is_the_smallest_newer_value_with_those_low_bits() -> None:
    """Brute force at 4 bits: the rule picks the smallest FV > newest whose low bits are the received ones."""
    bits = 4
    for newest in range(0, 80):
        for t in range(16):
            want = next(v for v in range(newest + 1, newest + 40) if v & 15 == t)
            assert reconstruct(newest, t, bits) == want


def test_auth_frame_layout_matches_the_dbc() -> None:
    proto = dbc.load_protocol()
    m = proto.encoder("Auth", 3).encode({"Cmd": 5, "Sender": 1, "Freshness": 0xBEEF, "MAC": 0x12_3456_789A})
    assert bytes(m.data) == pack_auth(5, 1, 0xBEEF, 0x12_3456_789A)
    assert unpack_auth(m.data) == (5, 1, 0xBEEF, 0x12_3456_789A)


def _keys(tmp_path, fingers: int = 3) -> KeyStore:
    return KeyStore.load(KeyStore.generate(tmp_path / "keys.json", fingers))


def test_key_file_is_private_and_never_printed(tmp_path) -> None:
    ks = _keys(tmp_path)
    assert stat.S_IMODE((tmp_path / "keys.json").stat().st_mode) == 0o600
    raw = json.loads((tmp_path / "keys.json").read_text())
    assert len(ks.keys) == 3 and all(len(k) == 16 for k in ks.keys.values())
    assert all(v not in repr(ks) for v in raw.values())
    assert all(v not in repr(Security(ks, 1)) for v in raw.values())


@pytest.mark.parametrize(("text", "needle"), [
    ("[]", "JSON object"), ('{"finger1": "zz"}', "finger1: not hex"),
    ('{"finger1": "00"}', "finger1: 1 bytes"), ("{", "not JSON"), ('{"finger1": 3}', "finger1: a key")])
def test_bad_key_file_one_line_error(tmp_path, text: str, needle: str) -> None:
    p = tmp_path / "k.json"
    p.write_text(text)
    with pytest.raises(secoc.KeyFileError, match=needle) as exc:
        KeyStore.load(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def _pair(tmp_path, epoch: int = 7) -> tuple[Signer, Verifier, dbc.Protocol]:
    proto = dbc.load_protocol()
    ks = _keys(tmp_path)
    protected = {proto.info(b, 2).frame_id: (proto.info(b, 2).frame_id & 31, b)
                 for b in ("TipTarget", "NodeCommand")}
    return Signer(Security(ks, epoch)), Verifier(ks.key("finger2"), epoch, protected, CLASSIC, 2), proto


def test_verifier_accepts_the_senders_frames_in_order_and_rejects_repeats(tmp_path) -> None:
    signer, ver, proto = _pair(tmp_path)
    fid = proto.info("TipTarget", 2).frame_id
    frames = []
    for i in range(300):
        payload = bytes([i & 255, i & 255, 1, 2, 3, 4, 5, 6])
        frames.append((payload, signer.auth_payload(2, fid & 31, fid, payload)))
    for payload, auth in frames:
        ver.hold(fid, payload)
        assert ver.verify(auth) == (fid, payload)
    assert ver.newest(0) == fv_base(7, 0) + 300
    payload, auth = frames[-1]  # the newest again
    ver.hold(fid, payload)
    assert ver.verify(auth) == AuthReason.STALE_FRESHNESS
    payload, auth = frames[10]  # an old one
    ver.hold(fid, payload)
    assert ver.verify(auth) == AuthReason.STALE_FRESHNESS


def test_truncated_freshness_wraps_and_loss_is_tolerated(tmp_path) -> None:
    signer, ver, proto = _pair(tmp_path)
    fid = proto.info("NodeCommand", 2).frame_id
    payload = bytes([0, 0, 1])
    for n in range(70_000):  # lose every frame but one in 5000: the low 16 bits wrap in between
        auth = signer.auth_payload(2, fid & 31, fid, payload)
        if n % 5000 == 4999:
            ver.hold(fid, payload)
            assert ver.verify(auth) == (fid, payload)
    assert ver.newest(0) == signer.freshness(2)


def test_forgery_other_key_other_finger_other_epoch(tmp_path) -> None:
    signer, ver, proto = _pair(tmp_path)
    fid = proto.info("TipTarget", 2).frame_id
    payload = bytes(8)
    good = signer.auth_payload(2, fid & 31, fid, payload)
    other_finger = Signer(signer.security).auth_payload(1, fid & 31, fid, payload)  # finger 1's key
    other_epoch = Signer(Security(signer.security.keys, 8)).auth_payload(2, fid & 31, fid, payload)
    tampered = bytearray(good)
    tampered[7] ^= 0x01
    ver.hold(fid, bytes([1, *payload[1:]]))  # the payload changed after signing
    assert ver.verify(good) == AuthReason.BAD_MAC
    for auth in (other_finger, other_epoch, bytes(tampered)):
        ver.hold(fid, payload)
        assert ver.verify(auth) == AuthReason.BAD_MAC
    assert ver.newest(0) == fv_base(7, 0)  # nothing accepted, nothing moved
    assert ver.verify(good) == (fid, payload)  # the genuine pair, still held, goes through


def test_console_slot_has_its_own_counter(tmp_path) -> None:
    signer, ver, proto = _pair(tmp_path)
    console = Signer(signer.security.for_sender(secoc.SENDER_CONSOLE))
    fid = proto.info("NodeCommand", 2).frame_id
    for s in (signer, signer, console, signer, console):
        p = bytes([0, 0, 2])
        ver.hold(fid, p)
        assert ver.verify(s.auth_payload(2, fid & 31, fid, p)) == (fid, p)


def test_auth_without_command_and_unknown_cmd(tmp_path) -> None:
    signer, ver, proto = _pair(tmp_path)
    fid = proto.info("NodeCommand", 2).frame_id
    assert ver.verify(signer.auth_payload(2, fid & 31, fid, b"abc")) == AuthReason.NO_COMMAND
    assert ver.verify(pack_auth(9, 0, 1, 1)) == AuthReason.UNKNOWN_CMD
    assert ver.verify(pack_auth(fid & 31, 5, 1, 1)) == AuthReason.UNKNOWN_SENDER
    assert ver.verify(b"\x01") == AuthReason.WRONG_LENGTH


def _mcu(tmp_path, secured: bool):
    from cangrip.dbc.transport import make_bus
    from cangrip.firmware_py.node import McuNode

    ks = _keys(tmp_path)
    bus = make_bus(f"virtual:secoc-mcu-{tmp_path.name}-{secured}")
    sec = Security(ks, 5)
    node = McuNode(bus, 1, security=Security(ks.only(["finger1"]), 5, nvm=sec.nvm) if secured else None)
    return node, Signer(sec), bus


@pytest.mark.parametrize("secured", [False, True])
def test_attacker_frame_latches_e2e_errors_only_without_authentication(tmp_path, secured: bool) -> None:
    """Order of checks: with keys, a command frame with a wrong CRC (anyone can send one) never reaches the E2E
    check, so it cannot latch E2E_ERRORS; without keys it does (the E2E check is all there is)."""
    import can

    from cangrip.dbc import Fault

    node, _signer, bus = _mcu(tmp_path, secured)
    try:
        proto = node.proto
        fid = proto.info("NodeCommand", 1).frame_id
        bad = can.Message(arbitration_id=fid, data=bytes([0x00, 0x01, 0x02]), is_extended_id=False)
        node._handle(bad)
        node._handle(can.Message(arbitration_id=proto.info("Auth", 1).frame_id, data=pack_auth(fid & 31, 0, 1, 7),
                                 is_extended_id=False))
        latched = bool(node.program.faults & Fault.E2E_ERRORS)
        assert latched is (not secured)
        if secured:
            assert node.program.summary.rejected == {"secoc_bad_mac": 1}
    finally:
        bus.shutdown()


def test_host_frames_verify_with_attacker_frames_interleaved(tmp_path) -> None:
    """Up to HOLD - 1 frames of an attacker between a host command and its Auth frame cost the host nothing."""
    import can

    node, signer, bus = _mcu(tmp_path, True)
    try:
        proto = node.proto
        enc = proto.encoder("NodeCommand", 1)
        fid, auth_id = proto.info("NodeCommand", 1).frame_id, proto.info("Auth", 1).frame_id
        for i in range(5):
            cmd = enc.encode({"Command": 5})
            node._handle(cmd)
            for _ in range(secoc.HOLD - 1):
                node._handle(can.Message(arbitration_id=fid, data=bytes([i, i, 1]), is_extended_id=False))
            node._handle(can.Message(arbitration_id=auth_id, data=signer.auth_payload(1, fid & 31, fid, cmd.data),
                                     is_extended_id=False))
        assert node.program.summary.accepted["NodeCommand"] == 5
        assert node.program.summary.accepted["Auth"] == 5
    finally:
        bus.shutdown()


def test_restarted_verifier_keeps_its_freshness(tmp_path) -> None:
    """The newest freshness is non-volatile: a verifier restarted on the same state refuses a replay of a frame
    its earlier life accepted; one that forgot it (a fresh state) would obey it."""
    proto = dbc.load_protocol()
    ks = _keys(tmp_path)
    sec = Security(ks, 3)
    signer = Signer(sec)
    fid = proto.info("NodeCommand", 1).frame_id
    protected = {fid: (fid & 31, "NodeCommand")}
    before = Verifier(ks.key("finger1"), 3, protected, CLASSIC, 1, sec.nvm)
    old = (bytes([0, 0, 1]), signer.auth_payload(1, fid & 31, fid, bytes([0, 0, 1])))
    for p, a in (old, (bytes([0, 1, 2]), signer.auth_payload(1, fid & 31, fid, bytes([0, 1, 2])))):
        before.hold(fid, p)
        assert before.verify(a) == (fid, p)
    restarted = Verifier(ks.key("finger1"), 3, protected, CLASSIC, 1, sec.nvm)
    restarted.hold(fid, old[0])
    assert restarted.verify(old[1]) == AuthReason.STALE_FRESHNESS
    forgetful = Verifier(ks.key("finger1"), 3, protected, CLASSIC, 1)
    forgetful.hold(fid, old[0])
    assert forgetful.verify(old[1]) == (fid, old[0])


def test_fd_hook_seals_and_opens_a_frame_with_reserved_fields(tmp_path) -> None:
    """The FD profile's hook: a 48-byte command frame with Freshness (32 bits) and MAC (64 bits) reserved after
    its data; sealed, then E2E-protected over everything; opened before the E2E check; any change refused."""
    from cangrip.dbc.e2e import crc_ok, protect

    key = bytes(range(16))
    ids = list(range(16))
    fv_byte = 30
    frame = bytearray(48)
    frame[2:fv_byte] = bytes(range(100, 100 + fv_byte - 2))
    frame[1] = 7
    fv = fv_base(9, 0) + 70_000
    secoc.seal_fd(frame, key=key, data_id=0x25, freshness=fv, fv_byte=fv_byte)
    protect(frame, 7, ids)
    assert crc_ok(frame, ids)
    assert int.from_bytes(frame[fv_byte:fv_byte + 4], "little") == fv & 0xFFFF_FFFF
    assert secoc.open_fd(frame, key=key, data_id=0x25, newest=fv - 5, fv_byte=fv_byte) == fv
    assert secoc.open_fd(frame, key=key, data_id=0x45, newest=fv - 5, fv_byte=fv_byte) is None  # other id
    assert secoc.open_fd(frame, key=key, data_id=0x25, newest=fv, fv_byte=fv_byte) is None  # a repeat
    for i in (1, 2, fv_byte - 1, fv_byte, fv_byte + 4, fv_byte + 11):
        bad = bytearray(frame)
        bad[i] ^= 0x01
        assert secoc.open_fd(bad, key=key, data_id=0x25, newest=fv - 5, fv_byte=fv_byte) is None, i
    with pytest.raises(ValueError, match="do not fit"):
        secoc.seal_fd(bytearray(16), key=key, data_id=1, freshness=1, fv_byte=8)


def test_key_file_command(tmp_path, capsys) -> None:
    p = tmp_path / "k.json"
    assert secoc.main([str(p), "--fingers", "2"]) == 0
    assert sorted(KeyStore.load(p).keys) == ["finger1", "finger2"]
    assert secoc.main([str(p)]) == 2  # never overwrites
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "File exists" in err[0]
