"""firmware_py.wire and the pure McuProgram: ConfigWrite mapping, the node's IK bookkeeping, apply-at-SYNC.

Truths: the written value and the field the DBC's ParamId names (spelled out here), the kinematics
owner's ``IKWalker`` (the paper's bookkeeping: θ advances only on success, which is the node's STAY
policy), forward kinematics, and the frame order of docs/runtime.md.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cangrip import dbc
from cangrip.dbc import Accepted, ConfigResult, IkStatus, NodeCommand, ParamId
from cangrip.firmware_py.kinematics import IKWalker, fk
from cangrip.firmware_py.node import McuProgram, NodeConfig
from cangrip.firmware_py.statemachine import check_config
from cangrip.firmware_py.wire import (
    IK_MIN_CONDITIONING,
    BlockedPolicy,
    IkBook,
    Settings,
    apply_param,
    default_settings,
    encoder_inputs,
    mask_of,
    param_value,
    status_values,
)

DT = 0.004
S0 = default_settings(DT, 0.02, 0.1)
PROTO = dbc.load_protocol()


def write(s: Settings, pid: ParamId, value: float, index: int = 0) -> tuple[ConfigResult, Settings]:
    out = apply_param(s, pid, index, value, dt_s=DT, torque_max_nm=0.5)
    return out.result, out.settings


@pytest.mark.parametrize(
    ("pid", "index", "value", "field"),
    [
        (ParamId.LINK_LENGTH, 0, 0.05, lambda s: (s.mcu.link_m, s.mcu.model.link_m)),
        (ParamId.JOINT_STOP_LO, 2, -1.0, lambda s: s.mcu.q_min_rad),
        (ParamId.JOINT_STOP_HI, 0, 2.0, lambda s: s.mcu.q_max_rad),
        (ParamId.OMEGA, 3, 20.0, lambda s: s.mcu.gains.motion.omega2),
        (ParamId.XI_PHASE1, 1, 5.0, lambda s: s.mcu.gains.motion.xi),
        (ParamId.P_SWITCH, 0, 30.0, lambda s: s.mcu.gains.motion.p),
        (ParamId.ALPHA, 0, 0.9, lambda s: s.mcu.gains.motion.alpha),
        (ParamId.FORCE_GAIN_K1, 0, 0.5, lambda s: s.mcu.gains.force.kf1),
        (ParamId.TORQUE_LIMIT, 2, 0.25, lambda s: s.mcu.gains.torque_limit_nm),
        (ParamId.COMMAND_TIMEOUT, 0, 0.3, lambda s: s.mcu.watchdog_timeout_s),
        (ParamId.BLOCKED_POLICY, 0, 1.0, lambda s: s.blocked_policy),
        (ParamId.HEARTBEAT_PERIOD, 0, 0.2, lambda s: s.heartbeat_period_s),
        (ParamId.IK_TOLERANCE, 0, 1e-6, lambda s: s.ik_tol),
    ],
)
def test_each_param_lands_in_its_field_and_reads_back(pid: ParamId, index: int, value: float, field: object) -> None:
    expected = {
        ParamId.LINK_LENGTH: (0.05, 0.05),
        ParamId.JOINT_STOP_LO: (-math.pi / 2, -1.0, -2.6),
        ParamId.JOINT_STOP_HI: (2.0, 2.0, 2.0),
        ParamId.OMEGA: (900.0, 900.0, 400.0),  # stored as omega^2
        ParamId.XI_PHASE1: (5.0, 9.0, 9.0),
        ParamId.P_SWITCH: (30.0, 30.0, 30.0),
        ParamId.ALPHA: 0.9,
        ParamId.FORCE_GAIN_K1: 0.5,
        ParamId.TORQUE_LIMIT: (0.5, 0.25, 0.5),
        ParamId.COMMAND_TIMEOUT: 0.3,
        ParamId.BLOCKED_POLICY: BlockedPolicy.STAY,
        ParamId.HEARTBEAT_PERIOD: 0.2,
        ParamId.IK_TOLERANCE: 1e-6,
    }[pid]
    res, s = write(S0, pid, value, index)
    assert res == ConfigResult.OK
    got = field(s)  # type: ignore[operator]
    assert got == pytest.approx(expected)
    assert param_value(s, pid, index) == pytest.approx(value)
    # everything else is untouched
    assert sum(a != b for a, b in zip(vars(S0.mcu).values(), vars(s.mcu).values(), strict=True)) <= 2


@pytest.mark.parametrize(
    ("pid", "index", "value"),
    [
        (ParamId.LINK_LENGTH, 0, 0.0),
        (ParamId.LINK_LENGTH, 0, 0.6),
        (ParamId.LINK_LENGTH, 1, 0.04),  # not per joint
        (ParamId.JOINT_STOP_LO, 1, 2.0),  # lo above joint 1's hi (pi/2)
        (ParamId.JOINT_STOP_HI, 3, 7.0),  # beyond 2 pi
        (ParamId.OMEGA, 0, -30.0),
        (ParamId.TORQUE_LIMIT, 0, 0.51),  # above the actuator frame's range
        (ParamId.TORQUE_LIMIT, 0, 0.0),
        (ParamId.COMMAND_TIMEOUT, 0, 0.001),  # below one tick
        (ParamId.BLOCKED_POLICY, 0, 0.5),
        (ParamId.HEARTBEAT_PERIOD, 0, 11.0),
        (ParamId.IK_TOLERANCE, 0, -1e-9),
        (ParamId.P_SWITCH, 2, 0.0),  # "no sliding mode" is for every joint
        (ParamId.OMEGA, 4, 30.0),  # no joint 4
    ],
)
def test_out_of_range_writes_name_the_parameter_and_change_nothing(pid: ParamId, index: int, value: float) -> None:
    out = apply_param(S0, pid, index, value, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.OUT_OF_RANGE and out.settings is S0
    assert pid.name.lower() in out.reason and "\n" not in out.reason


def test_unknown_param_id() -> None:
    out = apply_param(S0, 99, 0, 1.0, dt_s=DT, torque_max_nm=0.5)
    assert out.result == ConfigResult.UNKNOWN and math.isnan(param_value(S0, 99, 0))


def test_xi_phase2_float32_of_the_invariant_value_is_kept_and_another_is_refused_by_the_core() -> None:
    m = S0.mcu.gains.motion
    p, om2 = m.p[0], m.omega2[0]  # type: ignore[index]
    invariant = (m.alpha * p * p + om2) / (2 * p)  # alpha p^2 - 2 xi2 p + omega^2 = 0
    as_f32 = float(np.float32(invariant + 3e-6))  # what a float32 on the wire can carry, near it
    res, s = write(S0, ParamId.XI_PHASE2, as_f32)
    assert res == ConfigResult.OK and check_config(s.mcu, DT) == ""
    assert param_value(s, ParamId.XI_PHASE2, 1) == pytest.approx(invariant, rel=1e-12)
    res, s = write(S0, ParamId.XI_PHASE2, invariant * 1.2)
    assert res == ConfigResult.OK  # in range: the core's gain check has the last word
    assert "invariant" in check_config(s.mcu, DT)


# ---- IK bookkeeping ---------------------------------------------------------------------------


def test_stay_policy_is_the_papers_bookkeeping_and_nearest_moves_to_the_reported_point() -> None:
    rng = np.random.default_rng(7)
    link = S0.mcu.link_m
    stay = Settings(mcu=S0.mcu, blocked_policy=BlockedPolicy.STAY)
    book_stay, book_near = IkBook(stay), IkBook(S0)
    q0 = (0.3, 0.6, 0.5)
    book_stay.arm(q0)
    book_near.arm(q0)
    limits = [(S0.mcu.q_min_rad[j], S0.mcu.q_max_rad[j]) for j in range(3)]
    walker = IKWalker(link, q0, limits=limits, min_conditioning=IK_MIN_CONDITIONING)  # the node's IK
    statuses = set()
    for i in range(300):
        r = 3.3 * link * math.sqrt(rng.uniform())
        a = rng.uniform(-math.pi, math.pi)
        target = (r * math.sin(a), r * math.cos(a))
        blocked = tuple(bool(b) for b in rng.uniform(size=3) < 0.2)
        step = walker.step(target, blocked)
        rep = book_stay.new_target(target[0], target[1], None, i, blocked)
        assert rep is not None
        statuses.add(rep.status)
        assert rep.status.name.lower() == step.result.status
        assert rep.theta == pytest.approx(walker.q, abs=1e-12)  # θ_k: the solution, or θ_{k-1} kept
        tip = fk(rep.theta, link)[2]
        assert rep.tip == pytest.approx(tip, abs=1e-12)
        assert rep.distance == pytest.approx(math.hypot(tip[0] - target[0], tip[1] - target[1]), abs=1e-12)
        assert rep.moved_mask == (int(step.result.pattern[::-1], 2) if step.advanced else 0)
        # NEAREST: θ_k is the solver's (nearest) configuration and θ_{k-1} advances to it
        prev = book_near.theta_prev
        near = book_near.new_target(target[0], target[1], None, i, blocked)
        assert near is not None and prev is not None
        assert book_near.theta_prev == near.theta
        for j in range(3):
            if blocked[j]:
                assert near.theta[j] == prev[j]  # a blocked joint never moves
    assert {IkStatus.OK, IkStatus.UNREACHABLE_WORKSPACE, IkStatus.IMPOSSIBLE_BLOCKING} <= statuses


def test_resolve_puts_blocked_joints_at_their_measured_angle() -> None:
    link = S0.mcu.link_m
    book = IkBook(S0)
    book.arm((0.3, 0.6, 0.5))
    rep = book.new_target(0.07, 0.05, None, 3, (False, False, False))
    assert rep is not None and rep.status == IkStatus.OK
    measured = (rep.theta[0], 0.41, rep.theta[2])
    again = book.resolve((False, True, False), measured)
    assert again is not None and again.seq == 3
    assert again.theta[1] == 0.41
    if again.status == IkStatus.OK:
        assert fk(again.theta, link)[2] == pytest.approx((0.07, 0.05), abs=1e-9)
    assert IkBook(S0).resolve((True, False, False), measured) is None  # nothing to re-solve when not armed


def test_frame_value_helpers() -> None:
    q, tr = encoder_inputs({"Q1": None, "Q2": 0.5, "Q3": -0.25, "Transducer1": 0, "Transducer2": 1,
                            "Transducer3": 0})
    assert math.isnan(q[0]) and q[1:] == [0.5, -0.25] and tr == (False, True, False)
    assert mask_of((True, False, True)) == 0b101
    from cangrip.dbc.enums import NodeState

    v = status_values(NodeState.PREOP, None, 0, 0, (False, False, False))
    assert v["IkStatus"] == IkStatus.NO_TARGET and v["State"] == dbc.NodeState.PREOP


# ---- the pure program: when commands apply ----------------------------------------------------


def frame(base: str, values: dict[str, float | None], enc: dict[str, dbc.Encoder]) -> Accepted:
    e = enc.setdefault(base, PROTO.encoder(base, None if base == "SYNC" else 1))
    res = PROTO.decode(e.encode(values))
    assert isinstance(res, Accepted)
    return res


def test_commands_apply_at_the_next_sync_and_a_lost_sync_advances_one_tick() -> None:
    prog = McuProgram(PROTO, 1)
    enc: dict[str, dbc.Encoder] = {}
    assert prog.boot() == [("Heartbeat", {"State": 0, "Faults": 0})]
    q: dict[str, float | None] = {"Q1": 0.3, "Q2": 0.6, "Q3": 0.5, "Transducer1": 0, "Transducer2": 0, "Transducer3": 0}

    def tick(k: int, *cmds: Accepted, sync: bool = True) -> list[tuple[str, dict[str, float | None]]]:
        out = prog.on_accepted(frame("SYNC", {"Tick": k}, enc)) if sync else []
        for c in cmds:
            out += prog.on_accepted(c)
        return out + prog.on_accepted(frame("Encoders", q, enc))

    for k in range(5):
        tick(k)
    start = frame("NodeCommand", {"Command": int(NodeCommand.START)}, enc)
    out = tick(5, start)  # arrives after SYNC(5): applied at SYNC(6)
    assert dict(out)["Status"]["State"] == dbc.NodeState.PREOP
    out = tick(6)
    assert out[-1][0] == "ActuatorTorque" and prog.state.name == "OPERATIONAL"
    target = frame("TipTarget", {"X": 0.07, "Y": 0.08, "Phi": None}, enc)
    for k in (7, 8, 9):
        tick(k)
    out = tick(10, target)  # the status of tick 10 still has no target: it applies at SYNC(11)
    assert [b for b, _ in out] == ["Status", "JointAngles", "JointMeasured", "Elbows", "TipReport", "ActuatorTorque"]
    assert dict(out)["Status"]["IkStatus"] == IkStatus.NO_TARGET
    for k in (11, 12, 13, 14):
        tick(k)
    out = tick(15, sync=False)  # SYNC(15) lost: the Encoders frame runs tick 15 all the same
    assert prog.summary.sync_missing == 1 and prog.tick == 15
    assert dict(out)["Status"]["IkStatus"] == IkStatus.OK
    tick(15)  # the late SYNC(15) is stale
    assert prog.summary.sync_stale == 1


def test_enter_preop_leaves_operational_and_is_refused_while_latched() -> None:
    prog = McuProgram(PROTO, 1)
    enc: dict[str, dbc.Encoder] = {}
    prog.boot()
    q: dict[str, float | None] = {"Q1": 0.3, "Q2": 0.6, "Q3": 0.5, "Transducer1": 0, "Transducer2": 0,
                                  "Transducer3": 0}
    k = 0

    def tick(*cmds: Accepted) -> None:
        nonlocal k
        for c in cmds:
            prog.on_accepted(c)
        prog.on_accepted(frame("SYNC", {"Tick": k}, enc))
        prog.on_accepted(frame("Encoders", q, enc))
        k += 1

    def cmd(c: NodeCommand) -> Accepted:
        return frame("NodeCommand", {"Command": int(c)}, enc)

    tick()
    tick(cmd(NodeCommand.START))
    assert prog.state.name == "OPERATIONAL" and prog.ik.armed
    tick(cmd(NodeCommand.ENTER_PREOP))
    assert prog.state.name == "PREOP" and not prog.ik.armed
    tick(cmd(NodeCommand.START))
    for _ in range(60):  # no command for 0.24 s > 0.2 s: COMMAND_TIMEOUT
        tick()
    assert prog.state.name == "TIMEOUT" and not prog.ik.armed
    n = prog.summary.refusals
    tick(cmd(NodeCommand.ENTER_PREOP))
    assert prog.state.name == "TIMEOUT" and prog.summary.refusals == n + 1
    assert "enter_preop" in prog.summary.refusal_reasons[-1]


def test_periods_follow_the_control_rate_and_the_dbc_cycle_times() -> None:
    host_s = PROTO.info("Status", 1).cycle_time_s
    hb_s = PROTO.info("Heartbeat", 1).cycle_time_s
    assert (host_s, hb_s) == (0.02, 0.1)  # the DBC's GenMsgCycleTime
    for dt, host_every, hb_every in ((0.004, 5, 25), (0.002, 10, 50)):
        prog = McuProgram(PROTO, 1, NodeConfig(control_period_s=dt))
        assert (prog.host_every, prog.heartbeat_every) == (host_every, hb_every)
        assert prog.settings.mcu.estimator.dt_s == dt and prog.settings.mcu.host_period_s == pytest.approx(0.02)
    with pytest.raises(ValueError, match="control_period_s"):
        McuProgram(PROTO, 1, NodeConfig(control_period_s=0.0))
