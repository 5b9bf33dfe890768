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
  but the finger keeps working (a CLEAR then only resets the bit). Only CLEAR leaves FAULT /
  COMMAND_TIMEOUT: back to OPERATIONAL (or PREOP if the fault came from PREOP), holding position until a
  NEW target arrives.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cangrip.dbc.enums import Fault, FaultReason, Limit, NodeState
from cangrip.firmware_py.blockdetect import BlockConfig, BlockDetector
from cangrip.firmware_py.control import DEFAULT_DT_S, Controller, check_gains, check_robust
from cangrip.firmware_py.estimator import EstimatorConfig, JointEstimator, KalmanBackend
from cangrip.firmware_py.faults import STOPPING_FAULTS, ZERO_TORQUE_FAULTS
from cangrip.firmware_py.gains import DEFAULT_TORQUE_LIMIT_NM, DEFAULT_WATCHDOG_S, GainSet
from cangrip.firmware_py.identify import Estimate, Recording, estimate_from_recording, excitation, excitation_ref
from cangrip.firmware_py.interp import DEFAULT_HOST_PERIOD_S, InterpMode, TargetInterpolator
from cangrip.firmware_py.model import DEFAULT_LINK_M, DiagonalModel, RigidModel, forward_dynamics, jacobian

FloatArray = NDArray[np.float64]
_F64 = np.dtype(np.float64)

#: Default watchdog timeout: 10 host periods of 20 ms, s.
#: Slack on the watchdog comparison, s (so that float sums of tick times do not fire it one tick early).
WATCHDOG_SLACK_S = 1e-9
#: Default hold torque cap as a fraction of the actuator limit.
DEFAULT_HOLD_FRACTION = 0.30
#: largest |g| the MCU's model accepts, m/s^2 (twice the Earth's: beyond it a wrong unit or a slip, not a tilt)
MAX_GRAVITY_MPS2 = 20.0
#: Span of the encoder-difference speed the block detector uses, s (5 ticks at 250 Hz: a 14-bit encoder's
#: LSB over it is 0.019 rad/s, well under the detector's 0.15 rad/s "still" threshold); whole ticks of the
#: control period, at least one (:func:`raw_vel_ticks`).
RAW_VEL_S = 0.02


def raw_vel_ticks(dt_s: float) -> int:
    """The encoder-difference span :data:`RAW_VEL_S` in ticks of ``dt_s`` (rounded, at least 1)."""
    return max(1, round(RAW_VEL_S / dt_s))


class CommandKind(IntEnum):
    """Host commands the node hands to ``on_command`` (only frames that passed the codec checks)."""

    CONFIGURE = 0  # values: McuConfig or None (defaults)
    START = 1  # PREOP -> OPERATIONAL
    STOP = 2  # OPERATIONAL -> PREOP (torque off)
    TARGET = 3  # values: joint target θ_k (3 angles, rad)
    FORCE = 4  # values: force set-point F_d (2 values, N)
    CLEAR = 5  # clear the latched faults
    KEEPALIVE = 6  # no data; feeds the watchdog
    CALIBRATE = 7  # OPERATIONAL: run the identification excitation, then write the estimates into the model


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
    model: RigidModel | DiagonalModel = field(default_factory=RigidModel)  # the MCU's own model
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    block: BlockConfig = field(default_factory=BlockConfig)
    interp_mode: InterpMode = InterpMode.CONTINUOUS
    host_period_s: float = DEFAULT_HOST_PERIOD_S
    stop_tol_rad: float = 1e-3  # a joint within this of a stop counts as ON_STOP

    @property
    def hold_cap_nm(self) -> float:
        """Torque cap while holding after a timeout or fault, N·m."""
        return self.hold_fraction * min(self.gains.torque_limit_nm)


def check_config(cfg: McuConfig, dt_s: float = DEFAULT_DT_S) -> str:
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
    if not math.isclose(cfg.model.link_m, cfg.link_m, rel_tol=1e-12):
        return f"model.link_m: {cfg.model.link_m} m differs from link_m {cfg.link_m} m"
    g = cfg.model.gravity_mps2 if isinstance(cfg.model, RigidModel) else (0.0, 0.0)
    if not (len(g) == 2 and all(map(math.isfinite, g)) and math.hypot(*g) <= MAX_GRAVITY_MPS2):
        return f"model.gravity_mps2: must be 2 finite components with |g| <= {MAX_GRAVITY_MPS2:g} m/s^2, got {g}"
    if not (math.isfinite(cfg.host_period_s) and cfg.host_period_s > 0.0):
        return f"host_period_s: must be > 0 s, got {cfg.host_period_s}"
    if not math.isclose(cfg.estimator.dt_s, dt_s, rel_tol=1e-9):
        return f"estimator.dt_s: {cfg.estimator.dt_s} s differs from the control tick {dt_s} s"
    ra = cfg.estimator.reacquire_accel_rad_s2
    if not (math.isfinite(ra) and ra >= 0.0):
        return f"estimator.reacquire_accel_rad_s2: must be a finite acceleration >= 0 rad/s^2, got {ra}"
    if not (math.isfinite(cfg.watchdog_timeout_s) and cfg.watchdog_timeout_s > 0.0):
        return f"watchdog_timeout_s: must be > 0 s, got {cfg.watchdog_timeout_s}"
    if not 0.0 < cfg.hold_fraction <= 1.0:
        return f"hold_fraction: must be in (0, 1], got {cfg.hold_fraction}"
    if any(t > DEFAULT_TORQUE_LIMIT_NM * 10 for t in cfg.gains.torque_limit_nm):
        return f"gains.torque_limit_nm: implausible limit {cfg.gains.torque_limit_nm}"
    gc = check_gains(cfg.gains, dt_s)
    if gc.ok:
        gc = check_robust(cfg.gains, cfg.model, cfg.q_min_rad, cfg.q_max_rad)
    return "" if gc.ok else gc.reason


def _float_list(values: object, n: int) -> bool:
    """True for a list or tuple of n Python floats (which numpy would convert as they are)."""
    return isinstance(values, (list, tuple)) and len(values) == n and (n == 0 or set(map(type, values)) == _FLOAT_ONLY)


_FLOAT_ONLY = {float}
_BOOL_ONLY = {bool}


def _as_vec(values: object, n: int) -> FloatArray | None:
    """values as a finite float vector of length n, or None (never raises)."""
    if type(values) is np.ndarray and values.shape == (n,) and values.dtype == _F64:  # the usual case
        return values.copy() if all(map(math.isfinite, values.tolist())) else None
    if _float_list(values, n):  # the node's decoded values
        a = np.array(values)
        return a if all(map(math.isfinite, a.tolist())) else None
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.shape != (n,) or not np.isfinite(a).all():
        return None
    return a.copy()


def _as_vec_any(values: object, n: int) -> FloatArray:
    """values as a float vector of length n (NaN/Inf kept), or n NaNs when malformed (never raises)."""
    if type(values) is np.ndarray and values.shape == (n,) and values.dtype == _F64:  # the usual case
        return values.copy()
    if _float_list(values, n):  # the node's decoded values
        return np.array(values)
    try:
        a = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return np.full(n, np.nan)
    return a.copy() if a.shape == (n,) else np.full(n, np.nan)


def _as_flags(values: object, n: int) -> NDArray[np.bool_] | None:
    """values as n booleans, or None when malformed (never raises)."""
    if type(values) is np.ndarray and values.shape == (n,) and values.dtype == np.bool_:  # the usual case
        return values.copy()
    if isinstance(values, (tuple, list)) and len(values) == n and all(type(v) is bool for v in values):
        return np.array(values, dtype=bool)
    try:
        a = np.asarray(values).reshape(-1)
    except (TypeError, ValueError):
        return None
    if a.shape != (n,) or a.dtype.kind not in "biuf" or (a.dtype.kind == "f" and not np.isfinite(a).all()):
        return None
    return a.astype(bool)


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
class FaultCause:
    """Which check latched a fault (the node sends it as a FaultDetail frame): the check, the joint it
    concerns (1..3, 0 = none), what it measured and the threshold it crossed (SI, in the unit the DBC's
    FAULT_REASON_UNIT gives the reason; None = no value)."""

    reason: FaultReason
    joint: int = 0
    value: float | None = None
    limit: float | None = None


@dataclass(frozen=True)
class FaultLatched:
    """New latched fault bits (report them; EMCY-like), with the checks that latched them."""

    faults: Fault
    detail: str
    causes: tuple[FaultCause, ...] = ()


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


@dataclass(frozen=True)
class StartCalibration:
    """Run the identification excitation about the current position (``firmware_py.identify``)."""


@dataclass(frozen=True)
class Calibrated:
    """The identification ended: its estimate (written into the model when ``applied``) or why not."""

    estimate: Estimate | None
    applied: bool
    detail: str


Action = (AnnounceBoot | ApplyConfig | Refused | FaultLatched | Hold | NewTarget | TorqueOff | StartCalibration
          | Calibrated)


@dataclass(frozen=True)
class Transition:
    """The state after an event, the latched faults, and what the node must do."""

    state: NodeState
    faults: Fault
    actions: tuple[Action, ...] = ()


class McuStateMachine:
    """The node's life cycle and watchdog. Time ``now_s`` is always passed in (s, monotonic)."""

    def __init__(self, dt_s: float = DEFAULT_DT_S) -> None:
        self.dt_s = dt_s
        self.state = NodeState.BOOT
        self.faults = Fault(0)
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
        st = self.state
        if st == NodeState.OPERATIONAL:  # the usual case first
            if self.target is not None:
                return DriveMode.TRACK
            return DriveMode.OFF if self.hold_q is None else DriveMode.HOLD
        if st not in (NodeState.TIMEOUT, NodeState.FAULT) or (self.hold_q is None and self.target is None):
            return DriveMode.OFF
        if st == NodeState.TIMEOUT:
            return DriveMode.HOLD
        if st == NodeState.FAULT:
            if self.faults & ZERO_TORQUE_FAULTS or self.hold_q is None or self.config is None:
                return DriveMode.OFF
            return DriveMode.HOLD
        return DriveMode.OFF

    @property
    def torque_cap_nm(self) -> float:
        """The torque cap in force (N·m): the hold cap when holding, else the actuator limit."""
        cfg = self.config or McuConfig()
        if self.state != NodeState.OPERATIONAL and self.drive_mode == DriveMode.HOLD:
            return cfg.hold_cap_nm
        return min(cfg.gains.torque_limit_nm)

    def _hold_here(self, q_now: ArrayLike | None) -> Hold | TorqueOff:
        self.target = None
        self.force_setpoint_n = np.zeros(2)  # an old force set-point is an old command too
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
        if kind == CommandKind.CALIBRATE:
            if self.state != NodeState.OPERATIONAL:
                return self._t(Refused(kind, f"calibrate: not operational (state {self.state.name})"))
            return self._t(StartCalibration())
        if kind == CommandKind.FORCE:
            f = _as_vec(values, 2)
            if f is None:
                return self._t(Refused(kind, f"force: need 2 finite values (N), got {values!r}"))
            if self.state != NodeState.OPERATIONAL:
                return self._t(Refused(kind, f"force: not operational (state {self.state.name})"))
            self.force_setpoint_n = f.copy()
            return self._t()
        return self._t(Refused(kind, f"command: unknown kind {kind!r}"))

    def retarget(self, values: object, now_s: float) -> Transition:
        """A joint target the node planned itself (an IK re-solve after a joint blocked).

        Checked like a TARGET command, but it is not a host command: it does not feed the watchdog.
        """
        if self.state == NodeState.BOOT:
            return self._t(Refused(CommandKind.TARGET, "node: not booted"))
        return self._target(values)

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
            new = Fault.CONFIG_REFUSED & ~self.faults
            self.faults |= Fault.CONFIG_REFUSED
            self._resume = NodeState.PREOP
            self.state = NodeState.FAULT
            return self._t(Refused(CommandKind.CONFIGURE, reason),
                           FaultLatched(new, reason, (FaultCause(FaultReason.CONFIG_REFUSED),) if new else ()),
                           TorqueOff())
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
        for j, (x, lo, hi) in enumerate(zip(th.tolist(), self.config.q_min_rad, self.config.q_max_rad, strict=True)):
            if x < lo or x > hi:
                return self._t(Refused(CommandKind.TARGET,
                                       f"target[{j}]: {x:.4f} rad outside stops [{float(lo)}, {float(hi)}]"))
        self.target = th.copy()
        return self._t(NewTarget(th.copy()))

    def _clear(self, now_s: float, q_now: ArrayLike | None) -> Transition:
        if self.state not in (NodeState.FAULT, NodeState.TIMEOUT) and not self.faults:
            return self._t()
        if self.state in (NodeState.OPERATIONAL, NodeState.PREOP):
            # only non-stopping bits (JOINT_BLOCKED) were latched: clear them and carry on as before
            self.faults = Fault(0)
            return self._t()
        self.faults = Fault(0)
        self.refused_reason = ""
        if self.config is None or self._resume == NodeState.PREOP:
            self.state = NodeState.PREOP
            self.target = None
            self.hold_q = None
            return self._t(TorqueOff())
        self.state = NodeState.OPERATIONAL
        return self._t(self._hold_here(q_now))

    def on_fault(
        self, faults: Fault, now_s: float, detail: str, q_now: ArrayLike | None = None,
        causes: tuple[FaultCause, ...] = (),
    ) -> Transition:
        """A detector reports fault bits (``causes``: which checks); stopping ones enter FAULT, JOINT_BLOCKED
        is only latched."""
        new = faults & ~self.faults
        if not new:
            return self._t()
        self.faults |= faults
        actions: list[Action] = [FaultLatched(new, detail, causes)]
        if new & STOPPING_FAULTS and self.state != NodeState.BOOT:
            was_holding = self.state in (NodeState.OPERATIONAL, NodeState.TIMEOUT)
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

    def watchdog_due(self, now_s: float) -> bool:
        """True when :meth:`tick` at ``now_s`` latches COMMAND_TIMEOUT (otherwise it does nothing)."""
        if self.state != NodeState.OPERATIONAL or self.config is None:
            return False
        last = self.last_command_s
        return last is None or now_s - last > self.config.watchdog_timeout_s + WATCHDOG_SLACK_S

    def tick(self, now_s: float, q_now: ArrayLike | None = None) -> Transition:
        """Once per control tick: the watchdog (armed only in OPERATIONAL)."""
        if self.watchdog_due(now_s):
            assert self.config is not None
            last = self.last_command_s
            self.faults |= Fault.COMMAND_TIMEOUT
            self._resume = NodeState.OPERATIONAL
            self.state = NodeState.TIMEOUT
            age = math.inf if last is None else now_s - last
            hold = self._hold_here(q_now if q_now is not None else self.hold_q)
            detail = f"watchdog: no valid command for {age:.3f} s"
            cause = FaultCause(FaultReason.WATCHDOG, 0, age if math.isfinite(age) else None,
                               self.config.watchdog_timeout_s)
            return self._t(FaultLatched(Fault.COMMAND_TIMEOUT, detail, (cause,)), hold)
        return self._t()


# ---- the whole pure core of one finger MCU, one call per control tick ---------------------------


def limit_status(
    q_rad: FloatArray | list[float], cfg: McuConfig, saturated: bool, target_unreachable: bool = False
) -> Limit:
    """The currently-limiting statuses of this tick (never latched)."""
    bits = _TORQUE_SATURATED if saturated else 0  # the bits as ints, one Limit at the end
    tol = cfg.stop_tol_rad
    # the same float comparisons as on numpy arrays (q <= lo + tol, q >= hi - tol), without building them
    ql = q_rad if type(q_rad) is list else np.asarray(q_rad, dtype=float).tolist()
    for q, lo, hi in zip(ql, cfg.q_min_rad, cfg.q_max_rad, strict=True):
        if q <= float(lo) + tol or q >= float(hi) - tol:
            bits |= _ON_STOP
            break
    if target_unreachable:
        bits |= _TARGET_UNREACHABLE
    return _LIMITS[bits]


_TORQUE_SATURATED, _ON_STOP, _TARGET_UNREACHABLE = (int(Limit.TORQUE_SATURATED), int(Limit.ON_STOP),
                                                    int(Limit.TARGET_UNREACHABLE))
#: every combination of limit_status' three bits as its Limit
_LIMITS = [Limit(b) for b in range((_TORQUE_SATURATED | _ON_STOP | _TARGET_UNREACHABLE) + 1)]


@dataclass(frozen=True)
class TickOutput:
    """What one control tick produces: the torques to send and everything the status frame reports."""

    torque_nm: FloatArray  # finite, within the limit (or the hold cap)
    state: NodeState
    faults: Fault
    limits: Limit
    blocked: tuple[bool, ...]  # latched blocked-joint marks (for the IK and the host)
    q_rad: FloatArray  # estimated joint angles
    qd_rad_s: FloatArray  # estimated joint velocities
    events: tuple[Action, ...]  # what the state machine emitted during this tick (to report / log)


@dataclass
class CalibrationRun:
    """The identification excitation in progress: centre (rad), amplitudes (rad), base rate (rad/s),
    duration (s), start time (s) and what it recorded."""

    center: FloatArray
    amp: FloatArray
    w: float
    duration_s: float
    t0_s: float
    rec: Recording


class FingerCore:
    """State machine + estimator + interpolator + control law + block detector of one finger (pure).

    The asyncio node calls ``boot`` once, ``on_command`` for every accepted host command and ``tick``
    once per control tick with the sensor frame's values; it sends ``TickOutput.torque_nm``.
    """

    def __init__(self, dt_s: float = DEFAULT_DT_S, backend: KalmanBackend = KalmanBackend.FILTERPY) -> None:
        self.dt_s = dt_s
        self.backend = backend
        self.sm = McuStateMachine(dt_s)
        self.cfg = McuConfig()
        self.estimator = JointEstimator(cfg=self.cfg.estimator, backend=backend)
        self.detector = BlockDetector(cfg=self.cfg.block, dt_s=dt_s)
        self.controller: Controller | None = None
        self.interp: TargetInterpolator | None = None
        self.target_unreachable = False
        self._q: FloatArray | None = None
        self._qd = np.zeros(3)
        self._accel = [0.0, 0.0, 0.0]  # model acceleration of the torque applied over the coming tick, rad/s²
        self._raw_vel_ticks = raw_vel_ticks(dt_s)
        self._enc_hist: deque[list[float]] = deque(maxlen=self._raw_vel_ticks + 1)  # last encoder readings, rad
        self.calibration: CalibrationRun | None = None  # the identification run in progress
        self._pending: list[Action] = []  # actions of commands to report with the next tick
        self.last_estimate: Estimate | None = None

    def _apply(self, tr: Transition, now_s: float) -> Transition:
        for act in tr.actions:
            if isinstance(act, ApplyConfig):
                cfg = act.config
                self.cfg = cfg
                self.controller = Controller(cfg.model, cfg.gains, self.dt_s)
                est = JointEstimator(cfg=cfg.estimator, backend=self.backend)
                est.reset(self._q)  # keep the running estimate: the sensors did not change
                self.estimator = est
                self.detector = BlockDetector(cfg=cfg.block, dt_s=self.dt_s)
            elif isinstance(act, Hold):
                self.interp = TargetInterpolator(act.q_rad, self.cfg.host_period_s, self.cfg.interp_mode)
                if self.controller is not None:
                    self.controller.reset()
            elif isinstance(act, StartCalibration):
                self._start_calibration(now_s)
            elif isinstance(act, NewTarget) and self.interp is not None:
                self.interp.set_target(act.theta_rad, now_s)
                if self.controller is not None and self.calibration is None:
                    self.controller.new_segment()  # each segment starts the sliding-mode scheme over
        return tr

    def boot(self, now_s: float) -> Transition:
        return self._apply(self.sm.boot(now_s), now_s)

    def _start_calibration(self, now_s: float) -> None:
        """Start the excitation about the current estimate (refused, as a Calibrated action, without room)."""
        q = self._q if self._q is not None else self.sm.hold_q
        if q is None:
            self._pending.append(Calibrated(None, False, "calibrate: no position estimate"))
            return
        try:
            amp, w, dur = excitation(q, self.cfg.q_min_rad, self.cfg.q_max_rad)
        except ValueError as exc:
            self._pending.append(Calibrated(None, False, str(exc)))
            return
        self.calibration = CalibrationRun(np.asarray(q, dtype=float).copy(), amp, w, dur, now_s, Recording.empty())
        if self.controller is not None:
            self.controller.reset()

    def _finish_calibration(self, now_s: float, q: FloatArray) -> list[Action]:
        """Estimate from the recording, write it into the model (a new controller), hold where it ended."""
        run = self.calibration
        assert run is not None
        self.calibration = None
        model = self.cfg.model
        acts: list[Action] = []
        if not isinstance(model, RigidModel):
            acts.append(Calibrated(None, False, "calibrate: the MCU's diagonal model has no rigid-body parameters"))
        else:
            try:
                est = estimate_from_recording(run.rec, self.dt_s, model.link_m, model.gravity_mps2,
                                              com_m=model.com_m)
            except ValueError as exc:
                acts.append(Calibrated(None, False, str(exc)))
            else:
                new = est.apply(model)
                cfg = replace(self.cfg, model=new)
                reason = check_config(cfg, self.dt_s)
                self.last_estimate = est
                if reason:
                    acts.append(Calibrated(est, False, f"calibrate: estimate refused: {reason}"))
                else:
                    self.cfg = cfg
                    self.sm.config = cfg
                    self.controller = Controller(cfg.model, cfg.gains, self.dt_s)
                    acts.append(Calibrated(est, True, f"calibrate: {est.samples} samples, residual "
                                                      f"{est.residual_rms_nm:.2e} N*m"))
        hold = self.sm._hold_here(q)
        acts.append(hold)
        return list(self._apply(Transition(self.sm.state, self.sm.faults, tuple(acts)), now_s).actions)

    def on_command(self, kind: CommandKind, values: object, now_s: float) -> Transition:
        """An accepted host command. CLEAR also clears the detectors; a fault still present re-latches."""
        clearing = kind == CommandKind.CLEAR and bool(self.sm.faults)
        if clearing:
            still = self.detector.clear()
            if self.sm.faults & Fault.SENSOR_FAULT:
                self.estimator.reset(self._q)
        tr = self._apply(self.sm.on_command(kind, values, now_s, q_now=self._q), now_s)
        if clearing and any(still):
            js = [j for j, b in enumerate(still) if b]
            again = self.sm.on_fault(Fault.JOINT_BLOCKED, now_s, f"joints {js} still blocked", self._q,
                                     tuple(FaultCause(FaultReason.STILL_BLOCKED, j + 1) for j in js))
            tr = Transition(again.state, again.faults, tr.actions + again.actions)
        if clearing and any(self.detector.transducer_fault):
            # a transducer found wrong that still says blocked stays untrusted: the fault is still present
            js = [j for j, b in enumerate(self.detector.transducer_fault) if b]
            again = self.sm.on_fault(Fault.TRANSDUCER_FAULT, now_s, f"joints {js}: transducer still wrong",
                                     self._q, tuple(FaultCause(FaultReason.TRANSDUCER_STILL_WRONG, j + 1) for j in js))
            tr = Transition(again.state, again.faults, tr.actions + again.actions)
        return tr

    def _detector_velocity(self, qd: list[float]) -> list[float]:
        """Joint speeds for the block detector, rad/s: the encoder difference over RAW_VEL_S (whole ticks).

        The Kalman estimate is not usable there: its known input is the model acceleration of the torque,
        so for a seized joint under torque it predicts motion, gates the still readings and re-acquires
        over and over, and its velocity never stays below the detector's threshold (seen on the plant
        with the transducer stuck: the residual never fired). Falls back to the estimate per joint while
        the window holds a non-finite reading.
        """
        if len(self._enc_hist) <= self._raw_vel_ticks:
            return qd
        span = self._raw_vel_ticks * self.dt_s
        (a0, a1, a2), (b0, b1, b2) = self._enc_hist[-1], self._enc_hist[0]
        r0, r1, r2 = (a0 - b0) / span, (a1 - b1) / span, (a2 - b2) / span
        isf = math.isfinite
        return [r0 if isf(r0) else qd[0], r1 if isf(r1) else qd[1], r2 if isf(r2) else qd[2]]

    def _encoder_causes(self, bad: list[int], enc: list[float]) -> tuple[FaultCause, ...]:
        """Why the estimator latched SENSOR_FAULT on joints ``bad`` (0-based): a non-finite reading, else
        the last of ``max_rejects`` rejected readings: |reading - the filter's prediction| against its gate
        (``gate_sigma`` times the innovation's standard deviation), rad. Read after the tick's step, which
        left a rejected reading's prediction in the filter."""
        out = []
        for j in bad:
            z = float(enc[j])
            if not math.isfinite(z):
                out.append(FaultCause(FaultReason.ENCODER_NAN, j + 1))
                continue
            jk = self.estimator.joints[j]
            y, s_var = jk.core.innovation(z)
            out.append(FaultCause(FaultReason.ENCODER_JUMP, j + 1, abs(y), jk.cfg.gate_sigma * math.sqrt(s_var)))
        return tuple(out)

    def _transducer_cause(self, j: int, says_blocked: bool, vel_rad_s: float) -> FaultCause:
        """Which disagreement latched TRANSDUCER_FAULT on joint j (0-based), from the detector's rules
        (firmware_py/blockdetect.py): free while the residual said blocked, blocked while moving, or its probe
        moved the joint."""
        bc = self.detector.config
        if not says_blocked:
            return FaultCause(FaultReason.TRANSDUCER_SILENT, j + 1, None, bc.disagree_s)
        if abs(vel_rad_s) >= bc.moving_rad_s:
            return FaultCause(FaultReason.TRANSDUCER_MOVING, j + 1, abs(vel_rad_s), bc.moving_rad_s)
        return FaultCause(FaultReason.TRANSDUCER_PROBE, j + 1, None, bc.probe_moved_frac * bc.probe_rad)

    def retarget(self, theta_rad: object, now_s: float) -> Transition:
        """A new joint target (rad) planned by the node (IK re-solve): a TARGET that does not feed the watchdog."""
        return self._apply(self.sm.retarget(theta_rad, now_s), now_s)

    def tick(
        self,
        now_s: float,
        encoders_rad: ArrayLike,
        transducers: ArrayLike,
        force_meas_n: ArrayLike | None = None,
    ) -> TickOutput:
        """One control tick: encoder angles (rad), blocked-joint transducer flags, measured tip force (N).

        Never raises on bad values: encoders that are not 3 numbers count as NaN readings (SENSOR_FAULT),
        transducer flags that are not 3 values latch TRANSDUCER_FAULT (and count as free), a malformed
        or non-finite force is ignored (the set-point is used in its place).
        """
        events: list[Action] = []
        isf = math.isfinite
        # the tick runs on Python floats (the components' *_floats forms); arrays only where they are handed out
        enc: list[float] = (list(encoders_rad) if _float_list(encoders_rad, 3)  # type: ignore[arg-type]
                            else _as_vec_any(encoders_rad, 3).tolist())
        self._enc_hist.append(enc)
        tr_ok = isinstance(transducers, (tuple, list)) and len(transducers) == 3
        if tr_ok and set(map(type, transducers)) == _BOOL_ONLY:  # type: ignore[arg-type]
            tr_flags: list[bool] = list(transducers)  # type: ignore[arg-type]
        else:
            tr_a = _as_flags(transducers, 3)
            if tr_a is None:
                tr_flags = [False, False, False]
                events += self._apply(
                    self.sm.on_fault(
                        Fault.TRANSDUCER_FAULT, now_s, "transducer: malformed flags", self._q,
                        (FaultCause(FaultReason.TRANSDUCER_MALFORMED),),
                    ),
                    now_s,
                ).actions
            else:
                tr_flags = tr_a.tolist()
        fm: list[float] | None = None  # the measured force: 2 finite floats or None
        if force_meas_n is not None:
            if _float_list(force_meas_n, 2):
                fm = list(force_meas_n) if isf(force_meas_n[0]) and isf(force_meas_n[1]) else None  # type: ignore[index, arg-type]
            else:
                fa = _as_vec(force_meas_n, 2)
                fm = None if fa is None else fa.tolist()
        ql, qdl, sensor_fault = self.estimator.step_floats(enc, self._accel)
        q, qd = np.array(ql), np.array(qdl)
        q_ok = isf(ql[0]) and isf(ql[1]) and isf(ql[2])
        if q_ok:
            self._q, self._qd = q, qd
        if sensor_fault and not self.sm.faults & Fault.SENSOR_FAULT:
            bad = [j for j, jk in enumerate(self.estimator.joints) if jk.sensor_fault]
            events += self._apply(
                self.sm.on_fault(Fault.SENSOR_FAULT, now_s, f"encoder: joints {bad}", q,
                                 self._encoder_causes(bad, enc)), now_s
            ).actions
        sm = self.sm
        if sm.watchdog_due(now_s):  # else sm.tick does nothing
            events += self._apply(sm.tick(now_s, q_now=self._q), now_s).actions
        torque_l = [0.0, 0.0, 0.0]
        saturated = False
        accel: tuple[float, ...] | list[float] | None = None  # the model's q̈ for the torque sent (None: below)
        mode = self.sm.drive_mode
        if self._pending:
            events += self._pending
            self._pending = []
        run = self.calibration
        if run is not None and (self.sm.state != NodeState.OPERATIONAL or not q_ok):
            self.calibration = run = None  # a fault or a stop ends the excitation: nothing is estimated
            events.append(Calibrated(None, False, "calibrate: aborted (not operational or no estimate)"))
        if run is not None and now_s - run.t0_s >= run.duration_s:
            events += self._finish_calibration(now_s, q)
            run = None
            mode = self.sm.drive_mode
        if mode != DriveMode.OFF and self.controller is not None and self.interp is not None and q_ok:
            ref_q, ref_qd, ref_qdd = self.interp.sample_floats(now_s)
            if run is not None:
                xq, xqd, xqdd = excitation_ref(now_s - run.t0_s, run.center, run.amp, run.w, run.duration_s)
                ref_q, ref_qd, ref_qdd = xq.tolist(), xqd.tolist(), xqdd.tolist()
            if mode == DriveMode.TRACK and self.detector.probing_any:
                # the transducer probe: a small bump on the reference of a joint its transducer alone marked
                # (position and velocity only: no acceleration feed-forward, which the inverse model would
                # couple into the other joints' torques when the joint is in fact seized)
                off, dv = self.detector.probe_offset()
                dt = self.dt_s
                ref_q = [r + o for r, o in zip(ref_q, off, strict=True)]
                ref_qd = [v + d / dt for v, d in zip(ref_qd, dv, strict=True)]
            fd = self.sm.force_setpoint_n.tolist() if mode == DriveMode.TRACK else [0.0, 0.0]
            res = self.controller.step_floats(ql, qdl, ref_q, ref_qd, ref_qdd, fd, fm if fm is not None else fd)
            if res is None or res[5] is None:
                events += self._apply(
                    self.sm.on_fault(Fault.INTERNAL, now_s, "control law: non-finite torque", q,
                                     (FaultCause(FaultReason.TORQUE_NONFINITE),)), now_s
                ).actions
            else:
                (t0, t1, t2), _raw, sat, _s, _f, acc = res
                cap = float(self.sm.torque_cap_nm)
                # np.clip's rule (finite here): min(max(t, -cap), cap)
                torque_l = [min(max(t0, -cap), cap), min(max(t1, -cap), cap), min(max(t2, -cap), cap)]
                capped = abs(t0) > cap or abs(t1) > cap or abs(t2) > cap
                saturated = sat[0] or sat[1] or sat[2] or capped
                accel = None if capped else acc
                err = [ref_q[0] - ql[0], ref_q[1] - ql[1], ref_q[2] - ql[2]]
                tau = torque_l
                e_th = self.cfg.block.err_rad
                if fm is not None and (abs(err[0]) >= e_th or abs(err[1]) >= e_th or abs(err[2]) >= e_th):
                    # what the load explains (only needed while the residual may count): Jᵀ F + g(q)
                    load = (jacobian(q, self.cfg.model.link_m).T @ np.array(fm) + self.cfg.model.gravity(q)).tolist()
                    tau = [t - x if isf(x) else t for t, x in zip(tau, load, strict=True)]
                vel = self._detector_velocity(qdl)
                resid, newly_b, newly_f = self.detector.update_floats(
                    tr_flags, err, tau, vel, enc if mode == DriveMode.TRACK else None)  # the probe reads the encoder
                if newly_b[0] or newly_b[1] or newly_b[2]:
                    js = [j for j, b in enumerate(newly_b) if b]
                    bc = self.detector.config
                    causes = tuple(FaultCause(FaultReason.BLOCKED_RESIDUAL, j + 1, abs(err[j]), bc.err_rad)
                                   if resid[j] else FaultCause(FaultReason.BLOCKED_TRANSDUCER, j + 1)
                                   for j in js)
                    events += self._apply(
                        self.sm.on_fault(Fault.JOINT_BLOCKED, now_s, f"joints {js} blocked", q, causes), now_s
                    ).actions
                if newly_f[0] or newly_f[1] or newly_f[2]:
                    js = [j for j, b in enumerate(newly_f) if b]
                    events += self._apply(
                        self.sm.on_fault(
                            Fault.TRANSDUCER_FAULT, now_s, f"joints {js}: transducer disagrees", q,
                            tuple(self._transducer_cause(j, bool(tr_flags[j]), float(vel[j])) for j in js),
                        ),
                        now_s,
                    ).actions
        drive_off = self.sm.drive_mode == DriveMode.OFF
        if drive_off:
            torque_l = [0.0, 0.0, 0.0]
        else:
            t0, t1, t2 = torque_l
            if not (isf(t0) and isf(t1) and isf(t2)):
                torque_l = [t if isf(t) else 0.0 for t in torque_l]  # the last guard before the actuator
        torque = np.array(torque_l)
        blocked = self.detector.blocked
        if q_ok and self.controller is not None:
            if accel is None or drive_off:
                f_tip = np.zeros(2) if fm is None else np.array(fm)
                accel = forward_dynamics(self.cfg.model, q, qd, torque, f_tip).tolist()
            a0, a1, a2 = accel
            b0, b1, b2 = blocked
            self._accel = [a0 if isf(a0) and not b0 else 0.0, a1 if isf(a1) and not b1 else 0.0,
                           a2 if isf(a2) and not b2 else 0.0]
        else:
            self._accel = [0.0, 0.0, 0.0]
        if run is not None:
            run.rec.enc.append(np.array(enc))
            run.rec.torque.append(torque.copy())
            run.rec.force.append(np.zeros(2) if fm is None else np.array(fm))
        if q_ok:
            q_rep, ql_rep = q, ql
        else:
            q_rep = self._q if self._q is not None else np.zeros(3)
            ql_rep = q_rep.tolist()
        return TickOutput(
            torque_nm=torque,
            state=self.sm.state,
            faults=self.sm.faults,
            limits=limit_status(ql_rep, self.cfg, saturated, self.target_unreachable),
            blocked=blocked,
            q_rad=q_rep,
            qd_rad_s=qd if q_ok else self._qd,
            events=tuple(events),
        )
