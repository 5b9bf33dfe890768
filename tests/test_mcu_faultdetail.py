"""Which check latched which fault (FaultCause, sent as FaultDetail_Fn): the reason, joint, value and threshold.

Truths: the readings fed in (a jump of a known size on a known joint), the watchdog's documented timeout
(0.2 s) and the time of the last command, and for the encoder gate a filterpy KalmanFilter set up from the
estimator's documented model (constant velocity, R = noise² + lsb²/12, Q_discrete_white_noise): the gate is
``gate_sigma`` standard deviations of the innovation, whose variance does not depend on the readings.
"""

from __future__ import annotations

import math

import cantools
import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from cangrip import dbc
from cangrip.dbc.enums import FAULT_REASON_FAULT, FAULT_REASON_UNIT, Fault, FaultReason
from cangrip.firmware_py.estimator import EstimatorConfig, KalmanBackend
from cangrip.firmware_py.node import fault_detail_values
from cangrip.firmware_py.statemachine import (
    CommandKind,
    FaultCause,
    FaultLatched,
    FingerCore,
    McuStateMachine,
)

DT = 0.004
DB = cantools.database.load_file(str(dbc.DEFAULT_DBC))


def latched(events: tuple[object, ...]) -> list[FaultLatched]:
    return [e for e in events if isinstance(e, FaultLatched)]


def started(backend: KalmanBackend = KalmanBackend.SCALAR) -> FingerCore:
    core = FingerCore(DT, backend)
    core.boot(0.0)
    core.tick(0.0, [0.1, 0.2, 0.3], [False] * 3)
    core.on_command(CommandKind.CONFIGURE, None, 0.0)
    core.on_command(CommandKind.START, None, 0.0)
    return core


@pytest.mark.parametrize("backend", [KalmanBackend.SCALAR, KalmanBackend.FILTERPY])
def test_an_encoder_jump_names_its_joint_its_size_and_the_gate(backend: KalmanBackend) -> None:
    core = started(backend)
    q = [0.1, 0.2, 0.3]
    n_still = 50
    for k in range(1, n_still + 1):  # still readings, accepted (the hold keeps the joint there)
        core.on_command(CommandKind.KEEPALIVE, None, k * DT)
        out = core.tick(k * DT, q, [False] * 3)
        assert not out.faults
    jump = 0.41
    cfg = EstimatorConfig()
    causes: list[FaultCause] = []
    for i in range(cfg.max_rejects):  # joint 2 reads 0.41 rad off either way (no line to re-acquire on)
        t = (n_still + 1 + i) * DT
        out = core.tick(t, [q[0], q[1] + (-1) ** i * jump, q[2]], [False] * 3)
        for ev in latched(out.events):
            causes += ev.causes
    assert out.faults & Fault.SENSOR_FAULT
    assert [c.reason for c in causes] == [FaultReason.ENCODER_JUMP] and causes[0].joint == 2
    assert causes[0].value == pytest.approx(jump, abs=0.01)  # the prediction stayed near the still joint
    # the gate: 5 sigma of the innovation after n_still + 1 updates and max_rejects predictions
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, DT], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[cfg.noise_rad**2 + cfg.lsb_rad**2 / 12.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=DT, var=cfg.accel_psd / DT)
    kf.x = np.array([[q[1]], [0.0]])
    kf.P = np.array([[kf.R[0, 0], 0.0], [0.0, cfg.init_vel_var]])
    for _ in range(n_still):
        kf.predict()
        kf.update(np.array([[q[1]]]))
    for _ in range(cfg.max_rejects):
        kf.predict()
    gate = cfg.gate_sigma * math.sqrt(kf.P[0, 0] + kf.R[0, 0])
    assert causes[0].limit == pytest.approx(gate, rel=1e-6)
    assert causes[0].value > causes[0].limit


def test_a_nan_reading_is_named_with_its_joint_and_no_value() -> None:
    core = started()
    out = core.tick(DT, [0.1, 0.2, math.nan], [False] * 3)
    (ev,) = latched(out.events)
    assert ev.faults == Fault.SENSOR_FAULT
    assert ev.causes == (FaultCause(FaultReason.ENCODER_NAN, 3),)


def test_the_watchdog_says_how_long_it_heard_nothing_against_its_timeout() -> None:
    sm = McuStateMachine(DT)
    sm.boot(0.0)
    sm.on_command(CommandKind.CONFIGURE, None, 0.0)
    sm.on_command(CommandKind.START, None, 0.0, q_now=np.zeros(3))
    sm.on_command(CommandKind.KEEPALIVE, None, 1.0)  # the last command
    assert not sm.tick(1.2, np.zeros(3)).actions  # 0.2 s: not yet (the deadline is 0.2 s + 1 ns)
    tr = sm.tick(1.2 + DT, np.zeros(3))
    (ev,) = latched(tr.actions)
    (cause,) = ev.causes
    assert cause.reason == FaultReason.WATCHDOG and cause.joint == 0
    assert cause.value == pytest.approx(0.2 + DT) and cause.limit == pytest.approx(0.2)


def test_a_transducer_blocked_joint_is_named_by_its_transducer() -> None:
    core = started()
    q = [0.1, 0.2, 0.3]
    core.on_command(CommandKind.TARGET, [0.2, 0.3, 0.4], DT)
    found: list[FaultCause] = []
    for k in range(1, 20):
        out = core.tick(k * DT, q, [False, False, k >= 5])
        for ev in latched(out.events):
            found += ev.causes
    assert found[0] == FaultCause(FaultReason.BLOCKED_TRANSDUCER, 3)


def test_every_reason_latches_one_fault_bit_and_encodes_as_cantools_reads_it() -> None:
    """The generated tables agree with the DBC file as cantools reads it; each cause encodes to the frame."""
    msg = DB.get_message_by_name("FaultDetail_F2")
    reasons = {str(v): k for k, v in msg.get_signal_by_name("Reason").choices.items()}
    assert reasons == {r.name.lower(): int(r) for r in FaultReason}
    bits = {k: str(v) for k, v in msg.get_signal_by_name("Fault").choices.items()}
    enc = dbc.load_protocol().encoder("FaultDetail", 2)
    for r in FaultReason:
        fault = FAULT_REASON_FAULT[r]
        assert bin(int(fault)).count("1") == 1 and bits[int(fault).bit_length() - 1] == fault.name
        unit = FAULT_REASON_UNIT[r]
        value, limit = (0.25, 0.2) if unit else (None, None)
        m = enc.encode(fault_detail_values(FaultCause(r, 2, value, limit), 70000))
        got = msg.decode(bytes(m.data), decode_choices=False)
        assert got["Reason"] == int(r) and got["Fault"] == int(fault).bit_length() - 1 and got["Joint"] == 2
        assert got["TickLow"] == 70000 % 65536
        if unit:
            assert got["Value"] == pytest.approx(0.25) and got["Limit"] == pytest.approx(0.2)
        else:
            raw = msg.decode(bytes(m.data), decode_choices=False, scaling=False)
            assert raw["Value"] == raw["Limit"] == 0xFFFF  # the raw NoValue names
