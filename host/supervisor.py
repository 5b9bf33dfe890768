"""The host's view of its fingers (pure): heartbeat consumer, boot deadline, reset detection, latest status.

One ``Supervisor`` watches every finger, in simulated time (s) handed in by the caller:

- **Heartbeat consumer** (CANopen style): a finger that was heard from and sends no Heartbeat for
  ``timeout_periods`` heartbeat periods (default 3 x 0.1 s) is LOST; a heartbeat after that RECOVERS it.
  Only Heartbeat frames feed it (a Status frame does not keep a dead heartbeat alive).
- **Boot deadline**: a finger never heard from within ``boot_deadline_s`` of ``start()`` is LOST
  (``EventKind.BOOT_MISSING``); if it turns up later it is ``BOOTED`` late.
- **Reset detection** (CANopenNode's remote reset): a boot-up Heartbeat (State = boot) from a finger that
  was heard from before is a RESET: the finger restarted and must be re-armed; it never resumes by itself.
- **Latest status** of each finger (``FingerView``): state, latched faults, limits, blocked mask, IK
  status, target sequence, distance, planned and measured joint angles, tip report, elbows, with the
  time of each update.

Everything comes in as ``dbc.Accepted`` frames (values in SI) and goes out as ``SupervisorEvent`` data.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass, field

from cangrip.dbc import Accepted, Fault, IkStatus, NodeState

#: Default heartbeat timeout, in heartbeat periods.
TIMEOUT_PERIODS = 3
#: Default boot deadline, s of simulated time after ``Supervisor.start``.
BOOT_DEADLINE_S = 1.0
#: Slack on time comparisons, s (float sums of tick times).
SLACK_S = 1e-9


class Presence(enum.Enum):
    """Whether a finger is heard from."""

    UNSEEN = "unseen"  # nothing yet (within the boot deadline)
    ALIVE = "alive"  # heartbeats within the timeout
    LOST = "lost"  # heartbeat timeout, or never appeared by the boot deadline


class EventKind(enum.Enum):
    """What the supervisor noticed."""

    BOOTED = "booted"  # first boot-up frame of a finger
    APPEARED = "appeared"  # first heartbeat of a finger that was already running (not a boot-up)
    RESET = "reset"  # boot-up frame from a finger heard from before
    LOST = "lost"  # heartbeat timeout
    BOOT_MISSING = "boot_missing"  # no frame at all by the boot deadline
    RECOVERED = "recovered"  # a heartbeat from a lost finger (not a boot-up)
    STATE = "state"  # the reported state changed
    FAULTS = "faults"  # new latched fault bits
    BLOCKED = "blocked"  # the blocked-joint mask changed


@dataclass(frozen=True)
class SupervisorEvent:
    """One event: its kind, the finger (1..8), the simulated time (s) and a one-line detail."""

    kind: EventKind
    finger: int
    t_s: float
    detail: str


@dataclass
class FingerView:
    """Everything the host knows about one finger (angles rad, positions m in the finger's base frame,
    times s of simulated time; None = not received yet)."""

    finger: int
    presence: Presence = Presence.UNSEEN
    state: NodeState | None = None
    faults: int = 0
    limits: int = 0
    blocked_mask: int = 0
    moved_pattern: int = 0
    ik_status: IkStatus | None = None
    target_seq: int | None = None
    distance_m: float | None = None
    planned_rad: tuple[float, float, float] | None = None
    measured_rad: tuple[float | None, float | None, float | None] | None = None
    tip_report_m: tuple[float, float] | None = None
    elbows_m: tuple[tuple[float, float], tuple[float, float]] | None = None
    last_heartbeat_s: float | None = None
    last_status_s: float | None = None
    #: time of the last frame that reported a state (Status or Heartbeat), s
    state_s: float | None = None
    boots: int = 0
    resets: int = 0
    timeouts: int = 0

    @property
    def blocked(self) -> tuple[bool, bool, bool]:
        """Blocked joints from the last Status (bit j-1 = joint j)."""
        m = self.blocked_mask
        return (bool(m & 1), bool(m & 2), bool(m & 4))

    @property
    def measured_complete(self) -> tuple[float, float, float] | None:
        """The measured angles when all three are valid, else None."""
        m = self.measured_rad
        if m is None or any(v is None for v in m):
            return None
        return (float(m[0]), float(m[1]), float(m[2]))  # type: ignore[arg-type]


def _f(v: float | None) -> float:
    return float("nan") if v is None else float(v)


@dataclass
class Supervisor:
    """Watches fingers ``fingers`` (1..8) with heartbeat period ``heartbeat_period_s`` (from the DBC)."""

    fingers: Iterable[int]
    heartbeat_period_s: float
    timeout_periods: float = TIMEOUT_PERIODS
    boot_deadline_s: float = BOOT_DEADLINE_S
    views: dict[int, FingerView] = field(init=False)
    started_s: float | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if not self.heartbeat_period_s > 0.0:
            raise ValueError(f"Supervisor heartbeat_period_s: expected > 0 s, got {self.heartbeat_period_s!r}")
        self.views = {int(i): FingerView(int(i)) for i in self.fingers}
        self._missing_reported: set[int] = set()

    @property
    def timeout_s(self) -> float:
        """Heartbeat timeout, s."""
        return self.timeout_periods * self.heartbeat_period_s

    def start(self, t_s: float) -> None:
        """The boot deadline counts from here (the host's first tick)."""
        if self.started_s is None:
            self.started_s = t_s

    def on_frame(self, acc: Accepted, t_s: float) -> list[SupervisorEvent]:
        """Take one accepted finger frame (Heartbeat, Status, JointAngles, JointMeasured, TipReport,
        Elbows; others are ignored) received at simulated time ``t_s``."""
        if acc.finger is None or acc.finger not in self.views:
            return []
        v = self.views[acc.finger]
        vals = acc.values
        ev: list[SupervisorEvent] = []
        if acc.base == "Heartbeat":
            ev += self._heartbeat(v, vals, t_s)
        elif acc.base == "Status":
            ev += self._state(v, vals.get("State"), t_s)
            ev += self._faults(v, vals.get("Faults"), t_s)
            v.limits = int(vals.get("Limits") or 0)
            mask = int(vals.get("BlockedMask") or 0)
            if mask != v.blocked_mask:
                ev.append(SupervisorEvent(EventKind.BLOCKED, v.finger, t_s,
                                          f"blocked mask {v.blocked_mask:#05b} -> {mask:#05b}"))
                v.blocked_mask = mask
            v.moved_pattern = int(vals.get("MovedPattern") or 0)
            ik = vals.get("IkStatus")
            v.ik_status = None if ik is None else IkStatus(int(ik))
            seq = vals.get("TargetSeq")
            v.target_seq = None if seq is None else int(seq)
            v.distance_m = vals.get("Distance")
            v.last_status_s = t_s
        elif acc.base == "JointAngles":
            v.planned_rad = (_f(vals.get("Theta1")), _f(vals.get("Theta2")), _f(vals.get("Theta3")))
        elif acc.base == "JointMeasured":
            v.measured_rad = (vals.get("Q1"), vals.get("Q2"), vals.get("Q3"))
        elif acc.base == "TipReport":
            v.tip_report_m = (_f(vals.get("X")), _f(vals.get("Y")))
        elif acc.base == "Elbows":
            v.elbows_m = ((_f(vals.get("M1X")), _f(vals.get("M1Y"))), (_f(vals.get("M2X")), _f(vals.get("M2Y"))))
        return ev

    def _heartbeat(self, v: FingerView, vals: dict[str, float | None], t_s: float) -> list[SupervisorEvent]:
        ev: list[SupervisorEvent] = []
        raw = vals.get("State")
        state = None if raw is None else NodeState(int(raw))
        seen_before = v.last_heartbeat_s is not None or v.boots > 0
        if state is NodeState.BOOT:
            if seen_before:
                v.resets += 1
                ev.append(SupervisorEvent(EventKind.RESET, v.finger, t_s,
                                          f"boot-up frame from a finger heard from before (reset {v.resets})"))
            else:
                late = "" if v.presence is Presence.UNSEEN else " (after the boot deadline)"
                ev.append(SupervisorEvent(EventKind.BOOTED, v.finger, t_s, f"boot-up frame{late}"))
            v.boots += 1
        elif not seen_before:
            ev.append(SupervisorEvent(EventKind.APPEARED, v.finger, t_s,
                                      f"first heartbeat in state {state.name.lower() if state else '?'}"))
        elif v.presence is Presence.LOST:
            ev.append(SupervisorEvent(EventKind.RECOVERED, v.finger, t_s,
                                      f"heartbeat again after {t_s - (v.last_heartbeat_s or t_s):.3f} s"))
        v.presence = Presence.ALIVE
        v.last_heartbeat_s = t_s
        ev += self._state(v, raw, t_s)
        ev += self._faults(v, vals.get("Faults"), t_s)
        return ev

    def _state(self, v: FingerView, raw: float | None, t_s: float) -> list[SupervisorEvent]:
        if raw is None:
            return []
        state = NodeState(int(raw))
        v.state_s = t_s
        if state is v.state:
            return []
        old = "none" if v.state is None else v.state.name.lower()
        v.state = state
        return [SupervisorEvent(EventKind.STATE, v.finger, t_s, f"state {old} -> {state.name.lower()}")]

    def _faults(self, v: FingerView, raw: float | None, t_s: float) -> list[SupervisorEvent]:
        if raw is None:
            return []
        bits = int(raw)
        new = bits & ~v.faults
        v.faults = bits
        if not new:
            return []
        return [SupervisorEvent(EventKind.FAULTS, v.finger, t_s, f"new latched faults {Fault(new)!r}")]

    def check(self, t_s: float) -> list[SupervisorEvent]:
        """Heartbeat timeouts and the boot deadline at simulated time ``t_s`` (call it every tick)."""
        ev: list[SupervisorEvent] = []
        for v in self.views.values():
            if v.presence is Presence.ALIVE and v.last_heartbeat_s is not None:
                quiet = t_s - v.last_heartbeat_s
                if quiet > self.timeout_s + SLACK_S:
                    v.presence = Presence.LOST
                    v.timeouts += 1
                    ev.append(SupervisorEvent(EventKind.LOST, v.finger, t_s,
                                              f"no heartbeat for {quiet:.3f} s (timeout {self.timeout_s:.3f} s)"))
            elif (v.presence is Presence.UNSEEN and self.started_s is not None
                  and t_s - self.started_s > self.boot_deadline_s + SLACK_S
                  and v.finger not in self._missing_reported):
                v.presence = Presence.LOST
                self._missing_reported.add(v.finger)
                ev.append(SupervisorEvent(EventKind.BOOT_MISSING, v.finger, t_s,
                                          f"no boot-up frame within {self.boot_deadline_s:g} s"))
        return ev
