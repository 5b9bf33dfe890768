"""Finger MCU life cycle: BOOT -> PREOP -> OPERATIONAL, latched FAULT / COMMAND_TIMEOUT, watchdog (pure).

Events come in as method calls with the time passed in explicitly (s); what the node must do comes back
as data (``Transition`` with a tuple of actions). Nothing here does I/O.

- BOOT: ``boot()`` announces boot-up and enters PREOP. A (re)started MCU has no target: it never resumes
  an old command.
- PREOP: CONFIGURE (a ``McuConfig``, or None for the defaults) is checked; a refused one latches
  CONFIG_REFUSED with its one-line reason. START enters OPERATIONAL holding the current position.
- OPERATIONAL: TARGET commands are followed; the watchdog is fed by every accepted command (the node calls
  ``on_command`` only for frames that passed the codec/E2E checks, nothing else feeds it). No command for
  ``watchdog_timeout_s`` (default 0.2 s = 10 host periods of 20 ms) latches COMMAND_TIMEOUT: hold the
  position under a torque cap (default 30 % of the limit, 0.15 N·m).
- Latched faults (``on_fault``): SENSOR_FAULT, TRANSDUCER_FAULT, CONFIG_REFUSED, INTERNAL enter FAULT
  (zero torque for SENSOR_FAULT/INTERNAL, capped hold otherwise); JOINT_BLOCKED is latched and reported
  but the finger keeps working. Only CLEAR leaves FAULT / COMMAND_TIMEOUT: back to OPERATIONAL (or PREOP
  if never configured), holding position until a NEW target arrives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware_py.control import DEFAULT_TORQUE_LIMIT_NM, GainSet, check_gains
from firmware_py.faults import STOPPING_FAULTS, ZERO_TORQUE_FAULTS, LatchedFault, NodeState
from firmware_py.model import DEFAULT_LINK_M

FloatArray = NDArray[np.float64]

#: Default watchdog timeout: 10 host periods of 20 ms, s.
DEFAULT_WATCHDOG_S = 0.200
#: Slack on the watchdog comparison, s (so that float sums of tick times do not fire it one tick early).
WATCHDOG_SLACK_S = 1e-9
#: Default hold torque cap as a fraction of the actuator limit.
DEFAULT_HOLD_FRACTION = 0.30


class CommandKind(IntEnum):
    """Host commands the node hands to ``on_command`` (only frames that passed the codec checks)."""

    CONFIGURE = 0  # values: McuConfig or None (defaults)
    START = 1  # PREOP -> OPERATIONAL
    STOP = 2  # OPERATIONAL -> PREOP (torque off)
    TARGET = 3  # values: joint target θ_k (3 angles, rad)
    FORCE = 4  # values: force set-point F_d (2 values, N)
    CLEAR = 5  # clear the latched faults
    KEEPALIVE = 6  # no data; feeds the watchdog


class DriveMode(IntEnum):
    """What the actuators do in the current state."""

    OFF = 0  # zero torque (BOOT, PREOP, FAULT with untrusted sensors)
    HOLD = 1  # hold ``hold_q`` under the torque cap
    TRACK = 2  # follow the targets with the control law


@dataclass(frozen=True)
class McuConfig:
    """What the host configures in PREOP (SI units). Defaults are the project's defaults."""

    link_m: float = DEFAULT_LINK_M
    q_min_rad: tuple[float, float, float] = (-math.pi / 2, -2.6, -2.6)
    q_max_rad: tuple[float, float, float] = (math.pi / 2, 2.6, 2.6)
    gains: GainSet = field(default_factory=GainSet)
    watchdog_timeout_s: float = DEFAULT_WATCHDOG_S
    hold_fraction: float = DEFAULT_HOLD_FRACTION

    @property
    def hold_cap_nm(self) -> float:
        """Torque cap while holding after a timeout or fault, N·m."""
        return self.hold_fraction * min(self.gains.torque_limit_nm)


def check_config(cfg: McuConfig, dt_s: float = 0.004) -> str:
    """Empty string when the configuration is acceptable, else a one-line reason naming the field."""
    if not (math.isfinite(cfg.link_m) and cfg.link_m > 0.0):
        return f"link_m: must be a finite length > 0 m, got {cfg.link_m}"
    lo, hi = np.asarray(cfg.q_min_rad, dtype=float), np.asarray(cfg.q_max_rad, dtype=float)
    if lo.shape != (3,) or hi.shape != (3,):
        return "q_min_rad/q_max_rad: need 3 stops each"
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        return "q_min_rad/q_max_rad: NaN stop"
    bad = np.nonzero(lo >= hi)[0]
    if bad.size:
        j = int(bad[0])
        return f"q_min_rad[{j}]: must be below q_max_rad[{j}], got {lo[j]} >= {hi[j]}"
    if not (math.isfinite(cfg.watchdog_timeout_s) and cfg.watchdog_timeout_s > 0.0):
        return f"watchdog_timeout_s: must be > 0 s, got {cfg.watchdog_timeout_s}"
    if not 0.0 < cfg.hold_fraction <= 1.0:
        return f"hold_fraction: must be in (0, 1], got {cfg.hold_fraction}"
    if any(t > DEFAULT_TORQUE_LIMIT_NM * 10 for t in cfg.gains.torque_limit_nm):
        return f"gains.torque_limit_nm: implausible limit {cfg.gains.torque_limit_nm}"
    gc = check_gains(cfg.gains, dt_s)
    return "" if gc.ok else gc.reason


def _as_vec(values: object, n: int) -> FloatArray | None:
    """values as a finite float vector of length n, or None (never raises)."""
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        return None
    return a.copy()


# ---- actions returned to the node -------------------------------------------------------------


@dataclass(frozen=True)
class AnnounceBoot:
    """Send the boot-up frame."""


@dataclass(frozen=True)
class ApplyConfig:
    """Build the controller / estimator from this accepted configuration."""

    config: McuConfig


@dataclass(frozen=True)
class Refused:
    """A command was refused (not an error of the link): report ``reason`` in the status and the log."""

    kind: CommandKind
    reason: str


@dataclass(frozen=True)
class FaultLatched:
    """New latched fault bits (report them; EMCY-like)."""

    faults: LatchedFault
    detail: str


@dataclass(frozen=True)
class Hold:
    """Hold this position (rad) with at most ``cap_nm`` per joint (reset the interpolator to it)."""

    q_rad: FloatArray
    cap_nm: float


@dataclass(frozen=True)
class NewTarget:
    """Start a new interpolated segment to ``theta_rad``."""

    theta_rad: FloatArray


@dataclass(frozen=True)
class TorqueOff:
    """Zero torque on every actuator."""


Action = AnnounceBoot | ApplyConfig | Refused | FaultLatched | Hold | NewTarget | TorqueOff


@dataclass(frozen=True)
class Transition:
    """The state after an event, the latched faults, and what the node must do."""

    state: NodeState
    faults: LatchedFault
    actions: tuple[Action, ...] = ()


class McuStateMachine:
    """The node's life cycle and watchdog. Time ``now_s`` is always passed in (s, monotonic)."""

    def __init__(self, dt_s: float = 0.004) -> None:
        self.dt_s = dt_s
        self.state = NodeState.BOOT
        self.faults = LatchedFault.NONE
        self.config: McuConfig | None = None
        self.last_command_s: float | None = None
        self.hold_q: FloatArray | None = None
        self.target: FloatArray | None = None
        self.force_setpoint_n: FloatArray = np.zeros(2)
        self.refused_reason = ""
        self.commands_accepted = 0
        self._resume = NodeState.PREOP  # where CLEAR returns to

    # -- helpers ------------------------------------------------------------------------------

    def _t(self, *actions: Action) -> Transition:
        return Transition(self.state, self.faults, tuple(actions))

    @property
    def drive_mode(self) -> DriveMode:
        """OFF, HOLD (``hold_q`` under ``torque_cap_nm``) or TRACK, derived from the state."""
        if self.state in (NodeState.OPERATIONAL, NodeState.COMMAND_TIMEOUT, NodeState.FAULT) and (
            self.hold_q is None and self.target is None
        ):
            return DriveMode.OFF
        if self.state == NodeState.OPERATIONAL:
            return DriveMode.TRACK if self.target is not None else DriveMode.HOLD
        if self.state == NodeState.COMMAND_TIMEOUT:
            return DriveMode.HOLD
        if self.state == NodeState.FAULT:
            if self.faults & ZERO_TORQUE_FAULTS or self.hold_q is None or self.config is None:
                return DriveMode.OFF
            return DriveMode.HOLD
        return DriveMode.OFF

    @property
    def torque_cap_nm(self) -> float:
        """The torque cap in force (N·m): the hold cap when holding, else the actuator limit."""
        cfg = self.config or McuConfig()
        if self.drive_mode == DriveMode.HOLD and self.state != NodeState.OPERATIONAL:
            return cfg.hold_cap_nm
        return min(cfg.gains.torque_limit_nm)

    def _hold_here(self, q_now: ArrayLike | None) -> Hold | TorqueOff:
        self.target = None
        q = _as_vec(q_now, 3)
        if q is None:
            self.hold_q = None
            return TorqueOff()
        self.hold_q = q.copy()
        cap = self.torque_cap_nm
        return Hold(self.hold_q.copy(), cap)

    # -- events -------------------------------------------------------------------------------

    def boot(self, now_s: float) -> Transition:
        """Power-up: announce boot-up and enter PREOP (no target, no config, watchdog disarmed)."""
        if self.state != NodeState.BOOT:
            return self._t()
        self.state = NodeState.PREOP
        return self._t(AnnounceBoot(), TorqueOff())

    def on_command(
        self, kind: CommandKind, values: object, now_s: float, q_now: ArrayLike | None = None
    ) -> Transition:
        """An accepted host command (already validated by the codec); feeds the watchdog.

        ``q_now`` (rad) is the current estimated position, used when the command makes the node hold.
        """
        if self.state == NodeState.BOOT:
            return self._t(Refused(kind, "node: not booted"))
        self.last_command_s = now_s
        self.commands_accepted += 1
        if kind == CommandKind.CLEAR:
            return self._clear(now_s, q_now)
        if kind == CommandKind.KEEPALIVE:
            return self._t()
        if kind == CommandKind.CONFIGURE:
            return self._configure(values)
        if kind == CommandKind.START:
            return self._start(q_now)
        if kind == CommandKind.STOP:
            if self.state == NodeState.OPERATIONAL:
                self.state = NodeState.PREOP
                self.target = None
                return self._t(TorqueOff())
            return self._t(Refused(kind, f"stop: not operational (state {self.state.name})"))
        if kind == CommandKind.TARGET:
            return self._target(values)
        if kind == CommandKind.FORCE:
            f = _as_vec(values, 2)
            if f is None:
                return self._t(Refused(kind, f"force: need 2 finite values (N), got {values!r}"))
            if self.state != NodeState.OPERATIONAL:
                return self._t(Refused(kind, f"force: not operational (state {self.state.name})"))
            self.force_setpoint_n = f.copy()
            return self._t()
        return self._t(Refused(kind, f"command: unknown kind {kind!r}"))

    def _configure(self, values: object) -> Transition:
        if self.state != NodeState.PREOP:
            reason = f"configure: only in PREOP (state {self.state.name})"
            return self._t(Refused(CommandKind.CONFIGURE, reason))
        cfg = McuConfig() if values is None else values
        if not isinstance(cfg, McuConfig):
            reason = f"configure: expected McuConfig or None, got {type(values).__name__}"
        else:
            reason = check_config(cfg, self.dt_s)
        if reason:
            self.refused_reason = reason
            new = LatchedFault.CONFIG_REFUSED & ~self.faults
            self.faults |= LatchedFault.CONFIG_REFUSED
            self._resume = NodeState.PREOP
            self.state = NodeState.FAULT
            return self._t(Refused(CommandKind.CONFIGURE, reason), FaultLatched(new, reason), TorqueOff())
        assert isinstance(cfg, McuConfig)
        self.config = cfg
        return self._t(ApplyConfig(cfg))

    def _start(self, q_now: ArrayLike | None) -> Transition:
        if self.state != NodeState.PREOP:
            return self._t(Refused(CommandKind.START, f"start: only in PREOP (state {self.state.name})"))
        if self.config is None:
            return self._t(Refused(CommandKind.START, "start: not configured (send CONFIGURE first)"))
        q = _as_vec(q_now, 3)
        if q is None:
            return self._t(Refused(CommandKind.START, "start: no valid position estimate yet"))
        self.state = NodeState.OPERATIONAL
        return self._t(self._hold_here(q))

    def _target(self, values: object) -> Transition:
        th = _as_vec(values, 3)
        if th is None:
            return self._t(Refused(CommandKind.TARGET, f"target: need 3 finite angles (rad), got {values!r}"))
        if self.state != NodeState.OPERATIONAL:
            return self._t(Refused(CommandKind.TARGET, f"target: not operational (state {self.state.name})"))
        assert self.config is not None
        lo, hi = np.asarray(self.config.q_min_rad), np.asarray(self.config.q_max_rad)
        bad = np.nonzero((th < lo) | (th > hi))[0]
        if bad.size:
            j = int(bad[0])
            return self._t(
                Refused(CommandKind.TARGET, f"target[{j}]: {th[j]:.4f} rad outside stops [{lo[j]}, {hi[j]}]")
            )
        self.target = th.copy()
        return self._t(NewTarget(th.copy()))

    def _clear(self, now_s: float, q_now: ArrayLike | None) -> Transition:
        if self.state not in (NodeState.FAULT, NodeState.COMMAND_TIMEOUT) and not self.faults:
            return self._t()
        self.faults = LatchedFault.NONE
        self.refused_reason = ""
        if self.config is None or self._resume == NodeState.PREOP:
            self.state = NodeState.PREOP
            self.target = None
            self.hold_q = None
            return self._t(TorqueOff())
        self.state = NodeState.OPERATIONAL
        return self._t(self._hold_here(q_now))

    def on_fault(
        self, faults: LatchedFault, now_s: float, detail: str, q_now: ArrayLike | None = None
    ) -> Transition:
        """A detector reports fault bits; stopping ones enter FAULT, JOINT_BLOCKED is only latched."""
        new = faults & ~self.faults
        if not new:
            return self._t()
        self.faults |= faults
        actions: list[Action] = [FaultLatched(new, detail)]
        if new & STOPPING_FAULTS and self.state != NodeState.BOOT:
            was_holding = self.state in (NodeState.OPERATIONAL, NodeState.COMMAND_TIMEOUT)
            if self.state != NodeState.FAULT:
                self._resume = NodeState.OPERATIONAL if was_holding else NodeState.PREOP
            self.state = NodeState.FAULT
            if self.drive_mode == DriveMode.OFF or not was_holding:
                self.target = None
                actions.append(TorqueOff())
            else:
                hold = self._hold_here(q_now if q_now is not None else self.hold_q)
                actions.append(hold)
        return self._t(*actions)

    def tick(self, now_s: float, q_now: ArrayLike | None = None) -> Transition:
        """Once per control tick: the watchdog (armed only in OPERATIONAL)."""
        if self.state != NodeState.OPERATIONAL or self.config is None:
            return self._t()
        last = self.last_command_s
        if last is None or now_s - last > self.config.watchdog_timeout_s + WATCHDOG_SLACK_S:
            self.faults |= LatchedFault.COMMAND_TIMEOUT
            self._resume = NodeState.OPERATIONAL
            self.state = NodeState.COMMAND_TIMEOUT
            age = math.inf if last is None else now_s - last
            hold = self._hold_here(q_now if q_now is not None else self.hold_q)
            detail = f"watchdog: no valid command for {age:.3f} s"
            return self._t(FaultLatched(LatchedFault.COMMAND_TIMEOUT, detail), hold)
        return self._t()
