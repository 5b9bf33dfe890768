"""A bench rig for the console: the plant and the finger MCUs on one bus, no host node.

``BenchRig(bus_factory, scenario)`` starts one ``McuNode`` per finger and the ``PlantNode`` as asyncio tasks
of this process (wired by :class:`hil_sim.wiring.Wiring`), each on its own bus from ``bus_factory`` (for a
python-can ``virtual`` channel every node needs its own bus object). The scenario's scheduled faults are
dropped (the console injects faults) and its duration is made long (``duration_s``, default 3600 s, the
schema's maximum), so the rig runs until :meth:`BenchRig.stop`.

Lockstep with ``expect_host=True`` (the default): the plant waits for HostTick(k) on host ticks, so whoever
drives the rig (``cangrip console --host``) sends it after its batch, as the host node does
(docs/runtime.md). With ``expect_host=False`` the plant only waits for the MCUs' torques and runs as fast as
they answer; a console then only monitors and injects.

As its own process (for a console in another process)::

    python -m cangrip.hil_sim.bench_rig --bus remote:ws://127.0.0.1:PORT [--scenario NAME|FILE] [--no-host-ticks]

prints ``READY`` once the nodes listen, runs until SIGINT/SIGTERM (or the duration), then prints one JSON
line with the node summaries; exit 0, 2 for a bad argument.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import signal
import sys
import uuid
from collections.abc import Callable
from typing import Any, cast

import can

from cangrip import dbc
from cangrip.dbc.secoc import Security
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.node import McuNode
from cangrip.hil_sim.cli_bus import add_bus_argument
from cangrip.hil_sim.jsonout import to_jsonable
from cangrip.hil_sim.plant_node import PlantNode
from cangrip.hil_sim.rig import Gate
from cangrip.hil_sim.scenario import Scenario, SchemaError, load_scenario
from cangrip.hil_sim.wiring import PLANT, Wiring, node_makers, rig_security

#: the longest rig run the scenario schema allows, s
RIG_DURATION_S = 3600.0


def rig_scenario(scenario: Scenario, *, duration_s: float = RIG_DURATION_S) -> Scenario:
    """The scenario as the rig runs it: no scheduled faults, ``duration_s`` long (s)."""
    return dataclasses.replace(scenario, faults=[], duration_s=duration_s)


class BenchRig:
    """The plant and every finger MCU as tasks of this process, without a host node.

    :param bus_factory: returns a new bus on the rig's channel, one per node (never shut down here: the
        caller owns them; :attr:`buses` lists them).
    :param scenario: fingers, object, rate; its faults are dropped and its duration set by ``duration_s``.
    :param proto: the loaded DBC (default ``dbc.load_protocol()``).
    :param expect_host: lockstep: the plant waits for HostTick(k) on host ticks (a console acting as host).
    :param deadline_s: lockstep: the plant's longest wall-clock wait for one tick's frames, s.
    :param mode: "lockstep" or "realtime" (None: the scenario's).
    :param duration_s: how long the plant runs, simulated s.
    :param gate: lockstep: hold the plant at this gate (``hil_sim.rig``'s) before each tick's SYNC, so that
        whoever holds the gate owns the simulated time (``cangrip console --rig``).
    :param security: the MCUs' keys and freshness epoch (None: the scenario's ``security``, see
        ``wiring.rig_security``); a console on the rig signs with :attr:`security`.
    """

    def __init__(self, bus_factory: Callable[[], can.BusABC], scenario: Scenario, *,
                 proto: dbc.Protocol | None = None, expect_host: bool = True, deadline_s: float = 0.5,
                 mode: str | None = None, duration_s: float = RIG_DURATION_S, gate: Gate | None = None,
                 security: Security | None = None) -> None:
        self.proto = proto or dbc.load_protocol()
        self.scenario = rig_scenario(scenario, duration_s=duration_s)
        #: what the MCUs were provisioned with (keys, epoch; None: E2E only): a console on this rig signs with it
        self.security = security if security is not None else rig_security(self.scenario)
        self.buses: list[can.BusABC] = []
        run_mode = mode or self.scenario.mode
        if run_mode not in ("lockstep", "realtime"):
            raise ValueError(f"BenchRig: mode must be 'lockstep' or 'realtime', got {run_mode!r}")

        def bus(_name: str) -> can.BusABC:
            b = bus_factory()
            self.buses.append(b)
            return b

        # no acceptance filters: the rig's nodes see every frame on the bus (the console's too)
        makers = node_makers(self.scenario, proto=self.proto, host=False,
                             plant_mode=run_mode,  # type: ignore[arg-type]
                             deadline_s=deadline_s, expect_host=expect_host, security=self.security)
        if gate is not None:
            if run_mode != "lockstep":
                raise ValueError("BenchRig: a gate holds a lockstep plant only")
            sc, proto = self.scenario, self.proto
            makers[PLANT] = lambda bus: PlantNode(bus, sc, proto=proto, mode="lockstep", deadline_s=deadline_s,
                                                  expect_host=expect_host, before_tick=gate.before_tick)
        self.wiring = Wiring(makers, bus, filters=False)
        self.wiring.build_all()
        self.mcus = [cast(McuNode, self.wiring.nodes[f"finger{i}"])
                     for i in range(1, self.scenario.fingers.count + 1)]
        self.plant = cast(PlantNode, self.wiring.nodes[PLANT])

    async def start(self) -> None:
        """Start the MCUs (each listening once its boot-up frame is out), then the plant (SYNC(0) next)."""
        await self.wiring.start()
        self.wiring.start_node(PLANT)

    @property
    def running(self) -> bool:
        """True while the plant task runs."""
        return self.wiring.plant_running

    async def stop(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Stop the plant, then the MCUs; returns their summaries as JSON-able dicts (wall timeout, s)."""
        out = {name: to_jsonable(s) for name, s in (await self.wiring.stop(timeout_s=timeout_s)).items()}
        if PLANT in out:
            out[PLANT].pop("truth", None)
        return out

    async def wait(self) -> None:
        """Until the plant's run ends (its duration, or :meth:`stop`)."""
        task = self.wiring.tasks.get(PLANT)
        if task is not None:
            await asyncio.shield(task)


def virtual_factory(channel: str | None = None) -> tuple[str, Callable[[], can.BusABC]]:
    """A fresh in-process virtual channel name and a factory of buses on it."""
    name = channel or f"cangrip-rig-{uuid.uuid4().hex[:8]}"
    return name, lambda: make_bus(f"virtual:{name}")


async def _amain(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    rig = BenchRig(lambda: make_bus(args.bus), scenario, expect_host=not args.no_host_ticks,
                   deadline_s=args.deadline, mode="realtime" if args.realtime else None,
                   duration_s=args.duration)
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, done.set)
    try:
        await rig.start()
        print("READY", flush=True)
        waiter = asyncio.create_task(rig.wait())
        stopper = asyncio.create_task(done.wait())
        await asyncio.wait({waiter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        stopper.cancel()
        summary = await rig.stop()
        print(json.dumps(summary), flush=True)
    finally:
        for b in rig.buses:
            b.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m cangrip.hil_sim.bench_rig``: the rig as its own process; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m cangrip.hil_sim.bench_rig", description=__doc__.splitlines()[0])
    add_bus_argument(ap)
    ap.add_argument("--scenario", default="default", help="a scenario file or built-in name")
    ap.add_argument("--no-host-ticks", action="store_true", help="the plant does not wait for HostTick")
    ap.add_argument("--realtime", action="store_true", help="pace ticks by the wall clock")
    ap.add_argument("--deadline", type=float, default=0.5, metavar="S", help="lockstep wait per tick, s")
    ap.add_argument("--duration", type=float, default=RIG_DURATION_S, metavar="S", help="simulated s")
    args = ap.parse_args(argv)
    try:
        return asyncio.run(_amain(args))
    except (SchemaError, ValueError, can.CanError, OSError) as exc:
        print(f"bench_rig: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
