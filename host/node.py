"""The host coordinator's bus node: arms the fingers, streams tip targets and force set-points every host
tick, supervises heartbeats and statuses, and decides what to do on faults (CONTINUE/REPLAN/HOLD/RELEASE).

Two layers, as every node of the project:

- ``HostCore`` (pure, no I/O, no asyncio): ``on_frame(msg) -> [frames to send]``. Time is the plant's SYNC
  tick (``t = tick / control_rate_hz``, simulated s); on a host tick (``tick % host_every == 0``, host
  period from the DBC's cycle times) it runs node management, the fault decision and the set-points, and
  closes the batch with ``HostTick(tick)``. It takes the frames in and composes the parts that do the
  work, one job each: the arming of the fingers (``host.arming``), the fault decisions
  (``host.decisions``), the set-point stream (``host.stream``) and the encoders (``host.outbox``).
- ``HostNode`` (the asyncio shell): handed its bus, moves frames between the bus and the core; in
  real-time mode it runs ``planner.decide`` in an executor while the core repeats the last set-points
  (the object kept still) until the result comes.

Conventions (docs/runtime.md, docs/host.md): set-points are in each finger's base frame (m, N: the force
the tip exerts on the object); a host tick at time t sends the plan's pose at ``t + lead_s`` (one host
period by default: the MCU reaches a target one host period after it gets it, docs/mcu.md).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can
import numpy as np
from numpy.typing import NDArray

from cangrip import dbc
from cangrip.dbc import Accepted, RejectReason
from cangrip.dbc.asyncbus import AsyncBus
from cangrip.dbc.enums import FaultReason
from cangrip.dbc.secoc import Security
from cangrip.hil_sim.geometry import Disc
from cangrip.hil_sim.scenario import Scenario
from cangrip.host.arming import Arm, ArmingSequence
from cangrip.host.decisions import Course, Decider, DecisionEvent, DecisionRequest, FingerReadout, releases
from cangrip.host.outbox import Batch, Outbox
from cangrip.host.planner import Decision, grasp_frames
from cangrip.host.scenario_map import ConfigItem, host_setup
from cangrip.host.stream import SetpointStream
from cangrip.host.supervisor import EventKind, Supervisor, SupervisorEvent
from cangrip.host.trajectory import Trajectory

FloatArray = NDArray[np.float64]

__all__ = [
    "DECIDE_TOL_M",
    "Arm",
    "DecisionEvent",
    "DecisionRequest",
    "HostCore",
    "HostNode",
    "HostSummary",
    "NodeEvent",
]

LOG = logging.getLogger("cangrip.host")

ClockMode = Literal["lockstep", "realtime"]

#: the Obstacle frame is sent again when the disc's centre moved by more than this relative to the finger's
#: contact (the object turned: the offset is fixed in the object's frame), m; a tenth of a millimetre is the
#: TipTarget's resolution x 10
OBSTACLE_RESEND_M = 1e-4
#: How close (m) a finger must reach each tip target for the planner to count it as following, in the
#: node: 0.25 mm, the penetration of a 5 N contact (the blocked-finger limit) at the plant's default
#: 2e4 N/m contact stiffness; the planner's own 0.1 mm default is tighter than a compliant contact and
#: the 20 ms-old object pose (measured in closed loop: a seized finger is 0.15 mm off its hold target).
DECIDE_TOL_M = 2.5e-4

#: frames the host listens to, per finger
FINGER_FRAMES = ("Status", "JointAngles", "JointMeasured", "Elbows", "TipReport", "ConfigAck", "Heartbeat",
                 "FaultDetail")
#: system frames the host listens to
SYSTEM_FRAMES = ("SYNC", "ObjectPose", "PlantEvent")


@dataclass(frozen=True)
class NodeEvent:
    """A supervision or node-management event of one finger (1..8)."""

    tick: int
    t_s: float
    finger: int
    kind: str
    detail: str


@dataclass
class HostSummary:
    """What the host node did, returned by ``HostNode.run``."""

    host_ticks: int = 0
    last_tick: int | None = None
    frames_received: int = 0
    frames_accepted: int = 0
    frames_sent: dict[str, int] = field(default_factory=dict)
    send_failed: int = 0
    encode_errors: int = 0
    internal_errors: int = 0
    #: rejected frames by reason (frames this node does not listen to are in ``ignored``)
    rejected: dict[str, int] = field(default_factory=dict)
    ignored: int = 0
    #: per finger: host ticks on which the previous host tick's Status had not arrived
    missing_status: dict[int, int] = field(default_factory=dict)
    decisions: list[DecisionEvent] = field(default_factory=list)
    events: list[NodeEvent] = field(default_factory=list)
    fingers: dict[int, dict[str, object]] = field(default_factory=dict)
    setpoints_infeasible: int = 0
    torque_rows_dropped: int = 0
    mode: str = "follow"
    plant_events: dict[str, int] = field(default_factory=dict)
    #: largest |object position - plan position| seen in ObjectPose, m (None: no ObjectPose received)
    max_pose_error_m: float | None = None
    decide_wall_max_s: float = 0.0
    #: host ticks that repeated the last set-points while a decision was under way (real-time mode)
    frozen_ticks: int = 0
    #: the object pose of the plan in force at each host tick: [t_s, x_m, y_m, theta_rad] (the held pose
    #: after HOLD, the new plan after REPLAN), so that a report measures the object against it
    plan_in_force: list[list[float]] = field(default_factory=list)
    #: the MCUs' FaultDetail frames (which check latched which fault), in arrival order: finger, t_s (host
    #: time of arrival), reason (DBC value name), joint, value, limit (SI, None: no value), tick_low
    fault_details: list[dict[str, object]] = field(default_factory=list)


class HostCore:
    """The host coordinator's logic, pure: frames in, frames out (see the module doc).

    :param scenario: the run (fingers, object, trajectory, rate).
    :param proto: the protocol (default ``dbc.load_protocol()``).
    :param inline_decisions: call ``planner.decide`` inside ``on_frame`` (lockstep); else queue a
        ``DecisionRequest`` for ``take_request`` and apply the result given to ``deliver``.
    :param base_dir: folder of the scenario file (for a trajectory file path).
    :param boot_deadline_s: simulated time after the first SYNC for a finger to appear, s.
    :param config_timeout_s: time to wait for ConfigAcks (and for the start) before resending, s.
    :param config_retries: resends before a finger is left out (FAILED).
    :param release_ramp_s: time to ramp the forces to zero on RELEASE before the stop, s.
    :param lead_s: how far ahead of the tick time the plan is sampled, s (None: one host period).
    :param anchor: "measured": decisions start the plan from the last ObjectPose; "plan": from the plan.
    :param decide_tol_m: the planner's follow tolerance, m (see ``DECIDE_TOL_M``).
    :param rearm_recovered: re-arm a finger whose heartbeat comes back after a loss (default False: it
        stays marked lost, no automatic resume; a finger that resets, i.e. sends a boot-up frame, is
        always re-armed).
    :param security: authenticate every command to a finger (dbc/secoc.py: the fingers' keys, the epoch);
        None: E2E only.
    """

    def __init__(self, scenario: Scenario, *, proto: dbc.Protocol | None = None, inline_decisions: bool = True,
                 base_dir: str | Path | None = None, boot_deadline_s: float = 1.0,
                 config_timeout_s: float = 0.2, config_retries: int = 3, release_ramp_s: float = 0.25,
                 lead_s: float | None = None, anchor: str = "measured",
                 decide_tol_m: float = DECIDE_TOL_M, rearm_recovered: bool = False,
                 security: Security | None = None) -> None:
        self.proto = dbc.load_protocol() if proto is None else proto
        self.scenario = scenario
        self.fingers = tuple(range(1, scenario.fingers.count + 1))
        self.rate_hz = float(scenario.control_rate_hz)
        # the DBC's cycle times are in s: at the scenario's rate they are whole ticks (the scenario checks it)
        self.host_every = max(1, round(self._cycle("HostTick", None) * self.rate_hz))
        self.heartbeat_every = max(1, round(self._cycle("Heartbeat", 1) * self.rate_hz))
        self.host_period_s = self.host_every / self.rate_hz
        self.lead_s = self.host_period_s if lead_s is None else float(lead_s)
        hb_period_s = self.heartbeat_every / self.rate_hz
        setup = host_setup(scenario, base_dir=base_dir, heartbeat_period_s=hb_period_s,
                           default_period_s=self.proto.control_period_s)
        self.grasp = setup.grasp
        self.distributor = setup.distributor
        self.config_items: tuple[ConfigItem, ...] = setup.config
        # each finger's whole list (the common items, then its gravity in its base frame when the plane is vertical)
        self.finger_config: dict[int, tuple[ConfigItem, ...]] = setup.finger_config
        self.supervisor = Supervisor(self.fingers, hb_period_s, boot_deadline_s=boot_deadline_s)
        self.arming = ArmingSequence(self.fingers, self.finger_config, self.config_items,
                                     config_timeout_s=config_timeout_s, config_retries=config_retries,
                                     rearm_recovered=rearm_recovered, note=self._event,
                                     calibrate=scenario.calibrate)
        self.readout = FingerReadout(self.fingers, self.arming, self.supervisor, setup.q0_rad, setup.stops_rad)
        # the plan: plan time = simulated time - plan_t0
        self.course = Course(setup.trajectory, 0.0, tuple(True for _ in self.fingers),
                             tuple(float(v) for v in self.distributor.f_max_n))
        self.decider = Decider(self.course, self.readout, self.grasp, self.distributor,
                               host_period_s=self.host_period_s, inline=inline_decisions, anchor=anchor,
                               tol_m=decide_tol_m)
        self.stream = SetpointStream(self.grasp, self.distributor, len(self.fingers), lead_s=self.lead_s,
                                     release_ramp_s=release_ramp_s,
                                     initial_targets=self.grasp.tip_targets(self.course.plan.sample(0.0).pose))
        accept = self.proto.names(FINGER_FRAMES, self.fingers) | set(SYSTEM_FRAMES)
        self.rx = self.proto.receiver(accept)
        #: DBC ids the host does not take (sensor and torque frames): counted as the receiver would
        #: (NOT_ACCEPTED) without decoding or building a Rejected
        self._ignored_ids = frozenset(m.frame_id for m in self.proto.messages.values() if m.name not in accept)
        #: python-can ``can_filters`` for the host's bus: the frames it takes (see McuNode.can_filters)
        self.can_filters = self.proto.can_filters(accept)
        #: FD profile: ids of the frames that bundle several messages (split before they are handled)
        self._bundled_ids = frozenset(self.proto.messages[n].frame_id for n in accept
                                      if len(self.proto.messages[n].parts) > 1)
        self.outbox = Outbox(self.proto, self.fingers, security)
        self.tick: int | None = None
        self.t_s = 0.0
        self.s = HostSummary(missing_status={f: 0 for f in self.fingers}, decisions=self.decider.events)
        self._plant_events: Counter[str] = Counter()
        #: per finger, the Obstacle frame last sent (dx, dy, r in m), None: to be sent when it is streamed
        self._obstacle_sent: dict[int, tuple[float, float, float] | None] = dict.fromkeys(self.fingers)
        self._disc_r = self.grasp.shape.radius_m if isinstance(self.grasp.shape, Disc) else None
        self._frames = grasp_frames(self.grasp)
        #: the plan's pose at this tick: (plan, plan_t0, t_s, pose), kept for the tick's ObjectPose
        self._pose_now: tuple[Trajectory, float, float, FloatArray] | None = None

    # ---- helpers ----------------------------------------------------------------------------------

    def _cycle(self, base: str, finger: int | None) -> float:
        c = self.proto.info(base, finger).cycle_time_s
        if c is None or not c > 0.0:
            raise dbc.ProtocolError(f"{base}: the DBC gives it no cycle time (GenMsgCycleTime)")
        return c

    def _event(self, finger: int, kind: str, detail: str, level: int = logging.INFO) -> None:
        tick = -1 if self.tick is None else self.tick
        self.s.events.append(NodeEvent(tick, self.t_s, finger, kind, detail))
        LOG.log(level, "tick %d t=%.3f s finger %d %s: %s", tick, self.t_s, finger, kind, detail)

    @property
    def mode(self) -> str:
        """The course's mode: "follow", "hold", "release" (the forces ramping to zero) or "released"."""
        return self.course.mode

    # ---- frames in --------------------------------------------------------------------------------

    def on_frame(self, msg: can.Message) -> list[can.Message]:
        """Take one received frame; returns the frames to send now, in order (a host tick's batch)."""
        self.s.frames_received += 1
        if msg.arbitration_id in self._ignored_ids:
            self.rx.rejected[RejectReason.NOT_ACCEPTED] += 1
            return []
        res = self.rx.receive(msg, now=self.t_s)
        if not isinstance(res, Accepted):
            return []
        self.s.frames_accepted += 1
        if res.arbitration_id in self._bundled_ids:  # FD profile: a Report carries Status, JointAngles, ...
            for part in self.proto.split(res):
                self._on_accepted(part)
            return []
        return self._on_accepted(res)

    def _on_accepted(self, res: Accepted) -> list[can.Message]:
        if res.base == "SYNC":
            return self._on_sync(int(res.values["Tick"] or 0))
        if res.base == "ConfigAck":
            self.arming.on_ack(res)
        elif res.base == "ObjectPose":
            self._on_pose(res)
        elif res.base == "FaultDetail":
            self._on_fault_detail(res)
        elif res.base == "PlantEvent":
            ev = res.values.get("Event")
            self._plant_events[dbc.PlantEventKind(int(ev)).name.lower() if ev is not None else "?"] += 1
        else:
            self._supervision(self.supervisor.on_frame(res, self.t_s))
        return []

    def _on_fault_detail(self, res: Accepted) -> None:
        v = res.values
        reason = v.get("Reason")
        try:
            name = FaultReason(int(reason)).name.lower() if reason is not None else "?"
        except ValueError:
            name = str(reason)
        self.s.fault_details.append({"finger": res.finger, "t_s": self.t_s, "reason": name, "joint": v.get("Joint"),
                                     "value": v.get("Value"), "limit": v.get("Limit"), "tick_low": v.get("TickLow")})

    def _on_pose(self, res: Accepted) -> None:
        course = self.course
        if not course.steering or self.tick is None:
            return
        x, y = res.values.get("X"), res.values.get("Y")
        if x is None or y is None:
            return
        th = res.values.get("Theta")
        self.decider.measured(self.t_s, np.array([x, y, 0.0 if th is None else th]))
        want = self._plan_pose()
        err = math.hypot(x - want[0], y - want[1])
        if self.s.max_pose_error_m is None or err > self.s.max_pose_error_m:
            self.s.max_pose_error_m = err

    def _supervision(self, events: list[SupervisorEvent]) -> None:
        for e in events:
            lost = e.kind in (EventKind.LOST, EventKind.BOOT_MISSING, EventKind.RESET)
            self._event(e.finger, e.kind.value, e.detail, logging.WARNING if lost else logging.INFO)
            self.arming.on_supervision(e)

    # ---- the host tick ----------------------------------------------------------------------------

    def _on_sync(self, tick: int) -> list[can.Message]:
        self.tick = tick
        self.t_s = tick / self.rate_hz
        self.supervisor.start(self.t_s)
        self._supervision(self.supervisor.check(self.t_s))
        if tick % self.host_every:
            return []
        batch = self.outbox.batch(tick, self.t_s)
        self.s.host_ticks += 1
        self.s.last_tick = tick
        self._count_missing()
        self.arming.step(batch, self.t_s, self.supervisor.views, may_arm=self.course.steering)
        applied = self.decider.step(tick, self.t_s, operating=self.arming.operating)
        if applied is not None and releases(applied):
            self.stream.begin_release(self.t_s)
        self._setpoints(batch)
        batch.put("HostTick", None, {"Tick": tick})
        return batch.frames

    def _count_missing(self) -> None:
        for f in self.fingers:
            v = self.supervisor.views[f]
            if self.arming.running(f) and (
                    v.last_status_s is None or v.last_status_s < self.t_s - self.host_period_s - 1e-9):
                self.s.missing_status[f] += 1

    def _setpoints(self, batch: Batch) -> None:
        course, stream = self.course, self.stream
        if course.mode == "released":
            return
        pose = self._plan_pose()
        self.s.plan_in_force.append([round(self.t_s, 9), float(pose[0]), float(pose[1]), float(pose[2])])
        if course.mode == "release":
            sp = stream.release(self.t_s)
            if sp is None:  # the forces are down: stop every finger
                self.arming.release(batch)
                course.mode = "released"
                self._event(0, "released", "forces ramped to zero, every finger stopped")
                return
        elif self.decider.outstanding:  # real time, decision under way: the last set-points, the object kept still
            sp = stream.frozen()
        else:
            sp, ok = stream.compute(self.t_s, course, self.readout, operating=self.arming.operating)
            if not ok:
                self.decider.ask()
        targets, forces = sp
        offsets = self._obstacle_offsets(pose)
        for i, f in enumerate(self.fingers):
            if not self.arming.streamed(f, self.supervisor.views[f]):
                self._obstacle_sent[f] = None  # a finger that comes back gets the disc again
                continue
            if offsets is not None:
                self._put_obstacle(batch, f, offsets[i])
            batch.put("TipTarget", f, {"X": float(targets[i, 0]), "Y": float(targets[i, 1]), "Phi": None})
            batch.put("ForceSetpoint", f, {"Fx": float(forces[i, 0]), "Fy": float(forces[i, 1])})

    def _plan_pose(self) -> FloatArray:
        """The plan's pose at this tick's time (the set-points' and the ObjectPose check's: one sample)."""
        course, t_s = self.course, self.t_s
        memo = self._pose_now
        if memo is not None and memo[0] is course.plan and memo[1] == course.plan_t0 and memo[2] == t_s:
            return memo[3]
        pose = course.plan.sample(max(t_s - course.plan_t0, 0.0)).pose
        pose.setflags(write=False)
        self._pose_now = (course.plan, course.plan_t0, t_s, pose)
        return pose

    def _obstacle_offsets(self, pose: FloatArray) -> FloatArray | None:
        """Each finger's disc centre minus its contact point at ``pose`` (base frames, m); None: no disc."""
        if self._disc_r is None:
            return None
        fr = self._frames
        pts = fr.contact_points_world(pose)
        return fr.vectors_to_local(np.asarray(pose[:2], dtype=float)[None, :] - pts)

    def _put_obstacle(self, batch: Batch, f: int, off: FloatArray) -> None:
        """The Obstacle frame (before the TipTarget it goes with) when the finger has not had it, or when the
        disc moved relative to its contact by more than ``OBSTACLE_RESEND_M`` (the object turned)."""
        assert self._disc_r is not None
        now = (float(off[0]), float(off[1]), float(self._disc_r))
        last = self._obstacle_sent[f]
        if last is not None and math.hypot(now[0] - last[0], now[1] - last[1]) <= OBSTACLE_RESEND_M:
            return
        batch.put("Obstacle", f, {"DX": now[0], "DY": now[1], "R": now[2]})
        self._obstacle_sent[f] = now

    # ---- decisions off the loop (real-time mode) ----------------------------------------------------

    def take_request(self) -> DecisionRequest | None:
        """The decision asked for on the last host tick, if any (real-time mode; once)."""
        return self.decider.take_request()

    def deliver(self, req: DecisionRequest, decision: Decision, wall_s: float) -> None:
        """Hand in the result of a request; it is applied at the start of the next host tick."""
        self.decider.deliver(req, decision, wall_s)

    def note_send_failed(self) -> None:
        self.s.send_failed += 1

    def note_internal_error(self) -> None:
        self.s.internal_errors += 1

    # ---- summary ----------------------------------------------------------------------------------

    def summary(self) -> HostSummary:
        """The figures so far."""
        s = self.s
        s.frames_sent = dict(sorted(self.outbox.sent.items()))
        s.encode_errors = self.outbox.encode_errors
        s.rejected = {r.value: n for r, n in sorted(self.rx.rejected.items(), key=lambda kv: kv[0].value)
                      if r is not RejectReason.NOT_ACCEPTED}
        s.ignored = self.rx.rejected.get(RejectReason.NOT_ACCEPTED, 0)
        s.setpoints_infeasible = self.stream.infeasible
        s.torque_rows_dropped = self.stream.torque_rows_dropped
        s.frozen_ticks = self.stream.frozen_ticks
        s.decide_wall_max_s = self.decider.wall_max_s
        s.mode = self.course.mode
        s.plant_events = dict(sorted(self._plant_events.items()))
        s.fingers = {}
        for f in self.fingers:
            a, v = self.arming[f], self.supervisor.views[f]
            s.fingers[f] = {
                "arm": a.arm.value, "presence": v.presence.value,
                "state": None if v.state is None else v.state.name.lower(), "faults": v.faults,
                "blocked_mask": v.blocked_mask, "boots": v.boots, "resets": v.resets, "timeouts": v.timeouts,
                "arm_cycles": a.cycles, "failure": a.failure,
            }
        return s


class HostNode:
    """The host coordinator on a bus (see the module doc).

    :param bus: its python-can bus (handed in, never created; wrapped in an ``AsyncBus`` that does not
        shut it down).
    :param scenario: the run.
    :param proto: the protocol (default ``dbc.load_protocol()``).
    :param clock_mode: "lockstep" (decisions inline: the plant waits for HostTick) or "realtime"
        (decisions in an executor, the last plan streamed meanwhile); default the scenario's mode.
    Other keywords go to ``HostCore``.
    """

    def __init__(self, bus: can.BusABC, scenario: Scenario, *, proto: dbc.Protocol | None = None,
                 clock_mode: ClockMode | None = None, base_dir: str | Path | None = None,
                 security: Security | None = None, **core_options: float | int | None) -> None:
        self.bus = bus
        self.clock_mode: ClockMode = scenario.mode if clock_mode is None else clock_mode
        if self.clock_mode not in ("lockstep", "realtime"):
            raise ValueError(f"HostNode clock_mode: expected 'lockstep' or 'realtime', got {self.clock_mode!r}")
        self.core = HostCore(scenario, proto=proto, inline_decisions=self.clock_mode == "lockstep",
                             base_dir=base_dir, security=security, **core_options)  # type: ignore[arg-type]
        self._stopping = False
        self._future: asyncio.Future[tuple[Decision, float]] | None = None
        self._future_req: DecisionRequest | None = None
        self.ready = asyncio.Event()
        self.abus: AsyncBus | None = None

    @property
    def can_filters(self) -> list[can.typechecking.CanFilter]:
        """python-can ``can_filters`` for the host's bus: the frames it takes."""
        return self.core.can_filters

    def stop(self) -> None:
        """Ask ``run`` to return (within its 50 ms poll)."""
        self._stopping = True

    async def run(self) -> HostSummary:
        """Run until ``stop()``; returns the summary. Never raises on bad frames (they are counted)."""
        loop = asyncio.get_running_loop()
        abus = self.abus = AsyncBus(self.bus, shutdown_bus=False)
        self.ready.set()
        try:
            while not self._stopping:
                self._collect()
                msg = await abus.recv(timeout_s=0.05)
                if msg is None:
                    continue
                try:
                    out = self.core.on_frame(msg)
                except Exception:  # a bug must not kill the coordinator's loop: count, log, go on
                    self.core.note_internal_error()
                    LOG.exception("host: internal error on frame 0x%03X", msg.arbitration_id)
                    continue
                req = self.core.take_request()
                if req is not None and self._future is None:
                    self._future_req = req
                    self._future = loop.run_in_executor(None, req.run)
                for m in out:
                    if not (abus.send_nowait(m) or await abus.send_retry(m)):
                        self.core.note_send_failed()
        finally:
            await abus.aclose()
        return self.core.summary()

    def _collect(self) -> None:
        fut = self._future
        if fut is not None and fut.done():
            self._future = None
            req, self._future_req = self._future_req, None
            if req is not None and not fut.cancelled() and fut.exception() is None:
                d, wall = fut.result()
                self.core.deliver(req, d, wall)
