"""Writes dbc/gripper.dbc from the tables below (the committed DBC is the source of truth code reads).

Run ``.venv/bin/python -m cangrip.dbc.generate`` after editing a table: it writes ``gripper.dbc`` and the
Python enums of its value tables (``enums.py``); ``tests/test_dbc.py`` fails when either committed file and
this generator disagree. Every number here is SI (m, rad, N, N*m, s; cycle times ms).

Layout: 11-bit ids, ``id = (node << 5) | cmd`` (ODrive style); node 0 = system/broadcast, nodes 1..8 =
fingers. All signals are little endian (Intel), the codec relies on it. E2E-protected frames start with
``CRC`` (byte 0, CRC-8H2F) and ``Counter`` (byte 1, 8-bit alive counter whose low nibble is the AUTOSAR
profile-2 counter that indexes the 16-entry data-ID list stored in the ``E2EDataIDs`` attribute).
"""

from __future__ import annotations

import functools
import itertools
import sys
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

from cangrip.dbc.e2e import profile2_crc

MAX_FINGERS = 8
BITRATE_BPS = 1_000_000
CONTROL_PERIOD_MS = 4  # 250 Hz plant tick
HOST_PERIOD_MS = 20
HEARTBEAT_PERIOD_MS = 100

DBC_PATH = Path(__file__).with_name("gripper.dbc")

# ---------------------------------------------------------------------------------------------- enums
FAULT_KIND = {1: "seize", 2: "release", 3: "transducer_stuck", 4: "transducer_false_alarm",
              5: "transducer_late", 6: "encoder_noise", 7: "encoder_spike", 8: "encoder_nan",
              9: "torque_limit", 10: "clear"}
PLANT_EVENT = {1: "slip", 2: "contact_lost", 3: "contact_made", 4: "fault_applied", 5: "fault_cleared",
               6: "collision"}  # collision: a link began to penetrate (Joint = the link)
NODE_COMMAND = {1: "start", 2: "stop", 3: "clear_faults", 4: "reset", 5: "enter_preop", 6: "calibrate"}
NODE_STATE = {0: "boot", 1: "preop", 2: "operational", 3: "fault", 4: "timeout", 5: "stopped"}
IK_STATUS = {0: "ok", 1: "unreachable_workspace", 2: "impossible_blocking", 3: "joint_limits",
             4: "no_target"}
# latched faults (only NodeCommand clear_faults / reset clears them)
FAULTS = {0x0001: "COMMAND_TIMEOUT", 0x0002: "SENSOR_FAULT", 0x0004: "JOINT_BLOCKED",
          0x0008: "TRANSDUCER_FAULT", 0x0010: "CONFIG_REFUSED", 0x0020: "INTERNAL",
          0x0040: "E2E_ERRORS", 0x0080: "PLANT_TIMEOUT", 0x0100: "TORQUE_OVERLOAD"}
# currently-limiting statuses (not latched: set while the condition holds)
LIMITS = {0x01: "TORQUE_SATURATED", 0x02: "ON_STOP", 0x04: "TARGET_UNREACHABLE", 0x08: "FORCE_SATURATED",
          0x10: "SETPOINT_STALE"}
JOINT_MASK = {0x1: "joint1", 0x2: "joint2", 0x4: "joint3"}
PARAM_ID = {1: "link_length", 2: "joint_stop_lo", 3: "joint_stop_hi", 4: "omega", 5: "xi_phase1",
            6: "xi_phase2", 7: "p_switch", 8: "alpha", 9: "force_gain_k1", 10: "force_gain_k2",
            11: "force_gain_k3", 12: "p_force", 13: "torque_limit", 14: "command_timeout",
            15: "blocked_policy", 16: "heartbeat_period", 17: "ik_tolerance", 18: "gravity",
            19: "control_period", 20: "link_mass", 21: "link_com", 22: "link_inertia", 23: "rotor_inertia",
            24: "viscous_friction", 25: "coulomb_friction", 26: "control_law", 27: "robust_eta",
            28: "robust_phi", 29: "force_bound", 30: "integral_gain", 31: "encoder_noise"}
CONFIG_RESULT = {0: "ok", 1: "out_of_range", 2: "refused_unstable", 3: "refused_state", 4: "unknown"}
NO_VALUE = "NoValue"  # the VAL_ entry that marks the reserved "no value" raw of a signal


# ---------------------------------------------------------------------------------------------- tables
@dataclass(frozen=True)
class Sig:
    """One signal: Intel bit position, raw width, scaling and physical range (SI)."""

    name: str
    start: int
    length: int
    signed: bool = False
    scale: float = 1.0
    offset: float = 0.0
    minimum: float = 0.0
    maximum: float | None = None  # None: the full raw range of an unsigned integer
    unit: str = ""
    choices: dict[int, str] | None = None
    is_float: bool = False
    bitfield: bool = False
    comment: str = ""


@dataclass(frozen=True)
class Msg:
    """One message (per finger when ``per_finger``): command number, length, roles, timing, signals."""

    base: str
    cmd: int
    length: int
    sender: str  # "Plant", "Host" or "Finger" (the finger of the message)
    receivers: tuple[str, ...]  # roles as above; "Fingers" = every finger
    cycle_ms: int  # 0 = event-driven
    signals: tuple[Sig, ...]
    per_finger: bool = True
    e2e: bool = False
    #: made E2E after the first data IDs were assigned: its IDs are assigned after every other frame's,
    #: so that the existing frames keep theirs (logs recorded before still decode)
    e2e_added: bool = False
    comment: str = ""
    extra: dict[str, str] = field(default_factory=dict)


E2E_HEADER = (
    Sig("CRC", 0, 8, maximum=255, comment="AUTOSAR E2E profile 2 CRC-8H2F over bytes 1.. and the data ID"),
    Sig("Counter", 8, 8, maximum=255,
        comment="alive counter, +1 per frame mod 256; low nibble = profile-2 counter (data-ID index)"),
)

NO_VAL16 = {-32768: NO_VALUE}


def angle(name: str, start: int, comment: str = "", *, no_value: bool = False) -> Sig:
    """int16 angle at 1e-4 rad; ``no_value`` reserves raw -32768 for "no value"."""
    return Sig(name, start, 16, True, 1e-4, 0.0, -3.2767, 3.2767, "rad",
               NO_VAL16 if no_value else None, comment=comment)


def pos(name: str, start: int, comment: str = "") -> Sig:
    """int16 position at 1e-5 m (10 um), +-0.32 m."""
    return Sig(name, start, 16, True, 1e-5, 0.0, -0.32, 0.32, "m", comment=comment)


def force(name: str, start: int, limit_n: float) -> Sig:
    """int16 force at 1e-3 N, +-limit_n."""
    return Sig(name, start, 16, True, 1e-3, 0.0, -limit_n, limit_n, "N")


def torque(name: str, start: int) -> Sig:
    """int16 torque at 2e-5 N*m, +-0.5 N*m (the actuator limit)."""
    return Sig(name, start, 16, True, 2e-5, 0.0, -0.5, 0.5, "N*m")

TICK_MAX = 2**32 - 1

SYSTEM: tuple[Msg, ...] = (
    Msg("SYNC", 1, 4, "Plant", ("Host", "Fingers"), CONTROL_PERIOD_MS,
        (Sig("Tick", 0, 32, maximum=TICK_MAX, unit="tick", comment="plant control tick number"),),
        per_finger=False, comment="time master: sent by the plant at the start of each control tick"),
    Msg("FaultInject", 2, 8, "Host", ("Plant",), 0,
        (*E2E_HEADER,
         Sig("Finger", 16, 4, maximum=8, comment="finger 1..8, 0 = every finger"),
         Sig("Joint", 20, 4, maximum=3, comment="joint 1..3, 0 = every joint / not applicable"),
         Sig("Kind", 24, 8, minimum=1, maximum=10, choices=FAULT_KIND),
         Sig("Param", 32, 32, is_float=True, minimum=-1000.0, maximum=1000.0,
             comment="float32, meaning set by Kind: noise std (rad), spike (rad), delay (s), limit (N*m)")),
        per_finger=False, e2e=True, comment="fault injection into the plant (test harness, console)"),
    Msg("ObjectPose", 3, 6, "Plant", ("Host",), HOST_PERIOD_MS,
        (pos("X", 0), pos("Y", 16),
         angle("Theta", 32, "object orientation, wrapped to (-pi, pi]")),
        per_finger=False, comment="rig ground truth of the object pose (gripper frame), for monitoring"),
    Msg("PlantEvent", 4, 7, "Plant", ("Host",), 0,
        (Sig("Event", 0, 8, minimum=1, maximum=max(PLANT_EVENT), choices=PLANT_EVENT),
         Sig("Finger", 8, 4, maximum=8, comment="finger concerned, 0 = none / every"),
         Sig("Joint", 12, 4, maximum=3, comment="joint concerned (collision: the link), 0 = none / every"),
         Sig("Kind", 16, 8, maximum=10, choices={0: "none", **FAULT_KIND},
             comment="fault kind for fault_applied / fault_cleared, else none"),
         Sig("Tick", 24, 32, maximum=TICK_MAX, unit="tick", comment="plant tick of the event")),
        per_finger=False, comment="plant events (slip, contacts, faults applied), event-driven"),
    Msg("HostTick", 5, 6, "Host", ("Plant",), HOST_PERIOD_MS,
        (*E2E_HEADER,
         Sig("Tick", 16, 32, maximum=TICK_MAX, unit="tick",
             comment="the SYNC tick whose host batch this frame closes"),),
        per_finger=False, e2e=True, e2e_added=True,
        comment="end of the host's batch of commands for a SYNC tick; the plant waits for it in lockstep"),
)

# ---- FaultDetail (EMCY-like): which check latched which fault, sent once when it latches (console `why`) ----
#: Fault's bits by bit number (FaultDetail.Fault names one bit, not a mask)
FAULT_BIT = {b.bit_length() - 1: name for b, name in FAULTS.items()}
#: the check that latched a fault (FaultDetail.Reason) -> (fault bit name, unit of Value and Limit, "" = none)
FAULT_REASONS: dict[int, tuple[str, str, str]] = {
    1: ("watchdog", "COMMAND_TIMEOUT", "s"),  # Value: time since the last valid command; Limit: the timeout
    2: ("encoder_nan", "SENSOR_FAULT", ""),  # a NaN / Inf / NoValue encoder reading of Joint
    3: ("encoder_jump", "SENSOR_FAULT", "rad"),  # Value: |reading - the filter's prediction|; Limit: the gate
    4: ("transducer_malformed", "TRANSDUCER_FAULT", ""),  # the transducer flags were not 3 values
    5: ("transducer_moving", "TRANSDUCER_FAULT", "rad/s"),  # said blocked while the joint moves: |qdot|
    6: ("transducer_probe", "TRANSDUCER_FAULT", "rad"),  # said blocked, the probe moved the joint; Limit: motion
    7: ("transducer_silent", "TRANSDUCER_FAULT", "s"),  # said free while the residual said blocked; Limit: time
    8: ("transducer_still_wrong", "TRANSDUCER_FAULT", ""),  # a clear while it still disagrees
    9: ("blocked_transducer", "JOINT_BLOCKED", ""),  # the joint's blocked-joint transducer fired
    10: ("blocked_residual", "JOINT_BLOCKED", "rad"),  # motion residual: Value |q_ref - q|, Limit its threshold
    11: ("still_blocked", "JOINT_BLOCKED", ""),  # a clear while the joint is still blocked
    12: ("config_refused", "CONFIG_REFUSED", ""),  # a configuration the MCU refused (reason in the summary)
    13: ("period_unconfirmed", "CONFIG_REFUSED", "s"),  # start at a period no host confirmed: Value it, Limit DBC's
    14: ("torque_nonfinite", "INTERNAL", ""),  # the control law produced a non-finite torque
    15: ("e2e_crc", "E2E_ERRORS", ""),  # a host command frame of this finger failed its CRC
    16: ("e2e_repeated", "E2E_ERRORS", ""),
    17: ("e2e_wrong_sequence", "E2E_ERRORS", ""),
    18: ("wrong_length", "E2E_ERRORS", ""),
}
FAULT_REASON = {k: v[0] for k, v in FAULT_REASONS.items()}
NO_VAL_U16 = {0xFFFF: NO_VALUE}


def detail_value(name: str, start: int, comment: str) -> Sig:
    """uint16 magnitude at 1e-4 in the SI unit its Reason sets (FAULT_REASONS: rad, s, rad/s); 0xFFFF = no value."""
    return Sig(name, start, 16, scale=1e-4, maximum=6.5534, unit="SI", choices=NO_VAL_U16, comment=comment)


FAULT_DETAIL = Msg(
    "FaultDetail", 0, 8, "Finger", ("Host",), 0,
    (Sig("Fault", 0, 4, maximum=8, choices=FAULT_BIT, comment="the latched Faults bit, by its bit number"),
     Sig("Joint", 4, 4, maximum=3, comment="joint 1..3 the check concerns, 0 = none"),
     Sig("Reason", 8, 8, minimum=1, maximum=max(FAULT_REASON), choices=FAULT_REASON,
         comment="the check that latched it; sets the unit of Value and Limit (docs/protocol.md)"),
     detail_value("Value", 16, "what the check measured (unit set by Reason), NoValue = none"),
     detail_value("Limit", 32, "the threshold it crossed (unit set by Reason), NoValue = none"),
     Sig("TickLow", 48, 16, maximum=0xFFFF, unit="tick",
         comment="SYNC tick of the latch mod 65536 (unwrapped against the SYNC last heard)")),
    comment="EMCY-like fault detail: sent once when a fault latches (event-driven: no cost per tick); "
            "cmd 0, the finger's highest-priority id")
# ---- end of FaultDetail ----------------------------------------------------------------------------------

FINGER: tuple[Msg, ...] = (
    FAULT_DETAIL,
    Msg("NodeCommand", 1, 3, "Host", ("Finger",), 0,
        (*E2E_HEADER, Sig("Command", 16, 8, minimum=1, maximum=max(NODE_COMMAND), choices=NODE_COMMAND)),
        e2e=True, comment="NMT-like state command to one finger MCU"),
    Msg("ActuatorTorque", 2, 8, "Finger", ("Plant",), CONTROL_PERIOD_MS,
        (*E2E_HEADER, torque("T1", 16), torque("T2", 32),
         torque("T3", 48)),
        e2e=True, comment="joint torques commanded by the finger MCU, one frame per control tick"),
    Msg("Encoders", 3, 7, "Plant", ("Finger",), CONTROL_PERIOD_MS,
        (angle("Q1", 0, "joint 1 angle, NoValue = invalid reading", no_value=True),
         angle("Q2", 16, "joint 2 angle", no_value=True),
         angle("Q3", 32, "joint 3 angle", no_value=True),
         Sig("Transducer1", 48, 1, maximum=1, comment="1 = blocked-joint transducer of joint 1 fired"),
         Sig("Transducer2", 49, 1, maximum=1, comment="1 = blocked-joint transducer of joint 2 fired"),
         Sig("Transducer3", 50, 1, maximum=1, comment="1 = blocked-joint transducer of joint 3 fired")),
        comment="measured joint angles and blocked-joint transducers, each control tick"),
    Msg("TipForce", 4, 4, "Plant", ("Finger",), CONTROL_PERIOD_MS,
        (force("Fx", 0, 32.0), force("Fy", 16, 32.0)),
        comment="measured fingertip contact force (force the finger exerts on the object), each tick"),
    Msg("TipTarget", 5, 8, "Host", ("Finger",), HOST_PERIOD_MS,
        (*E2E_HEADER, pos("X", 16), pos("Y", 32),
         angle("Phi", 48, "optional theta* (t1+t2+t3) of the paper, NoValue = not given", no_value=True)),
        e2e=True, comment="fingertip target in the finger base frame; Status.TargetSeq echoes its Counter"),
    Msg("ForceSetpoint", 6, 6, "Host", ("Finger",), HOST_PERIOD_MS,
        (*E2E_HEADER, force("Fx", 16, 20.0), force("Fy", 32, 20.0)),
        e2e=True, comment="contact force set-point of the fingertip (finger base frame)"),
    Msg("Status", 7, 8, "Finger", ("Host",), HOST_PERIOD_MS,
        (Sig("State", 0, 4, maximum=5, choices=NODE_STATE),
         Sig("IkStatus", 4, 4, maximum=4, choices=IK_STATUS),
         Sig("Faults", 8, 16, maximum=0x01FF, choices=FAULTS, bitfield=True, comment="latched faults"),
         Sig("Limits", 24, 8, maximum=0x1F, choices=LIMITS, bitfield=True,
             comment="statuses limiting the finger now (not latched)"),
         Sig("MovedPattern", 32, 3, maximum=7, choices=JOINT_MASK, bitfield=True,
             comment="joints the IK moved, bit j-1 = joint j"),
         Sig("BlockedMask", 35, 3, maximum=7, choices=JOINT_MASK, bitfield=True,
             comment="joints considered blocked, bit j-1 = joint j"),
         Sig("TargetSeq", 40, 8, maximum=255, comment="Counter of the TipTarget frame being executed"),
         Sig("Distance", 48, 16, scale=1e-5, maximum=0.65535, unit="m",
             comment="distance from the reached tip to the target")),
        comment="finger MCU state, faults and IK result"),
    Msg("JointAngles", 8, 6, "Finger", ("Host",), HOST_PERIOD_MS,
        (angle("Theta1", 0), angle("Theta2", 16),
         angle("Theta3", 32)),
        comment="joint angles theta_k planned by the IK"),
    Msg("JointMeasured", 9, 6, "Finger", ("Host",), HOST_PERIOD_MS,
        (angle("Q1", 0, no_value=True), angle("Q2", 16, no_value=True),
         angle("Q3", 32, no_value=True)),
        comment="joint angles estimated by the finger MCU, NoValue = no valid estimate"),
    Msg("Elbows", 10, 8, "Finger", ("Host",), HOST_PERIOD_MS,
        (pos("M1X", 0), pos("M1Y", 16),
         pos("M2X", 32), pos("M2Y", 48)),
        comment="elbow points M1 (end of link 1) and M2 (end of link 2) of the planned pose"),
    Msg("TipReport", 11, 4, "Finger", ("Host",), HOST_PERIOD_MS,
        (pos("X", 0), pos("Y", 16)),
        comment="tip = FK(theta_k): the target, or the nearest reachable point when not reachable"),
    Msg("ConfigWrite", 12, 8, "Host", ("Finger",), 0,
        (*E2E_HEADER,
         Sig("ParamId", 16, 8, minimum=1, maximum=max(PARAM_ID), choices=PARAM_ID),
         Sig("Index", 24, 8, maximum=3,
             comment="joint 1..3, 0 = not indexed / every joint (gravity: 1 = g_x, 2 = g_y, base frame; "
                     "force_bound: 1 = F_x, 2 = F_y)"),
         Sig("Value", 32, 32, is_float=True, minimum=-1e6, maximum=1e6,
             comment="float32: parameters span decades (0.04 m .. 100 rad/s), one fixed scale cannot")),
        e2e=True, comment="SDO-like parameter write"),
    Msg("ConfigAck", 13, 7, "Finger", ("Host",), 0,
        (Sig("ParamId", 0, 8, minimum=1, maximum=max(PARAM_ID), choices=PARAM_ID),
         Sig("Index", 8, 8, maximum=3),
         Sig("Result", 16, 8, maximum=4, choices=CONFIG_RESULT),
         Sig("Value", 24, 32, is_float=True, minimum=-1e6, maximum=1e6, comment="value now in effect")),
        comment="answer to a ConfigWrite"),
    Msg("Heartbeat", 14, 3, "Finger", ("Host",), HEARTBEAT_PERIOD_MS,
        (Sig("State", 0, 8, maximum=5, choices=NODE_STATE),
         Sig("Faults", 8, 16, maximum=0x01FF, choices=FAULTS, bitfield=True, comment="latched faults")),
        comment="CANopen-like heartbeat; State boot = the boot-up frame"),
    # SecOC companion frame (dbc/secoc.py, docs/security.md): sent by the host right after each command frame
    # it authenticates when authentication is on; no E2E header of its own (the MAC covers the command)
    Msg("Auth", 15, 8, "Host", ("Finger",), 0,
        (Sig("Cmd", 0, 5, minimum=1, maximum=31, comment="command number (id & 31) of the frame authenticated"),
         Sig("Sender", 5, 3, maximum=7, comment="freshness sender slot: 0 = host, 1 = console"),
         Sig("Freshness", 8, 16, maximum=0xFFFF, comment="low 16 bits of the sender's message counter"),
         Sig("MAC", 24, 40, comment="AES-CMAC over data ID, payload, full freshness; leftmost 40 bits")),
        comment="SecOC authenticator of the host command frame just sent (classic profile)"),
    # issue 18: the object's outline for the IK's link clearance, sent when the plan (or its turn) changes
    Msg("Obstacle", 16, 8, "Host", ("Finger",), 0,
        (*E2E_HEADER,
         pos("DX", 16, "disc centre minus the TipTarget in force, finger base frame"),
         pos("DY", 32, "disc centre minus the TipTarget in force, finger base frame"),
         Sig("R", 48, 16, scale=1e-5, maximum=0.65535, unit="m", comment="disc radius; 0 = no obstacle")),
        e2e=True, e2e_added=True,
        comment="the object's disc the finger's links keep clear of, relative to its tip target (event)"),
)


# ---------------------------------------------------------------------------------------------- writer
def frame_id(node: int, cmd: int) -> int:
    """The 11-bit id of command ``cmd`` (0..31) of node ``node`` (0..8)."""
    return (node << 5) | cmd


def _hiding_differences(length: int) -> dict[int, set[int]]:
    """For a frame of ``length`` bytes: counter-nibble flip mask -> data-ID differences that would hide a
    1- or 2-bit error flipping those counter bits (the CRC is affine, so this is independent of content).

    A flip in the low nibble of the counter also changes the (unsent) data ID, so the error the CRC sees
    is the flipped bits plus a data-ID difference in the last CRC input byte: the data IDs must be chosen.
    """
    base = profile2_crc(bytes(length), 0)
    nbits = 8 * length
    out: dict[int, set[int]] = {}
    for bits in itertools.chain(((b,) for b in range(nbits)), itertools.combinations(range(nbits), 2)):
        err = bytearray(length)
        for b in bits:
            err[b // 8] ^= 1 << (b % 8)
        mask = err[1] & 0x0F
        if not mask:
            continue
        bad = out.setdefault(mask, set())
        for diff in range(256):
            if profile2_crc(err, diff) ^ base == err[0]:
                bad.add(diff)
    return out


@functools.cache
def counter_table(length: int) -> tuple[int, ...]:
    """16 data-ID offsets g[c] (g[0] = 0, all distinct) for frames of ``length`` bytes such that no 1- or
    2-bit error is hidden by the data-ID change it causes (found by a deterministic backtracking search)."""
    hiding = _hiding_differences(length)
    table = [0] * 16

    def fits(c: int, v: int) -> bool:
        if v in table[:c]:
            return False
        return all(c ^ m >= c or (v ^ table[c ^ m]) not in bad for m, bad in hiding.items())

    def place(c: int) -> bool:
        if c == 16:
            return True
        for k in range(256):
            v = (k * 101 + 29 * c) & 0xFF
            if fits(c, v):
                table[c] = v
                if place(c + 1):
                    return True
        return False

    if not place(1):
        raise RuntimeError(f"no data-ID table for {length}-byte frames")
    return tuple(table)


def assign_data_ids(lengths: list[int]) -> list[list[int]]:
    """Data-ID lists for E2E frames of the given lengths (in id order): ``D_i ^ g_len[c]``, with D_i chosen
    so that, for each counter, the data ID differs between every two frames (no masquerade passes)."""
    used: list[set[int]] = [set() for _ in range(16)]
    out = []
    for i, length in enumerate(lengths):
        g = counter_table(length)
        for k in range(256):
            d = (0x3C + 17 * (i + k)) & 0xFF
            ids = [d ^ g[c] for c in range(16)]
            if all(ids[c] not in used[c] for c in range(16)):
                break
        else:
            raise RuntimeError(f"no free data IDs for E2E frame {i}")
        for c in range(16):
            used[c].add(ids[c])
        out.append(ids)
    return out


def _num(x: float) -> str:
    return format(Decimal(repr(float(x))).normalize(), "f")


def _nodes(roles: tuple[str, ...], finger: int | None) -> list[str]:
    out: list[str] = []
    for role in roles:
        if role == "Fingers":
            out += [f"Finger{n}" for n in range(1, MAX_FINGERS + 1)]
        elif role == "Finger":
            out.append(f"Finger{finger}")
        else:
            out.append(role)
    return out


def _instances() -> list[tuple[int, str, Msg, int | None]]:
    items: list[tuple[int, str, Msg, int | None]] = [(frame_id(0, m.cmd), m.base, m, None) for m in SYSTEM]
    for n in range(1, MAX_FINGERS + 1):
        items += [(frame_id(n, m.cmd), f"{m.base}_F{n}", m, n) for m in FINGER]
    return sorted(items, key=lambda item: item[0])


def _render_signal(s: Sig, fid: int, receivers: str, out: list[str], comments: list[str], vals: list[str],
                   valtypes: list[str], attrs: list[str]) -> None:
    """One signal's SG_ line, and its comment, value table, float type and bitfield mark (classic and FD)."""
    maximum = s.maximum if s.maximum is not None else 2**s.length - 1
    sign = "-" if s.signed else "+"
    out.append(f' SG_ {s.name} : {s.start}|{s.length}@1{sign} ({_num(s.scale)},{_num(s.offset)}) '
               f'[{_num(s.minimum)}|{_num(maximum)}] "{s.unit}" {receivers}')
    if s.comment:
        comments.append(f'CM_ SG_ {fid} {s.name} "{s.comment}";')
    if s.choices:
        entries = " ".join(f'{k} "{v}"' for k, v in sorted(s.choices.items(), reverse=True))
        vals.append(f"VAL_ {fid} {s.name} {entries} ;")
    if s.is_float:
        valtypes.append(f"SIG_VALTYPE_ {fid} {s.name} : 1;")
    if s.bitfield:
        attrs.append(f'BA_ "CangripBitfield" SG_ {fid} {s.name} 1;')


def render() -> str:
    """The DBC text."""
    nodes = ["Plant", "Host", *[f"Finger{n}" for n in range(1, MAX_FINGERS + 1)]]
    out = ['VERSION "cangrip-1"', "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_",
           "\tSIG_VALTYPE_", "", "BS_:", "", "BU_: " + " ".join(nodes), ""]
    comments = ['CM_ "cangrip gripper bus: id = (node << 5) | cmd, node 0 = system, 1..8 = fingers; '
                'SI units; E2E frames: CRC byte 0, Counter byte 1 (AUTOSAR profile 2 style).";']
    attrs: list[str] = []
    vals: list[str] = []
    valtypes: list[str] = []
    instances = _instances()
    # data IDs in id order, frames made E2E later (``e2e_added``) after the others
    e2e_order = sorted((inst for inst in instances if inst[2].e2e), key=lambda inst: inst[2].e2e_added)
    e2e_ids = dict(zip((inst[0] for inst in e2e_order),
                       assign_data_ids([inst[2].length for inst in e2e_order]), strict=True))
    for fid, name, msg, finger in instances:
        sender = f"Finger{finger}" if msg.sender == "Finger" else msg.sender
        receivers = ",".join(_nodes(msg.receivers, finger))
        out.append(f"BO_ {fid} {name}: {msg.length} {sender}")
        for s in msg.signals:
            _render_signal(s, fid, receivers, out, comments, vals, valtypes, attrs)
        out.append("")
        if msg.comment:
            comments.append(f'CM_ BO_ {fid} "{msg.comment}";')
        attrs.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {msg.cycle_ms};')
        attrs.append(f'BA_ "GenMsgSendType" BO_ {fid} {0 if msg.cycle_ms else 1};')
        if msg.e2e:
            ids = ",".join(str(d) for d in e2e_ids[fid])
            attrs.append(f'BA_ "E2EDataIDs" BO_ {fid} "{ids}";')
    out += ["", *comments]
    out += ['BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;',
            'BA_DEF_ BO_ "GenMsgSendType" ENUM "Cyclic","Event";',
            'BA_DEF_ BO_ "E2EDataIDs" STRING ;',
            'BA_DEF_ SG_ "CangripBitfield" ENUM "No","Yes";',
            'BA_DEF_ "BusType" STRING ;',
            'BA_DEF_ "Baudrate" INT 10000 1000000;',
            'BA_DEF_ "ControlPeriodMs" INT 1 1000;',
            'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
            'BA_DEF_DEF_ "GenMsgSendType" "Cyclic";',
            'BA_DEF_DEF_ "E2EDataIDs" "";',
            'BA_DEF_DEF_ "CangripBitfield" "No";',
            'BA_DEF_DEF_ "BusType" "CAN";',
            f'BA_DEF_DEF_ "Baudrate" {BITRATE_BPS};',
            f'BA_DEF_DEF_ "ControlPeriodMs" {CONTROL_PERIOD_MS};',
            'BA_ "BusType" "CAN";',
            f'BA_ "Baudrate" {BITRATE_BPS};',
            f'BA_ "ControlPeriodMs" {CONTROL_PERIOD_MS};',
            *attrs, *vals, *valtypes, ""]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------- CAN FD profile
# The FD profile (dbc/gripper_fd.dbc) is generated from the classic tables above: each FD frame bundles the
# classic messages ("parts") that travel together each tick or host period, re-laid out byte-aligned one
# after the other behind one E2E header, with bit-rate switching. Host -> node command frames reserve a
# 32-bit ``Freshness`` and a 64-bit ``MAC`` (AUTOSAR SecOC style, filled by the authentication layer) at
# their end. Every signal carries the ``CangripPart`` attribute naming the classic message it belongs to, so
# the codec can split an FD frame into the classic messages the nodes handle (and pack them back).

FD_DBC_PATH = Path(__file__).with_name("gripper_fd.dbc")
FD_DATA_BITRATE_BPS = 5_000_000
#: the payload sizes a CAN FD frame can have (DLC 0..15)
FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FRESHNESS_BITS = 32
MAC_BITS = 64


@dataclass(frozen=True)
class FdMsg:
    """One FD frame: its name, command number (the id's priority), the classic parts it bundles and whether
    it reserves Freshness + MAC (host -> node commands)."""

    base: str
    cmd: int
    parts: tuple[str, ...]
    secured: bool = False
    comment: str = ""


FD_SYSTEM: tuple[FdMsg, ...] = (
    FdMsg("SYNC", 1, ("SYNC",)),
    FdMsg("FaultInject", 2, ("FaultInject",), secured=True),
    FdMsg("ObjectPose", 3, ("ObjectPose",)),
    FdMsg("PlantEvent", 4, ("PlantEvent",)),
    FdMsg("HostTick", 5, ("HostTick",), secured=True),
)
FD_FINGER: tuple[FdMsg, ...] = (
    FdMsg("FaultDetail", 0, ("FaultDetail",)),
    FdMsg("NodeCommand", 1, ("NodeCommand",), secured=True),
    FdMsg("ActuatorTorque", 2, ("ActuatorTorque",)),
    FdMsg("Sensors", 3, ("TipForce", "Encoders"),
          comment="each control tick, plant -> finger: TipForce and Encoders in one frame (the order the "
                  "classic plant sends them: the MCU steps on Encoders with this tick's force)"),
    FdMsg("Command", 5, ("TipTarget", "ForceSetpoint"), secured=True,
          comment="each host period, host -> finger: TipTarget and ForceSetpoint in one frame; "
                  "Status.TargetSeq echoes its Counter"),
    FdMsg("Report", 7, ("Status", "JointAngles", "JointMeasured", "Elbows", "TipReport"),
          comment="each host period, finger -> host: Status, JointAngles, JointMeasured, Elbows, TipReport"),
    FdMsg("ConfigWrite", 12, ("ConfigWrite",), secured=True),
    FdMsg("ConfigAck", 13, ("ConfigAck",)),
    FdMsg("Heartbeat", 14, ("Heartbeat",)),
    FdMsg("Obstacle", 16, ("Obstacle",), secured=True),
)


def fd_size(n_bytes: int) -> int:
    """The smallest CAN FD payload size holding ``n_bytes``."""
    for size in FD_SIZES:
        if size >= n_bytes:
            return size
    raise ValueError(f"fd_size: {n_bytes} bytes do not fit a CAN FD frame (64 at most)")


def _classic(base: str) -> Msg:
    for m in (*SYSTEM, *FINGER):
        if m.base == base:
            return m
    raise KeyError(f"FD profile: no classic message {base!r}")


def fd_layout(fm: FdMsg) -> tuple[Msg, list[tuple[str, Sig]]]:
    """The FD frame of ``fm`` as a :class:`Msg` (length, roles, cycle of its first part) and the part of
    each of its signals (``""`` for the frame's own: CRC, Counter, Freshness, MAC)."""
    parts = [_classic(b) for b in fm.parts]
    e2e = any(p.e2e for p in parts)
    sigs: list[tuple[str, Sig]] = [("", s) for s in E2E_HEADER] if e2e else []
    pos_bits = 16 if e2e else 0
    for p in parts:
        own = [s for s in p.signals if not (p.e2e and s.name in ("CRC", "Counter"))]
        base_bit = 16 if p.e2e else 0
        for s in own:
            sigs.append((p.base, Sig(s.name, s.start - base_bit + pos_bits, s.length, s.signed, s.scale,
                                     s.offset, s.minimum, s.maximum, s.unit, s.choices, s.is_float,
                                     s.bitfield, s.comment)))
        width = max(s.start + s.length for s in own) - base_bit
        pos_bits += 8 * ((width + 7) // 8)
    if fm.secured:
        sigs.append(("", Sig("Freshness", pos_bits, FRESHNESS_BITS, maximum=2**FRESHNESS_BITS - 1,
                             comment="SecOC freshness value (reserved: 0 until the authentication layer)")))
        pos_bits += FRESHNESS_BITS
        sigs.append(("", Sig("MAC", pos_bits, MAC_BITS, maximum=2**MAC_BITS - 1,
                             comment="SecOC truncated AES-CMAC, 64 bit (reserved: 0 until the "
                                     "authentication layer)")))
        pos_bits += MAC_BITS
    first = parts[0]
    msg = Msg(fm.base, fm.cmd, fd_size((pos_bits + 7) // 8), first.sender, first.receivers, first.cycle_ms,
              tuple(s for _, s in sigs), per_finger=first.per_finger, e2e=e2e,
              comment=fm.comment or first.comment)
    return msg, sigs


def _fd_instances() -> list[tuple[int, str, Msg, int | None, list[tuple[str, Sig]]]]:
    items: list[tuple[int, str, Msg, int | None, list[tuple[str, Sig]]]] = []
    for fm in FD_SYSTEM:
        msg, sigs = fd_layout(fm)
        items.append((frame_id(0, fm.cmd), fm.base, msg, None, sigs))
    for n in range(1, MAX_FINGERS + 1):
        for fm in FD_FINGER:
            msg, sigs = fd_layout(fm)
            items.append((frame_id(n, fm.cmd), f"{fm.base}_F{n}", msg, n, sigs))
    return sorted(items, key=lambda item: item[0])


def assign_fd_data_ids(count: int) -> list[list[int]]:
    """Data-ID lists for ``count`` FD E2E frames: distinct per counter between all frames (masquerade), with
    the 8-byte counter table (the 1- and 2-bit search is for classic lengths; on FD the frame's CRC-17/21
    covers wire errors, the E2E CRC the software path)."""
    return assign_data_ids([8] * count)


def render_fd() -> str:
    """The FD profile's DBC text."""
    nodes = ["Plant", "Host", *[f"Finger{n}" for n in range(1, MAX_FINGERS + 1)]]
    out = ['VERSION "cangrip-fd-1"', "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_",
           "\tSIG_VALTYPE_", "", "BS_:", "", "BU_: " + " ".join(nodes), ""]
    comments = ['CM_ "cangrip gripper bus, CAN FD profile (generated from gripper.dbc\'s tables): frames bundle '
                'the classic messages named by each signal\'s CangripPart; bit-rate switching.";']
    attrs: list[str] = []
    vals: list[str] = []
    valtypes: list[str] = []
    instances = _fd_instances()
    e2e_fids = [inst[0] for inst in instances if inst[2].e2e]
    e2e_ids = dict(zip(e2e_fids, assign_fd_data_ids(len(e2e_fids)), strict=True))
    for fid, name, msg, finger, sigs in instances:
        sender = f"Finger{finger}" if msg.sender == "Finger" else msg.sender
        receivers = ",".join(_nodes(msg.receivers, finger))
        out.append(f"BO_ {fid} {name}: {msg.length} {sender}")
        for part, s in sigs:
            _render_signal(s, fid, receivers, out, comments, vals, valtypes, attrs)
            if part:
                attrs.append(f'BA_ "CangripPart" SG_ {fid} {s.name} "{part}";')
        out.append("")
        if msg.comment:
            comments.append(f'CM_ BO_ {fid} "{msg.comment}";')
        attrs.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {msg.cycle_ms};')
        attrs.append(f'BA_ "GenMsgSendType" BO_ {fid} {0 if msg.cycle_ms else 1};')
        attrs.append(f'BA_ "VFrameFormat" BO_ {fid} 14;')
        attrs.append(f'BA_ "CANFD_BRS" BO_ {fid} 1;')
        if msg.e2e:
            ids = ",".join(str(d) for d in e2e_ids[fid])
            attrs.append(f'BA_ "E2EDataIDs" BO_ {fid} "{ids}";')
    out += ["", *comments]
    out += ['BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;',
            'BA_DEF_ BO_ "GenMsgSendType" ENUM "Cyclic","Event";',
            'BA_DEF_ BO_ "E2EDataIDs" STRING ;',
            'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved",'
            '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
            '"reserved","StandardCAN_FD","ExtendedCAN_FD";',
            'BA_DEF_ BO_ "CANFD_BRS" ENUM "0","1";',
            'BA_DEF_ SG_ "CangripBitfield" ENUM "No","Yes";',
            'BA_DEF_ SG_ "CangripPart" STRING ;',
            'BA_DEF_ "BusType" STRING ;',
            'BA_DEF_ "Baudrate" INT 10000 1000000;',
            'BA_DEF_ "BaudrateCANFD" INT 10000 8000000;',
            'BA_DEF_ "ControlPeriodMs" INT 1 1000;',
            'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
            'BA_DEF_DEF_ "GenMsgSendType" "Cyclic";',
            'BA_DEF_DEF_ "E2EDataIDs" "";',
            'BA_DEF_DEF_ "VFrameFormat" "StandardCAN_FD";',
            'BA_DEF_DEF_ "CANFD_BRS" "1";',
            'BA_DEF_DEF_ "CangripBitfield" "No";',
            'BA_DEF_DEF_ "CangripPart" "";',
            'BA_DEF_DEF_ "BusType" "CAN FD";',
            f'BA_DEF_DEF_ "Baudrate" {BITRATE_BPS};',
            f'BA_DEF_DEF_ "BaudrateCANFD" {FD_DATA_BITRATE_BPS};',
            f'BA_DEF_DEF_ "ControlPeriodMs" {CONTROL_PERIOD_MS};',
            'BA_ "BusType" "CAN FD";',
            f'BA_ "Baudrate" {BITRATE_BPS};',
            f'BA_ "BaudrateCANFD" {FD_DATA_BITRATE_BPS};',
            f'BA_ "ControlPeriodMs" {CONTROL_PERIOD_MS};',
            *attrs, *vals, *valtypes, ""]
    return "\n".join(out)


#: the Python enums generated from the value tables: (class, base, table, docstring)
ENUMS: tuple[tuple[str, str, dict[int, str], str], ...] = (
    ("NodeState", "IntEnum", NODE_STATE, "Finger MCU state (Status.State, Heartbeat.State)."),
    ("IkStatus", "IntEnum", IK_STATUS, "Result of the finger's inverse kinematics (Status.IkStatus)."),
    ("NodeCommand", "IntEnum", NODE_COMMAND, "NMT-like command to a finger (NodeCommand.Command)."),
    ("FaultKind", "IntEnum", {0: "none", **FAULT_KIND},
     "Fault injected into the plant (FaultInject.Kind, PlantEvent.Kind; 0 = none in PlantEvent)."),
    ("PlantEventKind", "IntEnum", PLANT_EVENT, "Plant event (PlantEvent.Event)."),
    ("ParamId", "IntEnum", PARAM_ID,
     "Finger parameter addressed by ConfigWrite / ConfigAck (Index = joint 1..3 or 0; gravity: 1 = g_x, 2 = g_y)."),
    ("ConfigResult", "IntEnum", CONFIG_RESULT, "Answer of a finger to a ConfigWrite (ConfigAck.Result)."),
    ("Fault", "IntFlag", FAULTS,
     "Latched fault bits (Status.Faults, Heartbeat.Faults); only clear_faults / reset clears them."),
    ("Limit", "IntFlag", LIMITS, "Currently-limiting statuses (Status.Limits), recomputed, never latched."),
    ("FaultReason", "IntEnum", FAULT_REASON, "The check that latched a fault (FaultDetail.Reason)."),
    ("JointMask", "IntFlag", JOINT_MASK,
     "Joint bit masks (Status.MovedPattern, Status.BlockedMask): bit j-1 = joint j."),
)
ENUMS_PATH = Path(__file__).with_name("enums.py")


def render_enums() -> str:
    """The Python source of ``dbc/enums.py``: one class per value table, members as the DBC names them."""
    out = ['"""The enums of gripper.dbc\'s value tables, written by ``python -m cangrip.dbc.generate``: do not edit.',
           "",
           "Each member is the DBC's name in upper case with its raw value; ``tests/test_dbc.py`` checks them against",
           "the committed DBC as cantools reads it.", '"""', "", "from enum import IntEnum, IntFlag", "",
           "__all__ = [", *(f'    "{name}",' for name in sorted([*(e[0] for e in ENUMS), *EXTRA_ENUM_NAMES],
                                                            key=lambda n: (not n.isupper(), n))), "]"]
    for name, base, table, doc in ENUMS:
        out += ["", "", f"class {name}({base}):", f'    """{doc}"""', ""]
        width = 4 if base == "IntFlag" else 0
        for raw, member in sorted(table.items()):
            value = f"0x{raw:0{width}X}" if base == "IntFlag" else str(raw)
            out.append(f"    {member.upper()} = {value}")
    out += _fault_reason_tables()
    return "\n".join(out) + "\n"


#: names render_enums writes besides the enum classes
EXTRA_ENUM_NAMES = ("FAULT_REASON_FAULT", "FAULT_REASON_UNIT")


def _fault_reason_tables() -> list[str]:
    """enums.py's tables of FAULT_REASONS: the Fault bit each reason latches, the unit of its Value / Limit."""
    out = ["", "", "#: the Fault bit each FaultDetail.Reason latches", "FAULT_REASON_FAULT = {"]
    out += [f"    FaultReason.{name.upper()}: Fault.{fault}," for name, fault, _ in FAULT_REASONS.values()]
    out += ["}", "#: the unit of FaultDetail.Value and .Limit for each Reason (\"\" = none: both are NoValue)",
            "FAULT_REASON_UNIT = {"]
    out += [f'    FaultReason.{name.upper()}: "{unit}",' for name, _, unit in FAULT_REASONS.values()]
    return [*out, "}"]


def main() -> int:
    """Write the DBC, its Python enums and the FD profile's DBC next to this file (or the classic DBC to the
    path given as the only argument)."""
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else DBC_PATH
    path.write_text(render(), encoding="ascii")
    print(f"wrote {path}")
    if len(sys.argv) <= 1:
        ENUMS_PATH.write_text(render_enums(), encoding="ascii")
        print(f"wrote {ENUMS_PATH}")
        FD_DBC_PATH.write_text(render_fd(), encoding="ascii")
        print(f"wrote {FD_DBC_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
