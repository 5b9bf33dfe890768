"""The enums of gripper.dbc's value tables, written by ``python -m cangrip.dbc.generate``: do not edit.

Each member is the DBC's name in upper case with its raw value; ``tests/test_dbc.py`` checks them against
the committed DBC as cantools reads it.
"""

from enum import IntEnum, IntFlag

__all__ = [
    "FAULT_REASON_FAULT",
    "FAULT_REASON_UNIT",
    "ConfigResult",
    "Fault",
    "FaultKind",
    "FaultReason",
    "IkStatus",
    "JointMask",
    "Limit",
    "NodeCommand",
    "NodeState",
    "ParamId",
    "PlantEventKind",
]


class NodeState(IntEnum):
    """Finger MCU state (Status.State, Heartbeat.State)."""

    BOOT = 0
    PREOP = 1
    OPERATIONAL = 2
    FAULT = 3
    TIMEOUT = 4
    STOPPED = 5


class IkStatus(IntEnum):
    """Result of the finger's inverse kinematics (Status.IkStatus)."""

    OK = 0
    UNREACHABLE_WORKSPACE = 1
    IMPOSSIBLE_BLOCKING = 2
    JOINT_LIMITS = 3
    NO_TARGET = 4


class NodeCommand(IntEnum):
    """NMT-like command to a finger (NodeCommand.Command)."""

    START = 1
    STOP = 2
    CLEAR_FAULTS = 3
    RESET = 4
    ENTER_PREOP = 5
    CALIBRATE = 6


class FaultKind(IntEnum):
    """Fault injected into the plant (FaultInject.Kind, PlantEvent.Kind; 0 = none in PlantEvent)."""

    NONE = 0
    SEIZE = 1
    RELEASE = 2
    TRANSDUCER_STUCK = 3
    TRANSDUCER_FALSE_ALARM = 4
    TRANSDUCER_LATE = 5
    ENCODER_NOISE = 6
    ENCODER_SPIKE = 7
    ENCODER_NAN = 8
    TORQUE_LIMIT = 9
    CLEAR = 10


class PlantEventKind(IntEnum):
    """Plant event (PlantEvent.Event)."""

    SLIP = 1
    CONTACT_LOST = 2
    CONTACT_MADE = 3
    FAULT_APPLIED = 4
    FAULT_CLEARED = 5
    COLLISION = 6


class ParamId(IntEnum):
    """Finger parameter addressed by ConfigWrite / ConfigAck (Index = joint 1..3 or 0; gravity: 1 = g_x, 2 = g_y)."""

    LINK_LENGTH = 1
    JOINT_STOP_LO = 2
    JOINT_STOP_HI = 3
    OMEGA = 4
    XI_PHASE1 = 5
    XI_PHASE2 = 6
    P_SWITCH = 7
    ALPHA = 8
    FORCE_GAIN_K1 = 9
    FORCE_GAIN_K2 = 10
    FORCE_GAIN_K3 = 11
    P_FORCE = 12
    TORQUE_LIMIT = 13
    COMMAND_TIMEOUT = 14
    BLOCKED_POLICY = 15
    HEARTBEAT_PERIOD = 16
    IK_TOLERANCE = 17
    GRAVITY = 18
    CONTROL_PERIOD = 19
    LINK_MASS = 20
    LINK_COM = 21
    LINK_INERTIA = 22
    ROTOR_INERTIA = 23
    VISCOUS_FRICTION = 24
    COULOMB_FRICTION = 25
    CONTROL_LAW = 26
    ROBUST_ETA = 27
    ROBUST_PHI = 28
    FORCE_BOUND = 29
    INTEGRAL_GAIN = 30
    ENCODER_NOISE = 31


class ConfigResult(IntEnum):
    """Answer of a finger to a ConfigWrite (ConfigAck.Result)."""

    OK = 0
    OUT_OF_RANGE = 1
    REFUSED_UNSTABLE = 2
    REFUSED_STATE = 3
    UNKNOWN = 4


class Fault(IntFlag):
    """Latched fault bits (Status.Faults, Heartbeat.Faults); only clear_faults / reset clears them."""

    COMMAND_TIMEOUT = 0x0001
    SENSOR_FAULT = 0x0002
    JOINT_BLOCKED = 0x0004
    TRANSDUCER_FAULT = 0x0008
    CONFIG_REFUSED = 0x0010
    INTERNAL = 0x0020
    E2E_ERRORS = 0x0040
    PLANT_TIMEOUT = 0x0080
    TORQUE_OVERLOAD = 0x0100


class Limit(IntFlag):
    """Currently-limiting statuses (Status.Limits), recomputed, never latched."""

    TORQUE_SATURATED = 0x0001
    ON_STOP = 0x0002
    TARGET_UNREACHABLE = 0x0004
    FORCE_SATURATED = 0x0008
    SETPOINT_STALE = 0x0010


class FaultReason(IntEnum):
    """The check that latched a fault (FaultDetail.Reason)."""

    WATCHDOG = 1
    ENCODER_NAN = 2
    ENCODER_JUMP = 3
    TRANSDUCER_MALFORMED = 4
    TRANSDUCER_MOVING = 5
    TRANSDUCER_PROBE = 6
    TRANSDUCER_SILENT = 7
    TRANSDUCER_STILL_WRONG = 8
    BLOCKED_TRANSDUCER = 9
    BLOCKED_RESIDUAL = 10
    STILL_BLOCKED = 11
    CONFIG_REFUSED = 12
    PERIOD_UNCONFIRMED = 13
    TORQUE_NONFINITE = 14
    E2E_CRC = 15
    E2E_REPEATED = 16
    E2E_WRONG_SEQUENCE = 17
    WRONG_LENGTH = 18


class JointMask(IntFlag):
    """Joint bit masks (Status.MovedPattern, Status.BlockedMask): bit j-1 = joint j."""

    JOINT1 = 0x0001
    JOINT2 = 0x0002
    JOINT3 = 0x0004


#: the Fault bit each FaultDetail.Reason latches
FAULT_REASON_FAULT = {
    FaultReason.WATCHDOG: Fault.COMMAND_TIMEOUT,
    FaultReason.ENCODER_NAN: Fault.SENSOR_FAULT,
    FaultReason.ENCODER_JUMP: Fault.SENSOR_FAULT,
    FaultReason.TRANSDUCER_MALFORMED: Fault.TRANSDUCER_FAULT,
    FaultReason.TRANSDUCER_MOVING: Fault.TRANSDUCER_FAULT,
    FaultReason.TRANSDUCER_PROBE: Fault.TRANSDUCER_FAULT,
    FaultReason.TRANSDUCER_SILENT: Fault.TRANSDUCER_FAULT,
    FaultReason.TRANSDUCER_STILL_WRONG: Fault.TRANSDUCER_FAULT,
    FaultReason.BLOCKED_TRANSDUCER: Fault.JOINT_BLOCKED,
    FaultReason.BLOCKED_RESIDUAL: Fault.JOINT_BLOCKED,
    FaultReason.STILL_BLOCKED: Fault.JOINT_BLOCKED,
    FaultReason.CONFIG_REFUSED: Fault.CONFIG_REFUSED,
    FaultReason.PERIOD_UNCONFIRMED: Fault.CONFIG_REFUSED,
    FaultReason.TORQUE_NONFINITE: Fault.INTERNAL,
    FaultReason.E2E_CRC: Fault.E2E_ERRORS,
    FaultReason.E2E_REPEATED: Fault.E2E_ERRORS,
    FaultReason.E2E_WRONG_SEQUENCE: Fault.E2E_ERRORS,
    FaultReason.WRONG_LENGTH: Fault.E2E_ERRORS,
}
#: the unit of FaultDetail.Value and .Limit for each Reason ("" = none: both are NoValue)
FAULT_REASON_UNIT = {
    FaultReason.WATCHDOG: "s",
    FaultReason.ENCODER_NAN: "",
    FaultReason.ENCODER_JUMP: "rad",
    FaultReason.TRANSDUCER_MALFORMED: "",
    FaultReason.TRANSDUCER_MOVING: "rad/s",
    FaultReason.TRANSDUCER_PROBE: "rad",
    FaultReason.TRANSDUCER_SILENT: "s",
    FaultReason.TRANSDUCER_STILL_WRONG: "",
    FaultReason.BLOCKED_TRANSDUCER: "",
    FaultReason.BLOCKED_RESIDUAL: "rad",
    FaultReason.STILL_BLOCKED: "",
    FaultReason.CONFIG_REFUSED: "",
    FaultReason.PERIOD_UNCONFIRMED: "s",
    FaultReason.TORQUE_NONFINITE: "",
    FaultReason.E2E_CRC: "",
    FaultReason.E2E_REPEATED: "",
    FaultReason.E2E_WRONG_SEQUENCE: "",
    FaultReason.WRONG_LENGTH: "",
}
