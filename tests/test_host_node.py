"""The host node over a real python-can virtual bus, driven by a small driver that plays the plant's SYNC
and the fingers' frames (real codec frames; the fingers run the project's IK on the targets they get).

Truths are independent of the node: the scenario's numbers, the grasp geometry written out here, the
min-jerk closed form, the equilibrium equations, and the reachable sets of docs/explanation/algorithm.md.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, Fault, NodeCommand, NodeState
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.firmware_py.kinematics import solve
from cangrip.hil_sim.geometry import initial_configurations, stops_from_scenario
from cangrip.hil_sim.scenario import Scenario, Trajectory
from cangrip.host.forces import CONE_MARGIN, F_MIN_N
from cangrip.host.node import DECIDE_TOL_M, HostNode, HostSummary
from cangrip.host.planner import CONTACT_STIFFNESS_NPM

pytestmark = pytest.mark.usefixtures("no_leaks")

PROTO = dbc.load_protocol()
RATE = 250.0
L = 0.04
R_DISC = 0.025
B_RADIUS = 0.085
MASS = 0.1
HOST_CMDS = ("NodeCommand", "ConfigWrite", "TipTarget", "ForceSetpoint", "Obstacle")


# ---- independent geometry -------------------------------------------------------------------------


def axes(i: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Finger i (0-based) of n: base position, its local x and y axes in the world, polar angle."""
    a = math.pi + 2 * math.pi * i / n
    u = -np.array([math.cos(a), math.sin(a)])  # local +y: towards the centre
    return -B_RADIUS * u, np.array([u[1], -u[0]]), u, a


def expected_targets(pose: np.ndarray, n: int) -> np.ndarray:
    out = []
    c, s = math.cos(pose[2]), math.sin(pose[2])
    for i in range(n):
        base, ex, ey, a = axes(i, n)
        p_obj = R_DISC * np.array([math.cos(a), math.sin(a)])
        p = pose[:2] + np.array([c * p_obj[0] - s * p_obj[1], s * p_obj[0] + c * p_obj[1]])
        out.append([(p - base) @ ex, (p - base) @ ey])
    return np.array(out)


def min_jerk(delta: np.ndarray, t: float, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose and acceleration of a min-jerk rest-to-rest move by ``delta`` from t0 to t1."""
    tau = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / (t1 - t0) ** 2
    return s * delta, dds * delta


# ---- the driver -----------------------------------------------------------------------------------


@dataclass
class SimFinger:
    """One finger MCU as the host sees it on the bus: boot-up, ConfigAcks, start/stop, IK on targets."""

    n: int
    q: np.ndarray
    stops: tuple[tuple[float, float], ...]
    boots: bool = True
    heartbeats: bool = True
    refuse: dbc.ParamId | None = None
    state: NodeState = NodeState.BOOT
    faults: int = 0
    blocked: tuple[bool, bool, bool] = (False, False, False)
    last_seq: int = 0
    commands: list[tuple[int, str, dict[str, float | None]]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.enc = {b: PROTO.encoder(b, self.n) for b in
                    ("Status", "JointAngles", "JointMeasured", "TipReport", "Elbows", "ConfigAck", "Heartbeat")}

    def frame(self, base: str, values: dict[str, float | None], tick: int) -> can.Message:
        return self.enc[base].encode(values, timestamp=tick / RATE)

    def boot(self, tick: int) -> list[can.Message]:
        """Power-up (or reset): boot-up frame, then pre-operational with no target."""
        self.state, self.faults = NodeState.BOOT, 0
        msg = self.frame("Heartbeat", {"State": int(NodeState.BOOT), "Faults": 0}, tick)
        self.state = NodeState.PREOP
        return [msg]

    def handle(self, acc: Accepted, tick: int) -> list[can.Message]:
        self.commands.append((tick, acc.base, dict(acc.values)))
        v = acc.values
        if acc.base == "NodeCommand":
            cmd = NodeCommand(int(v["Command"] or 0))
            if cmd is NodeCommand.STOP:
                self.state = NodeState.PREOP
            elif cmd is NodeCommand.CLEAR_FAULTS:
                self.faults = 0
            elif cmd is NodeCommand.START and self.state is NodeState.PREOP:
                self.state = NodeState.OPERATIONAL
        elif acc.base == "ConfigWrite":
            pid = dbc.ParamId(int(v["ParamId"] or 0))
            res = ConfigResult.OUT_OF_RANGE if pid is self.refuse else ConfigResult.OK
            return [self.frame("ConfigAck", {"ParamId": int(pid), "Index": v["Index"], "Result": int(res),
                                             "Value": v["Value"]}, tick)]
        elif acc.base == "TipTarget" and self.state is NodeState.OPERATIONAL:
            x, y = float(v["X"] or 0.0), float(v["Y"] or 0.0)
            self.q = np.array(solve(tuple(self.q), L, (x, y), limits=self.stops, blocked=self.blocked).q)
            self.last_seq = acc.counter or 0
        return []

    def tick_frames(self, tick: int) -> list[can.Message]:
        out = []
        if tick % 5 == 0 and self.heartbeats:
            a = np.cumsum(self.q)
            pts = np.cumsum(L * np.stack([np.sin(a), np.cos(a)], axis=1), axis=0)
            mask = sum(1 << j for j, b in enumerate(self.blocked) if b)
            out += [
                self.frame("Status", {"State": int(self.state), "IkStatus": 0, "Faults": self.faults, "Limits": 0,
                                      "MovedPattern": 7 & ~mask, "BlockedMask": mask, "TargetSeq": self.last_seq,
                                      "Distance": 0.0}, tick),
                self.frame("JointAngles", {f"Theta{j + 1}": float(self.q[j]) for j in range(3)}, tick),
                self.frame("JointMeasured", {f"Q{j + 1}": float(self.q[j]) for j in range(3)}, tick),
                self.frame("TipReport", {"X": float(pts[2, 0]), "Y": float(pts[2, 1])}, tick),
                self.frame("Elbows", {"M1X": float(pts[0, 0]), "M1Y": float(pts[0, 1]), "M2X": float(pts[1, 0]),
                                      "M2Y": float(pts[1, 1])}, tick),
            ]
        if tick % 25 == 0 and self.heartbeats:
            out.append(self.frame("Heartbeat", {"State": int(self.state), "Faults": self.faults}, tick))
        return out

    def block(self, mask: tuple[bool, bool, bool]) -> None:
        self.blocked = mask
        self.faults |= int(Fault.JOINT_BLOCKED)


@dataclass
class Run:
    summary: HostSummary
    batches: dict[int, list[Accepted]]  # host tick -> the host's frames of that tick, in order
    fingers: list[SimFinger]
    rejected_by_driver: int


async def drive(vchannel: str, scenario: Scenario, n_ticks: int,
                on_tick: Callable[[int, list[SimFinger]], list[can.Message]] | None = None,
                fingers: list[SimFinger] | None = None, clock_mode: str = "lockstep", pace_s: float = 0.0,
                object_pose: tuple[float, float, float] | None = None, **options: object) -> Run:
    """Run HostNode against the driver for ``n_ticks`` SYNC ticks in lockstep: the driver waits for
    HostTick(k) on every host tick before the fingers answer and the next SYNC goes out."""
    q0 = initial_configurations(scenario)
    stops = stops_from_scenario(scenario)
    if fingers is None:
        fingers = [SimFinger(i + 1, q0[i].copy(), stops) for i in range(scenario.fingers.count)]
    host_bus, drv_bus = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    node = HostNode(host_bus, scenario, proto=PROTO, clock_mode=clock_mode, **options)  # type: ignore[arg-type]
    pose_enc = PROTO.encoder("ObjectPose")
    task = asyncio.create_task(node.run())
    sync = PROTO.encoder("SYNC")
    rx = PROTO.receiver(PROTO.names(HOST_CMDS, range(1, 9)) | {"HostTick"})
    batches: dict[int, list[Accepted]] = {}
    try:
        await asyncio.wait_for(node.ready.wait(), 5.0)
        async with AsyncBus(drv_bus, shutdown_bus=False) as abus:
            for f in fingers:
                if f.boots:
                    for m in f.boot(0):
                        await abus.send(m)
            for k in range(n_ticks):
                if pace_s:
                    await asyncio.sleep(pace_s)
                extra = on_tick(k, fingers) if on_tick is not None else []
                await abus.send(sync.encode({"Tick": k}, timestamp=k / RATE))
                if object_pose is not None and k % 5 == 0:  # as the plant: right after SYNC on host ticks
                    x, y, th = object_pose
                    extra.append(pose_enc.encode({"X": x, "Y": y, "Theta": th}, timestamp=k / RATE))
                for m in extra:
                    await abus.send(m)
                replies: list[can.Message] = []
                if k % 5 == 0:
                    batch = batches.setdefault(k, [])
                    while True:
                        msg = await abus.recv(timeout_s=10.0)
                        assert msg is not None, f"no HostTick({k}) from the host"
                        res = rx.receive(msg, now=k / RATE)
                        assert isinstance(res, Accepted), res
                        batch.append(res)
                        if res.base == "HostTick":
                            assert res.values["Tick"] == k
                            break
                        assert res.finger is not None
                        replies += fingers[res.finger - 1].handle(res, k)
                for f in fingers:
                    replies += f.tick_frames(k)
                for m in replies:
                    await abus.send(m)
        node.stop()
        summary = await asyncio.wait_for(task, 5.0)
    finally:
        node.stop()
        if not task.done():
            task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        host_bus.shutdown()
        drv_bus.shutdown()
    return Run(summary, batches, fingers, sum(rx.rejected.values()))


def scenario(**kw: object) -> Scenario:
    base = Scenario(duration_s=2.0)
    return dataclasses.replace(base, **kw)  # type: ignore[arg-type]


def cmds(f: SimFinger, base: str | None = None) -> list[tuple[int, str, dict[str, float | None]]]:
    return [c for c in f.commands if base is None or c[1] == base]


def pressed_targets(f: SimFinger) -> list[tuple[int, float, float]]:
    """(tick, X, Y) of each TipTarget a finger got, less the contact depth of that tick's ForceSetpoint: the
    host sets a target F_n / k inside the surface (planner.CONTACT_STIFFNESS_NPM), along the inward normal,
    which is the local +y axis of these bases as long as the object does not turn."""
    forces = {t: v for t, _, v in cmds(f, "ForceSetpoint")}
    out = []
    for t, _, v in cmds(f, "TipTarget"):
        fy = float(forces[t]["Fy"] or 0.0) if t in forces else 0.0
        out.append((t, float(v["X"] or 0.0), float(v["Y"] or 0.0) - fy / CONTACT_STIFFNESS_NPM))
    return out


def node_events(s: HostSummary, kind: str, finger: int | None = None) -> list[object]:
    return [e for e in s.events if e.kind == kind and (finger is None or e.finger == finger)]


# ---- boot -----------------------------------------------------------------------------------------


async def test_boot_sequence_stop_clear_config_then_start_after_every_ack(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))
    run = await drive(vchannel, sc, 60)
    for f in run.fingers:
        seq = [(b, v.get("Command"), v.get("ParamId")) for _, b, v in f.commands if b in ("NodeCommand", "ConfigWrite")]
        assert seq[0] == ("NodeCommand", NodeCommand.STOP, None)
        assert seq[1] == ("NodeCommand", NodeCommand.CLEAR_FAULTS, None)
        assert seq[2] == ("NodeCommand", NodeCommand.STOP, None)  # a finger latched in timeout needs two
        writes = [c for c in cmds(f, "ConfigWrite")]
        start_ticks = [t for t, b, v in cmds(f, "NodeCommand") if v["Command"] == NodeCommand.START]
        assert len(start_ticks) == 1 and seq[-1] == ("NodeCommand", NodeCommand.START, None)
        assert start_ticks[0] > max(t for t, _, _ in writes)  # start only after the acks came back
        by = {(int(v["ParamId"] or 0), int(v["Index"] or 0)): v["Value"] for _, _, v in writes}
        assert by[(int(dbc.ParamId.LINK_LENGTH), 0)] == pytest.approx(0.04)
        for j in (1, 2, 3):  # the scenario's stops, joint by joint
            assert by[(int(dbc.ParamId.JOINT_STOP_LO), j)] == pytest.approx(-2.6)
            assert by[(int(dbc.ParamId.JOINT_STOP_HI), j)] == pytest.approx(2.6)
            assert by[(int(dbc.ParamId.TORQUE_LIMIT), j)] == pytest.approx(0.5)
        # no set-point before the start; every host tick after it has one
        first_target = min(t for t, _, _ in cmds(f, "TipTarget"))
        assert first_target >= start_ticks[0]
        assert f.state is NodeState.OPERATIONAL
    assert all(v["arm"] == "running" for v in run.summary.fingers.values())
    assert run.summary.internal_errors == 0 and run.summary.rejected == {}


async def test_refused_configuration_is_never_started(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))
    q0 = initial_configurations(sc)
    stops = stops_from_scenario(sc)
    fingers = [SimFinger(i + 1, q0[i].copy(), stops, refuse=dbc.ParamId.OMEGA if i == 1 else None)
               for i in range(3)]
    run = await drive(vchannel, sc, 60, fingers=fingers)
    f2 = run.fingers[1]
    assert not [c for c in cmds(f2, "NodeCommand") if c[2]["Command"] == NodeCommand.START]
    assert not cmds(f2, "TipTarget") and f2.state is NodeState.PREOP
    (ev,) = node_events(run.summary, "config_failed", 2)
    assert "omega" in ev.detail and "out_of_range" in ev.detail  # type: ignore[attr-defined]
    assert run.summary.fingers[2]["arm"] == "failed"
    for f in (run.fingers[0], run.fingers[2]):
        assert f.state is NodeState.OPERATIONAL and cmds(f, "TipTarget")
    # the grasp goes on without finger 2: a decision with it out
    assert run.summary.decisions and run.summary.decisions[0].active == (True, False, True)


# ---- streaming ------------------------------------------------------------------------------------


async def test_targets_and_forces_follow_the_trajectory_and_balance_it(vchannel: str) -> None:
    delta = np.array([0.02, 0.01, 0.3])
    t0, t1 = 0.1, 0.5
    sc = scenario(duration_s=0.7, gravity=True,
                  trajectory=Trajectory(kind="line", delta=(0.02, 0.01, 0.3), start_s=t0, end_s=t1))
    run = await drive(vchannel, sc, 160)
    inertia = 0.5 * MASS * R_DISC**2
    checked = 0
    for k, batch in run.batches.items():
        names = [(a.base, a.finger) for a in batch]
        assert names[-1] == ("HostTick", None)  # HostTick closes every batch
        tips = {a.finger: a for a in batch if a.base == "TipTarget"}
        frc = {a.finger: a for a in batch if a.base == "ForceSetpoint"}
        if k < 20:  # boot (configuration, start) takes the first host ticks
            continue
        assert set(tips) == set(frc) == {1, 2, 3}, f"tick {k}: {names}"
        t = k / RATE + 0.02  # the plan one host period ahead: where the finger is at the next host tick
        pose, acc = min_jerk(delta, t, t0, t1)
        want = expected_targets(pose, 3)
        F = np.zeros(2)
        moment = 0.0
        c, s = math.cos(pose[2]), math.sin(pose[2])
        for i in range(3):
            tt, ff = tips[i + 1].values, frc[i + 1].values
            assert tt["Phi"] is None
            _, ex, ey, a = axes(i, 3)
            fw = float(ff["Fx"] or 0.0) * ex + float(ff["Fy"] or 0.0) * ey  # world force on the object
            p_obj = R_DISC * np.array([math.cos(a), math.sin(a)])
            p = np.array([c * p_obj[0] - s * p_obj[1], s * p_obj[0] + c * p_obj[1]])
            n_in = -p / R_DISC
            t_dir = np.array([-n_in[1], n_in[0]])
            # the contact point, pressed F_n / k along the inward normal (in the finger's base frame)
            depth = float(fw @ n_in) / CONTACT_STIFFNESS_NPM
            target = want[i] + depth * np.array([n_in @ ex, n_in @ ey])
            assert (tt["X"], tt["Y"]) == pytest.approx(tuple(target), abs=6e-6), f"tick {k} finger {i + 1}"
            assert fw @ n_in >= F_MIN_N - 2e-3  # the squeeze
            assert abs(fw @ t_dir) <= (1.0 - CONE_MARGIN) * 0.8 * (fw @ n_in) + 2e-3  # inside the margin
            F += fw
            moment += p[0] * fw[1] - p[1] * fw[0]
        # Newton-Euler with gravity along -y: sum F = m a - m g, sum p x F = I theta''
        np.testing.assert_allclose(F, MASS * acc[:2] + np.array([0.0, MASS * 9.81]), atol=2e-3)
        assert moment == pytest.approx(inertia * acc[2], abs=6e-5)
        checked += 1
    assert checked >= 25
    assert run.summary.setpoints_infeasible == 0 and run.summary.decisions == []


# ---- supervision ----------------------------------------------------------------------------------


async def test_heartbeat_timeout_within_three_periods_and_one_tick(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))

    def silence(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 101:
            fingers[1].heartbeats = False  # last heartbeat (and status) at tick 100
        if k == 250:
            fingers[1].heartbeats = True  # it comes back (as after a bus-off): marked, not resumed
        return []

    run = await drive(vchannel, sc, 320, on_tick=silence)
    (ev,) = node_events(run.summary, "lost", 2)
    dt = ev.t_s - 100 / RATE  # type: ignore[attr-defined]
    assert 0.3 < dt <= 0.3 + 1 / RATE + 1e-9
    lost_tick = ev.tick  # type: ignore[attr-defined]
    later = [t for t, _, _ in run.fingers[1].commands if t > lost_tick]
    assert later == []  # a lost finger gets no set-points, and is not re-armed when it comes back
    assert node_events(run.summary, "recovered", 2) and run.summary.fingers[2]["arm"] == "lost"
    (d,) = run.summary.decisions
    assert d.active == (True, False, True) and d.tick >= lost_tick and "finger 2" in d.trigger


async def test_boot_deadline_reports_a_finger_that_never_appears(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))
    q0 = initial_configurations(sc)
    stops = stops_from_scenario(sc)
    fingers = [SimFinger(i + 1, q0[i].copy(), stops, boots=i != 2, heartbeats=i != 2) for i in range(3)]
    run = await drive(vchannel, sc, 300, fingers=fingers)
    (ev,) = node_events(run.summary, "boot_missing", 3)
    assert 1.0 < ev.t_s <= 1.0 + 1 / RATE + 1e-9  # type: ignore[attr-defined]
    assert run.fingers[2].commands == []  # nothing sent to a finger that never appeared
    assert run.summary.decisions[0].active == (True, True, False)
    assert run.summary.decisions[0].tick >= ev.tick  # type: ignore[attr-defined]


async def test_reset_is_flagged_and_rearmed_never_resumed_silently(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))

    def reset(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        return fingers[0].boot(k) if k == 151 else []

    run = await drive(vchannel, sc, 300, on_tick=reset)
    (ev,) = node_events(run.summary, "reset", 1)
    assert ev.tick == 151  # type: ignore[attr-defined]
    after = [(t, b, v) for t, b, v in run.fingers[0].commands if t > 151]
    mgmt = [(b, v.get("Command")) for _, b, v in after if b in ("NodeCommand", "ConfigWrite")]
    assert mgmt[0] == ("NodeCommand", NodeCommand.STOP) and mgmt[1] == ("NodeCommand", NodeCommand.CLEAR_FAULTS)
    assert mgmt[-1] == ("NodeCommand", NodeCommand.START)
    n_writes = len(cmds(run.fingers[0], "ConfigWrite"))
    assert sum(1 for b, _ in mgmt if b == "ConfigWrite") == n_writes // 2  # the whole configuration again
    start_tick = max(t for t, b, v in after if b == "NodeCommand" and v["Command"] == NodeCommand.START)
    assert not [t for t, b, _ in after if b == "TipTarget" and t < start_tick]  # not streamed until restarted
    assert run.fingers[0].state is NodeState.OPERATIONAL
    acts = [d.active for d in run.summary.decisions]
    assert (False, True, True) in acts and acts[-1] == (True, True, True)  # out while re-armed, then back
    assert run.summary.fingers[1]["resets"] == 1 and run.summary.fingers[1]["arm_cycles"] == 2


# ---- fault decisions ------------------------------------------------------------------------------


def m1_reach_scale(q1: float, dx_total: float, tol: float = DECIDE_TOL_M) -> float:
    """Joint 1 of finger 1 (left, base frame +y = world +x) blocked at q1: its tip reaches the disc of
    radius 2l about M1 = l (sin q1, cos q1) (docs/explanation/algorithm.md); the target (0, 0.06 + dx) stays in it while
    dx <= dx_max. Returns the largest fraction of dx_total it can follow."""
    m1 = L * np.array([math.sin(q1), math.cos(q1)])
    dx_max = math.sqrt((2 * L + tol) ** 2 - m1[0] ** 2) + m1[1] - 0.06
    return dx_max / dx_total


@pytest.mark.parametrize(("mask", "dx", "action"), [
    ((True, False, False), 0.01, "continue"),
    ((True, False, False), 0.03, "replan"),
    ((False, True, True), 0.02, "hold"),
])
async def test_blocked_joint_gets_the_decision_the_reachable_set_gives(
        vchannel: str, mask: tuple[bool, bool, bool], dx: float, action: str) -> None:
    sc = scenario(duration_s=1.2, gravity=True,
                  trajectory=Trajectory(kind="line", delta=(dx, 0.0, 0.0), start_s=0.4, end_s=1.0))
    q1 = float(initial_configurations(sc)[0][0])
    s_star = m1_reach_scale(q1, dx)
    if action == "continue":
        assert s_star >= 1.0  # the whole move stays in the reachable disc
    elif action == "replan":
        assert 0.05 < s_star < 1.0
    # joints 2-3 blocked: the tip stays at |tip| = 0.06 from the base (the circle |M3|); the target
    # (0, 0.06 + s dx) leaves it by s dx >= 0.05 * 0.02 = 1 mm > 0.25 mm for every useful scale: HOLD

    def seize(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 50:  # at rest (t = 0.2 s < start 0.4 s)
            fingers[0].block(mask)
        return []

    run = await drive(vchannel, sc, 280, on_tick=seize)
    (d,) = run.summary.decisions
    assert d.action == action, d.reason
    assert "finger 1" in d.trigger and "blocked" in d.trigger
    assert 50 < d.tick <= 60
    assert d.f_max_n[0] == pytest.approx(5.0) and d.f_max_n[1] == pytest.approx(10.0)
    if action == "replan":
        assert s_star - 2e-3 <= d.scale <= s_star + 1e-9
    tips = [(t, y) for t, _, y in pressed_targets(run.fingers[0]) if t > d.tick]
    last_y = tips[-1][1]  # finger 1's target at the end (after the move), on the surface
    want_dx = {"continue": dx, "replan": s_star * dx, "hold": 0.0}[action]
    assert last_y - 0.06 == pytest.approx(want_dx, abs={"replan": 2e-3 * dx + 1e-5}.get(action, 1e-5))


@pytest.mark.parametrize("anchor", ["measured", "plan"])
async def test_hold_keeps_the_object_where_it_was_measured(vchannel: str, anchor: str) -> None:
    """The plant reports the object 0.1 mm above the plan: a HOLD (joints 2-3 of finger 1 seized) keeps it
    there, so every finger's target is the contact of the measured pose, not of the plan's."""
    sc = scenario(duration_s=1.2, trajectory=Trajectory(kind="line", delta=(0.02, 0.0, 0.0), start_s=0.4, end_s=1.0))
    measured = (0.0, 1e-4, 0.0)

    def seize(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 50:
            fingers[0].block((False, True, True))
        return []

    run = await drive(vchannel, sc, 150, on_tick=seize, object_pose=measured, anchor=anchor)
    (d,) = run.summary.decisions
    assert d.action == "hold", d.reason
    want = expected_targets(np.array(measured if anchor == "measured" else (0.0, 0.0, 0.0)), 3)
    for i, f in enumerate(run.fingers):
        tips = [(x, y) for t, x, y in pressed_targets(f) if t > d.tick]
        assert tips
        for xy in tips:
            assert xy == pytest.approx(tuple(want[i]), abs=6e-6)
    assert run.summary.max_pose_error_m == pytest.approx(1e-4, abs=1e-5)


async def test_one_finger_left_against_gravity_releases_with_a_force_ramp_then_stop(vchannel: str) -> None:
    """Fingers 2 and 3 lost with gravity on: finger 1 alone (normal along world +x) would have to push
    with m g along +y, 90 degrees off its normal, outside its 38.7-degree friction cone: no equilibrium,
    so RELEASE: its force set-point ramps to zero, then it is stopped."""
    sc = scenario(gravity=True, trajectory=Trajectory(kind="hold"))

    def lose(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 101:
            fingers[1].heartbeats = fingers[2].heartbeats = False
        return []

    run = await drive(vchannel, sc, 300, on_tick=lose)
    d = run.summary.decisions[-1]
    assert d.action == "release" and d.active == (True, False, False), d.reason
    f1 = run.fingers[0]
    forces = [(t, math.hypot(float(v["Fx"] or 0.0), float(v["Fy"] or 0.0)))
              for t, b, v in f1.commands if b == "ForceSetpoint" and t >= d.tick]
    mags = [m for _, m in forces]
    assert mags[0] > 0.3 and all(b <= a + 1e-3 for a, b in itertools.pairwise(mags))  # ramps down
    assert len(forces) == math.ceil(0.25 / 0.02)  # over the 0.25 s ramp: factors 1, 0.92, ..., 0.04
    stops = [t for t, b, v in f1.commands if b == "NodeCommand" and v["Command"] == NodeCommand.STOP]
    assert stops and stops[-1] > forces[-1][0]
    assert not [t for t, b, _ in f1.commands if b in ("TipTarget", "ForceSetpoint") and t > stops[-1]]
    assert f1.state is NodeState.PREOP and run.summary.mode == "released"


async def test_realtime_decides_off_the_loop_and_keeps_streaming(vchannel: str) -> None:
    """Real-time mode: the HOLD of the joints-2-3 case comes from the executor; meanwhile (and after) every
    host tick still carries every finger's set-points."""
    sc = scenario(duration_s=1.2, gravity=True,
                  trajectory=Trajectory(kind="line", delta=(0.02, 0.0, 0.0), start_s=0.4, end_s=1.0))

    def seize(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 50:
            fingers[0].block((False, True, True))
        return []

    run = await drive(vchannel, sc, 250, on_tick=seize, clock_mode="realtime", pace_s=1 / RATE)
    (d,) = run.summary.decisions
    assert d.action == "hold", d.reason
    assert d.applied_tick > d.tick  # it took effect later: the loop did not wait for it
    for k, batch in run.batches.items():
        if k >= 20:
            assert {a.finger for a in batch if a.base == "TipTarget"} == {1, 2, 3}, k
    last = pressed_targets(run.fingers[0])[-1]
    assert last[2] == pytest.approx(0.06, abs=1e-5)  # held: the object never moved
    assert run.summary.frozen_ticks >= 1


async def test_realtime_repeats_the_last_setpoints_while_deciding_mid_move(vchannel: str) -> None:
    """Seized mid-move in real-time mode: from the request until the decision takes effect, every finger
    gets exactly the set-points of the host tick before the request (the object kept still), although the
    plan was moving."""
    sc = scenario(duration_s=1.2, trajectory=Trajectory(kind="line", delta=(0.02, 0.0, 0.0), start_s=0.1,
                                                        end_s=1.1))

    def seize(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k == 100:  # t = 0.4 s, the object moving at about 30 mm/s
            fingers[0].block((False, True, True))
        return []

    run = await drive(vchannel, sc, 260, on_tick=seize, clock_mode="realtime", pace_s=1 / RATE)
    (d,) = run.summary.decisions
    assert d.applied_tick > d.tick  # it takes effect at a later host tick than it was asked
    for f in run.fingers:
        tips = {t: (v["X"], v["Y"]) for t, b, v in f.commands if b == "TipTarget"}
        frc = {t: (v["Fx"], v["Fy"]) for t, b, v in f.commands if b == "ForceSetpoint"}
        assert tips[d.tick - 5] != tips[d.tick - 10]  # the plan was moving
        for t in range(d.tick, d.applied_tick, 5):  # from the request on: the set-points of the tick before
            assert tips[t] == tips[d.tick - 5] and frc[t] == frc[d.tick - 5], t


# ---- bad frames -----------------------------------------------------------------------------------


async def test_bad_frames_are_counted_and_never_stop_the_loop(vchannel: str) -> None:
    sc = scenario(trajectory=Trajectory(kind="hold"))
    status1 = PROTO.info("Status", 1).frame_id
    hb2 = PROTO.info("Heartbeat", 2).frame_id

    def garbage(k: int, fingers: list[SimFinger]) -> list[can.Message]:
        if k != 40:
            return []
        return [
            can.Message(arbitration_id=status1, data=b"\x02\x00", is_extended_id=False),  # too short
            can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False),  # unknown id
            can.Message(arbitration_id=hb2, data=b"\x09\x00\x00", is_extended_id=False),  # State 9: no such
            can.Message(arbitration_id=hb2, data=b"\x02\x00\x00", is_extended_id=True),  # extended
            can.Message(arbitration_id=status1, is_remote_frame=True, dlc=8, is_extended_id=False),
            can.Message(is_error_frame=True),
        ]

    run = await drive(vchannel, sc, 80, on_tick=garbage)
    s = run.summary
    assert s.internal_errors == 0
    assert set(run.batches) == set(range(0, 80, 5))  # every HostTick came
    assert sum(s.rejected.values()) == 6, s.rejected
    assert s.rejected.get("wrong_length") == 1 and s.rejected.get("unknown_id") == 1
    assert s.fingers[2]["state"] == "operational"  # the bad heartbeat changed nothing
