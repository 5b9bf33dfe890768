"""The host's outgoing frames: its encoders, one batch of frames per host tick, every frame counted by message."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence

import can

from cangrip import dbc
from cangrip.dbc import NodeCommand
from cangrip.dbc.e2e import protect
from cangrip.dbc.secoc import FD, Security, Signer

LOG = logging.getLogger("cangrip.host")

#: the host's command frames to each finger
FINGER_COMMANDS = ("NodeCommand", "ConfigWrite", "TipTarget", "ForceSetpoint", "Obstacle")


class Outbox:
    """The host's encoders (one per message and finger, so each keeps its own E2E counter) and the counts
    of what they encoded.

    :param proto: the protocol.
    :param fingers: the finger numbers (1..8) the host commands.
    :param security: sign every command frame to a finger (dbc/secoc.py): on classic a companion ``Auth_Fn``
        frame right after it; on FD the frame's own ``Freshness`` and ``MAC`` fields, sealed before its E2E
        CRC is written; None: E2E only.
    """

    def __init__(self, proto: dbc.Protocol, fingers: Sequence[int], security: Security | None = None) -> None:
        #: the frames of the profile (classic: one encoder per message and finger; FD: TipTarget and
        #: ForceSetpoint travel in one Command frame, sent once both are put)
        self.packer = proto.packer()
        for f in fingers:
            for base in FINGER_COMMANDS:
                proto.name(base, f)  # every command exists in the profile (UnknownMessageError otherwise)
        self.signer = None if security is None else Signer(security, FD if proto.is_fd else None)
        #: classic: the Auth_Fn id of each finger; FD: none (the MAC is in the command frame)
        self._auth_id = ({f: proto.info("Auth", f).frame_id for f in fingers}
                         if security is not None and not proto.is_fd else {})
        #: FD: frame id -> (the byte of its Freshness field, its E2E data IDs) of the secured command frames
        self._sealed: dict[int, tuple[int, tuple[int, ...]]] = {}
        self._fd = proto.is_fd
        if security is not None and proto.is_fd:
            for info in proto.messages.values():
                if info.finger in fingers and info.freshness is not None and info.e2e_data_ids is not None:
                    self._sealed[info.frame_id] = (info.freshness[0] // 8, info.e2e_data_ids)
        #: frames encoded, by message base name
        self.sent: Counter[str] = Counter()
        #: frames that could not be encoded (a bad value; logged, left out of the batch)
        self.encode_errors = 0

    def batch(self, tick: int, t_s: float) -> Batch:
        """An empty batch for host tick ``tick`` at simulated time ``t_s`` (s, the frames' timestamp)."""
        return Batch(self, tick, t_s)


class Batch:
    """The frames of one host tick, in the order they are put (the order they go on the bus)."""

    def __init__(self, outbox: Outbox, tick: int, t_s: float) -> None:
        self._outbox = outbox
        self.tick = tick
        self.t_s = t_s
        self.frames: list[can.Message] = []

    def put(self, base: str, finger: int | None, values: dict[str, float | None]) -> None:
        """Encode message ``base`` (of ``finger``; None for a system message) and append it; a value that
        cannot be encoded is counted and logged, never raised (one bad value must not stop the batch)."""
        ob = self._outbox
        try:
            frames = [msg for _, msg in ob.packer.put(base, values, finger=finger, timestamp=self.t_s)]
        except dbc.EncodeError as exc:
            ob.encode_errors += 1
            LOG.error("tick %s: %s", self.tick, exc)
            return
        ob.sent[base] += 1
        for msg in frames:
            self.frames.append(msg)
            if ob.signer is not None and finger is not None and ob._fd:
                sealed = ob._sealed.get(msg.arbitration_id)
                if sealed is not None:  # FD: the MAC in the frame, then the E2E CRC over it (same counter)
                    fv_byte, ids = sealed
                    data = bytearray(msg.data)
                    ob.signer.seal(finger, msg.arbitration_id, data, fv_byte)
                    protect(data, data[1], ids)
                    msg.data = data
            elif ob.signer is not None and finger is not None:
                fid = msg.arbitration_id
                auth = ob.signer.auth_payload(finger, fid & 0x1F, fid, msg.data)
                self.frames.append(can.Message(arbitration_id=ob._auth_id[finger], data=auth, is_extended_id=False,
                                               timestamp=self.t_s))
                ob.sent["Auth"] += 1

    def command(self, finger: int, cmd: NodeCommand) -> None:
        """Append a NodeCommand to ``finger``."""
        self.put("NodeCommand", finger, {"Command": int(cmd)})
