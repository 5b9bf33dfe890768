"""Per-frame cost of the project's codec against bare cantools and a bare python-can virtual bus, one run.

    .venv/bin/python benchmarks/bench_codec.py [--frames 20000]

Rows: our encode (rounding, saturation, E2E, a checked can.Message) and decode (length, range, finiteness,
E2E CRC) beside cantools' ``encode(strict=True)`` / ``decode_message``; our stateful ``Receiver.receive``
(adds the E2E sequence and age checks); and the python-can virtual bus send + recv of the same frame.

Second table, authenticated commands (dbc/secoc.py, docs/security.md): per host command frame, the host's
sign (freshness + AES-CMAC over data ID || payload || freshness, truncated to 40 bits, the Auth_Fn frame's
bytes) and the MCU's verify (hold the command, rebuild the freshness, AES-CMAC, compare), beside our encode
and receive of the same frame; and one bare AES-CMAC (``cryptography``) of an 8-byte frame's MAC input
(2 + 8 + 8 bytes).
"""

from __future__ import annotations

import argparse
import secrets
import timeit
import uuid
from collections.abc import Callable, Iterator

import can

from cangrip import dbc
from cangrip.dbc.secoc import CLASSIC, KeyStore, Security, Signer, Verifier, aes_cmac, mac_input

CASES: list[tuple[str, dict[str, float | None]]] = [
    ("ActuatorTorque", {"T1": 0.1, "T2": -0.2, "T3": 0.3}),
    ("Encoders", {"Q1": 0.5, "Q2": -1.0, "Q3": 1.5, "Transducer1": 0, "Transducer2": 1, "Transducer3": 0}),
    ("Status", {"State": 2, "IkStatus": 0, "Faults": 5, "Limits": 1, "MovedPattern": 3, "BlockedMask": 0,
                "TargetSeq": 9, "Distance": 0.001}),
]


def _best_us(fn: Callable[[], object], n: int) -> float:
    return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    n = ap.parse_args().frames
    proto = dbc.load_protocol()
    db = proto.db
    chan = f"bench-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=chan), can.Bus(interface="virtual", channel=chan)
    print(f"per frame, best of 5 x {n} (µs)")
    header = (f"{'message':<15} {'ours enc':>9} {'ours dec':>9} {'receive':>8} {'cantools enc':>13} "
              f"{'cantools dec':>13} {'ratio':>6} {'virtual tx+rx':>14}")
    print(header)
    print("-" * len(header))
    try:
        for base, vals in CASES:
            enc = proto.encoder(base, 1)
            cmsg = db.get_message_by_name(proto.name(base, 1))
            cvals = dict(vals, **({"CRC": 0, "Counter": 0} if proto.info(base, 1).e2e else {}))
            frames = [enc.encode(vals) for _ in range(n * 6)]
            data = bytes(frames[0].data)
            receiver = proto.receiver(max_age_s={base: None})
            it = iter(frames)
            ours_e = _best_us(lambda enc=enc, vals=vals: enc.encode(vals), n)
            ours_d = _best_us(lambda f=frames[0]: proto.decode(f), n)
            recv = timeit.timeit(lambda r=receiver, i=it: r.receive(next(i)), number=n) / n * 1e6
            ct_e = _best_us(lambda cmsg=cmsg, cvals=cvals: cmsg.encode(cvals, strict=True), n)
            ct_d = _best_us(lambda cmsg=cmsg, data=data: db.decode_message(cmsg.frame_id, data), n)

            def bus_round(f: can.Message = frames[0]) -> None:
                tx.send(f)
                rx.recv(0)

            vbus = _best_us(bus_round, n)
            ratio = (ours_e + ours_d) / (ct_e + ct_d)
            print(f"{base:<15} {ours_e:>9.2f} {ours_d:>9.2f} {recv:>8.2f} {ct_e:>13.2f} {ct_d:>13.2f} "
                  f"{ratio:>5.2f}x {vbus:>14.2f}")
    finally:
        tx.shutdown()
        rx.shutdown()
    print("ratio = (ours encode + decode) / (cantools encode + decode); the goal is <= 2x")
    auth_table(proto, n)


AUTH_CASES: list[tuple[str, dict[str, float | None]]] = [
    ("TipTarget", {"X": 0.05, "Y": 0.1, "Phi": None}),
    ("ForceSetpoint", {"Fx": 0.5, "Fy": -0.25}),
    ("NodeCommand", {"Command": 1}),
]


def auth_table(proto: dbc.Protocol, n: int) -> None:
    """The cost per frame of authenticating a host command (sign on the host, verify on the MCU)."""
    keys = KeyStore({"finger1": secrets.token_bytes(16)}, "<bench>")
    key = keys.key("finger1")
    print(f"\nauthenticated commands, per frame, best of 5 x {n} (µs); MAC {CLASSIC.mac_bits} bits, "
          f"freshness {CLASSIC.fv_bits} bits on the wire")
    header = (f"{'message':<15} {'encode':>8} {'receive':>8} {'sign':>8} {'verify':>8} "
              f"{'sign+verify / encode+receive':>29}")
    print(header)
    print("-" * len(header))
    for base, vals in AUTH_CASES:
        info = proto.info(base, 1)
        enc = proto.encoder(base, 1)
        frames = [enc.encode(vals) for _ in range(n * 6)]
        receiver = proto.receiver(max_age_s={base: None})
        it = iter(frames)
        enc_us = _best_us(lambda enc=enc, vals=vals: enc.encode(vals), n)
        recv_us = timeit.timeit(lambda r=receiver, i=it: r.receive(next(i)), number=n) / n * 1e6
        signer = Signer(Security(keys, 1))
        fid, cmd = info.frame_id, info.frame_id & 0x1F
        # n * 6 signed frames in order, verified in order by one MCU-side verifier (each held, then its Auth)
        signed = [(bytes(f.data), signer.auth_payload(1, cmd, fid, f.data)) for f in frames]
        fresh = Signer(Security(keys, 1))
        sign_us = _best_us(lambda s=fresh, d=bytes(frames[0].data), c=cmd, i=fid: s.auth_payload(1, c, i, d), n)
        ver = Verifier(key, 1, {fid: (cmd, base)}, CLASSIC, 1)
        pairs = iter(signed)

        def verify_one(v: Verifier = ver, p: Iterator[tuple[bytes, bytes]] = pairs, fid: int = fid) -> None:
            data, auth = next(p)
            v.hold(fid, data)
            v.verify(auth)

        # best of 5 x n, the frames in order (each run goes on with the next ones: all must verify)
        ver_us = min(timeit.repeat(verify_one, number=n, repeat=5)) / n * 1e6
        assert ver.stats.verified[base] == 5 * n and not ver.stats.rejected, ver.stats
        ratio = (sign_us + ver_us) / (enc_us + recv_us)
        print(f"{base:<15} {enc_us:>8.2f} {recv_us:>8.2f} {sign_us:>8.2f} {ver_us:>8.2f} {ratio:>28.2f}x")
    msg = mac_input(0x25, bytes(8), 1 << 32)
    cmac_us = _best_us(lambda: aes_cmac(key, msg), n)
    print(f"bare AES-CMAC of the {len(msg)}-byte MAC input (cryptography): {cmac_us:.2f} µs")


if __name__ == "__main__":
    main()
