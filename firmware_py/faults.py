"""Fault and limit bit enums of a finger MCU: latched faults kept apart from currently-limiting statuses."""

from __future__ import annotations

from enum import IntEnum, IntFlag


class LatchedFault(IntFlag):
    """Latched fault bits: once set, only an explicit clear from the host resets them.

    The numeric values are the wire bits of the status frame (the DBC's ``VAL_`` table mirrors them).
    """

    NONE = 0
    COMMAND_TIMEOUT = 0x01  # no valid, fresh command within the watchdog timeout
    SENSOR_FAULT = 0x02  # encoder NaN/Inf or too many consecutive gated readings
    JOINT_BLOCKED = 0x04  # a joint seized (transducer or motion residual); operation continues degraded
    TRANSDUCER_FAULT = 0x08  # blocked-joint transducer disagrees with the motion
    CONFIG_REFUSED = 0x10  # the host's configuration failed the gain / limit checks
    INTERNAL = 0x20  # non-finite control output or another internal inconsistency


class LimitStatus(IntFlag):
    """Currently-limiting statuses: recomputed every tick, never latched."""

    NONE = 0
    TORQUE_SATURATED = 0x01  # at least one actuator torque was clipped to its limit this tick
    ON_STOP = 0x02  # at least one joint is at (or beyond) a mechanical stop
    TARGET_UNREACHABLE = 0x04  # the last target could not be reached (IK status other than ok)


#: Latched faults that stop normal operation (state FAULT). JOINT_BLOCKED is latched but does not stop
#: the finger: the paper's point is to keep working with the joint frozen.
STOPPING_FAULTS = (
    LatchedFault.SENSOR_FAULT
    | LatchedFault.TRANSDUCER_FAULT
    | LatchedFault.CONFIG_REFUSED
    | LatchedFault.INTERNAL
)

#: Latched faults whose safe action is zero torque (the position measurement cannot be trusted).
ZERO_TORQUE_FAULTS = LatchedFault.SENSOR_FAULT | LatchedFault.INTERNAL


class NodeState(IntEnum):
    """Life-cycle state of a finger MCU (wire values of the status frame)."""

    BOOT = 0
    PREOP = 1
    OPERATIONAL = 2
    FAULT = 3
    COMMAND_TIMEOUT = 4
