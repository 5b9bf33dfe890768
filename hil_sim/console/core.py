"""``ConsoleCore`` (pure, no I/O, no asyncio): decodes every frame it is given through the DBC, holds the
console's own encoders (one E2E counter per frame id), the targets it streams and the commands it has
queued, and builds the batch of each host tick.
"""

from __future__ import annotations

import difflib
import fnmatch
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc import Accepted, NodeCommand, Rejected
from cangrip.dbc.enums import FAULT_REASON_UNIT, FaultReason
from cangrip.dbc.secoc import SENDER_CONSOLE, Security, Signer
from cangrip.firmware_py.kinematics import solve
from cangrip.firmware_py.kinematics.finger import FINGER
from cangrip.hil_sim.console.parse import FINGER_FRAMES, ConsoleError
from cangrip.hil_sim.geometry import GraspError
from cangrip.hil_sim.rig import signal_default, signal_raw

#: a target deeper than this inside the object's outline is refused by ``move`` (a grasp's contact lies on it), m
INSIDE_TOL_M = 1e-3
#: points checked along each link of the IK's answer (a link through the object refuses the move too)
LINK_SAMPLES = 40
#: FaultDetail frames ``why`` keeps per finger
KEEP_DETAILS = 50
#: FaultDetail.TickLow wraps at this many ticks
TICK_LOW_SPAN = 1 << 16
#: what each FaultDetail.Reason says (DBC name -> text; {j} joint, {v} value, {l} limit, with their units)
REASON_TEXT = {
    "watchdog": "no valid command for {v} > watchdog timeout {l}",
    "encoder_nan": "encoder joint {j} gave no valid reading (NaN / NoValue)",
    "encoder_jump": "encoder joint {j} jumped {v} from the estimate > gate {l} (readings rejected in a row)",
    "transducer_malformed": "the blocked-joint transducer flags were malformed",
    "transducer_moving": "transducer joint {j} said blocked while the joint moved at {v} >= {l}",
    "transducer_probe": "transducer joint {j} said blocked but the probe moved the joint (>= {l})",
    "transducer_silent": "transducer joint {j} said free while the motion residual said blocked (for {l})",
    "transducer_still_wrong": "transducer joint {j} still disagreed at a clear",
    "blocked_transducer": "joint {j} blocked: its blocked-joint transducer fired",
    "blocked_residual": "joint {j} blocked by the motion residual: error {v} >= {l} under torque, still, growing",
    "still_blocked": "joint {j} still blocked at a clear",
    "config_refused": "a configuration was refused (the MCU's summary has the reason)",
    "period_unconfirmed": "start at a control period of {v} no host confirmed (the DBC's {l})",
    "torque_nonfinite": "the control law gave a non-finite torque",
    "e2e_crc": "a host command frame failed its E2E CRC",
    "e2e_repeated": "a host command frame repeated its E2E counter",
    "e2e_wrong_sequence": "a host command frame skipped E2E counters",
    "wrong_length": "a host command frame had the wrong length",
}


@dataclass
class FingerView:
    """What one finger last said (decoded SI values, None = not heard yet) and what the console streams."""

    frames: dict[str, dict[str, float | None]] = field(default_factory=dict)
    """Latest accepted values by base name (Status, JointAngles, ..., Encoders, TipForce)."""
    ticks: dict[str, int] = field(default_factory=dict)
    """SYNC tick when each base was last heard (-1 before any SYNC)."""
    acks: list[dict[str, float | None]] = field(default_factory=list)
    """Every ConfigAck, in order."""
    details: list[dict[str, float | None]] = field(default_factory=list)
    """The last FaultDetail frames, in order, each with its full latch tick (``Tick``, TickLow unwrapped)."""
    details_heard: int = 0
    """FaultDetail frames heard in all (``details`` keeps the last KEEP_DETAILS)."""
    target: tuple[float, float, float | None] | None = None
    """The TipTarget the console streams: x m, y m, phi rad (None = no θ*), base frame."""
    force: tuple[float, float] | None = None
    """The ForceSetpoint the console streams, N, base frame."""
    hold: bool = False
    """Started without a target: the next batch takes the measured tip (FK of Encoders) as its target."""


class ConsoleCore:
    """The console's state and frame logic (pure: no I/O, no asyncio, no clock).

    :param proto: the loaded DBC.
    :param n_fingers: fingers on the bus (1..8).
    :param link_m: link length for FK of the measured angles, m.
    :param rate_hz: control rate (SYNC ticks per simulated s).
    :param host: act as the host: stream targets every host tick and close each batch with HostTick.
    :param grasp: the host's grasp geometry (``host.grasp.Grasp``) for ``object`` / ``traj`` (None: refused).
    """

    def __init__(self, proto: dbc.Protocol, *, n_fingers: int = 3, link_m: float = FINGER.link_m,
                 rate_hz: float | None = None, host: bool = False, grasp: Any = None,
                 stops: Sequence[tuple[float, float]] | None = None, q0: Any = None,
                 security: Security | None = None) -> None:
        self.proto = proto
        self.signer = None if security is None else Signer(security.for_sender(SENDER_CONSOLE))
        """Authenticated commands: each command frame to a finger is followed by its Auth_Fn frame (the
        console's own freshness slot, so it may command beside a host node); None: E2E only."""
        self.stops = None if stops is None else [(float(lo), float(hi)) for lo, hi in stops]
        """The joint stops (lo, hi) rad the MCUs were configured with (the scenario's); None: no stops."""
        self.q0 = None if q0 is None else np.asarray(q0, dtype=float)
        """(n, 3) boot joint angles, rad: the IK's previous angles of a finger not heard yet."""
        self.n = n_fingers
        self.link_m = link_m
        self.rate_hz = 1.0 / proto.control_period_s if rate_hz is None else rate_hz
        self.host = host
        self.grasp = grasp
        sync_s = proto.info("SYNC").cycle_time_s
        host_s = proto.info("HostTick").cycle_time_s
        if sync_s is None or host_s is None:
            raise ConsoleError(f"{proto.path.name}: SYNC and HostTick need a cycle time")
        self.host_every = max(1, round(host_s * self.rate_hz))  # the DBC's host period in ticks of this rate
        self.fingers = {f: FingerView() for f in range(1, n_fingers + 1)}
        self.tick: int | None = None
        self.object_pose: dict[str, float | None] | None = None
        self.plant_events: list[dict[str, float | None]] = []
        self.events_seen = 0
        """PlantEvent frames heard in all (``plant_events`` keeps the last 200)."""
        self.frames = 0
        self.latest: dict[str, dict[str, float | None]] = {}
        """The last values of every message heard, by its full DBC name (``watch``)."""
        self.accepted: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.encode_errors = 0
        self._encoders: dict[tuple[str, int | None], dbc.Encoder] = {}
        self._queue: list[can.Message] = []
        self.plan: Any = None  # host.trajectory.Trajectory being streamed
        self.plan_t0_s = 0.0
        self.pose_cmd = np.zeros(3)
        """The object pose the console last commanded (x m, y m, theta rad), from the initial pose."""
        self.lead_s = host_s
        """A host tick at t streams the plan's pose at t + lead_s (one host period, as the host node)."""

    # ---- time -----------------------------------------------------------------------------------

    @property
    def now_s(self) -> float:
        """Simulated time of the last SYNC, s (0 before any)."""
        return 0.0 if self.tick is None else self.tick / self.rate_hz

    def is_host_tick(self, tick: int) -> bool:
        return tick % self.host_every == 0

    # ---- receiving ------------------------------------------------------------------------------

    def on_frame(self, msg: can.Message) -> Accepted | Rejected:
        """Decode one frame (every check but the sequence) and remember what it says; never raises."""
        self.frames += 1
        try:
            res = self.proto.decode(msg)
        except Exception as exc:  # the codec never raises; if it did, count it, never crash the loop
            self.rejected["malformed"] += 1
            return Rejected(dbc.RejectReason.MALFORMED, msg.arbitration_id, msg.timestamp, detail=str(exc))
        if isinstance(res, Rejected):
            self.rejected[res.reason.value] += 1
            return res
        self.accepted[res.base] += 1
        v = res.values
        self.latest[res.name] = v
        if res.base == "SYNC":
            self.tick = int(v["Tick"] or 0)
        elif res.base == "ObjectPose":
            self.object_pose = dict(v)
        elif res.base == "PlantEvent":
            self.plant_events.append(dict(v))
            self.events_seen += 1
            del self.plant_events[:-200]
        elif res.finger is not None and res.finger in self.fingers and res.base in FINGER_FRAMES:
            fv = self.fingers[res.finger]
            fv.frames[res.base] = dict(v)
            fv.ticks[res.base] = -1 if self.tick is None else self.tick
            if res.base == "ConfigAck":
                fv.acks.append(dict(v))
                del fv.acks[:-500]
        elif res.base == "FaultDetail" and res.finger in self.fingers:
            fv = self.fingers[res.finger]
            low = int(v["TickLow"] or 0)
            now = self.tick if self.tick is not None else low
            fv.details.append({**v, "Tick": float(now - (now - low) % TICK_LOW_SPAN)})
            fv.details_heard += 1
            del fv.details[:-KEEP_DETAILS]
        return res

    # ---- sending --------------------------------------------------------------------------------

    def encode(self, base: str, finger: int | None, values: dict[str, Any]) -> can.Message:
        """A frame from the console's own encoder of that frame id (its E2E counter advances)."""
        key = (base, finger)
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoders[key] = self.proto.encoder(base, finger)
        try:
            msg = enc.encode(values, timestamp=self.now_s)
        except dbc.EncodeError as exc:
            self.encode_errors += 1
            raise ConsoleError(f"cannot encode {base}: {exc}") from exc
        self.sent[base] += 1
        return msg

    def signed(self, msg: can.Message) -> list[can.Message]:
        """``msg`` and, with keys, the Auth_Fn frame that authenticates it (a command to a finger only)."""
        info = self.proto.by_id(msg.arbitration_id)
        if self.signer is None or info is None or info.finger is None or info.base == "Auth":
            return [msg]
        fid = msg.arbitration_id
        auth = self.signer.auth_payload(info.finger, fid & 0x1F, fid, msg.data)
        self.sent["Auth"] += 1
        return [msg, can.Message(arbitration_id=self.proto.info("Auth", info.finger).frame_id, data=auth,
                                 is_extended_id=False, timestamp=msg.timestamp)]

    def _targets(self, finger: int) -> list[int]:
        return list(self.fingers) if finger == 0 else [finger]

    def node_command(self, finger: int, command: NodeCommand) -> None:
        """Queue a NodeCommand to one finger (0 = every finger). stop/reset drop the streamed set-points;
        start without a target makes the finger hold its measured tip."""
        for f in self._targets(finger):
            self._queue += self.signed(self.encode("NodeCommand", f, {"Command": int(command)}))
            fv = self.fingers[f]
            if command in (NodeCommand.STOP, NodeCommand.RESET, NodeCommand.ENTER_PREOP):
                fv.target, fv.force, fv.hold = None, None, False
            elif command == NodeCommand.START and fv.target is None:
                fv.hold = True

    def config_write(self, finger: int, param: int, index: int, value: float) -> None:
        """Queue a ConfigWrite (value SI)."""
        self._queue += self.signed(self.encode("ConfigWrite", finger, {"ParamId": param, "Index": index,
                                                                        "Value": value}))

    def fault_inject(self, kind: int, finger: int, joint: int, param: float) -> None:
        """Queue a FaultInject to the plant (finger 0 = every finger, joint 0 = every joint / n.a.)."""
        self._check_frame("FaultInject", None, {"Param": param})  # refused, never saturated to the range
        self._queue.append(self.encode("FaultInject", None, {"Finger": finger, "Joint": joint, "Kind": kind,
                                                             "Param": param}))

    def set_target(self, finger: int, x_m: float, y_m: float, phi_rad: float | None = None) -> None:
        """Stream this TipTarget (base frame) from the next host tick on; cancels an object plan."""
        self._check_frame("TipTarget", finger, {"X": x_m, "Y": y_m})
        self.plan = None
        fv = self.fingers[finger]
        fv.target, fv.hold = (x_m, y_m, phi_rad), False

    def check_target(self, finger: int, x_m: float, y_m: float, phi_rad: float | None = None) -> str | None:
        """Why the MCU would not reach this TipTarget (base frame, m), one line in mm; None when it would.

        Solved with the firmware's own IK as the MCU will solve it: from the finger's last JointAngles (else
        its boot angles), with its reported BlockedMask and the scenario's stops; a status other than ``ok``
        names the IK's nearest reachable tip. Then the object: a target more than ``INSIDE_TOL_M`` inside its
        outline (the pose of the last ObjectPose, else the start pose (0, 0, 0)) names the nearest outline
        point."""
        fv = self.fingers[finger]
        ja = fv.frames.get("JointAngles")
        if ja is not None and all(ja.get(k) is not None for k in ("Theta1", "Theta2", "Theta3")):
            q_prev = tuple(float(ja[k] or 0.0) for k in ("Theta1", "Theta2", "Theta3"))
        elif self.q0 is not None:
            q_prev = tuple(float(a) for a in self.q0[finger - 1])
        else:
            q_prev = (0.0, 0.0, 0.0)
        mask = int((fv.frames.get("Status") or {}).get("BlockedMask") or 0)
        blocked = tuple(bool(mask >> j & 1) for j in range(3))
        res = solve(q_prev, self.link_m, (x_m, y_m), limits=self.stops, blocked=blocked, phi=phi_rad)
        where = f"F{finger} target ({x_m * 1e3:+.2f}, {y_m * 1e3:+.2f}) mm"
        if not res.ok:
            why = {"unreachable_workspace": "out of the finger's reach",
                   "impossible_blocking": "out of reach with its blocked joints",
                   "joint_limits": "blocked by its stops"}.get(res.status, res.status)
            return (f"{where} is {why} (IK {res.status}): nearest reachable point "
                    f"({res.tip[0] * 1e3:+.2f}, {res.tip[1] * 1e3:+.2f}) mm, {res.distance * 1e3:.2f} mm away")
        if self.grasp is None:
            return None
        pose = (0.0, 0.0, 0.0)
        op = self.object_pose
        if op is not None and all(op.get(k) is not None for k in ("X", "Y", "Theta")):
            pose = (float(op["X"] or 0.0), float(op["Y"] or 0.0), float(op["Theta"] or 0.0))
        base = self.grasp.bases[finger - 1]
        depth, nl = self._inside(base, pose, (x_m, y_m))
        if depth > INSIDE_TOL_M:
            return (f"{where} is {depth * 1e3:.2f} mm inside the object (pose ({pose[0] * 1e3:+.2f}, "
                    f"{pose[1] * 1e3:+.2f}) mm, {pose[2]:+.4f} rad): nearest outline point "
                    f"({nl[0] * 1e3:+.2f}, {nl[1] * 1e3:+.2f}) mm")
        # the IK's configuration: a link through the object (the tip beyond it) cannot get there either
        pts = [(0.0, 0.0), res.m1, res.m2, res.tip]
        for k in range(3):
            for i in range(1, LINK_SAMPLES):
                u = i / LINK_SAMPLES
                p = (pts[k][0] + u * (pts[k + 1][0] - pts[k][0]), pts[k][1] + u * (pts[k + 1][1] - pts[k][1]))
                d, _ = self._inside(base, pose, p)
                if d > INSIDE_TOL_M:
                    return (f"{where}: the IK's answer puts link {k + 1} {d * 1e3:.2f} mm inside the object "
                            f"(pose ({pose[0] * 1e3:+.2f}, {pose[1] * 1e3:+.2f}) mm, {pose[2]:+.4f} rad) at "
                            f"({p[0] * 1e3:+.2f}, {p[1] * 1e3:+.2f}) mm")
        return None

    def _inside(self, base: Any, pose: tuple[float, float, float], p_local: tuple[float, float]
                ) -> tuple[float, tuple[float, float]]:
        """How deep a base-frame point lies inside the object at ``pose`` (m, <= 0 outside) and the nearest
        outline point, base frame, m."""
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        w = base.to_world(p_local)
        dx, dy = float(w[0]) - pose[0], float(w[1]) - pose[1]
        px, py = c * dx + s_ * dy, -s_ * dx + c * dy  # the point in the object frame
        shape = self.grasp.shape
        if hasattr(shape, "radius_m"):
            r = math.hypot(px, py)
            depth = shape.radius_m - r
            near = (shape.radius_m, 0.0) if r == 0.0 else (px * shape.radius_m / r, py * shape.radius_m / r)
        else:
            sx, sy = shape.half_width_m - abs(px), shape.half_height_m - abs(py)
            depth = min(sx, sy)
            near = ((math.copysign(shape.half_width_m, px), py) if sx <= sy
                    else (px, math.copysign(shape.half_height_m, py)))
        nw = (pose[0] + c * near[0] - s_ * near[1], pose[1] + s_ * near[0] + c * near[1])
        nl = base.to_local(nw)
        return depth, (float(nl[0]), float(nl[1]))

    def set_force(self, finger: int, fx_n: float, fy_n: float) -> None:
        """Stream this ForceSetpoint (base frame, N) from the next host tick on."""
        self._check_frame("ForceSetpoint", finger, {"Fx": fx_n, "Fy": fy_n})
        self.fingers[finger].force = (fx_n, fy_n)

    def message(self, name: str) -> dbc.codec.MessageInfo:
        """The DBC message of this full name (case-insensitive). :raises ConsoleError: none, with a did-you-mean."""
        info = self.proto.messages.get(name)
        if info is None:
            info = next((m for n, m in self.proto.messages.items() if n.lower() == name.lower()), None)
        if info is None:
            close = difflib.get_close_matches(name, list(self.proto.messages), n=3, cutoff=0.6)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ConsoleError(f"no message {name!r} in {self.proto.path.name}{hint}")
        return info

    def send_named(self, name: str, signals: dict[str, Any]) -> can.Message:
        """Queue DBC message ``name`` with these signal values, as :meth:`hil_sim.rig.Rig.send` takes them (an
        enum by its choice name, a bit field by names; a signal not given is its "no value" code, else 0);
        the E2E counter and CRC come from the console's own encoder of that frame id. Returns the frame.

        :raises ConsoleError: an unknown message or signal (did-you-mean), a bad value or one out of range.
        """
        info = self.message(name)
        by_name = {s.name: s for s in info.signals}
        for sig in signals:
            if sig not in by_name:
                close = difflib.get_close_matches(sig, list(by_name), n=3, cutoff=0.5)
                hint = f"; did you mean {' or '.join(close)}?" if close else ""
                raise ConsoleError(f"{info.name} has no signal {sig!r}{hint} (signals: {', '.join(by_name)})")
        try:
            values = {s.name: signal_raw(info.name, s, signals[s.name]) if s.name in signals else signal_default(s)
                      for s in info.signals}
        except ValueError as exc:
            raise ConsoleError(str(exc)) from None
        self._check_frame(info.base, info.finger,
                          {k: v for k, v in values.items() if k in signals and v is not None})
        msg = self.encode(info.base, info.finger, values)
        self._queue += self.signed(msg)
        return msg

    def queue_raw(self, msg: can.Message) -> None:
        """Queue a raw frame as given (no encoder, no E2E)."""
        self._queue.append(msg)
        self.sent["raw"] += 1

    def matching(self, globs: Sequence[str]) -> list[str]:
        """The DBC message names matching any glob (fnmatch, case-insensitive); every name for no globs.

        :raises ConsoleError: a glob that matches no message (with a did-you-mean)."""
        names = list(self.proto.messages)
        for g in globs:
            if not any(fnmatch.fnmatchcase(n.lower(), g.lower()) for n in names):
                close = difflib.get_close_matches(g, names, n=3, cutoff=0.5)
                hint = f"; did you mean {' or '.join(close)}?" if close else ""
                raise ConsoleError(f"{g!r} matches no message in {self.proto.path.name}{hint}")
        return [n for n in names if not globs or any(fnmatch.fnmatchcase(n.lower(), g.lower()) for g in globs)]

    def frame_text(self, res: Accepted) -> str:
        """One accepted frame, decoded with the DBC's value names: ``0.120 Status_F1 State=operational ...``
        (simulated s of the last SYNC first; no time without a SYNC)."""
        info = self.proto.info(res.base, res.finger)
        vals = " ".join(f"{s.name}={self._name(res.base, s.name, res.values.get(s.name), res.finger)}"
                        for s in info.signals if s.name in res.values)
        when = "" if self.tick is None else f"{self.now_s:.3f} "
        return f"{when}{res.name} {vals}".rstrip()

    def _check_frame(self, base: str, finger: int | None, values: dict[str, float]) -> None:
        for sig in self.proto.info(base, finger).signals:
            if sig.name in values and not sig.minimum <= values[sig.name] <= sig.maximum:
                raise ConsoleError(f"{base}.{sig.name} = {values[sig.name]:g} {sig.unit} outside the DBC's "
                                   f"[{sig.minimum:g}, {sig.maximum:g}]")

    def start_plan(self, trajectory: Any) -> None:
        """Stream the object trajectory (poses from the initial pose) through the grasp from now on."""
        if self.grasp is None:
            raise ConsoleError("no grasp geometry (give --scenario)")
        self.plan, self.plan_t0_s = trajectory, self.now_s
        for fv in self.fingers.values():
            fv.hold = False

    def move_object(self, delta: Sequence[float], duration_s: float) -> None:
        """Move the commanded object pose by delta (dx m, dy m, dtheta rad) in ``duration_s`` (min-jerk)."""
        from cangrip.host.trajectory import Line

        start = tuple(float(a) for a in self.pose_cmd)
        end = tuple(float(a) + float(d) for a, d in zip(start, delta, strict=True))
        if self.grasp is not None:  # the fingers must be able to follow: refused like an unreachable move
            try:
                self.grasp.check_reach(end)
            except GraspError as exc:
                raise ConsoleError(f"object: the end pose ({end[0] * 1e3:g} mm, {end[1] * 1e3:g} mm, "
                                   f"{end[2]:g} rad) is out of the fingers' reach: {exc}") from None
        self.start_plan(Line(start, end, duration_s))  # type: ignore[arg-type]

    def _plan_step(self, tick: int) -> None:
        if self.plan is None:
            return
        t = tick / self.rate_hz - self.plan_t0_s + self.lead_s
        pose = np.asarray(self.plan.sample(min(t, self.plan.duration_s)).pose, dtype=float)
        tips = self.grasp.tip_targets(pose)
        for f, fv in self.fingers.items():
            fv.target = (float(tips[f - 1][0]), float(tips[f - 1][1]), None)
        self.pose_cmd = pose
        if t >= self.plan.duration_s:
            self.plan = None

    def measured_tip(self, finger: int) -> tuple[float, float] | None:
        """The tip from the plant's Encoders through FK, base frame, m (None: no valid reading yet)."""
        from cangrip.firmware_py.kinematics import fk

        enc = self.fingers[finger].frames.get("Encoders")
        if enc is None or any(enc.get(k) is None for k in ("Q1", "Q2", "Q3")):
            return None
        q = [float(enc[k] or 0.0) for k in ("Q1", "Q2", "Q3")]
        return fk(q, self.link_m)[2]

    def batch(self, tick: int) -> list[can.Message]:
        """The frames of host tick ``tick``: the queued commands in order, then (host mode) every streamed
        TipTarget and ForceSetpoint, then HostTick(tick)."""
        out, self._queue = self._queue, []
        if self.host:
            self._plan_step(tick)
            for f, fv in self.fingers.items():
                if fv.target is None and fv.hold:
                    tip = self.measured_tip(f)
                    if tip is not None:
                        fv.target, fv.hold = (tip[0], tip[1], None), False
                if fv.target is not None:
                    x, y, phi = fv.target
                    out += self.signed(self.encode("TipTarget", f, {"X": x, "Y": y, "Phi": phi}))
                if fv.force is not None:
                    out += self.signed(self.encode("ForceSetpoint", f, {"Fx": fv.force[0], "Fy": fv.force[1]}))
            out.append(self.encode("HostTick", None, {"Tick": tick}))
        return out

    def flush(self) -> list[can.Message]:
        """The queued commands, to send now (no plant clock: there is no host tick to wait for)."""
        out, self._queue = self._queue, []
        return out

    # ---- conditions (for wait) ------------------------------------------------------------------

    def status_value(self, finger: int, signal: str) -> float | None:
        st = self.fingers[finger].frames.get("Status")
        return None if st is None else st.get(signal)

    def blocked(self, finger: int, joint: int) -> bool | None:
        """Status.BlockedMask bit joint-1 of the finger's last Status (None: no Status yet)."""
        m = self.status_value(finger, "BlockedMask")
        return None if m is None else bool(int(m) & (1 << (joint - 1)))

    def faults(self, finger: int) -> int:
        """The latched fault bits of the finger's last Status (0 before one)."""
        m = self.status_value(finger, "Faults")
        return 0 if m is None else int(m)

    def events_since(self, seen: int) -> list[dict[str, float | None]]:
        """The PlantEvents heard after the first ``seen`` (at most the last 200)."""
        new = self.events_seen - seen
        return self.plant_events[-new:] if new > 0 else []

    def tip_error_m(self, finger: int) -> float | None:
        """|measured tip - streamed target|, m (None without both)."""
        tip, tgt = self.measured_tip(finger), self.fingers[finger].target
        if tip is None or tgt is None:
            return None
        return math.hypot(tip[0] - tgt[0], tip[1] - tgt[1])

    # ---- display --------------------------------------------------------------------------------

    def _name(self, base: str, signal: str, value: float | None, finger: int | None = 1) -> str:
        if value is None:
            return "none"
        sig = next(s for s in self.proto.info(base, finger).signals if s.name == signal)
        if sig.kind == "enum":
            return sig.choices.get(int(value), str(int(value)))
        if sig.kind == "bitfield":
            names = [nm for bit, nm in sorted(sig.choices.items()) if int(value) & bit]
            return "|".join(names) if names else "-"
        return f"{value:g}"

    @staticmethod
    def _q(values: dict[str, float | None] | None, keys: Sequence[str]) -> str:
        if values is None:
            return "-"
        return " ".join("none" if values.get(k) is None else f"{float(values[k] or 0.0):+.4f}" for k in keys) + " rad"

    @staticmethod
    def _mm(p: Sequence[float | None] | None) -> str:
        if p is None or any(c is None for c in p):
            return "-"
        return f"({float(p[0] or 0.0) * 1e3:+.2f}, {float(p[1] or 0.0) * 1e3:+.2f}) mm"

    def state_name(self, finger: int) -> str:
        """The finger's node state by its DBC name (Status, else Heartbeat; "?" before either)."""
        fv = self.fingers[finger]
        for base in ("Status", "Heartbeat"):
            got = fv.frames.get(base)
            if got is not None:
                return self._name(base, "State", got.get("State"), finger)
        return "?"

    def faults_text(self, finger: int, bits: int) -> str:
        return self._name("Status", "Faults", float(bits), finger)

    def event_text(self, ev: dict[str, float | None]) -> str:
        """One PlantEvent by its DBC names: ``fault_applied seize F1 J2 (tick 510)``."""
        kind = int(ev.get("Kind") or 0)
        return (f"{self._name('PlantEvent', 'Event', ev.get('Event'), None)}"
                f"{' ' + self._name('PlantEvent', 'Kind', float(kind), None) if kind else ''}"
                f" F{int(ev.get('Finger') or 0)} J{int(ev.get('Joint') or 0)} (tick {int(ev.get('Tick') or 0)})")

    def status_text(self, finger: int | None = None) -> str:
        """The decoded status of every finger (or one), the object pose and the bus counts."""
        lines = []
        if self.tick is None:
            lines.append("clock: no SYNC seen (no plant on the bus?)")
        else:
            lines.append(f"tick {self.tick} = {self.now_s:.3f} s simulated")
        if self.object_pose is not None:
            p = self.object_pose
            lines.append(f"object: x {float(p['X'] or 0) * 1e3:+.3f} mm, y {float(p['Y'] or 0) * 1e3:+.3f} mm, "
                         f"theta {float(p['Theta'] or 0):+.4f} rad (ObjectPose)")
        for f in [finger] if finger else list(self.fingers):
            fv = self.fingers[f]
            st = fv.frames.get("Status")
            if st is None:
                hb = fv.frames.get("Heartbeat")
                state = self._name("Heartbeat", "State", hb.get("State"), f) if hb else "not heard"
                lines.append(f"F{f} {state} (no Status yet)")
            else:
                lines.append(
                    f"F{f} {self._name('Status', 'State', st['State'], f)}  "
                    f"ik={self._name('Status', 'IkStatus', st['IkStatus'], f)}  "
                    f"faults={self._name('Status', 'Faults', st['Faults'], f)}  "
                    f"limits={self._name('Status', 'Limits', st['Limits'], f)}  "
                    f"blocked={self._name('Status', 'BlockedMask', st['BlockedMask'], f)}  "
                    f"moved={self._name('Status', 'MovedPattern', st['MovedPattern'], f)}  "
                    f"seq={int(st['TargetSeq'] or 0)}  dist={float(st['Distance'] or 0) * 1e3:.3f} mm")
            lines.append(f"   planned  {self._q(fv.frames.get('JointAngles'), ('Theta1', 'Theta2', 'Theta3'))}"
                         f"   measured {self._q(fv.frames.get('JointMeasured'), ('Q1', 'Q2', 'Q3'))}"
                         f"   encoders {self._q(fv.frames.get('Encoders'), ('Q1', 'Q2', 'Q3'))}")
            rep = fv.frames.get("TipReport")
            lines.append(f"   tip: measured {self._mm(self.measured_tip(f))}   "
                         f"reported {self._mm(None if rep is None else (rep['X'], rep['Y']))}   "
                         f"target {self._mm(None if fv.target is None else fv.target[:2])}")
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        lines.append(f"bus: {self.frames} frames heard, rejected: {rej}")
        return "\n".join(lines)

    def ack_text(self, finger: int, ack: dict[str, float | None]) -> str:
        pid = self._name("ConfigAck", "ParamId", ack["ParamId"], finger)
        idx = int(ack["Index"] or 0)
        res = self._name("ConfigAck", "Result", ack["Result"], finger)
        return f"F{finger} ConfigAck {pid}{f'[{idx}]' if idx else ''}: {res}, value in effect {ack['Value']:g}"

    # ---- why: the fault details the MCUs sent -------------------------------------------------------

    def detail_text(self, finger: int, d: dict[str, float | None]) -> str:
        """One FaultDetail in words, by the DBC's names and units: ``F2: JOINT_BLOCKED at t=3.004 s (tick 751):
        joint 2 blocked: its blocked-joint transducer fired``."""
        fault = self._name("FaultDetail", "Fault", d.get("Fault"), finger)
        reason = self._name("FaultDetail", "Reason", d.get("Reason"), finger)
        try:
            unit = FAULT_REASON_UNIT[FaultReason(int(d.get("Reason") or 0))]
        except ValueError:
            unit = ""
        vmax = next(s.maximum for s in self.proto.info("FaultDetail", finger).signals if s.name == "Value")

        def q(x: float | None) -> str:
            if x is None:
                return "?"
            digits = 3 if unit == "s" else 4
            return f"{'>= ' if x >= vmax else ''}{x:.{digits}f} {unit}".rstrip()

        text = REASON_TEXT.get(reason, f"reason {reason}").format(j=int(d.get("Joint") or 0), v=q(d.get("Value")),
                                                                  l=q(d.get("Limit")))
        tick = int(d.get("Tick") or 0)
        return f"F{finger}: {fault} at t={tick / self.rate_hz:.3f} s (tick {tick}): {text} [{reason}]"

    def details_since(self, finger: int, heard: int) -> list[str]:
        """The finger's FaultDetail frames heard after the first ``heard``, in words (at most the kept ones)."""
        fv = self.fingers[finger]
        new = min(fv.details_heard - heard, len(fv.details))
        return [self.detail_text(finger, d) for d in fv.details[len(fv.details) - new:]] if new > 0 else []

    def why_text(self, finger: int, last: int = 5) -> str:
        """The finger's last ``last`` FaultDetail frames in words, and the faults its last Status reports."""
        fv = self.fingers[finger]
        st = fv.frames.get("Status") or fv.frames.get("Heartbeat")
        now = "not heard yet" if st is None else self.faults_text(finger, int(st.get("Faults") or 0))
        head = f"F{finger} latched faults now: {now}"
        if not fv.details:
            return f"{head}; no FaultDetail heard (the MCU sends one when a fault latches)"
        shown = fv.details[-last:]
        more = len(fv.details) - len(shown)
        lines = [head + (f"; the last {len(shown)} of {len(fv.details)} fault details:" if more else ":")]
        lines += ["  " + self.detail_text(finger, d) for d in shown]
        return "\n".join(lines)

    # ---- watch: signals by their DBC names -----------------------------------------------------------

    def watch_signal(self, spec: str) -> tuple[str, str]:
        """``MESSAGE.SIGNAL`` (DBC names, case-insensitive) -> (message name, signal name).

        :raises ConsoleError: no such message or signal (did-you-mean)."""
        name, dot, sig = spec.partition(".")
        if not dot or not name or not sig:
            raise ConsoleError(f"{spec!r}: expected MESSAGE.SIGNAL (e.g. JointMeasured_F2.Q2)")
        info = self.message(name)
        by_lower = {s.name.lower(): s.name for s in info.signals}
        if sig.lower() not in by_lower:
            close = difflib.get_close_matches(sig, [s.name for s in info.signals], n=3, cutoff=0.5)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ConsoleError(f"{info.name} has no signal {sig!r}{hint} (signals: "
                               f"{', '.join(s.name for s in info.signals)})")
        return info.name, by_lower[sig.lower()]

    def signal_now(self, message: str, signal: str) -> float | None:
        """The last value heard of ``message.signal`` (SI; None: not heard, or no value)."""
        got = self.latest.get(message)
        return None if got is None else got.get(signal)

    def signal_text(self, message: str, signal: str) -> str:
        """The last value of ``message.signal`` by the DBC's value names, with its unit ("-": not heard)."""
        info = self.proto.messages[message]
        if message not in self.latest:
            return "-"
        value = self.latest[message].get(signal)
        sig = next(s for s in info.signals if s.name == signal)
        text = self._name(info.base, signal, value, info.finger)
        return f"{text} {sig.unit}" if value is not None and sig.kind in ("scaled", "float32") and sig.unit else text

