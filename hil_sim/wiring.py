"""The wiring of a rig: a scenario's nodes built on buses from a factory, filtered, started in order, stopped."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import can

from cangrip import dbc
from cangrip.dbc.secoc import KeyStore, Security
from cangrip.firmware_py.node import McuNode, NodeConfig
from cangrip.hil_sim.plant_node import Mode, PlantNode
from cangrip.hil_sim.scenario import Scenario
from cangrip.host.node import HostNode

__all__ = [
    "PLANT",
    "BusFactory",
    "Node",
    "NodeMaker",
    "Recorder",
    "Wiring",
    "node_makers",
    "rig_security",
]

#: the name of the plant node: it starts last, and the end of its run is the end of the rig's run
PLANT = "plant"


class Node(Protocol):
    """What the wiring needs of a node: ``run()`` serves until ``stop()`` (or its own end) and returns its
    summary. Optional: ``ready`` (an ``asyncio.Event`` set once it listens), ``can_filters`` (python-can
    acceptance filters for its bus), ``summary`` (its figures so far, for a crash)."""

    def stop(self) -> None: ...

    async def run(self) -> Any: ...


class Recorder(Protocol):
    """A log tap on the channel: ``run()`` records until ``aclose()``; ``drain()`` takes what is still queued."""

    async def run(self) -> Any: ...

    def drain(self) -> None: ...

    async def aclose(self) -> None: ...


#: node name -> a new bus on the rig's channel, one per call (wrapped as the caller likes: FaultBus, Probe);
#: the caller owns the buses and shuts them down (except a crashed node's: :meth:`Wiring.crash`)
BusFactory = Callable[[str], can.BusABC]
#: builds one node on the bus it is handed
NodeMaker = Callable[[can.BusABC], Node]


def rig_security(scenario: Scenario, keys: str | Path | None = None, epoch: int | None = None) -> Security | None:
    """What the rig provisions its nodes with when commands are authenticated: the key file ``keys`` (default
    the scenario's ``security.keys``; None and "" = off) and the freshness epoch (default the wall clock in s:
    a new epoch per rig, so a log of an earlier run replayed onto this one is stale). Raises
    ``secoc.KeyFileError`` (one line naming the file) for a key file that cannot be used."""
    path = scenario.security.keys if keys is None else str(keys)
    if not path:
        return None
    return Security(KeyStore.load(path), int(time.time()) if epoch is None else epoch)


def node_makers(scenario: Scenario, *, proto: dbc.Protocol, host: bool = True,
                host_options: Mapping[str, Any] | None = None, mcu_config: NodeConfig | None = None,
                plant_mode: Mode | None = None, deadline_s: float = 0.5,
                expect_host: bool = True, security: Security | None = None,
                io_bus_factory: BusFactory | None = None) -> dict[str, NodeMaker]:
    """The makers of a scenario's nodes, in start order: "host" (when ``host``), "finger1".."fingerN", "plant".

    :param host_options: keywords for ``HostNode`` (and so ``HostCore``).
    :param mcu_config: every MCU's ``NodeConfig`` (None: the default firmware); its ``control_period_s``,
        when None, is the scenario's 1 / control_rate_hz.
    :param plant_mode: "lockstep" or "realtime" (None: the scenario's).
    :param deadline_s: lockstep: the plant's longest wall-clock wait for one tick's frames, s.
    :param expect_host: lockstep: the plant waits for HostTick(k) on host ticks.
    :param security: authenticated commands (None: the scenario's ``security``, see :func:`rig_security`): the
        host holds every finger's key, each MCU its own; their freshness state survives a node's restart.
    :param io_bus_factory: the split layout (``bus.layout: split``): a new bus on the plant I/O channel for the
        named node (each MCU and the plant get one, with the node's I/O filters set); the makers' own bus is
        then the control bus. None: one bus.
    """
    mode: Mode = plant_mode or scenario.mode
    makers: dict[str, NodeMaker] = {}
    sec = security if security is not None else rig_security(scenario)
    if host:
        options = dict(host_options or {})
        makers["host"] = lambda bus: HostNode(bus, scenario, proto=proto, security=sec, **options)

    # every MCU runs at the scenario's rate (a given config keeps its own period when it names one)
    cfg = mcu_config or NodeConfig()
    if cfg.control_period_s is None:
        cfg = dataclasses.replace(cfg, control_period_s=1.0 / scenario.control_rate_hz)

    def mcu(finger: int) -> NodeMaker:
        own = None if sec is None else dataclasses.replace(sec, keys=sec.keys.only([f"finger{finger}"]))
        if io_bus_factory is None:
            return lambda bus: McuNode(bus, finger, proto=proto, config=cfg, security=own)

        def split(bus: can.BusABC) -> McuNode:
            io = io_bus_factory(f"finger{finger}")
            node = McuNode(bus, finger, proto=proto, config=cfg, security=own, io_bus=io)
            io.set_filters(node.io_can_filters)
            return node

        return split

    for i in range(1, scenario.fingers.count + 1):
        makers[f"finger{i}"] = mcu(i)
    makers[PLANT] = lambda bus: PlantNode(bus, scenario, proto=proto, mode=mode, deadline_s=deadline_s,
                                          expect_host=expect_host,
                                          io_bus=None if io_bus_factory is None else io_bus_factory(PLANT))
    return makers


class Wiring:
    """The nodes of one rig on one channel: each built on its own bus from ``bus_factory`` (with its
    ``can_filters`` set, as its CAN controller would have them), started in order (every node but the plant,
    each waited for until it listens, then the plant), stopped with their summaries collected.

    A node is built by :meth:`build` or, when not built yet, when it is started; so a caller that builds
    every node first has every bus on the channel before any node sends, and one that does not has the
    plant's bus join after the others booted. A crashed node (:meth:`crash`) is built afresh, on a new
    bus, when it is started again.

    :param makers: node name -> its maker, in start order; must hold :data:`PLANT`.
    :param bus_factory: a new bus for the named node, one per call (see :data:`BusFactory`).
    :param filters: set each node's ``can_filters`` on its bus (False: every node receives every frame,
        e.g. behind a fault-injecting bus that must see the junk).
    :param recorder: a log tap on the channel, started before the nodes and drained after them.
    """

    def __init__(self, makers: Mapping[str, NodeMaker], bus_factory: BusFactory, *, filters: bool = True,
                 recorder: Recorder | None = None) -> None:
        if PLANT not in makers:
            raise ValueError(f"Wiring: the makers need a {PLANT!r} node, got {sorted(makers)}")
        self.makers = dict(makers)
        self.bus_factory = bus_factory
        self.filters = filters
        self.recorder = recorder
        #: node name -> the node (its latest incarnation)
        self.nodes: dict[str, Node] = {}
        #: node name -> the bus its latest incarnation was built on
        self.buses: dict[str, can.BusABC] = {}
        #: node name -> its running task, in start order
        self.tasks: dict[str, asyncio.Task[Any]] = {}
        self._recorder_task: asyncio.Task[Any] | None = None

    @property
    def names(self) -> list[str]:
        """Every node name, in start order (the plant last)."""
        return [n for n in self.makers if n != PLANT] + [PLANT]

    def build(self, name: str) -> Node:
        """Build node ``name`` on a new bus from the factory, its acceptance filters set (when ``filters``)."""
        bus = self.bus_factory(name)
        node = self.makers[name](bus)
        can_filters = getattr(node, "can_filters", None)
        if self.filters and can_filters is not None:
            bus.set_filters(can_filters)
        self.nodes[name], self.buses[name] = node, bus
        return node

    def build_all(self) -> None:
        """Build every node not built yet, in start order (their buses join the channel in that order)."""
        for name in self.names:
            if name not in self.nodes:
                self.build(name)

    def start_node(self, name: str) -> asyncio.Task[Any]:
        """Start node ``name``'s ``run()`` as a task (built first if it is not built yet)."""
        node = self.nodes.get(name) or self.build(name)
        task = asyncio.create_task(node.run(), name=name)
        self.tasks[name] = task
        return task

    async def start(self, *, wait_ready: bool = True) -> None:
        """Start the recorder, then every node but the plant in order, and wait until each listens (its
        ``ready``, when ``wait_ready``; False: no wait at all). The plant is not started."""
        if self.recorder is not None and self._recorder_task is None:
            self._recorder_task = asyncio.create_task(self.recorder.run(), name="recorder")
        started = [n for n in self.names if n != PLANT]
        for name in started:
            self.start_node(name)
        if wait_ready:
            for name in started:
                ready = getattr(self.nodes[name], "ready", None)
                if ready is not None:
                    await ready.wait()

    async def run_plant(self) -> tuple[Any, float]:
        """Run the plant to its end in this task (built first if it is not built yet); returns its summary
        and the wall time of its run, s. Raises what the plant's run raises."""
        plant = self.nodes.get(PLANT) or self.build(PLANT)
        t0 = time.perf_counter()
        summary = await plant.run()
        return summary, time.perf_counter() - t0

    @property
    def plant_running(self) -> bool:
        """True while the plant runs as a task (:meth:`start_node`)."""
        task = self.tasks.get(PLANT)
        return task is not None and not task.done()

    async def crash(self, name: str) -> Any:
        """Kill node ``name`` as a power cut would: its task cancelled (no goodbye frame), its bus shut down,
        the node forgotten (the next start builds a fresh one); returns its summary so far."""
        task = self.tasks.pop(name)
        node, bus = self.nodes.pop(name), self.buses.pop(name)  # forgotten at once: a restart builds anew
        task.cancel()
        res = (await asyncio.gather(task, return_exceptions=True))[0]
        if not isinstance(res, BaseException):
            summary = res
        else:
            s = getattr(node, "summary", None)
            summary = s() if callable(s) else s
            if summary is None and hasattr(node, "core"):
                summary = node.core.summary()
        bus.shutdown()
        return summary

    async def stop(self, *, timeout_s: float = 10.0, errors: list[str] | None = None) -> dict[str, Any]:
        """Stop the running nodes and collect their summaries (as the nodes return them): the plant first
        (when it runs as a task), then every other node (all asked to stop, then each waited for, at most
        ``timeout_s`` wall s); then the recorder takes what is still queued.

        :param errors: when given, a node whose run raised is noted there as ``"name: Type: message"``
            (and has no summary) instead of the exception propagating.
        :returns: node name -> summary, in that order.
        """
        out: dict[str, Any] = {}

        async def collect(name: str) -> None:
            task = self.tasks.pop(name)
            try:
                out[name] = await asyncio.wait_for(task, timeout=timeout_s)
            except Exception as exc:
                if errors is None:
                    raise
                errors.append(f"{name}: {type(exc).__name__}: {exc}")

        if PLANT in self.tasks:
            self.nodes[PLANT].stop()
            await collect(PLANT)
        rest = list(self.tasks)
        for name in rest:
            self.nodes[name].stop()
        for name in rest:
            await collect(name)
        if self.recorder is not None:
            for _ in range(3):  # the frames the last sends put on the channel reach the recorder's queue
                await asyncio.sleep(0)
            self.recorder.drain()
        return out

    async def aclose(self) -> None:
        """Cancel whatever still runs (nodes and recorder) and close the recorder; the buses stay open."""
        tasks = list(self.tasks.values())
        if self._recorder_task is not None:
            tasks.append(self._recorder_task)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self.tasks.clear()
        self._recorder_task = None
        if self.recorder is not None:
            await self.recorder.aclose()

    async def run_to_end(self) -> tuple[dict[str, Any], float]:
        """The whole run: :meth:`start`, one loop turn, the plant to its end, :meth:`stop`, :meth:`aclose`
        (also on error).

        :returns: the summaries (the plant's first, then the others in start order) and the plant's wall
            time, s.
        """
        try:
            await self.start()
            await asyncio.sleep(0)  # one loop turn for the listening nodes before the plant's first SYNC
            plant_summary, wall_s = await self.run_plant()
            summaries = {PLANT: plant_summary, **await self.stop()}
        finally:
            await self.aclose()
        return summaries, wall_s
