"""Bus-load cost of authenticated commands on classic CAN (the companion Auth_Fn frame), predicted and measured.

    .venv/bin/python benchmarks/bench_secoc.py [--fingers 3,8] [--sim-s 2]

Predicted: ``cangrip busload``'s worst-case table (hil_sim.busload, stuffed frame lengths) of the DBC's cyclic
frames, plus one 8-byte Auth_Fn frame per cyclic host command frame (TipTarget and ForceSetpoint of each
finger, 50 Hz each); event frames (NodeCommand, ConfigWrite and their Auth frames) are left out, as busload
leaves them out. Measured: a whole-system lockstep run (hil_sim.reliability.run_system) of the default motion
for ``--sim-s`` simulated s, with and without keys, every frame on the bus costed with the same worst-case
length (busload.frame_bits), over the simulated time after the arming (the first 0.2 s). The per-frame CPU
cost of signing and verifying is bench_codec's second table.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path

from cangrip import dbc
from cangrip.dbc.secoc import KeyStore, Security
from cangrip.hil_sim.busload import bus_load, frame_bits
from cangrip.hil_sim.reliability import SystemRun, run_system
from cangrip.hil_sim.scenario import Scenario
from cangrip.hil_sim.yamlschema import load_text

SKIP_S = 0.2  # the arming (ConfigWrite bursts) is left out of the measured rate


def scenario(fingers: int, sim_s: float) -> Scenario:
    text = (f"name: secoc-load\nduration_s: {sim_s}\nfingers: {{count: {fingers}}}\n"
            f"trajectory: {{kind: line, delta: [0.005, 0.0, 0.0], start_s: 0.2, end_s: {sim_s - 0.1:.3f}}}\n")
    return load_text(Scenario, text, "<bench_secoc>")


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


if __name__ == "__main__":
    main()
