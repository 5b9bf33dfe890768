"""Injected plant faults (scheduled events) and the plant's event log records."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field


class FaultKind(enum.Enum):
    """What a :class:`FaultEvent` does. ``joint`` is 0..2 for every kind. The values are the names of
    the DBC's ``FaultInject.Kind`` table (``FaultKind(decoded.name)``); TRANSDUCER_OK is plant-only."""

    SEIZE = "seize"
    """The joint seizes at its current angle (its speed drops to zero)."""
    RELEASE = "release"
    """A seized joint turns freely again."""
    TRANSDUCER_STUCK = "transducer_stuck"
    """The blocked-joint transducer never reports a block (output stuck at False)."""
    TRANSDUCER_FALSE_ALARM = "transducer_false_alarm"
    """The transducer reports a block that is not there (output stuck at True)."""
    TRANSDUCER_LATE = "transducer_late"
    """The transducer reports both edges ``delay_s`` late."""
    TRANSDUCER_OK = "transducer_ok"
    """The transducer is healthy again (reports the true state at once)."""
    ENCODER_NOISE_BURST = "encoder_noise"
    """Extra Gaussian noise of ``magnitude`` rad (std) for ``duration_s``."""
    ENCODER_SPIKE = "encoder_spike"
    """One reading offset by ``magnitude`` rad."""
    ENCODER_NAN = "encoder_nan"
    """The reading is NaN for ``duration_s`` (at least one tick)."""
    TORQUE_LIMIT = "torque_limit"
    """The joint's actuator saturates at ``magnitude`` N*m (a weak motor; 0 = dead), at most the
    configured limit."""
    CLEAR = "clear"
    """Every fault of the joint ends: released, transducer healthy, encoder clean, full torque."""


@dataclass(frozen=True, order=True)
class FaultEvent:
    """A fault to inject: it takes effect at the start of control tick ``tick`` (the step that
    advances from ``tick`` to ``tick + 1``), or at the next step if that tick has passed."""

    tick: int
    kind: FaultKind = field(compare=False)
    finger: int = field(default=0, compare=False)
    joint: int = field(default=0, compare=False)
    magnitude: float = field(default=0.0, compare=False)
    """rad, for noise bursts (std) and spikes (offset)."""
    duration_s: float = field(default=0.0, compare=False)
    """s, for noise bursts and NaN."""
    delay_s: float = field(default=0.0, compare=False)
    """s, for a late transducer."""

    def validate(self, n_fingers: int) -> None:
        """Raise ValueError naming the bad field."""
        if not isinstance(self.kind, FaultKind):
            raise ValueError(f"FaultEvent.kind must be a FaultKind, got {self.kind!r}")
        if not (isinstance(self.tick, int) and self.tick >= 0):
            raise ValueError(f"FaultEvent.tick must be an int >= 0, got {self.tick!r}")
        if not (0 <= self.finger < n_fingers):
            raise ValueError(f"FaultEvent.finger must be in 0..{n_fingers - 1}, got {self.finger!r}")
        if not (0 <= self.joint < 3):
            raise ValueError(f"FaultEvent.joint must be in 0..2, got {self.joint!r}")
        for name in ("magnitude", "duration_s", "delay_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or (name != "magnitude" and v < 0):
                raise ValueError(
                    f"FaultEvent.{name} must be finite{' and >= 0' if name != 'magnitude' else ''}, got {v!r}"
                )


@dataclass(frozen=True)
class PlantEvent:
    """One entry of the plant's log. ``tick`` is the tick at which the event took effect (faults) or
    was first observed (contact changes, slips, drops: the state at the end of step ``tick - 1``).

    ``kind``: a :class:`FaultKind` value, or one of "contact_made", "contact_lost", "slip_start",
    "slip_end", "joint_breakaway", "joint_restick", "dropped", "regrasped", "nonfinite_command", "collision"
    (a link began to penetrate the object or another finger's link: ``joint`` is the link, 0-based; see
    ``Plant.collisions``). ``finger`` and ``joint`` are -1 when not applicable.
    """

    tick: int
    kind: str
    finger: int = -1
    joint: int = -1
    detail: str = ""
