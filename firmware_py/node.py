"""The finger MCU node: a pure frame-level program (``McuProgram``) and its thin asyncio shell (``McuNode``).

Time is the plant's: ``t = tick * control period`` from the SYNC frame (docs/runtime.md), never the wall
clock. Per tick: SYNC(k) applies the host commands received since SYNC(k-1) (in arrival order); the
Encoders frame (with the latest TipForce) runs ``FingerCore.tick``; then the node sends, on host ticks
(k % host_every == 0), Status, JointAngles, JointMeasured, Elbows and TipReport, every heartbeat period
(k % heartbeat_every == 0) the Heartbeat, and last the ActuatorTorque frame. Periods come from the DBC's
cycle times. Units: SI (m, rad, s, N, N·m).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from typing import Any

import can
import numpy as np

from cangrip import dbc
from cangrip.dbc import (
    Accepted,
    ConfigResult,
    Fault,
    Limit,
    NodeCommand,
    ParamId,
    Protocol,
    Rejected,
    RejectReason,
)
from cangrip.dbc.asyncbus import AsyncBus, TransportClosed
from cangrip.dbc.codec import SPLIT_IO_BUS
from cangrip.dbc.enums import FAULT_REASON_FAULT, FaultReason, NodeState
from cangrip.dbc.secoc import FD, AuthReason, Security, Verifier
from cangrip.firmware_py.estimator import KalmanBackend
from cangrip.firmware_py.kinematics import fk
from cangrip.firmware_py.statemachine import (
    Calibrated,
    CommandKind,
    FaultCause,
    FaultLatched,
    FingerCore,
    Refused,
    TickOutput,
    Transition,
    check_config,
)
from cangrip.firmware_py.wire import (
    PERIOD_REL_TOL,
    BlockedPolicy,
    IkBook,
    IkReport,
    ParamOutcome,
    Settings,
    ack_values,
    angles_values,
    apply_param,
    default_settings,
    elbows_values,
    encoder_inputs,
    heartbeat_values,
    param_value,
    status_values,
    tip_values,
    torque_values,
)

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())  # a library: silent unless the application configures logging

#: host command frames (queued, applied at the next SYNC)
HOST_FRAMES = ("TipTarget", "ForceSetpoint", "NodeCommand", "ConfigWrite", "Obstacle")
#: every frame a finger MCU listens to (besides SYNC)
MCU_FRAMES = (*HOST_FRAMES, "Encoders", "TipForce")
#: rejections on this finger's own command ids that latch the node's E2E_ERRORS report bit
E2E_ERROR_REASONS = frozenset(
    {RejectReason.E2E_CRC, RejectReason.E2E_REPEATED, RejectReason.E2E_WRONG_SEQUENCE, RejectReason.WRONG_LENGTH}
)
#: bound of the command queue between two SYNCs, frames (drop-oldest, counted)
COMMAND_QUEUE = 64
#: how many refusal reasons / fault events the summary keeps
KEEP_LAST = 20
#: the FaultDetail reason of each rejection that latches E2E_ERRORS
E2E_ERROR_CAUSES = {RejectReason.E2E_CRC: FaultReason.E2E_CRC, RejectReason.E2E_REPEATED: FaultReason.E2E_REPEATED,
                    RejectReason.E2E_WRONG_SEQUENCE: FaultReason.E2E_WRONG_SEQUENCE,
                    RejectReason.WRONG_LENGTH: FaultReason.WRONG_LENGTH}

Out = tuple[str, dict[str, float | None]]


@dataclass(frozen=True)
class NodeConfig:
    """Start-up settings of one finger MCU node (None = from the DBC / the core's defaults).

    :param settings: the configuration in force at (re)boot; ConfigWrite changes it in PREOP.
    :param control_period_s: control tick at boot, s (None: the DBC's ControlPeriodMs; must match the plant's
        SYNC rate). Unpinned (None), the node takes the period the host configures (ConfigWrite
        control_period, which the host writes when its rate is not the DBC's); pinned, a host that
        configures another period is refused, and a pinned period other than the DBC's that no host
        confirmed refuses START (CONFIG_REFUSED): an MCU never runs at a period nobody agreed on.
    :param backend: the Kalman filter implementation of the core: SCALAR (the default, the 2-state
        equations in floats, cross-checked against filterpy's KalmanFilter in tests/test_mcu_estimator.py)
        costs the node's tick about a third less than FILTERPY (docs/performance.md).
    """

    settings: Settings | None = None
    control_period_s: float | None = None
    backend: KalmanBackend = KalmanBackend.SCALAR


@dataclass
class McuSummary:
    """Figures of one node run (frames unless said otherwise)."""

    finger: int
    ticks: int = 0  # control ticks run (Encoders frames processed)
    last_tick: int | None = None  # the last SYNC tick seen
    state: str = "BOOT"  # the core's state at the end
    faults: int = 0  # Status.Faults at the end
    sent: Counter[str] = field(default_factory=Counter)  # by base name
    send_failed: int = 0
    accepted: Counter[str] = field(default_factory=Counter)  # by base name
    rejected: Counter[str] = field(default_factory=Counter)  # by reason (without not_accepted)
    ignored: int = 0  # well-formed frames for other nodes (not_accepted)
    rx_overflow: int = 0  # frames dropped by the AsyncBus receive queue
    commands: Counter[str] = field(default_factory=Counter)  # applied host commands by kind
    command_queue_overflow: int = 0
    dropped_by_reset: int = 0  # queued commands discarded by a RESET
    sync_missing: int = 0  # Encoders frames without a new SYNC (the tick was advanced by one)
    sync_stale: int = 0  # SYNC frames not newer than the last one (ignored)
    encoders_before_sync: int = 0  # Encoders frames before the first SYNC (no time yet: ignored)
    refusals: int = 0
    refusal_reasons: list[str] = field(default_factory=list)  # the last KEEP_LAST, "tick: reason"
    fault_events: list[str] = field(default_factory=list)  # the last KEEP_LAST, "tick: BITS detail"
    ik_status: Counter[str] = field(default_factory=Counter)  # IK outcomes of new targets and re-solves
    ik_resolves: int = 0  # re-solves after the blocked mask changed
    ik_errors: int = 0
    targets_ignored: int = 0  # TipTargets while not operational
    config_acks: Counter[str] = field(default_factory=Counter)  # by ConfigResult name
    resets: int = 0
    torque_nonfinite: int = 0  # non-finite torques replaced by 0 before encoding (should stay 0)
    calibrations: list[str] = field(default_factory=list)  # "tick: outcome; estimates" of each calibrate

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready figures."""
        d = asdict(self)
        for key in ("sent", "accepted", "rejected", "commands", "ik_status", "config_acks"):
            d[key] = dict(sorted(getattr(self, key).items()))
        return d


class McuProgram:
    """The frame-level logic of one finger MCU (pure: no I/O, no asyncio, no clock).

    Feed it every frame the receiver accepted (:meth:`on_accepted`) and every rejection
    (:meth:`on_rejected`); it returns the frames to send, in order, as ``(base name, values)``. ``now_s``
    is the simulated time to pass to the receiver.
    """

    def __init__(self, proto: Protocol, finger: int, config: NodeConfig | None = None) -> None:
        cfg = config or NodeConfig()
        self.proto = proto
        self.finger = finger
        #: the period the node boots with, s, and whether it was given (pinned) rather than the DBC's
        self.boot_dt_s = cfg.control_period_s if cfg.control_period_s is not None else proto.control_period_s
        self.period_pinned = cfg.control_period_s is not None
        self.dt_s = self.boot_dt_s
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"McuNode F{finger}: control_period_s must be > 0 s, got {self.dt_s}")
        host_s = proto.info("Status", finger).cycle_time_s
        hb_s = proto.info("Heartbeat", finger).cycle_time_s
        if host_s is None or hb_s is None:
            raise ValueError(f"{proto.path.name}: Status/Heartbeat of finger {finger} need a cycle time")
        self.host_cycle_s = host_s
        self.host_every = max(1, round(host_s / self.dt_s))
        self.initial = cfg.settings or default_settings(self.dt_s, self.host_every * self.dt_s, hb_s)
        reason = check_config(self.initial.mcu, self.dt_s)
        if reason:
            raise ValueError(f"McuNode F{finger}: settings.mcu refused: {reason}")
        self.torque_max_nm = proto.info("ActuatorTorque", finger).signals[0].maximum
        self.backend = cfg.backend
        self.summary = McuSummary(finger)
        self.tick: int | None = None
        self._queue: deque[Accepted] = deque()
        self._details: list[Out] = []  # FaultDetail frames of faults latched since the last frames sent
        self._reboot()

    # ---- life cycle ------------------------------------------------------------------------

    def _reboot(self) -> None:
        self.dt_s = self.boot_dt_s  # a reset forgets a configured period, as every other parameter
        self.host_every = max(1, round(self.host_cycle_s / self.dt_s))
        #: the period in force is agreed on: the DBC's, or one the host's ConfigWrite control_period set
        self.period_confirmed = math.isclose(self.dt_s, self.proto.control_period_s, rel_tol=PERIOD_REL_TOL)
        self.core = FingerCore(self.dt_s, self.backend)
        self.settings = self.initial
        self.ik = IkBook(self.settings)
        self.node_faults = Fault(0)  # the node's own latched report bits (E2E_ERRORS)
        self.blocked: tuple[bool, ...] = (False, False, False)
        self.force_n: list[float] | None = None
        self.last_target_s: float | None = None
        self.ran_tick = True  # no tick is pending until a SYNC arrives
        self.last_out: TickOutput | None = None
        self.q_valid = [False, False, False]

    def boot(self) -> list[Out]:
        """Power-up: the boot-up Heartbeat (State=boot); the core then waits in PREOP."""
        self._note(self.core.boot(self.now_s))
        return [("Heartbeat", heartbeat_values(NodeState.BOOT, 0))]

    @property
    def now_s(self) -> float:
        """Simulated time of the last SYNC, s (0 before the first)."""
        return 0.0 if self.tick is None else self.tick * self.dt_s

    @property
    def heartbeat_every(self) -> int:
        """Heartbeat period in ticks."""
        return max(1, round(self.settings.heartbeat_period_s / self.dt_s))

    @property
    def state(self) -> NodeState:
        return self.core.sm.state

    @property
    def faults(self) -> int:
        """Status.Faults: the core's latched bits and the node's."""
        return int(self.core.sm.faults) | int(self.node_faults)

    # ---- receive --------------------------------------------------------------------------

    def on_rejected(self, rej: Rejected) -> None:
        """Count a rejected frame; E2E / length errors on this finger's command ids latch E2E_ERRORS."""
        if rej.reason == RejectReason.NOT_ACCEPTED:
            self.summary.ignored += 1
            return
        self.summary.rejected[rej.reason.value] += 1
        if rej.reason in E2E_ERROR_REASONS and rej.finger == self.finger and rej.name is not None:
            info = self.proto.messages.get(rej.name)
            # a host command, or an FD frame that bundles host commands (Command = TipTarget + ForceSetpoint)
            host = info is not None and (info.base in HOST_FRAMES or any(
                part in HOST_FRAMES for part, _names in info.parts))
            if host and not self.node_faults & Fault.E2E_ERRORS:
                self.node_faults |= Fault.E2E_ERRORS
                self._event(f"E2E_ERRORS {rej.name} {rej.reason.value} {rej.detail}")
                self._detail(FaultCause(E2E_ERROR_CAUSES[rej.reason]))

    def on_auth_rejected(self, reason: AuthReason) -> None:
        """Count an authenticated frame that failed (by reason, beside the codec's reasons); latches nothing:
        a frame anyone on the bus can send must not change the finger's state."""
        self.summary.rejected[reason.value] += 1

    def on_accepted(self, acc: Accepted) -> list[Out]:
        """Handle one accepted frame; returns the frames to send now, in order."""
        self.summary.accepted[acc.base] += 1
        base = acc.base
        if base == "Auth":  # the verifier took it (the receiver accepts it only to count it)
            return []
        if base == "SYNC":
            return self._with_details(self._on_sync(int(acc.values["Tick"] or 0)))
        if base == "Encoders":
            return self._with_details(self._on_encoders(acc.values))
        if base == "TipForce":
            fx, fy = acc.values["Fx"], acc.values["Fy"]
            self.force_n = None if fx is None or fy is None else [float(fx), float(fy)]
            return []
        if base in HOST_FRAMES:
            if len(self._queue) >= COMMAND_QUEUE:
                self._queue.popleft()
                self.summary.command_queue_overflow += 1
            self._queue.append(acc)
        return []

    def _with_details(self, outs: list[Out]) -> list[Out]:
        """The FaultDetail frames of the faults latched since the last send, first (EMCY-like: at once)."""
        if not self._details:
            return outs
        details, self._details = self._details, []
        return details + outs

    def _on_sync(self, tick: int) -> list[Out]:
        if self.tick is not None and tick <= self.tick:
            self.summary.sync_stale += 1
            return []
        self.tick = tick
        self.summary.last_tick = tick
        self.ran_tick = False
        return self._apply_queue()

    def _on_encoders(self, values: dict[str, float | None]) -> list[Out]:
        outs: list[Out] = []
        if self.tick is None:
            self.summary.encoders_before_sync += 1
            return outs
        if self.ran_tick:  # the SYNC of this tick was lost: advance by one tick
            self.summary.sync_missing += 1
            self.tick += 1
            self.summary.last_tick = self.tick
            outs += self._apply_queue()
        self.ran_tick = True
        return outs + self._run_tick(values)

    # ---- commands (applied at SYNC) ---------------------------------------------------------------

    def _apply_queue(self) -> list[Out]:
        outs: list[Out] = []
        while self._queue:
            acc = self._queue.popleft()
            outs += self._apply(acc)
        return outs

    def _apply(self, acc: Accepted) -> list[Out]:
        now = self.now_s
        v = acc.values
        if acc.base == "NodeCommand":
            return self._node_command(int(v["Command"] or 0))
        if acc.base == "ConfigWrite":
            return self._config_write(int(v["ParamId"] or 0), int(v["Index"] or 0), float(v["Value"] or 0.0))
        if acc.base == "Obstacle":
            self.summary.commands["obstacle"] += 1
            self.ik.set_obstacle(float(v["DX"] or 0.0), float(v["DY"] or 0.0), float(v["R"] or 0.0))
            return []
        if acc.base == "ForceSetpoint":
            self.summary.commands["force"] += 1
            self._note(self.core.on_command(CommandKind.FORCE, (v["Fx"], v["Fy"]), now))
            return []
        # TipTarget
        self.summary.commands["target"] += 1
        if self.state != NodeState.OPERATIONAL or not self.ik.armed:
            self.summary.targets_ignored += 1
            self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
            return []
        x, y, phi = v["X"], v["Y"], v["Phi"]
        rep = self.ik.new_target(float(x or 0.0), float(y or 0.0), None if phi is None else float(phi),
                                 int(acc.counter or 0), self.blocked)
        self.last_target_s = now
        self._execute(rep, fed=True)
        return []

    def _execute(self, rep: IkReport | None, *, fed: bool) -> None:
        """Hand the IK outcome to the core: a new segment to θ_k, or (policy STAY, no motion) nothing."""
        now = self.now_s
        if rep is None:
            return
        self.summary.ik_status[rep.status.name.lower()] += 1
        self.summary.ik_errors = self.ik.errors
        self.core.target_unreachable = rep.status != dbc.IkStatus.OK
        stay = rep.status != dbc.IkStatus.OK and self.settings.blocked_policy == BlockedPolicy.STAY
        if fed:
            kind = CommandKind.KEEPALIVE if stay else CommandKind.TARGET
            self._note(self.core.on_command(kind, None if stay else rep.theta, now))
        elif not stay:
            self._note(self.core.retarget(rep.theta, now))

    def _node_command(self, cmd: int) -> list[Out]:
        now = self.now_s
        try:
            name = NodeCommand(cmd).name.lower()
        except ValueError:
            name = f"command_{cmd}"
        self.summary.commands[name] += 1
        was = self.state
        if cmd == NodeCommand.RESET:
            self.summary.resets += 1
            self.summary.dropped_by_reset += len(self._queue)
            self._queue.clear()
            tick, ran = self.tick, self.ran_tick
            self._reboot()
            self.tick, self.ran_tick = tick, ran
            return self.boot()
        if cmd == NodeCommand.START:
            if not self.period_confirmed and self.state == NodeState.PREOP:
                reason = (f"control_period: this MCU runs at {self.dt_s:g} s (--rate {1 / self.dt_s:g} Hz) but "
                          f"the host configured none, so its period is the DBC's {self.proto.control_period_s:g} s")
                self._refusal(f"start: {reason}")
                cause = FaultCause(FaultReason.PERIOD_UNCONFIRMED, 0, self.dt_s, self.proto.control_period_s)
                self._note(self.core.sm.on_fault(Fault.CONFIG_REFUSED, now, reason, causes=(cause,)))
                return []
            if self.core.sm.config is None and self.state == NodeState.PREOP:
                self._note(self.core.on_command(CommandKind.CONFIGURE, self.settings.mcu, now))
            self._note(self.core.on_command(CommandKind.START, None, now))
        elif cmd == NodeCommand.STOP:
            self._note(self.core.on_command(CommandKind.STOP, None, now))
        elif cmd == NodeCommand.CALIBRATE:
            self._note(self.core.on_command(CommandKind.CALIBRATE, None, now))
        elif cmd == NodeCommand.CLEAR_FAULTS:
            self.node_faults = Fault(0)
            self._note(self.core.on_command(CommandKind.CLEAR, None, now))
        elif cmd == NodeCommand.ENTER_PREOP:
            kind = CommandKind.STOP if self.state == NodeState.OPERATIONAL else CommandKind.KEEPALIVE
            if self.state in (NodeState.FAULT, NodeState.TIMEOUT):
                self._refusal(f"enter_preop: refused in {self.state.name} (clear the faults first)")
            self._note(self.core.on_command(kind, None, now))
        self._sync_ik(was)
        return []

    def _sync_ik(self, was: NodeState) -> None:
        """Keep the IK book in step with the core's state: armed exactly while OPERATIONAL."""
        st = self.state
        if st != NodeState.OPERATIONAL:
            if self.ik.armed:
                self.ik.disarm()
                self.core.target_unreachable = False
            return
        if was != NodeState.OPERATIONAL or not self.ik.armed:
            hold = self.core.sm.hold_q
            q = hold if hold is not None else (self.last_out.q_rad if self.last_out is not None else None)
            if q is not None:
                self.ik.arm([float(a) for a in q])
                self.core.target_unreachable = False
                self.last_target_s = None

    def _config_write(self, pid: int, index: int, value: float) -> list[Out]:
        now = self.now_s
        self.summary.commands["config_write"] += 1
        result = ConfigResult.OK
        if self.state != NodeState.PREOP:
            result = ConfigResult.REFUSED_STATE
            self._refusal(f"ConfigWrite {pid}[{index}]: only in PREOP (state {self.state.name})")
            self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
        else:
            out = apply_param(self.settings, pid, index, value, dt_s=self.dt_s, torque_max_nm=self.torque_max_nm)
            new_dt = out.settings.mcu.estimator.dt_s
            if out.result == ConfigResult.OK and pid == ParamId.CONTROL_PERIOD and self.period_pinned and (
                    new_dt != self.dt_s):
                out = ParamOutcome(ConfigResult.OUT_OF_RANGE, self.settings,
                                   f"control_period: the host configures {value:g} s but this MCU was started "
                                   f"at {self.dt_s:g} s (--rate {1 / self.dt_s:g} Hz)")
            if out.result == ConfigResult.OK and pid == ParamId.CONTROL_PERIOD:
                unstable = check_config(out.settings.mcu, new_dt) if new_dt != self.dt_s else ""
                if unstable:  # the configuration in force would not run at that tick (a pole too fast for it)
                    result = ConfigResult.REFUSED_UNSTABLE
                    self._refusal(f"control_period: {value:g} s: {unstable}")
                    self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
                else:
                    self.period_confirmed = True
                    if new_dt != self.dt_s:
                        self._adopt_period(out.settings)
                    else:
                        self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
            elif out.result != ConfigResult.OK:
                result = out.result
                self._refusal(out.reason)
                self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
            elif out.settings.mcu != self.settings.mcu:
                tr = self._note(self.core.on_command(CommandKind.CONFIGURE, out.settings.mcu, now))
                if any(isinstance(a, Refused) for a in tr.actions):
                    result = ConfigResult.REFUSED_UNSTABLE
                else:
                    self._take(out.settings)
            else:
                self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
                self._take(out.settings)
        self.summary.config_acks[result.name.lower()] += 1
        return [("ConfigAck", ack_values(pid, index, result, param_value(self.settings, pid, index)))]

    def _adopt_period(self, settings: Settings) -> None:
        """Run at the control period of ``settings`` from now on (PREOP): a new core for the new tick, with
        the configuration the old one had (its estimator's and interpolator's tick the new one)."""
        was_configured = self.core.sm.config is not None
        self.dt_s = settings.mcu.estimator.dt_s
        self.host_every = max(1, round(self.host_cycle_s / self.dt_s))
        self.core = FingerCore(self.dt_s, self.backend)
        now = self.now_s
        self._note(self.core.boot(now))
        self._note(self.core.on_command(CommandKind.KEEPALIVE, None, now))
        if was_configured:
            self._note(self.core.on_command(CommandKind.CONFIGURE, settings.mcu, now))
        self._take(settings)

    def _take(self, settings: Settings) -> None:
        self.settings = settings
        self.ik.settings = settings

    # ---- one control tick ---------------------------------------------------------------------

    def _run_tick(self, values: dict[str, float | None]) -> list[Out]:
        now = self.now_s
        tick = self.tick if self.tick is not None else 0
        enc, transducers = encoder_inputs(values)
        self.q_valid = [math.isfinite(a) for a in enc]
        was = self.state
        out = self.core.tick(now, enc, transducers, self.force_n)
        self.summary.ticks += 1
        self.last_out = out
        for act in out.events:
            self._action(act)
        self._sync_ik(was)
        if self.state == NodeState.OPERATIONAL and out.blocked != self.blocked:
            self.blocked = out.blocked
            if self.ik.target is not None:
                # a seized joint's angle: this tick's reading (the estimate lags a sudden stop)
                q_meas = [enc[j] if math.isfinite(enc[j]) else float(out.q_rad[j]) for j in range(3)]
                rep = self.ik.resolve(out.blocked, q_meas)
                self.summary.ik_resolves += 1
                self._execute(rep, fed=False)
        elif self.state != NodeState.OPERATIONAL:
            self.blocked = out.blocked
        outs: list[Out] = []
        if tick % self.host_every == 0:
            outs += self.status_frames(out)
        if tick % self.heartbeat_every == 0:
            outs.append(("Heartbeat", heartbeat_values(self.state, self.faults)))
        torque = np.asarray(out.torque_nm, dtype=float).tolist()
        if not all(map(math.isfinite, torque)):
            self.summary.torque_nonfinite += 1
        outs.append(("ActuatorTorque", torque_values(torque)))
        return outs

    def limits(self, out: TickOutput) -> int:
        """Status.Limits: the core's limiting bits, and SETPOINT_STALE when targets stopped coming."""
        bits = int(out.limits)
        if (
            self.state == NodeState.OPERATIONAL
            and self.last_target_s is not None
            and self.now_s - self.last_target_s > 2 * self.host_every * self.dt_s + 0.5 * self.dt_s
        ):
            bits |= int(Limit.SETPOINT_STALE)
        return bits

    def status_frames(self, out: TickOutput) -> list[Out]:
        """Status, JointAngles, JointMeasured, Elbows, TipReport of this tick."""
        rep = self.ik.report
        q_est = [float(a) for a in out.q_rad]
        if rep is not None:
            theta, tip, m1, m2 = rep.theta, rep.tip, rep.m1, rep.m2
        else:
            prev = self.ik.theta_prev
            theta = prev if prev is not None else (q_est[0], q_est[1], q_est[2])
            m1, m2, tip = fk(theta, self.settings.mcu.link_m)
        measured: list[float | None] = [q_est[j] if self.q_valid[j] else None for j in range(3)]
        return [
            ("Status", status_values(self.state, rep, self.faults, self.limits(out), out.blocked)),
            ("JointAngles", angles_values("Theta", list(theta))),
            ("JointMeasured", angles_values("Q", measured)),
            ("Elbows", elbows_values(m1, m2)),
            ("TipReport", tip_values(tip)),
        ]

    # ---- bookkeeping ----------------------------------------------------------------------------

    def _note(self, tr: Transition) -> Transition:
        for act in tr.actions:
            self._action(act)
        return tr

    def _action(self, act: object) -> None:
        if isinstance(act, Refused):
            self._refusal(act.reason)
        elif isinstance(act, Calibrated):
            est = act.estimate
            line = f"{self.tick}: {act.detail}" + ("" if est is None else (
                f"; masses {_fmt(est.mass_kg)} kg, viscous {_fmt(est.viscous_nms)} N*m*s/rad, "
                f"coulomb {_fmt(est.coulomb_nm)} N*m" + ("" if act.applied else " (not applied)")))
            _keep(self.summary.calibrations, line)
            log.info("F%d %s", self.finger, line)
        elif isinstance(act, FaultLatched):
            self._event(f"{act.faults!r} {act.detail}")
            for cause in act.causes:
                self._detail(cause)

    def _detail(self, cause: FaultCause) -> None:
        """Send a FaultDetail frame for this cause with the next frames (the same tick's)."""
        self._details.append(("FaultDetail", fault_detail_values(cause, self.tick or 0)))

    def _refusal(self, reason: str) -> None:
        self.summary.refusals += 1
        line = f"{self.tick}: {reason}"
        _keep(self.summary.refusal_reasons, line)
        log.info("F%d refused: %s", self.finger, line)

    def _event(self, text: str) -> None:
        line = f"{self.tick}: {text}"
        _keep(self.summary.fault_events, line)
        log.warning("F%d fault: %s", self.finger, line)

    def finish(self) -> McuSummary:
        """The summary with the final state."""
        self.summary.state = self.state.name
        self.summary.faults = self.faults
        self.summary.ik_errors = self.ik.errors
        return self.summary


def fault_detail_values(cause: FaultCause, tick: int) -> dict[str, float | None]:
    """FaultDetail frame values of one cause latched at SYNC tick ``tick`` (a non-finite value: NoValue;
    the codec saturates one beyond the signal's range at its maximum)."""
    def v(x: float | None) -> float | None:
        return None if x is None or not math.isfinite(x) else abs(float(x))

    return {"Fault": int(FAULT_REASON_FAULT[cause.reason]).bit_length() - 1, "Joint": cause.joint,
            "Reason": int(cause.reason), "Value": v(cause.value), "Limit": v(cause.limit), "TickLow": tick & 0xFFFF}


def _fmt(vals: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{v:.4g}" for v in vals) + ")"


def _keep(lst: list[str], line: str) -> None:
    lst.append(line)
    if len(lst) > KEEP_LAST:
        del lst[0]


class McuNode:
    """One finger MCU on a bus: ``await McuNode(bus, finger).run()`` until :meth:`stop`.

    :param bus: the python-can bus (handed in, never created here; not shut down here).
    :param finger: 1..max_fingers of the DBC.
    :param proto: the loaded DBC (default ``dbc.load_protocol()``).
    :param config: start-up settings (:class:`NodeConfig`).
    :param io_bus: the plant I/O bus of the split layout (scenario ``bus.layout: split``): SYNC and Encoders
        are taken from it and ActuatorTorque sent on it (``dbc.codec.SPLIT_IO_BUS``); ``bus`` is then the
        control bus (the host's commands and TipForce in, Status, heartbeats and config answers out). None:
        one bus for everything.
    """

    def __init__(
        self,
        bus: can.BusABC,
        finger: int,
        *,
        proto: Protocol | None = None,
        config: NodeConfig | None = None,
        security: Security | None = None,
        io_bus: can.BusABC | None = None,
    ) -> None:
        self.proto = proto or dbc.load_protocol()
        if not (isinstance(finger, int) and 1 <= finger <= self.proto.max_fingers):
            raise ValueError(f"McuNode: finger must be 1..{self.proto.max_fingers}, got {finger!r}")
        self.bus = bus
        self.finger = finger
        self.program = McuProgram(self.proto, finger, config)
        accept = self.proto.names(MCU_FRAMES, [finger]) | {"SYNC"}
        #: authenticated commands (dbc/secoc.py): every host command frame is held until the Auth frame that
        #: verifies it; None: commands are taken as E2E alone
        self.verifier: Verifier | None = None
        self._auth_id = -1
        #: FD profile with keys: frame id -> (length, byte of its Freshness field) of the sealed command frames
        self._sealed: dict[int, tuple[int, int]] = {}
        if security is not None:
            protected = {self.proto.info(b, finger).frame_id: (self.proto.info(b, finger).frame_id & 0x1F, b)
                         for b in HOST_FRAMES}
            key = security.keys.key(f"finger{finger}")  # the only key this MCU holds
            if self.proto.is_fd:  # the MAC is in the command frame itself (Command bundles TipTarget + ForceSetpoint)
                for fid in list(protected):
                    info = self.proto.messages[self.proto.by_id(fid).name]  # type: ignore[union-attr]
                    if info.freshness is None or info.mac is None:
                        raise ValueError(f"McuNode F{finger}: {self.proto.path.name}: {info.name} reserves no "
                                         "Freshness / MAC")
                    protected[fid] = (fid & 0x1F, info.base)
                    self._sealed[fid] = (info.length, info.freshness[0] // 8)
                self.verifier = Verifier(key, security.epoch, protected, FD, finger, security.nvm)
            else:
                self.verifier = Verifier(key, security.epoch, protected, security.profile, finger, security.nvm)
                self._auth_id = self.proto.info("Auth", finger).frame_id
                accept |= {self.proto.name("Auth", finger)}
        self.receiver = self.proto.receiver(accept)
        #: DBC ids this node does not take (the other fingers' frames, statuses): counted as ignored
        #: without decoding or building a Rejected, exactly what the receiver would count (NOT_ACCEPTED)
        self._ignored_ids = frozenset(m.frame_id for m in self.proto.messages.values() if m.name not in accept)
        #: python-can ``can_filters`` for this node's bus: the frames it takes (the launcher sets them on
        #: its in-process buses, where they are applied before the copy; see FilteringVirtualBus)
        self.can_filters = self.proto.can_filters(accept)
        self.io_bus = io_bus
        #: split layout: python-can ``can_filters`` of each bus (``can_filters`` is then the control bus's)
        self.io_can_filters: list[can.typechecking.CanFilter] = []
        if io_bus is not None:
            io_accept = (self.proto.names(sorted(SPLIT_IO_BUS), [finger]) | {"SYNC"}) & accept
            self.io_can_filters = self.proto.can_filters(io_accept)
            self.can_filters = self.proto.can_filters(accept - io_accept)
        self._io_abus: AsyncBus | None = None
        #: the frames of this profile (classic: one encoder per message; FD: bundles such as Report)
        self._packer = self.proto.packer()
        #: FD profile: ids of the frames that bundle several messages (split before the program sees them)
        self._bundled_ids = frozenset(self.proto.messages[n].frame_id for n in accept
                                      if len(self.proto.messages[n].parts) > 1)
        self.ready = asyncio.Event()  # set once listening (after the boot-up frame went out)
        self._stopping = False
        self._abus: AsyncBus | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    @property
    def summary(self) -> McuSummary:
        """The figures so far."""
        return self.program.finish()

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe to call from a signal handler of the loop, or before run)."""
        self._stopping = True
        for abus in (self._abus, self._io_abus):
            if abus is not None and not abus.closed:
                task = asyncio.get_running_loop().create_task(abus.aclose())
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)

    async def _send(self, abus: AsyncBus, outs: list[Out]) -> None:
        t = self.program.now_s
        for base, values in outs:
            try:
                frames = self._packer.put(base, values, finger=self.finger, timestamp=t)
            except dbc.EncodeError as exc:  # a bug, never a crash of the loop
                self.program.summary.send_failed += 1
                log.error("F%d: cannot encode %s: %s", self.finger, base, exc)
                continue
            for label, msg in frames:
                bus_for = self._io_abus if label in SPLIT_IO_BUS and self._io_abus is not None else abus
                try:
                    ok = bus_for.send_nowait(msg) or await bus_for.send_retry(msg, timeout_s=0.002)
                except TransportClosed:
                    return
                if ok:
                    self.program.summary.sent[label] += 1
                else:
                    self.program.summary.send_failed += 1

    def _authenticate(self, msg: can.Message) -> can.Message | None:
        """With a verifier: hold a command frame, or verify an Auth frame (the verified command, rebuilt from
        the held bytes, or None). The MAC is checked before anything else of the frame, so an attacker's frame
        never reaches the E2E checker (no counter reference moved, no E2E_ERRORS latched). On the FD profile a
        command frame carries its own Freshness and MAC: it is opened on arrival (the frame, or None)."""
        ver = self.verifier
        fid = msg.arbitration_id
        if self._sealed:  # FD: every protected frame carries its own Freshness and MAC
            sealed = self._sealed.get(fid)
            if ver is None or sealed is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame \
                    or not msg.is_fd:
                return msg  # not a sealed command frame (the codec refuses a wrong frame type before E2E)
            opened = ver.open(fid, msg.data, *sealed)
            if isinstance(opened, AuthReason):
                self.program.on_auth_rejected(opened)
                return None
            self.program.summary.accepted["Auth"] += 1
            return msg
        plain = not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd)
        if ver is None or not plain:
            return msg
        if fid in ver.protected:
            if ver.hold(fid, bytes(msg.data)):
                self.program.on_auth_rejected(AuthReason.UNAUTHENTICATED)
            return None
        if fid != self._auth_id:
            return msg
        res = ver.verify(msg.data)
        if isinstance(res, AuthReason):
            self.program.on_auth_rejected(res)
            return None
        cmd_id, payload = res
        self.program.summary.accepted["Auth"] += 1
        return can.Message(arbitration_id=cmd_id, data=payload, timestamp=msg.timestamp, is_extended_id=False,
                           check=False)

    def _handle(self, msg: can.Message) -> list[Out]:
        if msg.arbitration_id in self._ignored_ids:
            self.receiver.rejected[RejectReason.NOT_ACCEPTED] += 1
            self.program.summary.ignored += 1
            return []
        if self.verifier is not None:
            held = self._authenticate(msg)
            if held is None:
                return []
            msg = held
        res = self.receiver.receive(msg, now=self.program.now_s)
        if isinstance(res, Rejected):
            self.program.on_rejected(res)
            return []
        if res.arbitration_id in self._bundled_ids:
            outs: list[Out] = []
            for part in self.proto.split(res):
                outs += self.program.on_accepted(part)
            return outs
        return self.program.on_accepted(res)

    async def _run_split(self, abus: AsyncBus) -> McuSummary:
        """The split layout's loop: the plant I/O bus is the clock. Before each of its frames (SYNC, sensors)
        every control-bus frame already received is handled, in arrival order: a deterministic merge, since
        the program applies the host's commands at the next SYNC anyway and the plant sends SYNC(k+1) only
        after the host's HostTick(k), the last frame of the host's batch on the control bus."""
        assert self.io_bus is not None
        io = AsyncBus(self.io_bus, shutdown_bus=False)
        self._io_abus = io
        try:
            await self._send(abus, self.program.boot())
            self.ready.set()
            while not self._stopping:
                try:
                    msg = await io.recv()
                except TransportClosed:
                    break
                while msg is not None:
                    while (ctl := abus.recv_nowait() if not abus.closed else None) is not None:
                        outs = self._handle(ctl)
                        if outs:
                            await self._send(abus, outs)
                    outs = self._handle(msg)
                    if outs:
                        await self._send(abus, outs)
                    if self._stopping or io.closed:
                        break
                    msg = io.recv_nowait()
        finally:
            self.program.summary.rx_overflow = abus.stats.rx_overflow + io.stats.rx_overflow
            await io.aclose()
            await abus.aclose()
            for task in list(self._tasks):
                await task
        return self.summary

    async def run(self) -> McuSummary:
        """Boot, then serve frames until :meth:`stop`; returns the summary. Never raises on bad frames."""
        abus = AsyncBus(self.bus, shutdown_bus=False)
        self._abus = abus
        if self.io_bus is not None:
            return await self._run_split(abus)
        try:
            await self._send(abus, self.program.boot())
            self.ready.set()
            if self._stopping:
                return self.summary
            while not self._stopping:
                try:
                    msg = await abus.recv()
                except TransportClosed:
                    break
                while msg is not None:
                    outs = self._handle(msg)
                    if outs:
                        await self._send(abus, outs)
                    if self._stopping or abus.closed:
                        break
                    msg = abus.recv_nowait()
        finally:
            self.program.summary.rx_overflow = abus.stats.rx_overflow
            await abus.aclose()
            for task in list(self._tasks):
                await task
        return self.summary


__all__ = ["HOST_FRAMES", "MCU_FRAMES", "McuNode", "McuProgram", "McuSummary", "NodeConfig"]
