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

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, Fault, IkStatus, JointMask, NodeCommand, NodeState, ParamId
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.kinematics import fk, solve
from cangrip.firmware_py.node import McuNode
from cangrip.hil_sim.plant import Plant
from cangrip.hil_sim.plant.config import FingerBase, PlantConfig
from cangrip.hil_sim.plant.faults import FaultEvent, FaultKind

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
        self.missing = 0
        self.sent_torques: list[np.ndarray] = []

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
            raw = PROTO.decode(msg)  # stateless: what the MCU sent, even when the sequence check rejects it
            if isinstance(raw, Accepted) and raw.base == "ActuatorTorque":
                self.sent_torques.append(np.array([raw.values[f"T{j}"] for j in (1, 2, 3)], dtype=float))
            if isinstance(res, dbc.Rejected):
                self.rejected.append(res)
                if res.name == f"ActuatorTorque_F{self.finger}":  # e.g. a restarted MCU's counter: as the
                    self.missing += 1  # plant does, count it missing and hold the last torque
                    return self.torques[-1] if self.torques else np.zeros(3)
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
    cfg = PlantConfig(bases=(FingerBase.ccw(0.0, 0.0, 0.0),), obj=None)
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


def acks(rig: Rig) -> list[tuple[int, int, ConfigResult, float]]:
    out = []
    for g in rig.frames("ConfigAck"):
        v = g.acc.values
        out.append((int(v["ParamId"] or 0), int(v["Index"] or 0), ConfigResult(int(v["Result"] or 0)),
                    float(v["Value"] or 0.0)))
    return out


def faults_of(acc: Accepted) -> Fault:
    return Fault(int(acc.values["Faults"] or 0))


async def test_config_writes_acked_accepted_and_refused(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.run(5)
        # a stable change and an unstable one; the truth is np.roots of s^2 + 2 xi s + omega^2 (alpha = 1)
        assert np.all(np.roots([1.0, 2 * 9.0, 25.0**2]).real < 0)
        assert np.any(np.roots([1.0, 2 * -3.0, 25.0**2]).real > 0)
        await rig.step([rig.cfg(ParamId.OMEGA, 25.0), rig.cfg(ParamId.XI_PHASE1, -3.0, index=2)])
        await rig.run(5)
        assert acks(rig) == [(ParamId.OMEGA, 0, ConfigResult.OK, 25.0),
                             (ParamId.XI_PHASE1, 2, ConfigResult.REFUSED_UNSTABLE, 9.0)]
        st = rig.last("Status")
        assert state_of(st) == NodeState.FAULT and faults_of(st) & Fault.CONFIG_REFUSED
        assert any("xi" in r or "Hurwitz" in r for r in s.node.summary.refusal_reasons)
        # latched: writes are refused by state until clear_faults, which goes back to PREOP
        await rig.step([rig.cfg(ParamId.OMEGA, 20.0)])
        await rig.step([])
        assert acks(rig)[-1] == (ParamId.OMEGA, 0, ConfigResult.REFUSED_STATE, 25.0)
        await rig.run(3)
        await rig.step([rig.cmd(NodeCommand.CLEAR_FAULTS)])
        await rig.run(5)
        st = rig.last("Status")
        assert state_of(st) == NodeState.PREOP and faults_of(st) == 0
        # out of range: above the actuator limit, an index on a parameter that has none, a bad policy
        await rig.step([rig.cfg(ParamId.TORQUE_LIMIT, 0.8, index=1), rig.cfg(ParamId.ALPHA, 1.0, index=3),
                        rig.cfg(ParamId.BLOCKED_POLICY, 2.0), rig.cfg(ParamId.TORQUE_LIMIT, 0.3, index=3),
                        rig.cfg(ParamId.HEARTBEAT_PERIOD, 0.061)])
        await rig.run(5)
        assert acks(rig)[-5:] == [
            (ParamId.TORQUE_LIMIT, 1, ConfigResult.OUT_OF_RANGE, 0.5),
            (ParamId.ALPHA, 3, ConfigResult.OUT_OF_RANGE, 1.0),
            (ParamId.BLOCKED_POLICY, 0, ConfigResult.OUT_OF_RANGE, 0.0),
            (ParamId.TORQUE_LIMIT, 3, ConfigResult.OK, pytest.approx(0.3, rel=1e-6)),
            (ParamId.HEARTBEAT_PERIOD, 0, ConfigResult.OK, pytest.approx(0.06, rel=1e-6)),  # rounded to 15 ticks
        ]
        assert state_of(rig.last("Status")) == NodeState.PREOP  # out-of-range writes latch nothing
        # the new heartbeat period is in force: 15 ticks
        await rig.run(40, host=lambda k: [rig.force()])
        ticks = [g.tick for g in rig.frames("Heartbeat")][-3:]
        assert np.diff(ticks).tolist() == [15, 15]
        # operational: writes refused by state, the value in effect is reported
        await rig.step([rig.cmd(NodeCommand.START)])
        await rig.run(4)
        await rig.step([rig.cfg(ParamId.OMEGA, 30.0)])
        await rig.step([])
        assert acks(rig)[-1] == (ParamId.OMEGA, 0, ConfigResult.REFUSED_STATE, 25.0)
        await rig.run(5, host=lambda k: [rig.force()])
        assert state_of(rig.last("Status")) == NodeState.OPERATIONAL
    assert s.summary.config_acks == {"ok": 3, "out_of_range": 3, "refused_state": 2, "refused_unstable": 1}


def q_of(acc: Accepted, prefix: str = "Theta") -> tuple[float, float, float]:
    v = acc.values
    return (float(v[f"{prefix}1"] or 0.0), float(v[f"{prefix}2"] or 0.0), float(v[f"{prefix}3"] or 0.0))


def xy_of(acc: Accepted) -> np.ndarray:
    return np.array([float(acc.values["X"] or 0.0), float(acc.values["Y"] or 0.0)])


def on_grid(v: float, step: float = 1e-5) -> float:
    """What the codec makes of a position: rounded to its 1e-5 m resolution."""
    return round(v / step) * step


def mask_from_pattern(p: str) -> int:
    return sum(1 << j for j, c in enumerate(p) if c == "1")


def ramp_point(start: np.ndarray, end: np.ndarray, k: int, t0: int, ramp_ticks: int) -> np.ndarray:
    """The host's straight-line trajectory: from ``start`` at tick t0 to ``end`` at t0 + ramp_ticks."""
    s = min(1.0, (k - t0 + 5) / ramp_ticks) if ramp_ticks > 0 else 1.0
    return start + s * (end - start)


async def _track(rig: Rig, x: float, y: float, ticks: int, ramp_ticks: int = 100) -> tuple[int, np.ndarray]:
    """Move the target along a line from the reported tip to (x, y) over ``ramp_ticks``, then hold it,
    one TipTarget per host tick, for ``ticks`` ticks. Returns the first tick and the first target sent."""
    t0 = rig.tick
    start = xy_of(rig.last("TipReport"))
    end = np.array([x, y])

    def host(k: int) -> list[can.Message]:
        p = ramp_point(start, end, k, t0, ramp_ticks)
        return [rig.target(float(p[0]), float(p[1]))]

    await rig.run(ticks, host=host)
    return t0, ramp_point(start, end, t0, t0, ramp_ticks)


def status_at(rig: Rig, tick: int) -> tuple[Accepted, Accepted, Accepted, Accepted]:
    """Status, JointAngles, TipReport and Elbows sent at ``tick``."""
    pick = {g.acc.base: g.acc for g in rig.got if g.tick == tick}
    return pick["Status"], pick["JointAngles"], pick["TipReport"], pick["Elbows"]


async def test_reachable_target_tracked_and_reported(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot()
        await rig.run(5, host=lambda k: [rig.force()])
        k_prev = rig.tick - 5
        _, prev_angles, _, _ = status_at(rig, k_prev)
        x, y = 0.055, 0.075
        t0, first = await _track(rig, x, y, 250)
        # the first target went out at t0 (a host tick), was applied at SYNC(t0 + 1), reported at t0 + 5
        st, ang, tip, elb = status_at(rig, t0 + 5)
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.OK
        assert st.values["TargetSeq"] == 0  # the E2E counter of the first TipTarget frame
        target = (on_grid(first[0]), on_grid(first[1]))
        ref = solve(q_of(prev_angles), L, target, limits=LIMITS)  # the same inputs, solved here
        assert ref.ok
        np.testing.assert_allclose(q_of(ang), ref.q, atol=5e-4)
        assert st.values["MovedPattern"] == mask_from_pattern(ref.pattern)
        np.testing.assert_allclose(xy_of(tip), target, atol=2e-5)
        np.testing.assert_allclose(xy_of(tip), tip_of(q_of(ang)), atol=2e-5)  # TipReport = FK(θ_k)
        m1, m2, _ = fk(q_of(ang), L)
        elbows = [float(elb.values[k] or 0.0) for k in ("M1X", "M1Y", "M2X", "M2Y")]
        np.testing.assert_allclose(elbows, np.array([*m1, *m2]), atol=2e-5)
        assert float(st.values["Distance"] or 0.0) <= 2e-5
        # the plant's true tip is on the target (FK of the plant's joint angles)
        err = np.linalg.norm(rig.true_tip() - np.array([x, y]))
        print(f"\ntracking: tip error after 1 s = {err * 1e3:.3f} mm")
        assert err < 1.5e-3
        assert max(np.abs(t).max() for t in rig.torques) <= 0.5


async def test_unreachable_target_nearest_point_then_policy_stay(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot(writes=[(ParamId.BLOCKED_POLICY, 0.0, 0)])
        x, y = 0.1, 0.15  # 0.180 m from the base, beyond the 0.12 m reach
        await _track(rig, x, y, 250, ramp_ticks=150)
        prev_angles = status_at(rig, rig.tick - 10)[1]
        st, ang, tip, _ = status_at(rig, rig.tick - 5)
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.UNREACHABLE_WORKSPACE
        r = math.hypot(x, y)
        nearest = np.array([x, y]) * 3 * L / r  # closed form: the full reach along the target's direction
        np.testing.assert_allclose(float(st.values["Distance"] or 0.0), r - 3 * L, atol=3e-5)
        np.testing.assert_allclose(xy_of(tip), nearest, atol=3e-5)
        ref = solve(q_of(prev_angles), L, (on_grid(x), on_grid(y)), limits=LIMITS)
        assert ref.status == "unreachable_workspace"
        np.testing.assert_allclose(xy_of(tip), ref.tip, atol=3e-5)
        np.testing.assert_allclose(xy_of(tip), tip_of(q_of(ang)), atol=2e-5)
        assert int(st.values["Limits"] or 0) & dbc.Limit.TARGET_UNREACHABLE
        err = np.linalg.norm(rig.true_tip() - nearest)
        print(f"\nnearest point: plant tip {err * 1e3:.3f} mm from the closed-form nearest point")
        assert err < 1.5e-3
    async with Session(vchannel + "-stay") as s:
        rig = s.rig
        await rig.boot(writes=[(ParamId.BLOCKED_POLICY, 1.0, 0)])
        await _track(rig, 0.055, 0.075, 200)
        before = rig.true_tip()
        _, prev_angles, _, _ = status_at(rig, rig.tick - 5)
        t0, _ = await _track(rig, 0.1, 0.15, 100, ramp_ticks=0)
        st, ang, tip, _ = status_at(rig, t0 + 5)
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.UNREACHABLE_WORKSPACE
        assert q_of(ang) == q_of(prev_angles)  # stays: θ_k = θ_{k-1}
        assert st.values["MovedPattern"] == 0
        prev_tip = tip_of(q_of(prev_angles))
        np.testing.assert_allclose(xy_of(tip), prev_tip, atol=2e-5)
        np.testing.assert_allclose(float(st.values["Distance"] or 0.0),
                                   np.linalg.norm(prev_tip - np.array([0.1, 0.15])), atol=3e-5)
        assert np.linalg.norm(rig.true_tip() - before) < 3e-4  # the finger did not move


async def test_command_timeout_latched_held_until_clear_and_old_target_never_resumed(vchannel: str) -> None:
    timeout_s = 0.1
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot(writes=[(ParamId.COMMAND_TIMEOUT, timeout_s, 0)])
        await _track(rig, 0.055, 0.075, 150)
        # the host goes silent: its last frames went out at tick k_last and were applied at SYNC(k_last + 1)
        k_last = rig.tick - 5
        await rig.run(60)
        first = next(g for g in rig.frames("Status") if g.tick > k_last and state_of(g.acc) == NodeState.TIMEOUT)
        assert faults_of(first.acc) & Fault.COMMAND_TIMEOUT
        detect_s = (first.tick - (k_last + 1)) * DT
        print(f"\ntimeout {timeout_s} s: reported after {detect_s:.3f} s of silence (status every 20 ms)")
        assert timeout_s < detect_s <= timeout_s + 0.020 + DT
        latched_tip = rig.true_tip()
        held = rig.torques[first.tick:]  # rig.torques[k] is the torque of tick k
        assert max(np.abs(t).max() for t in held) <= 0.3 * 0.5 + 2e-5  # the hold cap
        # the host comes back with another target: still latched, the finger does not go there
        b = np.array([0.07, 0.06])
        await rig.run(100, host=lambda k: [rig.target(float(b[0]), float(b[1]))])
        assert state_of(rig.last("Status")) == NodeState.TIMEOUT
        assert state_of(rig.last("Heartbeat")) == NodeState.TIMEOUT
        assert np.linalg.norm(rig.true_tip() - latched_tip) < 5e-4
        # clear: operational, no target, holding where it is; neither the old nor the refused target resumes
        await rig.step([rig.cmd(NodeCommand.CLEAR_FAULTS)])
        await rig.run(99, host=lambda k: [rig.force()])
        st = rig.last("Status")
        assert state_of(st) == NodeState.OPERATIONAL and faults_of(st) == 0
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.NO_TARGET
        assert np.linalg.norm(rig.true_tip() - latched_tip) < 5e-4
        # a new target after the clear is followed
        await _track(rig, float(b[0]), float(b[1]), 200)
        assert np.linalg.norm(rig.true_tip() - b) < 1.5e-3


async def test_restart_and_reset_never_resume_the_old_command(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot()
        await _track(rig, 0.055, 0.075, 150)
        a = rig.true_tip()
        # power cycle: a new McuNode on the same bus; the host keeps streaming its old target B
        await s.restart_node()
        first = await s.abus.recv(timeout_s=2)
        assert first is not None
        boot = rig.rx.receive(first, now=rig.tick * DT)
        assert isinstance(boot, Accepted) and boot.base == "Heartbeat" and state_of(boot) == NodeState.BOOT
        n0 = len(rig.sent_torques)
        b = (0.07, 0.06)
        await rig.run(50, host=lambda k: [rig.target(*b)])
        assert len(rig.sent_torques) - n0 == 50
        assert all(np.all(t == 0.0) for t in rig.sent_torques[n0:])  # PREOP: torque off, old stream ignored
        assert state_of(rig.last("Status")) == NodeState.PREOP
        # start alone: the finger holds where it is (it never goes to the target it had, nor to B)
        await rig.step([rig.cmd(NodeCommand.START)])
        await rig.run(99, host=lambda k: [rig.force()])
        st = rig.last("Status")
        assert state_of(st) == NodeState.OPERATIONAL
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.NO_TARGET
        assert np.linalg.norm(rig.true_tip() - a) < 5e-4
        # a RESET command: boot-up frame again, PREOP, torque off
        await _track(rig, 0.06, 0.07, 100)
        await rig.step([rig.cmd(NodeCommand.RESET)])
        n1 = len(rig.got)
        await rig.run(10, host=lambda k: [rig.target(*b)])
        after = [g.acc for g in rig.got[n1:]]
        hb = [g for g in after if g.base == "Heartbeat"]
        assert hb and state_of(hb[0]) == NodeState.BOOT
        assert all(np.all(t == 0.0) for t in rig.sent_torques[-9:])
        assert state_of(rig.last("Status")) == NodeState.PREOP
    assert s.summary.resets == 1


async def _seize_joint2_on_the_way_to_b(rig: Rig, *, ticks_after: int, transducer_stuck: bool = False
                                       ) -> tuple[np.ndarray, int]:
    """Boot, then ramp finger 1's tip towards B = (70, 50) mm over 100 host ticks; 20 ticks in, joint 2
    seizes (its transducer stuck at "free" too when asked); run ``ticks_after`` more. Returns B, the tick."""
    await rig.boot()
    await rig.run(5, host=lambda k: [rig.force()])
    b = np.array([0.07, 0.05])
    t0 = rig.tick
    start = xy_of(rig.last("TipReport"))

    def host(k: int) -> list[can.Message]:
        p = ramp_point(start, b, k, t0, 100)
        return [rig.target(float(p[0]), float(p[1]))]

    await rig.run(20, host=host)
    k_seize = rig.tick
    if transducer_stuck:
        rig.plant.apply_fault(FaultEvent(k_seize, FaultKind.TRANSDUCER_STUCK, finger=0, joint=1))
    rig.plant.apply_fault(FaultEvent(k_seize, FaultKind.SEIZE, finger=0, joint=1))
    await rig.run(ticks_after, host=host)
    return b, k_seize


async def test_blocked_joint_resolved_with_the_new_mask_and_reported(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        # joint 2 seizes (bent at about its start angle) while the finger moves towards B
        b, k_seize = await _seize_joint2_on_the_way_to_b(rig, ticks_after=210)
        seized = float(rig.plant.state.q_rad[0][1])
        after = [g for g in rig.frames("Status") if g.tick > k_seize]
        first = after[0]
        assert first.tick <= k_seize + 5  # the first status after the seizure already reports it
        assert first.acc.values["BlockedMask"] == JointMask.JOINT2
        assert faults_of(first.acc) & Fault.JOINT_BLOCKED and state_of(first.acc) == NodeState.OPERATIONAL
        assert s.node.summary.ik_resolves == 1
        # the re-solved plan keeps joint 2 where it seized (the plant's true angle) and still reaches B
        _, ang, _, _ = status_at(rig, first.tick)
        assert abs(q_of(ang)[1] - seized) < 1e-3
        st, ang, tip, _ = status_at(rig, rig.tick - 5)
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.OK
        assert abs(q_of(ang)[1] - seized) < 1e-3
        np.testing.assert_allclose(xy_of(tip), b, atol=2e-5)
        err = np.linalg.norm(rig.true_tip() - b)
        print(f"\nblocked joint 2: tip {err * 1e3:.3f} mm from B with joints 1 and 3")
        assert err < 1.5e-3
        assert float(rig.plant.state.q_rad[0][1]) == seized  # still seized, never forced loose
        # a target the two free joints cannot reach: impossible_blocking, nearest point of the annulus
        th2 = q_of(ang)[1]
        outer = 2 * L * math.cos(th2 / 2) + L  # farthest tip with joint 2 fixed (closed form)
        assert outer < 0.1185
        c = b / np.linalg.norm(b) * 0.1195
        await _track(rig, float(c[0]), float(c[1]), 150, ramp_ticks=60)
        prev = status_at(rig, rig.tick - 10)[1]
        st, ang, tip, _ = status_at(rig, rig.tick - 5)
        ref = solve(q_of(prev), L, (on_grid(c[0]), on_grid(c[1])), limits=LIMITS, blocked=(False, True, False))
        assert ref.status == "impossible_blocking"
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.IMPOSSIBLE_BLOCKING
        np.testing.assert_allclose(xy_of(tip), ref.tip, atol=1e-4)
        np.testing.assert_allclose(xy_of(tip), c * outer / 0.1195, atol=2e-4)
        np.testing.assert_allclose(float(st.values["Distance"] or 0.0), 0.1195 - outer, atol=2e-4)
        np.testing.assert_allclose(xy_of(tip), tip_of(q_of(ang)), atol=2e-5)
        assert max(np.abs(t).max() for t in rig.torques) <= 0.5


async def test_bad_frames_counted_and_harmless_nan_encoder_gives_zero_torque(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot()
        a = (0.055, 0.075)
        await _track(rig, *a, 150)
        bad_enc = PROTO.encoder("TipTarget", 1)  # a second sender on finger 1's id
        f2 = PROTO.encoder("TipTarget", 2)
        tid = PROTO.info("TipTarget", 1).frame_id
        n = 0

        def host(k: int) -> list[can.Message]:
            nonlocal n
            n += 1
            crc = bad_enc.encode({"X": 0.0, "Y": 0.05, "Phi": None})
            crc.data[0] ^= 0x01  # CRC byte flipped
            short = can.Message(arbitration_id=tid, is_extended_id=False, data=crc.data[:5])
            other = f2.encode({"X": 0.0, "Y": 0.05, "Phi": None})  # finger 2's frame: not ours
            masq = f2.encode({"X": 0.0, "Y": 0.05, "Phi": None})
            masq.arbitration_id = tid  # finger 2's frame on finger 1's id
            unknown = can.Message(arbitration_id=0x7F0, is_extended_id=False, data=b"\x01\x02")
            remote = can.Message(arbitration_id=tid, is_extended_id=False, is_remote_frame=True, dlc=8)
            return [rig.target(*a), crc, short, other, masq, unknown, remote]

        await rig.run(100, host=host)
        summ = s.node.summary
        assert summ.rejected["e2e_crc"] == 2 * n and summ.rejected["wrong_length"] == n
        assert summ.rejected["unknown_id"] == n and summ.rejected["remote_frame"] == n
        assert summ.ignored >= n
        st = rig.last("Status")
        assert state_of(st) == NodeState.OPERATIONAL and faults_of(st) == Fault.E2E_ERRORS
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.OK
        assert np.linalg.norm(rig.true_tip() - np.array(a)) < 1e-3  # still on its own target
        await rig.step([rig.cmd(NodeCommand.CLEAR_FAULTS), rig.target(*a)])
        await rig.run(6 + (-(rig.tick + 6)) % 5, host=lambda k: [rig.target(*a)])
        assert faults_of(rig.last("Status")) == 0 and rig.tick % 5 == 0
        # an encoder without a value (NaN on the plant side, NoValue on the wire): zero torque at once
        q = rig.plant.sensors(0).angles_rad
        rig.encoder_override = [None, float(q[1]), float(q[2])]
        torque = await rig.step([rig.target(*a)])
        rig.encoder_override = None
        assert np.all(torque == 0.0)
        st = rig.last("Status")
        assert state_of(st) == NodeState.FAULT and faults_of(st) & Fault.SENSOR_FAULT
        assert rig.last("JointMeasured").values["Q1"] is None
        await rig.run(20, host=lambda k: [rig.target(*a)])
        assert all(np.all(t == 0.0) for t in rig.torques[-20:])
        assert s.node.summary.torque_nonfinite == 0


async def test_lockstep_run_is_bit_identical_for_a_seed(vchannel: str) -> None:
    logs = []
    for run in range(2):
        async with Session(f"{vchannel}-{run}") as s:
            rig = s.rig
            await rig.boot()
            await _track(rig, 0.07, 0.05, 60)
            rig.plant.apply_fault(FaultEvent(rig.tick, FaultKind.SEIZE, finger=0, joint=1))
            await _track(rig, 0.06, 0.07, 100)
            logs.append([(g.tick, g.acc.arbitration_id, tuple(sorted(g.acc.values.items()))) for g in rig.got])
    assert len(logs[0]) > 300
    assert logs[0] == logs[1]


async def test_run_is_safe_to_cancel_and_stop_before_run_returns(vchannel: str) -> None:
    bus = make_bus(f"virtual:{vchannel}")
    try:
        node = McuNode(bus, 3)
        task = asyncio.create_task(node.run())
        await asyncio.wait_for(node.ready.wait(), 5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        early = McuNode(bus, 3)
        early.stop()
        summary = await asyncio.wait_for(early.run(), 5)
        assert summary.sent["Heartbeat"] == 1 and summary.ticks == 0  # booted (announced), then stopped
    finally:
        bus.shutdown()
    with pytest.raises(ValueError, match=r"finger must be 1\.\.8"):
        McuNode(bus, 9)


async def test_seizure_seen_by_the_motion_residual_alone_is_resolved_too(vchannel: str) -> None:
    async with Session(vchannel) as s:
        rig = s.rig
        b, k_seize = await _seize_joint2_on_the_way_to_b(rig, ticks_after=300, transducer_stuck=True)
        seized = float(rig.plant.state.q_rad[0][1])
        first = next(g for g in rig.frames("Status") if g.acc.values["BlockedMask"])
        print(f"\nresidual-only detection: reported {first.tick - k_seize} ticks after the seizure")
        assert first.tick > k_seize + 25  # the residual needs 25 ticks (100 ms): it was not the transducer
        assert first.acc.values["BlockedMask"] == JointMask.JOINT2
        assert s.node.summary.ik_resolves == 1
        st, ang, _tip, _ = status_at(rig, rig.tick - 5)
        assert abs(q_of(ang)[1] - seized) < 2e-3
        # re-solved in time: the residual went quiet before it could be taken for a transducer fault
        assert state_of(st) == NodeState.OPERATIONAL and faults_of(st) == Fault.JOINT_BLOCKED
        assert IkStatus(int(st.values["IkStatus"] or 0)) == IkStatus.OK
        err = np.linalg.norm(rig.true_tip() - b)
        print(f"residual-only detection: tip {err * 1e3:.3f} mm from B with joints 1 and 3")
        assert err < 1.5e-3
        assert max(np.abs(t).max() for t in rig.torques) <= 0.5


async def test_trajectory_tracked_then_a_seizure_follows_what_stays_reachable_and_the_nearest_point_elsewhere(
    vchannel: str,
) -> None:
    """A tip trajectory streamed every host period: an arc, then joint 1 seizes and the path goes out of reach
    and back.

    Truth without the codec or the IK: the plant's joint angles through FK written out in this file, and the
    closed-form reachable set with joint 1 fixed (joints 2 and 3 free: the disk of radius 2l about M1, the
    paper's pattern 011; the stops of joints 2 and 3 do not cut it here) with its nearest point.
    """
    async with Session(vchannel) as s:
        rig = s.rig
        await rig.boot()
        await rig.run(5, host=lambda k: [rig.force()])
        centre, radius, n_arc = np.array([0.035, 0.07]), 0.025, 120
        start = xy_of(rig.last("TipReport"))
        arc = [centre + radius * np.array([math.cos(a), math.sin(a)])
               for a in np.linspace(-0.9 * math.pi, 0.2 * math.pi, n_arc)]
        lead_in = [start + (arc[0] - start) * (i + 1) / 25 for i in range(25)]  # reach the arc first
        targets = [*lead_in, *arc]
        sent: list[tuple[int, np.ndarray]] = []  # (tick, target): the k-th entry has E2E counter k
        tips: dict[int, np.ndarray] = {}
        k_seize: int | None = None
        m1 = np.zeros(2)

        def host(k: int) -> list[can.Message]:
            p = targets[min(len(sent), len(targets) - 1)]
            p = np.array([on_grid(p[0]), on_grid(p[1])])
            sent.append((k, p))
            return [rig.target(float(p[0]), float(p[1]))]

        while len(sent) < len(targets) + 2:
            if k_seize is None and len(sent) == len(targets):
                k_seize = rig.tick
                rig.plant.apply_fault(FaultEvent(k_seize, FaultKind.SEIZE, finger=0, joint=0))
                t1 = float(rig.plant.state.q_rad[0][0])
                m1 = L * np.array([math.sin(t1), math.cos(t1)])
                # out to 0.112 m from the base, 0.6 rad past link 1's direction (82 mm from M1 > 2l), and back
                here = targets[-1]
                far = 0.112 * np.array([math.sin(t1 + 0.6), math.cos(t1 + 0.6)])
                targets += [here + (far - here) * (i + 1) / 60 for i in range(60)] + [far] * 10
                targets += [far + (here - far) * (i + 1) / 60 for i in range(60)] + [here] * 5
            await rig.run(1, host=host)
            tips[rig.tick] = rig.true_tip()
        assert k_seize is not None

        def goal(p: np.ndarray) -> tuple[bool, np.ndarray]:
            d = p - m1
            r = float(np.hypot(*d))
            return (r <= 2 * L, p if r <= 2 * L else m1 + 2 * L * d / r)

        status_by_seq = {int(g.acc.values["TargetSeq"] or 0): g for g in rig.frames("Status")}
        report_at = {g.tick: g.acc for g in rig.frames("TipReport")}
        before, after = [], []
        n_unreachable = 0
        for seq, (k, p) in enumerate(sent[: len(targets)]):
            # every target's outcome is reported (a Status one host period later echoes its E2E counter)
            st = status_by_seq.get(seq % 256)
            assert st is not None, f"no Status for target {seq} (tick {k})"
            reach_tick = k + 6  # sent after SYNC(k), applied at SYNC(k+1), reached one host period later
            if seq < len(lead_in):
                continue
            if k < k_seize:
                before.append(float(np.hypot(*(tips[reach_tick] - p))))
                continue
            if k < k_seize + 10:  # the target in flight while the seizure is detected
                continue
            reachable, g = goal(p)
            n_unreachable += not reachable
            status = IkStatus(int(st.acc.values["IkStatus"] or 0))
            assert status == (IkStatus.OK if reachable else IkStatus.IMPOSSIBLE_BLOCKING), (seq, status)
            assert int(st.acc.values["BlockedMask"] or 0) == JointMask.JOINT1
            np.testing.assert_allclose(xy_of(report_at[st.tick]), g, atol=2e-4)
            after.append(float(np.hypot(*(tips[reach_tick] - g))))
        rms_before = math.sqrt(sum(e * e for e in before) / len(before))
        rms_after = math.sqrt(sum(e * e for e in after) / len(after))
        print(f"\narc: tip rms error {rms_before * 1e3:.3f} mm over {len(before)} targets before the seizure; "
              f"after it {rms_after * 1e3:.3f} mm against the target or its nearest reachable point "
              f"({len(after)} targets, {n_unreachable} unreachable)")
        assert 10 <= n_unreachable < len(after) - 10  # out of the blocked finger's reach and back
        assert rms_before < 0.6e-3  # measured 0.457 mm (a 36 mm/s arc)
        assert rms_after < 1.0e-3  # measured 0.594 mm
        assert max(np.abs(t).max() for t in rig.torques) <= 0.5
