"""The finger MCU node over a real python-can virtual bus, driven by the real plant and a scripted host.

The driver (``Rig``) plays the plant with ``hil_sim.plant.Plant`` (one free finger, no object): each tick
it sends SYNC(k), TipForce_F1 and Encoders_F1 built by the codec from the plant's sensors, then the
host frames of that tick, waits for the MCU's ActuatorTorque_F1 and integrates the plant with it.
Truths used: forward kinematics of the plant's true joint angles, ``firmware_py.kinematics.solve`` run
here on the reported inputs, closed-form reach of a 3-link finger, np.roots of the error dynamics.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import can
import numpy as np
import pytest

import dbc
from dbc import Accepted, ConfigResult, Fault, IkStatus, JointMask, NodeCommand, NodeState, ParamId
from dbc.transport import AsyncBus, make_bus
from firmware_py.kinematics import fk, solve
from firmware_py.node import McuNode
from hil_sim.plant import Plant
from hil_sim.plant.config import FingerBase, PlantConfig
from hil_sim.plant.faults import FaultEvent, FaultKind

pytestmark = pytest.mark.usefixtures("no_leaks")

L = 0.04
DT = 0.004
Q0 = (0.3, 0.6, 0.5)
#: the default stops of the MCU (McuConfig)
LIMITS = [(-math.pi / 2, math.pi / 2), (-2.6, 2.6), (-2.6, 2.6)]
PROTO = dbc.load_protocol()


def tip_of(q: Sequence[float]) -> np.ndarray:
    """Fingertip (m) by forward kinematics written out here (angles from +y towards +x)."""
    a = np.cumsum(np.asarray(q, dtype=float))
    return np.array([L * np.sin(a).sum(), L * np.cos(a).sum()])


@dataclass
class Got:
    """A frame the MCU sent, with the plant tick it came in."""

    tick: int
    acc: Accepted


class Rig:
    """Plant (real ``Plant``) + scripted host on one virtual bus, in lockstep with one MCU node."""

    def __init__(self, abus: AsyncBus, plant: Plant, finger: int = 1) -> None:
        self.abus = abus
        self.plant = plant
        self.finger = finger
        self.tick = 0
        enc = PROTO.encoder
        self.e_sync = enc("SYNC")
        self.e_enc = enc("Encoders", finger)
        self.e_force = enc("TipForce", finger)
        self.e_cmd = enc("NodeCommand", finger)
        self.e_cfg = enc("ConfigWrite", finger)
        self.e_target = enc("TipTarget", finger)
        self.e_fset = enc("ForceSetpoint", finger)
        names = ["ActuatorTorque", "Status", "JointAngles", "JointMeasured", "Elbows", "TipReport",
                 "ConfigAck", "Heartbeat"]
        self.rx = PROTO.receiver(PROTO.names(names, [finger]))
        self.got: list[Got] = []
        self.rejected: list[dbc.Rejected] = []
        self.encoder_override: list[float | None] | None = None
        self.torques: list[np.ndarray] = []

    # host frames
    def cmd(self, c: NodeCommand) -> can.Message:
        return self.e_cmd.encode({"Command": int(c)})

    def cfg(self, pid: ParamId, value: float, index: int = 0) -> can.Message:
        return self.e_cfg.encode({"ParamId": int(pid), "Index": index, "Value": value})

    def target(self, x: float, y: float, phi: float | None = None) -> can.Message:
        return self.e_target.encode({"X": x, "Y": y, "Phi": phi})

    def force(self, fx: float = 0.0, fy: float = 0.0) -> can.Message:
        return self.e_fset.encode({"Fx": fx, "Fy": fy})

    async def _collect_until_torque(self, timeout_s: float = 5.0) -> np.ndarray:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            left = deadline - loop.time()
            msg = await self.abus.recv(timeout_s=max(left, 0.0))
            assert msg is not None, f"MCU sent no ActuatorTorque at tick {self.tick}"
            res = self.rx.receive(msg, now=self.tick * DT)
            if isinstance(res, dbc.Rejected):
                self.rejected.append(res)
                continue
            self.got.append(Got(self.tick, res))
            if res.base == "ActuatorTorque":
                return np.array([res.values["T1"], res.values["T2"], res.values["T3"]], dtype=float)

    async def step(self, host: Iterable[can.Message] = (), raw: Iterable[can.Message] = ()) -> np.ndarray:
        """One lockstep tick; ``host`` frames go after the sensor frames, ``raw`` after those."""
        k = self.tick
        r = self.plant.sensors(0)
        assert r.tick == k
        q: list[float | None] = [None if not math.isfinite(a) else float(a) for a in r.angles_rad]
        if self.encoder_override is not None:
            q = list(self.encoder_override)
        send = self.abus.send_nowait
        send(self.e_sync.encode({"Tick": k}))
        send(self.e_force.encode({"Fx": float(r.tip_force_N[0]), "Fy": float(r.tip_force_N[1])}))
        send(self.e_enc.encode({"Q1": q[0], "Q2": q[1], "Q3": q[2], "Transducer1": int(r.blocked[0]),
                                "Transducer2": int(r.blocked[1]), "Transducer3": int(r.blocked[2])}))
        for m in host:
            send(m)
        for m in raw:
            send(m)
        torque = await self._collect_until_torque()
        self.torques.append(torque)
        self.plant.step([torque])
        self.tick += 1
        return torque

    async def run(self, n: int, host: object = None) -> None:
        """n ticks; ``host(k) -> frames`` is called on host ticks (k % 5 == 0) when given."""
        for _ in range(n):
            k = self.tick
            frames = host(k) if (host is not None and k % 5 == 0) else ()  # type: ignore[operator]
            await self.step(frames)

    # reading what the MCU sent
    def frames(self, base: str) -> list[Got]:
        return [g for g in self.got if g.acc.base == base]

    def last(self, base: str) -> Accepted:
        return self.frames(base)[-1].acc

    def true_tip(self) -> np.ndarray:
        return tip_of(self.plant.state.q_rad[0])

    async def boot(self, *, start: bool = True, writes: Sequence[tuple[ParamId, float, int]] = ()) -> None:
        """Host boot sequence: stop + clear, the writes, then start (on host ticks)."""
        await self.run(5)
        await self.step([self.cmd(NodeCommand.STOP), self.cmd(NodeCommand.CLEAR_FAULTS)])
        await self.run(4)
        await self.step([self.cfg(p, v, i) for p, v, i in writes])
        await self.run(4)
        if start:
            await self.step([self.cmd(NodeCommand.START)])
            await self.run(4)


def free_plant(q0: Sequence[float] = Q0, seed: int = 1) -> Plant:
    cfg = PlantConfig(bases=(FingerBase(0.0, 0.0, 0.0),), obj=None)
    return Plant(cfg, seed=seed, q0=np.array([q0], dtype=float))


class Session:
    """A node task and its rig on a fresh virtual channel; ``async with`` stops and closes everything."""

    def __init__(self, channel: str, q0: Sequence[float] = Q0) -> None:
        self.channel = channel
        self.q0 = q0

    async def __aenter__(self) -> Session:
        self.node_bus = make_bus(f"virtual:{self.channel}")
        self.rig_bus = make_bus(f"virtual:{self.channel}")
        self.abus = AsyncBus(self.rig_bus)
        self.rig = Rig(self.abus, free_plant(self.q0))
        self.node = McuNode(self.node_bus, 1)
        self.task = asyncio.create_task(self.node.run())
        await asyncio.wait_for(self.node.ready.wait(), 5)
        return self

    async def restart_node(self) -> None:
        """Stop the MCU and start a new McuNode on the same bus (a power cycle)."""
        self.node.stop()
        await asyncio.wait_for(self.task, 5)
        self.node = McuNode(self.node_bus, 1)
        self.task = asyncio.create_task(self.node.run())
        await asyncio.wait_for(self.node.ready.wait(), 5)

    async def __aexit__(self, *exc: object) -> None:
        self.node.stop()
        self.summary = await asyncio.wait_for(self.task, 5)
        await self.abus.aclose()
        self.node_bus.shutdown()


def state_of(acc: Accepted) -> NodeState:
    return NodeState(int(acc.values["State"] or 0))


# ---------------------------------------------------------------------------------------------- tests


async def test_boot_frame_first_then_preop_until_start(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        # the boot-up frame is the first thing the node sends, before any SYNC
        first = await s.abus.recv(timeout_s=2)
        assert first is not None
        res = rig.rx.receive(first, now=0.0)
        assert isinstance(res, Accepted) and res.base == "Heartbeat"
        assert state_of(res) == NodeState.BOOT and res.values["Faults"] == 0
        # targets before start are not executed: zero torque, the finger does not move
        await rig.run(60, host=lambda k: [rig.target(0.02, 0.08)])
        assert all(np.all(t == 0.0) for t in rig.torques)
        np.testing.assert_array_equal(rig.plant.state.q_rad[0], np.array(Q0))
        hbs = rig.frames("Heartbeat")
        assert [g.tick for g in hbs] == [0, 25, 50]  # every 25 ticks = 100 ms of simulated time
        assert all(state_of(g.acc) == NodeState.PREOP for g in hbs)
        statuses = rig.frames("Status")
        assert [g.tick for g in statuses] == list(range(0, 60, 5))  # every host period
        assert all(state_of(g.acc) == NodeState.PREOP for g in statuses)
        assert all(g.acc.values["IkStatus"] == IkStatus.NO_TARGET for g in statuses)
        # start: operational, holding where it is (no old target resumed)
        await rig.step([rig.cmd(NodeCommand.START)])
        await rig.run(60, host=lambda k: [rig.force()])  # a live host that sends no target
        assert state_of(rig.last("Status")) == NodeState.OPERATIONAL
        assert np.linalg.norm(rig.true_tip() - tip_of(Q0)) < 2e-4
    assert s.summary.state == "OPERATIONAL"
    assert s.summary.targets_ignored == 12
