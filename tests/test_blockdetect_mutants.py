"""Block detection pinned tick by tick, as mutation testing (tools/mutate.py) asked: every threshold from both
sides, every comparison at its boundary, the sign of a seizure's error, the probe's shape, and clear.

Two kinds of configuration: the defaults (the spec values in BlockConfig's docstring: 0.02 rad, 0.005 N·m,
0.15 rad/s, 25 ticks, 0.3 rad/s, 10 ticks, 75 ticks, 0.005 rad, 0.003 N·m, 5 ticks, 0.01 rad, 15 ticks, 0.3;
the times as ticks of the default 4 ms), tested a few percent on each side of each value and with literal tick
counts; and ``BIN``, whose values are binary fractions, so that a boundary case is an exact float equality.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest

from cangrip.firmware_py.blockdetect import BlockConfig, BlockDetector, BlockReport
from cangrip.firmware_py.control import DEFAULT_DT_S

#: the detector's tick (its default: the DBC's control period, 4 ms); BlockConfig's times are in s
DT = DEFAULT_DT_S
BIN = BlockConfig(err_rad=1 / 64, torque_nm=1 / 128, still_rad_s=1 / 8, detect_s=8 * DT, moving_rad_s=1 / 4,
                  moving_s=4 * DT, disagree_s=20 * DT, grow_rad=1 / 64, grow_nm=1 / 256, grow_avg_s=2 * DT,
                  probe_rad=1 / 64, probe_s=4 * DT, probe_moved_frac=1 / 4)
Z3 = [0.0, 0.0, 0.0]
FREE = [False, False, False]


def run(det: BlockDetector, n: int, err: Callable[[int], float], tau: Callable[[int], float],
        vel: float | Callable[[int], float] = 0.0, tr: bool = False, q: Callable[[int], float] | None = None,
        load: Callable[[int], float] | None = None) -> list[BlockReport]:
    """n ticks of joint 0 (joints 1 and 2 idle): error, torque, velocity and angle as functions of the tick."""
    out = []
    for k in range(n):
        v = vel(k) if callable(vel) else vel
        out.append(det.update([tr, False, False], [err(k), 0.0, 0.0], [tau(k), 0.0, 0.0], [v, 0.0, 0.0],
                              None if q is None else [q(k), 0.2, 0.1],
                              None if load is None else [load(k), 0.0, 0.0]))
    return out


def first(reports: Sequence[BlockReport], attr: str = "blocked", j: int = 0) -> int | None:
    return next((k for k, r in enumerate(reports) if getattr(r, attr)[j]), None)


def seizure(det: BlockDetector, n: int = 60, *, e0: float = 0.03, de: float = 0.0004, t0: float = 0.01,
            dt: float = 0.0005, vel: float = 0.0, sign: float = 1.0) -> list[BlockReport]:
    """A seizure under a moving reference, default config: |err| = e0 + de k grows (24 de over the 25-tick
    window: 0.0096 rad by default), |T| = t0 + dt k rises towards it (20 dt between the averages of the
    window's first and last 5 ticks: 0.01 N·m), the joint still."""
    return run(det, n, lambda k: sign * (e0 + de * k), lambda k: sign * (t0 + dt * k), vel)


# ---------------------------------------------------------------------------------------------- defaults
def test_residual_marks_on_the_25th_tick_and_reports_it_once() -> None:
    reps = seizure(BlockDetector())
    assert first(reps) == 24 and first(reps, "residual_blocked") == 24
    assert [k for k, r in enumerate(reps) if r.newly_blocked[0]] == [24]
    assert not any(r.blocked[1] or r.blocked[2] or r.transducer_fault[0] for r in reps)


@pytest.mark.parametrize(("kwargs", "marked_at"), [
    ({"e0": 0.0201}, 24), ({"e0": 0.0199}, 25),  # err_rad 0.02: the first tick below it does not count
    ({"t0": 0.0051}, 24), ({"t0": 0.0049}, 25),  # torque_nm 0.005
    ({"vel": 0.149}, 24), ({"vel": 0.151}, None), ({"vel": -0.151}, None),  # still_rad_s 0.15, |q̇|
    ({"de": 0.0051 / 24}, 24), ({"de": 0.0049 / 24}, None),  # grow_rad 0.005 over the window
    ({"dt": 0.0031 / 20}, 24), ({"dt": 0.0029 / 20}, None),  # grow_nm 0.003 between 5-tick averages
])
def test_each_default_threshold_from_both_sides(kwargs: dict[str, float], marked_at: int | None) -> None:
    assert first(seizure(BlockDetector(), **kwargs)) == marked_at


def test_a_seizure_with_a_negative_error_and_the_sign_of_the_torque_rise() -> None:
    # the same seizure mirrored (error and torque negative, the torque growing more negative): marked
    assert first(seizure(BlockDetector(), sign=-1.0)) == 24
    # a negative, growing error with a torque that rises AWAY from it (less negative): nothing takes a
    # torque that does not push towards the error, so it is not a seizure
    reps = run(BlockDetector(), 80, lambda k: -(0.03 + 0.0004 * k), lambda k: -0.03 + 0.0005 * k)
    assert first(reps) is None and first(reps, "residual_blocked") is None
    # a steady negative error with a torque drifting towards it: the demand did not grow, no seizure
    reps = run(BlockDetector(), 80, lambda k: -0.03, lambda k: -0.01 - 0.0005 * k)
    assert first(reps) is None


def test_an_error_that_changes_sign_takes_the_sign_of_the_newest_sample() -> None:
    # a target step across the joint: the error jumps from -0.021 to +0.03 and then grows; the torque
    # follows the new (positive) error: it is the newest error whose direction the torque must push
    err = [-0.021, -0.021] + [0.03 + 0.0004 * k for k in range(2, 60)]
    reps = run(BlockDetector(), 60, lambda k: err[k], lambda k: 0.01 + 0.0005 * k)
    assert first(reps) == 24
    # the other way round: the error flips sign on the window's last tick and grows on the other side,
    # while the torque keeps rising the old way: it does not push towards the (newest) error, no mark
    err = [0.03 + 0.0004 * k for k in range(24)] + [-0.05 - 0.0004 * k for k in range(36)]
    reps = run(BlockDetector(), 60, lambda k: err[k], lambda k: 0.01 + 0.0005 * k)
    assert first(reps) is None


def test_transducer_disagreement_after_50_more_ticks_of_residual() -> None:
    # disagree_ticks 75 - detect_ticks 25: residual marked at tick 24, TRANSDUCER_FAULT at tick 74
    reps = seizure(BlockDetector(), n=100)
    assert first(reps) == 24 and first(reps, "transducer_fault") == 74
    assert [k for k, r in enumerate(reps) if r.newly_transducer_fault[0]] == [74]


def test_residual_count_restarts_after_one_tick_of_motion_and_disagreement_too() -> None:
    # marked at 24; at 40 the joint moves for one tick; the residual's "seen" run restarts, so the
    # disagreement needs 25 + 50 ticks again from 41 (the mark itself stays latched)
    det = BlockDetector()
    reps = run(det, 140, lambda k: 0.03 + 0.0004 * k, lambda k: 0.01 + 0.0005 * k,
               vel=lambda k: 0.5 if k == 40 else 0.0)
    assert first(reps) == 24 and all(r.blocked[0] for r in reps[24:])
    assert not reps[40].residual_blocked[0] and reps[40 + 25].residual_blocked[0]
    assert first(reps, "transducer_fault") == 41 + 24 + 50
    # and without a new residual run after the motion, the fault never comes
    det = BlockDetector()
    reps = run(det, 140, lambda k: 0.03 + 0.0004 * k if k < 40 else 0.0, lambda k: 0.01 + 0.0005 * k)
    assert first(reps) == 24 and first(reps, "transducer_fault") is None


def test_disagreement_counts_on_while_the_residual_holds_after_the_error_falls() -> None:
    # the growth is needed to START the residual; once it says blocked, it keeps saying so while the
    # joint is still, pushed and behind, whatever the error does (here the reference comes back right
    # after the mark: the error falls to 0.03 rad and stays), and the transducer disagreement still
    # comes 50 ticks after the mark
    reps = run(BlockDetector(), 100, lambda k: 0.03 + 0.0004 * k if k <= 24 else 0.03,
               lambda k: 0.01 + 0.0005 * min(k, 24))
    assert first(reps) == 24 and all(r.residual_blocked[0] for r in reps[24:])
    assert first(reps, "transducer_fault") == 74


def test_moving_count_restarts_after_a_still_tick() -> None:
    # transducer says blocked; the joint moves for 5 ticks, stops for one, moves again: the 10 moving
    # ticks are counted from the restart (fault at 6 + 9 = 15)
    reps = run(BlockDetector(), 30, lambda k: 0.0, lambda k: 0.0, vel=lambda k: 0.0 if k == 5 else 0.5, tr=True)
    assert first(reps, "transducer_fault") == 15


@pytest.mark.parametrize(("vel", "fault_at"), [(0.301, 9), (-0.301, 9), (0.299, None)])
def test_transducer_blocked_while_moving_faults_on_the_10th_tick(vel: float, fault_at: int | None) -> None:
    reps = run(BlockDetector(), 30, lambda k: 0.0, lambda k: 0.0, vel=vel, tr=True)
    assert first(reps) == 0  # the transducer alone marks at once
    assert first(reps, "transducer_fault") == fault_at


def test_nan_load_is_no_load_and_a_load_is_subtracted() -> None:
    # a non-finite load component is ignored (the torque itself is used); a finite one is subtracted:
    # a load equal to the torque leaves nothing unexplained
    det = BlockDetector()
    reps = run(det, 60, lambda k: 0.03 + 0.0004 * k, lambda k: 0.01 + 0.0005 * k, load=lambda k: math.nan)
    assert first(reps) == 24
    det = BlockDetector()
    reps = run(det, 60, lambda k: 0.03 + 0.0004 * k, lambda k: 0.01 + 0.0005 * k,
               load=lambda k: 0.01 + 0.0005 * k)
    assert first(reps) is None


# ---------------------------------------------------------------------------------------------- probe
def _probe(det: BlockDetector, moved: Callable[[int], float], n: int) -> list[BlockReport]:
    """Transducer says blocked on a still joint at q = 0.5 (tick 0 starts the probe); the encoder then
    reads 0.5 + moved(k) on the following ticks."""
    return run(det, n, lambda k: 0.0, lambda k: 0.0, tr=True, q=lambda k: 0.5 + (moved(k) if k else 0.0))


def test_probe_offset_is_the_raised_cosine_of_the_docstring() -> None:
    # offset probe_rad (1 - cos 2πs) / 2 and its derivative per tick probe_rad π/N sin 2πs, s = (k+1)/N,
    # N = 15 ticks, probe_rad = 0.01; zero on the joints not probed and before/after the probe
    det = BlockDetector()
    assert det.probe_offset() == (Z3, Z3) and not det.probing_any
    det.update([True, False, False], Z3, Z3, Z3, [0.5, 0.2, 0.1])
    for k in range(15):
        s = (k + 1) / 15
        off, vel = det.probe_offset()
        assert off[0] == pytest.approx(0.005 * (1 - math.cos(2 * math.pi * s)), abs=1e-15), k
        assert vel[0] == pytest.approx(0.01 * math.pi / 15 * math.sin(2 * math.pi * s), abs=1e-15), k
        assert off[1:] == [0.0, 0.0] and vel[1:] == [0.0, 0.0]
        assert det.probing == (True, False, False) and det.probing_any  # from the probe's first tick (k = 0) on
        det.update([True, False, False], Z3, Z3, Z3, [0.5, 0.2, 0.1])
    assert det.probing == (False, False, False) and det.probe_offset() == (Z3, Z3) and not det.probing_any


@pytest.mark.parametrize(("moved", "disproved"), [(0.0031, True), (-0.0031, True), (0.0029, False)])
def test_probe_verdict_on_the_15th_tick_at_30_percent_of_10_mrad(moved: float, disproved: bool) -> None:
    # a joint whose encoder moved by at least 0.3 x 0.01 rad (either way) during the probe is free
    reps = _probe(BlockDetector(), lambda k: moved if k == 7 else 0.0, 25)
    assert first(reps, "transducer_fault") == (15 if disproved else None)
    assert reps[-1].blocked[0] == (not disproved)
    assert [r.blocked[0] for r in reps[:15]] == [True] * 15


def test_probe_ignores_a_non_finite_reading() -> None:
    reps = _probe(BlockDetector(), lambda k: math.nan if k == 3 else (0.004 if k == 8 else 0.0), 20)
    assert first(reps, "transducer_fault") == 15


def test_angles_alone_start_no_probe() -> None:
    # angles every tick, transducer free, nothing pushed: no probe runs, so nothing is ever disproved
    reps = run(BlockDetector(), 40, lambda k: 0.0, lambda k: 0.0, q=lambda k: 0.5)
    assert not any(any(r.blocked) or any(r.transducer_fault) for r in reps)
    det = BlockDetector(cfg=BlockConfig(probe_s=DT))  # the shortest probe still runs, for one tick
    det.update([True, False, False], Z3, Z3, Z3, [0.5, 0.2, 0.1])
    assert det.probing == (True, False, False)
    rep = det.update([True, False, False], Z3, Z3, Z3, [0.5 + 0.005, 0.2, 0.1])
    assert det.probing == (False, False, False) and rep.newly_transducer_fault[0]


def test_no_probe_without_angles_with_zero_probe_ticks_or_with_a_residual() -> None:
    det = BlockDetector()
    det.update([True, False, False], Z3, Z3, Z3)  # no angles: nothing to probe with
    assert det.probing == (False, False, False) and det.blocked[0]
    det = BlockDetector(cfg=BlockConfig(probe_s=0.0))
    det.update([True, False, False], Z3, Z3, Z3, [0.5, 0.2, 0.1])
    assert det.probing == (False, False, False) and det.blocked[0]
    det = BlockDetector()
    det.update([True, False, False], Z3, Z3, Z3, [math.nan, 0.2, 0.1])  # no valid angle to start from
    assert det.probing == (False, False, False)


# ---------------------------------------------------------------------------------------------- boundaries
def test_boundaries_are_inclusive_where_the_docstring_says_at_least_or_at_most() -> None:
    # BIN: err_rad 1/64, torque_nm 1/128, still 1/8, detect 8 ticks, grow_rad 1/64, grow_nm 1/256 (2-tick
    # averages). Every value here is exact: equality is equality.
    def marked(err: list[float], tau: list[float], vel: float = 0.0) -> int | None:
        return first(run(BlockDetector(cfg=BIN), len(err), lambda k: err[k], lambda k: tau[k], vel))

    grow_e = [1 / 32] * 7 + [1 / 32 + 1 / 64]  # grows by exactly grow_rad over the 8-tick window
    grow_t = [1 / 16] * 6 + [1 / 16 + 1 / 128] * 2  # 2-tick averages differ by 1/128 > 1/256
    assert marked(grow_e, grow_t) == 7
    assert marked([1 / 32] * 7 + [1 / 32 + 1 / 64 - 1 / 1024], grow_t) is None  # just under
    tau_at = [1 / 16] * 6 + [1 / 16 + 1 / 256] * 2  # rise exactly grow_nm
    assert marked([1 / 32 + k / 128 for k in range(8)], tau_at) == 7
    # |Δq| = err_rad, |T| = torque_nm, |q̇| = still_rad_s exactly: all count
    assert marked([1 / 64] * 7 + [1 / 32], [1 / 128] * 6 + [1 / 64] * 2) == 7
    assert marked([1 / 64] * 7 + [1 / 32], [1 / 64] * 6 + [1 / 32] * 2, vel=1 / 8) == 7


def test_one_detect_tick_marks_on_the_first_tick() -> None:
    # "for detect_ticks consecutive ticks": with 1 (and no growth asked for) the first tick that meets the
    # three conditions marks the joint
    cfg = BlockConfig(detect_s=DT, grow_rad=0.0, grow_nm=0.0)
    assert first(run(BlockDetector(cfg=cfg), 5, lambda k: 0.03, lambda k: 0.01)) == 0


def test_moving_disagreement_and_probe_boundaries_are_exact() -> None:
    # |q̇| = moving_rad_s counts as moving: TRANSDUCER_FAULT on the 4th tick
    reps = run(BlockDetector(cfg=BIN), 10, lambda k: 0.0, lambda k: 0.0, vel=1 / 4, tr=True)
    assert first(reps, "transducer_fault") == 3
    # residual marked at tick 7, then disagree_ticks - detect_ticks = 12 ticks more: fault at 19
    reps = run(BlockDetector(cfg=BIN), 30, lambda k: 1 / 32 + k / 128, lambda k: 1 / 16 + k / 64)
    assert first(reps) == 7 and first(reps, "transducer_fault") == 19
    # the probe (4 ticks) disproves at a motion of exactly probe_moved_frac x probe_rad = 1/256
    reps = _probe(BlockDetector(cfg=BIN), lambda k: 1 / 256 if k == 2 else 0.0, 8)
    assert first(reps, "transducer_fault") == 4 and not reps[-1].blocked[0]


# ---------------------------------------------------------------------------------------------- clear
def test_clear_keeps_a_joint_whose_residual_still_fires() -> None:
    det = BlockDetector()
    seizure(det, n=30)
    assert det.blocked[0]
    assert det.clear() == (True, False, False)  # the residual is still counting: stays marked
    # one more residual tick after a quiet one: the count is 1, still not quiet
    run(det, 1, lambda k: 0.0, lambda k: 0.0)
    run(det, 1, lambda k: 0.03, lambda k: 0.01)
    assert det.clear() == (True, False, False)
    run(det, 1, lambda k: 0.0, lambda k: 0.0)  # quiet now
    assert det.clear() == (False, False, False)


def test_clear_resets_the_transducer_fault_the_probe_and_the_moving_count() -> None:
    # a false alarm disproved by the probe: TRANSDUCER_FAULT, unmarked; the transducer clears; the
    # host's clear withdraws the fault
    det = BlockDetector()
    _probe(det, lambda k: 0.005 if k == 5 else 0.0, 16)
    assert det.transducer_fault[0] and not det.blocked[0]
    run(det, 1, lambda k: 0.0, lambda k: 0.0)
    assert det.clear() == (False, False, False) and det.transducer_fault == (False, False, False)
    # a probe still running when the transducer clears and the host clears: the probe stops
    det = BlockDetector()
    det.update([True, False, False], Z3, Z3, Z3, [0.5, 0.2, 0.1])
    det.update(FREE, Z3, Z3, Z3, [0.5, 0.2, 0.1])
    assert det.probing[0]
    assert det.clear() == (False, False, False) and det.probing == (False, False, False)
    # after a clear the moving count starts from zero: the fault comes on the 10th tick again
    reps = run(det, 20, lambda k: 0.0, lambda k: 0.0, vel=0.5, tr=True)
    assert first(reps, "transducer_fault") == 9


# ---------------------------------------------------------------------------------------------- inputs
def test_inputs_of_the_wrong_length_are_value_errors() -> None:
    det = BlockDetector()
    bad: list[tuple[object, object, object, object, object, object]] = [
        ([True, False], Z3, Z3, Z3, None, None),
        (np.zeros(2, dtype=bool), Z3, Z3, Z3, None, None),
        (FREE, [0.0, 0.0], Z3, Z3, None, None),
        (FREE, np.zeros(4), Z3, Z3, None, None),
        (FREE, Z3, [0.0] * 4, Z3, None, None),
        (FREE, Z3, Z3, [0.0, 0.0], None, None),
        (FREE, Z3, Z3, Z3, [0.0, 0.0], None),
        (FREE, Z3, Z3, Z3, None, [0.0, 0.0]),
        (np.zeros(2, dtype=int), Z3, Z3, Z3, None, None),
        (FREE, np.zeros(4, dtype=int), Z3, Z3, None, None),
    ]
    for args in bad:
        with pytest.raises(ValueError, match=r"BlockDetector\.update"):
            det.update(*args)  # type: ignore[arg-type]
    with pytest.raises(ValueError):  # not numbers
        det.update(FREE, ["0.1", "x", "y"], Z3, Z3)  # type: ignore[list-item]
    assert det.clear() == (False, False, False)  # a clear before any tick is harmless
    # ints, numpy arrays and float lists are all the same numbers
    a = BlockDetector()
    b = BlockDetector()
    for k in range(30):
        e, t = 0.03 + 0.0004 * k, 0.01 + 0.0005 * k
        ra = a.update(np.array([False, False, False]), np.array([e, 0.0, 0.0]), np.array([t, 0.0, 0.0]),
                      np.zeros(3))
        rb = b.update([0, 0, 0], [e, 0, 0], [t, 0, 0], [0, 0, 0])
        assert ra == rb
    assert a.blocked == (True, False, False)
