"""The wire protocol: gripper.dbc, its loader, the fixed-point codec and E2E protection.

``proto = dbc.load_protocol()`` reads the DBC once; ``proto.encoder("TipTarget", 1).encode({...})``
builds a frame; ``proto.receiver(accept).receive(msg)`` validates one; see docs/protocol.md.
"""

from cangrip.dbc.codec import (
    DEFAULT_DBC,
    Accepted,
    Encoder,
    MessageInfo,
    Protocol,
    Receiver,
    Rejected,
    RejectReason,
    SignalInfo,
    load_protocol,
)
from cangrip.dbc.e2e import E2EStatus, SequenceChecker, crc8h2f, profile2_crc
from cangrip.dbc.enums import (
    ConfigResult,
    Fault,
    FaultKind,
    IkStatus,
    JointMask,
    Limit,
    NodeCommand,
    NodeState,
    ParamId,
    PlantEventKind,
)
from cangrip.dbc.errors import DbcError, EncodeError, ProtocolError, UnknownMessageError

__all__ = [
    "DEFAULT_DBC",
    "Accepted",
    "ConfigResult",
    "DbcError",
    "E2EStatus",
    "EncodeError",
    "Encoder",
    "Fault",
    "FaultKind",
    "IkStatus",
    "JointMask",
    "Limit",
    "MessageInfo",
    "NodeCommand",
    "NodeState",
    "ParamId",
    "PlantEventKind",
    "Protocol",
    "ProtocolError",
    "Receiver",
    "RejectReason",
    "Rejected",
    "SequenceChecker",
    "SignalInfo",
    "UnknownMessageError",
    "crc8h2f",
    "load_protocol",
    "profile2_crc",
]
