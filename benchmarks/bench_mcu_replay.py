"""The MCUs' share of a scenario run on their own: every frame each finger MCU took in the run, replayed into
a fresh node (the codec's receive, the program, the codec's encode of what it sends; no bus, no asyncio).

    .venv/bin/python benchmarks/bench_mcu_replay.py [--scenario PATH] [--repeat N] [--profile]

The scenario (default: hil_sim/scenarios/default.yaml) runs once in-process; its run.log frames, in their
order, are the input: finger f's node gets the frames its acceptance filters pass, as its bus delivered
them. The replay must send exactly the frames finger f sent in the run (ids and bytes, in order): the
benchmark checks that first and fails otherwise, so the figures are those of the run's very work. Then it
prints the least CPU time (``time.process_time``) of ``--repeat`` replays of every finger, per control
tick, and the Python function calls per tick (cProfile, C functions included: a count the machine's load
does not move). Compare two trees by running this file on each, alternating (docs/performance.md); for an
instruction count, run it under ``valgrind --tool=callgrind``.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

import can

from cangrip import dbc
from cangrip.firmware_py.node import McuNode, NodeConfig
from cangrip.hil_sim.launcher import run_inprocess
from cangrip.hil_sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCENARIO = ROOT / "hil_sim" / "scenarios" / "default.yaml"


def _passes(msg: can.Message, ids: frozenset[int]) -> bool:
    return not msg.is_extended_id and msg.arbitration_id in ids


def record(path: Path) -> tuple[list[can.Message], int, float, int]:
    """The scenario's run.log frames, its finger count, control period (s) and SYNC count."""
    sc = load_scenario(path)
    if sc.bus_faults or sc.bus.layout != "single" or sc.bus.protocol != "classic" or sc.security.keys:
        raise SystemExit(f"bench_mcu_replay: {path}: needs one classic bus, no bus faults and no security")
    frames: list[can.Message] = []
    with tempfile.TemporaryDirectory() as tmp:
        asyncio.run(run_inprocess(sc, Path(tmp), progress=False, frames=frames))
    sync = dbc.load_protocol().info("SYNC").frame_id
    return frames, sc.fingers.count, 1.0 / sc.control_rate_hz, sum(1 for m in frames if m.arbitration_id == sync)


class Replay:
    """Each finger's input frames and the frames it sent, from one run's log."""

    def __init__(self, frames: list[can.Message], fingers: int, period_s: float) -> None:
        self.proto = dbc.load_protocol()
        self.config = NodeConfig(control_period_s=period_s)
        self.fingers = fingers
        self.inputs: list[list[can.Message]] = []
        self.sent: list[list[tuple[int, bytes]]] = []
        for f in range(1, fingers + 1):
            node = self.node(f)
            accept = frozenset(flt["can_id"] for flt in node.can_filters)
            own = frozenset(m.frame_id for m in self.proto.messages.values() if m.sender == f"Finger{f}")
            self.inputs.append([m for m in frames if _passes(m, accept)])
            self.sent.append([(m.arbitration_id, bytes(m.data)) for m in frames if _passes(m, own)])

    def node(self, finger: int) -> McuNode:
        return McuNode(None, finger, proto=self.proto, config=self.config)  # type: ignore[arg-type]

    def run(self, keep: bool = False) -> list[list[tuple[int, bytes]]]:
        """Replay every finger once (the boot frame first, as the node sends it); the frames each sent."""
        out: list[list[tuple[int, bytes]]] = []
        for f, msgs in zip(range(1, self.fingers + 1), self.inputs, strict=True):
            node = self.node(f)
            put, handle, prog = node._packer.put, node._handle, node.program
            sent: list[tuple[int, bytes]] = []
            outs = prog.boot()
            for msg in [None, *msgs]:
                if msg is not None:
                    outs = handle(msg)
                t = prog.now_s
                for base, values in outs:
                    for _label, frame in put(base, values, finger=f, timestamp=t):
                        if keep:
                            sent.append((frame.arbitration_id, bytes(frame.data)))
            out.append(sent)
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario YAML (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=5, help="timed replays (the least CPU is printed)")
    ap.add_argument("--profile", action="store_true", help="also print cProfile's top functions (tottime)")
    args = ap.parse_args()
    frames, fingers, period_s, ticks = record(args.scenario)
    rep = Replay(frames, fingers, period_s)
    got = rep.run(keep=True)
    for f, (mine, theirs) in enumerate(zip(got, rep.sent, strict=True), start=1):
        if mine != theirs:
            k = next((i for i, (a, b) in enumerate(zip(mine, theirs, strict=False)) if a != b),
                     min(len(mine), len(theirs)))
            sys.exit(f"bench_mcu_replay: finger {f}: the replay's frame {k} differs from the run's "
                     f"({len(mine)} frames sent, the run {len(theirs)})")
    n_in = sum(len(m) for m in rep.inputs)
    n_out = sum(len(s) for s in rep.sent)
    best = float("inf")
    for _ in range(args.repeat):
        c0 = time.process_time()
        rep.run()
        best = min(best, time.process_time() - c0)
    prof = cProfile.Profile()
    prof.enable()
    rep.run()
    prof.disable()
    stats = pstats.Stats(prof)
    calls = stats.total_calls  # type: ignore[attr-defined]
    print(f"{args.scenario.name}: {fingers} fingers, {ticks} ticks at {1 / period_s:g} Hz; per tick the MCUs "
          f"take {n_in / ticks:.1f} frames and send {n_out / ticks:.1f} (replayed: the run's frames, byte for byte)")
    print(f"{'figure':48s} {'value':>10s}")
    print(f"{'MCUs CPU per tick, least of ' + str(args.repeat) + ', ms':48s} {1e3 * best / ticks:10.3f}")
    print(f"{'  per MCU per tick, ms':48s} {1e3 * best / ticks / fingers:10.3f}")
    print(f"{'function calls per tick, all MCUs (cProfile)':48s} {calls / ticks:10.0f}")
    if args.profile:
        stats.sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
