"""PlantNode over real python-can virtual buses, driven by a test driver playing the MCUs and the host.

The driver sends real ActuatorTorque / HostTick / FaultInject frames built by the codec; the truth the
node's frames are checked against is the same plant driven directly (no bus) with the decoded torques.
"""

from __future__ import annotations

import asyncio
import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.transport import make_bus
from cangrip.hil_sim.plant import FaultEvent, FaultKind
from cangrip.hil_sim.plant_map import build_plant
from cangrip.hil_sim.plant_node import PlantNode, PlantSummary
from cangrip.hil_sim.scenario import ObjectSetup, Scenario, ScheduledFault

pytestmark = pytest.mark.usefixtures("no_leaks")

PROTO = dbc.load_protocol()
DELTA_NM = np.array([0.01, 0.01, 0.01])  # constant torque above the holding torques, N*m


def decoded_torques(tau: np.ndarray) -> np.ndarray:
    """What the plant receives for ``tau``: the values of real ActuatorTorque frames decoded by the DBC."""
    out = np.empty_like(tau)
    for i, t in enumerate(tau):
        res = PROTO.decode(PROTO.encoder("ActuatorTorque", i + 1).encode({"T1": t[0], "T2": t[1], "T3": t[2]}))
        assert isinstance(res, dbc.Accepted)
        out[i] = [res.values["T1"], res.values["T2"], res.values["T3"]]
    return out


@dataclass
class Driver:
    """Plays the 3 MCUs (an ActuatorTorque_Fi on each Encoders_Fi) and the host (HostTick(k) on host ticks),
    recording every frame it receives; hooks let a test skip, corrupt or add frames."""

    tau: np.ndarray
    skip_torque: Callable[[int, int], bool] = lambda tick, finger: False
    on_sync: Callable[[int, AsyncBus], None] | None = None
    corrupt: bool = False
    send_host: bool = True
    host_every: int = 5
    frames: list[tuple[int, bytes]] = field(default_factory=list)
    decoded: list[dbc.Accepted | dbc.Rejected] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.enc = [PROTO.encoder("ActuatorTorque", f) for f in (1, 2, 3)]
        self.host = PROTO.encoder("HostTick")
        self.tick = -1

    async def serve(self, *buses: can.BusABC) -> None:
        abuses = [AsyncBus(b, shutdown_bus=False) for b in buses]
        try:
            await asyncio.gather(*(self._serve(ab, abuses[0]) for ab in abuses))
        finally:
            for ab in abuses:
                await ab.aclose()

    async def _serve(self, ab: AsyncBus, ctl: AsyncBus) -> None:
        async for m in ab:
            self.frames.append((m.arbitration_id, bytes(m.data)))
            res = PROTO.decode(m)
            self.decoded.append(res)
            if not isinstance(res, dbc.Accepted):
                continue
            if res.base == "SYNC":
                self.tick = int(res.values["Tick"] or 0)
                if self.on_sync is not None:
                    self.on_sync(self.tick, ctl)
                if self.send_host and self.tick % self.host_every == 0:
                    ctl.send_nowait(self.host.encode({"Tick": self.tick}))
            elif res.base == "Encoders":
                i = (res.finger or 1) - 1
                if self.skip_torque(self.tick, i):
                    continue
                t = self.tau[i]
                msg = self.enc[i].encode({"T1": t[0], "T2": t[1], "T3": t[2]})
                if self.corrupt and i == 0:
                    self._send_bad(ab, msg)
                ab.send_nowait(msg)

    def _send_bad(self, ab: AsyncBus, good: can.Message) -> None:
        """Before each valid frame of finger 1: a wrong-CRC copy with other torques, a 7-byte copy, an
        unknown id, and a valid frame of another node (a Status, not for the plant)."""
        bad_crc = copy.deepcopy(good)
        bad_crc.data[2] ^= 0x55  # torque bytes changed, CRC byte left as it was
        short = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data[:7]), dlc=7,
                            is_extended_id=False, check=False)
        unknown = can.Message(arbitration_id=0x7F0, data=b"\x01\x02", is_extended_id=False)
        status = PROTO.encoder("Status", 1).encode({"State": 2, "IkStatus": 0, "Faults": 0, "Limits": 0,
                                                     "MovedPattern": 0, "BlockedMask": 0, "TargetSeq": 0,
                                                     "Distance": 0.0})
        for m in (bad_crc, short, unknown, status):
            ab.send_nowait(m)


async def run_node(vchannel: str, scenario: Scenario, driver: Driver, *, split: bool = False,
                   **node_kw: object) -> PlantSummary:
    """Run a PlantNode against ``driver`` on fresh virtual channels; return the node's summary."""
    nb = make_bus(f"virtual:{vchannel}")
    db = make_bus(f"virtual:{vchannel}")
    ios = (make_bus(f"virtual:{vchannel}-io"), make_bus(f"virtual:{vchannel}-io")) if split else None
    try:
        node = PlantNode(nb, scenario, io_bus=ios[0] if ios else None, **node_kw)  # type: ignore[arg-type]
        task = asyncio.create_task(driver.serve(db, *( [ios[1]] if ios else [])))
        await asyncio.sleep(0)
        summary = await node.run()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return summary
    finally:
        for b in (nb, db, *(ios or ())):
            b.shutdown()


def scenario(duration_s: float = 0.2, seed: int = 1, faults: list[ScheduledFault] | None = None) -> Scenario:
    return Scenario(duration_s=duration_s, seed=seed, faults=faults or [])


def direct_plant_readings(sc: Scenario, tau_per_tick: Callable[[int], np.ndarray],
                          faults: Sequence[FaultEvent] = ()) -> tuple[list[list[np.ndarray]], list[np.ndarray]]:
    """The same plant without a bus: per tick the sensor angles of every finger, and the true q."""
    plant, _, _ = build_plant(sc)
    plant.schedule(faults)
    angles, q = [], []
    for k in range(round(sc.duration_s * sc.control_rate_hz)):
        angles.append([plant.sensors(i).angles_rad.copy() for i in range(plant.n)])
        q.append(plant.state.q_rad)
        plant.step(list(tau_per_tick(k)))
    return angles, q


def encoder_values(driver: Driver) -> dict[tuple[int, int], np.ndarray]:
    """(tick, finger index) -> decoded Q1..Q3 (NaN for no value) of the Encoders frames the driver saw."""
    out: dict[tuple[int, int], np.ndarray] = {}
    tick = -1
    for r in driver.decoded:
        if isinstance(r, dbc.Accepted) and r.base == "SYNC":
            tick = int(r.values["Tick"] or 0)
        elif isinstance(r, dbc.Accepted) and r.base == "Encoders":
            out[(tick, (r.finger or 1) - 1)] = np.array(
                [np.nan if r.values[f"Q{j}"] is None else r.values[f"Q{j}"] for j in (1, 2, 3)], dtype=float)
    return out


def holding(sc: Scenario) -> np.ndarray:
    return np.asarray(build_plant(sc)[1].holding_torques)


# ------------------------------------------------------------------------------------------ tests
async def test_frames_decode_in_tick_order_and_match_the_plant_driven_directly(vchannel: str) -> None:
    sc = scenario(0.2)
    tau = holding(sc) + DELTA_NM
    drv = Driver(tau)
    s = await run_node(vchannel, sc, drv)
    n_ticks = 50
    assert s.ticks == n_ticks and s.missing_torque == [0, 0, 0] and s.deadline_waits == 0
    assert s.missing_host_ticks == 0 and s.rejected == {} and s.saturated == {}
    # every frame decodes through the DBC
    assert all(isinstance(r, dbc.Accepted) for r in drv.decoded), [r for r in drv.decoded if not isinstance(
        r, dbc.Accepted)][:3]
    # tick structure: SYNC(k), then TipForce/Encoders of each finger, ObjectPose on host ticks
    per_tick: dict[int, list[str]] = {}
    tick = -1
    for r in drv.decoded:
        assert isinstance(r, dbc.Accepted)
        if r.base == "SYNC":
            assert r.values["Tick"] == tick + 1
            tick += 1
            per_tick[tick] = []
        else:
            per_tick[tick].append(r.name)
    assert sorted(per_tick) == list(range(n_ticks))
    for k, names in per_tick.items():
        names = [x for x in names if not x.startswith("PlantEvent")]
        want = [f"{b}_F{f}" for f in (1, 2, 3) for b in ("TipForce", "Encoders")]
        assert names == want + (["ObjectPose"] if k % 5 == 0 else []), (k, names)
    # the encoder values are the plant's readings under the decoded torques, to the DBC's resolution
    angles, _ = direct_plant_readings(sc, lambda k: decoded_torques(tau))
    got = encoder_values(drv)
    lsb = 1e-4
    for k in range(n_ticks):
        for i in range(3):
            assert np.allclose(got[(k, i)], angles[k][i], rtol=0, atol=lsb / 2 + 1e-12), (k, i)
    # and they moved: the torques are not the holding ones
    assert abs(got[(n_ticks - 1, 0)][2] - got[(0, 0)][2]) > 0.01


async def test_same_seed_bit_identical_other_seed_differs(vchannel: str) -> None:
    sc = scenario(0.12)
    tau = holding(sc) + DELTA_NM
    runs: list[list[tuple[int, bytes]]] = []
    for seed in (7, 7, 8):
        drv = Driver(tau)
        await run_node(f"{vchannel}-{len(runs)}", scenario(0.12, seed), drv)
        runs.append(drv.frames)
    assert len(runs[0]) > 30 * 7
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    # the difference is sensor noise: the same frames in the same order, other Encoders/TipForce bytes
    assert [f[0] for f in runs[0]] == [f[0] for f in runs[2]]
    diff_ids = {a[0] for a, b in zip(runs[0], runs[2], strict=True) if a != b}
    assert diff_ids and all(PROTO.by_id(i).base in ("Encoders", "TipForce")  # type: ignore[union-attr]
                            for i in diff_ids)


async def test_scheduled_seizure_stops_the_joint_at_its_tick(vchannel: str) -> None:
    k_seize = 50  # at_s 0.2 s * 250 Hz
    sc = scenario(0.4, faults=[ScheduledFault(at_s=0.2, kind="seize", finger=2, joint=2)])
    tau = holding(sc) + DELTA_NM  # 0.01 N*m above holding: far below the 2 N*m breakaway
    drv = Driver(tau)
    s = await run_node(vchannel, sc, drv)
    assert s.faults_applied == [{"tick": k_seize, "kind": "seize", "finger": 2, "joint": 2, "source": "schedule"}]
    # the truth: the angle is bit-for-bit constant from the reading of tick k+1 on
    q = {r.tick: np.array(r.q_rad) for r in s.truth}
    after = [t for t in q if t > k_seize]
    assert all(q[t][1, 1] == q[after[0]][1, 1] for t in after)
    assert abs(q[k_seize][1, 1] - q[0][1, 1]) > 0.05  # it was moving before
    assert abs(q[max(q)][0, 1] - q[k_seize][0, 1]) > 0.05  # the same joint of finger 1 keeps moving
    # the encoder frames: the seized joint stays within noise (+-1.5 count of 2 pi / 2^14) of its angle
    enc = encoder_values(drv)
    count = 2 * np.pi / 2**14
    held = q[after[0]][1, 1]
    for k in range(k_seize + 1, 100):
        assert abs(enc[(k, 1)][1] - held) <= 1.5 * count + 1e-4, k
    moved = abs(enc[(k_seize, 1)][1] - enc[(0, 1)][1])
    assert moved > 100 * count
    # the PlantEvent frame names it, with its tick
    evs = [r.values for r in drv.decoded if isinstance(r, dbc.Accepted) and r.base == "PlantEvent"]
    assert {"Event": 4, "Finger": 2, "Joint": 2, "Kind": 1, "Tick": k_seize} in evs


async def test_faultinject_frame_takes_effect_at_the_next_tick(vchannel: str) -> None:
    sc = scenario(0.3)
    tau = holding(sc) + DELTA_NM
    fi = PROTO.encoder("FaultInject")
    k_sent = 30

    def inject(tick: int, ctl: AsyncBus) -> None:
        if tick == k_sent:  # seize finger 1 joint 3, in the host's batch of tick 30
            ctl.send_nowait(fi.encode({"Finger": 1, "Joint": 3, "Kind": int(dbc.FaultKind.SEIZE), "Param": 0.0}))

    drv = Driver(tau, on_sync=inject)
    s = await run_node(vchannel, sc, drv)
    assert s.fault_frames == 1
    assert s.faults_applied == [{"tick": k_sent + 1, "kind": "seize", "finger": 1, "joint": 3, "source": "frame"}]
    # the same plant with the fault scheduled at tick 31 gives the same truth
    _, q_direct = direct_plant_readings(sc, lambda k: decoded_torques(tau),
                                        [FaultEvent(k_sent + 1, FaultKind.SEIZE, 0, 2)])
    for r in s.truth:
        assert np.array_equal(np.array(r.q_rad), q_direct[r.tick]), r.tick
    q = {r.tick: np.array(r.q_rad) for r in s.truth}
    assert q[35][0, 2] == q[max(q)][0, 2] and q[30][0, 2] != q[35][0, 2]


async def test_missing_torque_frames_are_counted_and_the_last_torque_held(vchannel: str) -> None:
    sc = scenario(0.3)
    tau = holding(sc) + DELTA_NM
    k_off = 20  # finger 1 stops sending from tick 20 on
    drv = Driver(tau, skip_torque=lambda tick, i: i == 0 and tick >= k_off)
    s = await run_node(vchannel, sc, drv, deadline_s=0.3)  # generous: preemption here reaches 0.1 s
    assert s.missing_torque == [75 - k_off, 0, 0]
    # after 3 deadlines in a row finger 1 counts as silent: the plant stops waiting for it
    assert s.deadline_waits == 3 and s.silent == [{"tick": k_off + 2, "node": "finger1", "silent": True}]
    dec = decoded_torques(tau)
    _, q_direct = direct_plant_readings(sc, lambda k: dec)  # the last torque held
    _, q_zero = direct_plant_readings(sc, lambda k: dec if k < k_off else np.vstack([np.zeros(3), dec[1:]]))
    for r in s.truth:
        assert np.array_equal(np.array(r.q_rad), q_direct[r.tick]), r.tick
    last = s.truth[-1]
    assert not np.allclose(np.array(last.q_rad)[0], q_zero[last.tick][0], atol=1e-3)  # not dropped to 0


async def test_bad_frames_are_counted_and_harmless(vchannel: str) -> None:
    sc = scenario(0.12)
    tau = holding(sc) + DELTA_NM
    clean = Driver(tau)
    await run_node(f"{vchannel}-clean", sc, clean)
    bad = Driver(tau, corrupt=True)
    s = await run_node(vchannel, sc, bad)
    n = 30
    assert s.rejected == {"e2e_crc": n, "wrong_length": n, "unknown_id": n}
    assert s.ignored == n  # the Status frames: valid, not for the plant
    assert s.missing_torque == [0, 0, 0] and s.deadline_waits == 0
    plant_ids = {m.frame_id for m in PROTO.messages.values() if m.sender == "Plant"}
    assert [f for f in bad.frames if f[0] in plant_ids] == clean.frames


async def test_split_layout_puts_plant_io_on_its_own_bus(vchannel: str) -> None:
    sc = scenario(0.1)
    tau = holding(sc) + DELTA_NM
    drv = Driver(tau)
    s = await run_node(vchannel, sc, drv, split=True)
    assert s.ticks == 25 and s.missing_torque == [0, 0, 0] and s.missing_host_ticks == 0
    assert s.frames_sent["SYNC"] == 50  # on both buses
    # the driver's first bus is the control bus: it saw SYNC and ObjectPose but no sensor frames
    bases = [r.base for r in drv.decoded if isinstance(r, dbc.Accepted)]
    assert bases.count("SYNC") == 50 and bases.count("ObjectPose") == 5 and bases.count("Encoders") == 75


async def test_realtime_mode_runs_every_tick_and_reports_lateness(vchannel: str) -> None:
    sc = scenario(0.1)
    drv = Driver(holding(sc) + DELTA_NM)
    s = await run_node(vchannel, sc, drv, mode="realtime")
    assert s.ticks == 25 and s.mode == "realtime"
    assert set(s.lateness_s) == {"p50", "p99", "max"}
    syncs = [r.values["Tick"] for r in drv.decoded if isinstance(r, dbc.Accepted) and r.base == "SYNC"]
    assert syncs == list(range(25))


async def test_realtime_ticks_never_start_before_their_deadline(vchannel: str) -> None:
    # the last spin_s of a tick is a yielding wait on the clock: it returns at the deadline, not before
    sc = scenario(0.1)
    drv = Driver(holding(sc) + DELTA_NM)
    s = await run_node(vchannel, sc, drv, mode="realtime", spin_s=0.004)
    assert s.ticks == 25 and s.lateness_s["p50"] >= 0.0


async def test_a_late_realtime_tick_still_gets_the_answers_to_its_frames(vchannel: str) -> None:
    # every tick starts after its deadline (the hook blocks for more than a period): the plant must still
    # let the MCUs answer the tick's sensor frames before integrating it, so no torque is missing
    sc = scenario(0.1)
    drv = Driver(holding(sc) + DELTA_NM)

    async def block(_k: int) -> bool:
        time.sleep(1.5 / sc.control_rate_hz)  # a blocking 1.5 periods: the tick is late, whatever the clock
        return True

    s = await run_node(vchannel, sc, drv, mode="realtime", before_tick=block)
    assert s.ticks == 25 and s.late_ticks >= 24
    assert s.missing_torque == [0, 0, 0]


def test_spin_s_must_be_a_finite_non_negative_number() -> None:
    sc = scenario(0.1)
    bus = make_bus("virtual:spin-check")
    try:
        for bad in (-0.001, math.nan, math.inf):
            with pytest.raises(ValueError, match="spin_s"):
                PlantNode(bus, sc, spin_s=bad)
    finally:
        bus.shutdown()


async def test_stop_ends_the_run_early(vchannel: str) -> None:
    sc = scenario(10.0)
    drv = Driver(holding(sc))
    nb = make_bus(f"virtual:{vchannel}")
    db = make_bus(f"virtual:{vchannel}")
    try:
        node = PlantNode(nb, sc)
        task = asyncio.create_task(drv.serve(db))

        def stop_at(tick: int, ctl: AsyncBus) -> None:
            if tick == 20:
                node.stop()

        drv.on_sync = stop_at
        s = await node.run()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    finally:
        nb.shutdown()
        db.shutdown()
    # stopped during tick 20 (SYNC(20) sent, no step): 20 steps, and no frame counted missing
    assert s.stopped and s.ticks == 20 and s.frames_sent["SYNC"] == 21
    assert s.missing_torque == [0, 0, 0] and s.deadline_waits == 0


async def test_angles_beyond_the_dbc_range_saturate_and_are_counted(vchannel: str) -> None:
    sc = scenario(0.8)
    drv = Driver(holding(sc) + np.array([0.03, -0.02, 0.01]))  # the fingers let go and spin
    s = await run_node(vchannel, sc, drv)
    enc = encoder_values(drv)
    q_max = 3.2767  # the Encoders signals' DBC range, rad
    beyond = [(r.tick, i, j) for r in s.truth for i in range(3) for j in range(3) if abs(r.q_rad[i][j]) > q_max + 0.01]
    assert beyond, "the test needs angles beyond the range"
    for tick, i, j in beyond:
        q = s.truth[tick // 5].q_rad[i][j]
        assert enc[(tick, i)][j] == math.copysign(q_max, q)
    assert sum(s.saturated.values()) >= len(beyond)
    assert all(k.startswith("Encoders_F") for k in s.saturated)


async def test_a_silent_node_is_waited_for_three_times_then_not_until_it_sends_again(vchannel: str) -> None:
    sc = scenario(0.3)
    tau = holding(sc) + DELTA_NM
    drv = Driver(tau, skip_torque=lambda tick, i: i == 1 and 20 <= tick < 40, send_host=False)
    s = await run_node(vchannel, sc, drv, deadline_s=0.3)
    assert s.missing_torque == [0, 20, 0] and s.missing_host_ticks == 15
    # the host is silent after its 3rd host tick (tick 10), finger 2 after tick 22, back at tick 40
    assert s.silent == [{"tick": 10, "node": "host", "silent": True},
                        {"tick": 22, "node": "finger2", "silent": True},
                        {"tick": 40, "node": "finger2", "silent": False}]
    assert s.deadline_waits == 3 + 3


async def test_run_is_safe_to_cancel(vchannel: str) -> None:
    sc = scenario(10.0)
    reached = asyncio.Event()
    drv = Driver(holding(sc), on_sync=lambda tick, ctl: reached.set() if tick == 10 else None)
    nb, db = make_bus(f"virtual:{vchannel}"), make_bus(f"virtual:{vchannel}")
    try:
        node = PlantNode(nb, sc)
        dtask = asyncio.create_task(drv.serve(db))
        ntask = asyncio.create_task(node.run())
        await reached.wait()
        ntask.cancel()
        with pytest.raises(asyncio.CancelledError):
            await ntask
        dtask.cancel()
        with pytest.raises(asyncio.CancelledError):
            await dtask
    finally:
        nb.shutdown()
        db.shutdown()
    # the node's reader tasks are gone and its summary is complete up to where it stopped
    assert not node._tasks and 10 <= node.summary.ticks < 2500
    # cancelled while waiting for tick k's torques: SYNC(k) went out, step k did not happen
    assert node.summary.frames_sent["SYNC"] == node.summary.ticks + 1


def _gravity_fixture(fixture: str, fixture_s: float) -> Scenario:
    return Scenario(duration_s=0.2, seed=1, gravity=True,
                    object=ObjectSetup(fixture=fixture, fixture_s=fixture_s))  # type: ignore[arg-type]


async def test_boot_fixture_released_when_every_finger_reports_operational(vchannel: str) -> None:
    """The fixture watches the fingers' Status frames: fingers 1 and 2 say OPERATIONAL from tick 10,
    finger 3 from tick 20 (preop before); with fixture_s 0.02 s (5 ticks) the object is released at tick
    20 + 1 (the Status of tick 20 arrives during that tick's wait) + 5 = 26, and not moved before."""
    sc = _gravity_fixture("operational", 0.02)
    status = {f: PROTO.encoder("Status", f) for f in (1, 2, 3)}

    def on_sync(tick: int, ctl: AsyncBus) -> None:
        for f in (1, 2, 3):
            op = tick >= (20 if f == 3 else 10)
            ctl.send_nowait(status[f].encode({"State": 2 if op else 1, "IkStatus": 0, "Faults": 0, "Limits": 0,
                                              "MovedPattern": 0, "BlockedMask": 0, "TargetSeq": 0,
                                              "Distance": 0.0}))

    s = await run_node(vchannel, sc, Driver(holding(sc), on_sync=on_sync))
    assert s.fixture == "operational" and s.fixture_released_tick == 26
    poses = {rec.tick: rec.object_pose for rec in s.truth}
    assert all(p == [0.0, 0.0, 0.0] for k, p in poses.items() if k <= 26)
    assert poses[max(poses)] != [0.0, 0.0, 0.0]  # free afterwards: it moves under gravity
    assert s.frames_received["Status"] == 3 * s.ticks  # one per finger per SYNC, all read


async def test_boot_fixture_by_time_and_none(vchannel: str) -> None:
    s = await run_node(vchannel, _gravity_fixture("time", 0.04), Driver(holding(_gravity_fixture("time", 0.04))))
    assert s.fixture_released_tick == 10  # 0.04 s at 250 Hz
    s = await run_node(vchannel, _gravity_fixture("none", 0.0), Driver(holding(_gravity_fixture("none", 0.0))))
    assert s.fixture_released_tick is None and "Status" not in s.frames_received
    assert s.truth[1].object_pose != [0.0, 0.0, 0.0]  # unclamped: moves from the first step
