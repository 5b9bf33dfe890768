"""Cost of authenticated commands: bus load on classic CAN (the companion Auth_Fn frame) and on CAN FD (the MAC
inside the frames), predicted and measured; and on FD the per-frame CPU cost of sealing and opening.

    .venv/bin/python benchmarks/bench_secoc.py [--fingers 3,8] [--sim-s 2] [--fd-fingers 3,8] [--frames 2000]

Predicted: ``cangrip busload``'s worst-case table (hil_sim.busload, stuffed frame lengths) of the DBC's cyclic
frames, plus one 8-byte Auth_Fn frame per cyclic host command frame (TipTarget and ForceSetpoint of each
finger, 50 Hz each); event frames (NodeCommand, ConfigWrite and their Auth frames) are left out, as busload
leaves them out. Measured: a whole-system lockstep run (hil_sim.reliability.run_system) of the default motion
for ``--sim-s`` simulated s, with and without keys, every frame on the bus costed with the same worst-case
length (busload.frame_bits), over the simulated time after the arming (the first 0.2 s). The per-frame CPU
cost of signing and verifying is bench_codec's second table.

FD (gripper_fd.dbc, 500 Hz, 1/5 Mbit/s): the same lockstep run on the FD profile with and without keys, every
frame costed with its worst-case FD wire time (busload.message_s, as bench_fd_busload); the MAC fills the
command frames' reserved Freshness and MAC fields, so the frames and their lengths are the same and so is the
load. Per frame (best of 5 x --frames, µs): the FD encoder of the frame and an FD receiver's check, beside the
host's seal (next freshness, AES-CMAC truncated to 64 bits into the frame, E2E CRC written again) and the MCU's
open (freshness rebuilt from the slot's newest, AES-CMAC, compare), all frames in order and all verified.
"""

from __future__ import annotations

import argparse
import asyncio
import secrets
import tempfile
import timeit
from collections.abc import Iterator
from pathlib import Path

from cangrip import dbc
from cangrip.dbc.codec import load_profile
from cangrip.dbc.e2e import protect
from cangrip.dbc.secoc import FD, KeyStore, Security, Signer, Verifier
from cangrip.hil_sim.busload import bus_load, frame_bits, message_s
from cangrip.hil_sim.reliability import SystemRun, run_system
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import load_text

SKIP_S = 0.2  # the arming (ConfigWrite bursts) is left out of the measured rate


FD_BUS = "bus: {protocol: fd, bitrate: 1000000, data_bitrate: 5000000}\ncontrol_rate_hz: 500\n"


def scenario(fingers: int, sim_s: float, extra: str = "") -> Scenario:
    text = (f"name: secoc-load\nduration_s: {sim_s}\nfingers: {{count: {fingers}}}\n"
            f"trajectory: {{kind: line, delta: [0.005, 0.0, 0.0], start_s: 0.2, end_s: {sim_s - 0.1:.3f}}}\n"
            + extra)
    return load_text(Scenario, text, "<bench_secoc>")


def measured_fd(run: SystemRun, sc: Scenario) -> float:
    """Worst-case FD bus time per simulated s after SKIP_S (a fraction of the bus)."""
    t0 = round(SKIP_S * run.rate_hz)
    span_s = (run.frames[-1][0] - t0) / run.rate_hz
    return sum(message_s(m, sc.bus.bitrate, sc.bus.data_bitrate) for t, m in run.frames if t >= t0) / span_s


def fd_load_table(keys: KeyStore, counts: list[int], sim_s: float) -> None:
    fd = load_profile("fd")
    print(f"\nCAN FD at 1/5 Mbit/s, 500 Hz, worst-case FD frame times; measured over {sim_s - SKIP_S:g} s simulated")
    header = (f"{'fingers':>7} {'busload %':>10} {'measured %':>11} {'with keys %':>12} {'frames':>8} "
              f"{'frames, keys':>13} {'verified':>9} {'refused':>8}")
    print(header)
    print("-" * len(header))
    for n in counts:
        sc = scenario(n, sim_s, FD_BUS)
        plain = asyncio.run(run_system(sc, seed=1, proto=fd))
        secured = asyncio.run(run_system(sc, seed=1, proto=fd, security=Security(keys, 1)))
        verified = sum(secured.summaries[f"finger{f}"].accepted["Auth"] for f in range(1, n + 1))
        refused = sum(v for f in range(1, n + 1) for k, v in secured.summaries[f"finger{f}"].rejected.items()
                      if k.startswith("secoc_"))
        print(f"{n:>7} {100 * bus_load(fd, n, 500).load:>10.1f} {100 * measured_fd(plain, sc):>11.2f} "
              f"{100 * measured_fd(secured, sc):>12.2f} {len(plain.frames):>8} {len(secured.frames):>13} "
              f"{verified:>9} {refused:>8}")
    print("busload % = cangrip busload --protocol fd --fingers N --rate 500; measured / with keys = every frame of "
          "the run's bus;\nverified / refused = command frames the MCUs verified / refused (secoc_*) in the run "
          "with keys")


def _best_us(fn: object, n: int) -> float:
    return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6  # type: ignore[arg-type]


FD_CASES: list[tuple[str, dict[str, float | None]]] = [
    ("Command", {"X": 0.05, "Y": 0.1, "Phi": None, "Fx": 0.5, "Fy": -0.25}),
    ("NodeCommand", {"Command": 1}),
]


def fd_cpu_table(n: int) -> None:
    """Per frame on FD: encode, receive, seal (host), open (MCU)."""
    fd = load_profile("fd")
    keys = KeyStore({"finger1": secrets.token_bytes(16)}, "<bench>")
    print(f"\nCAN FD authenticated commands, per frame, best of 5 x {n} (µs); MAC {FD.mac_bits} bits and "
          f"freshness {FD.fv_bits} bits in the frame")
    header = (f"{'frame':<12} {'bytes':>5} {'encode':>8} {'receive':>8} {'seal':>8} {'open':>8} "
              f"{'seal+open / encode+receive':>27}")
    print(header)
    print("-" * len(header))
    for base, vals in FD_CASES:
        info = fd.info(base, 1)
        assert info.freshness is not None and info.e2e_data_ids is not None
        fv_byte, ids, fid = info.freshness[0] // 8, info.e2e_data_ids, info.frame_id
        enc = fd.encoder(base, 1)
        enc_us = _best_us(lambda enc=enc, vals=vals: enc.encode(vals), n)
        frames = [enc.encode(vals) for _ in range(n * 6)]
        receiver = fd.receiver(max_age_s={base: None})
        it = iter(frames)
        recv_us = timeit.timeit(lambda r=receiver, i=it: r.receive(next(i)), number=n) / n * 1e6
        signer = Signer(Security(keys, 1), FD)
        sealed: list[bytearray] = []
        for f in frames:
            data = bytearray(f.data)
            signer.seal(1, fid, data, fv_byte)
            protect(data, data[1], ids)
            sealed.append(data)
        fresh = Signer(Security(keys, 1), FD)
        body = bytearray(frames[0].data)

        def seal_one(s: Signer = fresh, d: bytearray = body, fid: int = fid, at: int = fv_byte,
                     ids: tuple[int, ...] = ids) -> None:
            s.seal(1, fid, d, at)
            protect(d, d[1], ids)

        seal_us = _best_us(seal_one, n)
        ver = Verifier(keys.key("finger1"), 1, {fid: (fid & 0x1F, base)}, FD, 1)
        datas: Iterator[bytearray] = iter(sealed)
        length = info.length

        def open_one(v: Verifier = ver, p: Iterator[bytearray] = datas, fid: int = fid, at: int = fv_byte,
                     length: int = length) -> None:
            v.open(fid, next(p), length, at)

        open_us = _best_us(open_one, n)
        assert ver.stats.verified[base] == 5 * n and not ver.stats.rejected, ver.stats
        ratio = (seal_us + open_us) / (enc_us + recv_us)
        print(f"{base:<12} {info.length:>5} {enc_us:>8.2f} {recv_us:>8.2f} {seal_us:>8.2f} {open_us:>8.2f} "
              f"{ratio:>26.2f}x")


def measured_bps(run: SystemRun, proto: dbc.Protocol) -> tuple[float, float]:
    """(all frames, Auth frames) worst-case bits per simulated s after SKIP_S."""
    t0 = round(SKIP_S * run.rate_hz)
    frames = [m for t, m in run.frames if t >= t0]
    span_s = (run.frames[-1][0] - t0) / run.rate_hz
    auth_ids = {i.frame_id for i in proto.messages.values() if i.base == "Auth"}
    total = sum(frame_bits(len(m.data)) for m in frames)
    auth = sum(frame_bits(len(m.data)) for m in frames if m.arbitration_id in auth_ids)
    return total / span_s, auth / span_s


def predicted_auth_bps(proto: dbc.Protocol, fingers: int) -> float:
    """Worst-case bits/s of one Auth_Fn frame per cyclic host command frame."""
    bits = frame_bits(proto.info("Auth", 1).length)
    bps = 0.0
    for base in ("TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite"):
        cycle = proto.info(base, 1).cycle_time_s
        if cycle:
            bps += fingers * bits / cycle
    return bps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fingers", default="3,8", help="comma-separated finger counts (default 3,8)")
    ap.add_argument("--sim-s", type=float, default=2.0, help="simulated s per run (default 2)")
    ap.add_argument("--fd-fingers", default="3,8", help="finger counts of the FD table (default 3,8; '' = none)")
    ap.add_argument("--frames", type=int, default=2000, help="frames per timing of the FD per-frame table")
    a = ap.parse_args()
    proto = dbc.load_protocol()
    counts = [int(x) for x in a.fingers.split(",")]
    print(f"bus load at {proto.bitrate / 1e6:g} Mbit/s, 250 Hz, worst-case stuffed frames (55 + 10*n bits); "
          f"measured over {a.sim_s - SKIP_S:g} s simulated of a lockstep run")
    header = (f"{'fingers':>7} {'busload %':>10} {'+ Auth pred. %':>15} {'measured %':>11} "
              f"{'with keys %':>12} {'Auth meas. %':>13} {'Auth frames/s':>14}")
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        keys = KeyStore.load(KeyStore.generate(Path(tmp) / "keys.json", proto.max_fingers))
        for n in counts:
            sc = scenario(n, a.sim_s)
            base = bus_load(proto, n)
            pred = predicted_auth_bps(proto, n)
            plain = asyncio.run(run_system(sc, seed=1))
            secured = asyncio.run(run_system(sc, seed=1, security=Security(keys, 1)))
            p_all, _ = measured_bps(plain, proto)
            s_all, s_auth = measured_bps(secured, proto)
            auth_bits = frame_bits(proto.info("Auth", 1).length)
            print(f"{n:>7} {100 * base.load:>10.1f} {100 * (base.total_bps + pred) / base.bitrate:>15.1f} "
                  f"{100 * p_all / base.bitrate:>11.1f} {100 * s_all / base.bitrate:>12.1f} "
                  f"{100 * s_auth / base.bitrate:>13.2f} {s_auth / auth_bits:>14.0f}")
    print("busload % = cangrip busload --fingers N (cyclic frames); + Auth pred. = with one Auth_Fn per cyclic "
          "host command frame;\nmeasured / with keys = every frame of the run's bus, without / with keys; "
          "Auth meas. = the Auth_Fn frames' share")
    fd_counts = [int(x) for x in a.fd_fingers.split(",") if x]
    if fd_counts:  # the keys were read into memory; their file went with the temporary folder
        fd_load_table(keys, fd_counts, a.sim_s)
    fd_cpu_table(a.frames)


if __name__ == "__main__":
    main()
