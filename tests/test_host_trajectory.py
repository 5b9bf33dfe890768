"""Object trajectories: minimum-jerk boundary conditions and closed-form values, continuity, and the
analytic derivatives against finite differences of the positions; trajectory files and their errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cangrip.host.trajectory import (
    Circle,
    Hold,
    Line,
    Rescaled,
    Spline,
    Trajectory,
    TrajectoryError,
    ViaPoints,
    load_trajectory,
)

START = (0.0, 0.0, 0.0)
END = (0.02, -0.01, 0.3)


def test_line_boundary_conditions_and_closed_form_midpoint() -> None:
    traj = Line(START, END, 2.0)
    for t, pose in ((0.0, START), (2.0, END), (-1.0, START), (5.0, END)):
        s = traj.sample(t)
        np.testing.assert_allclose(s.pose, pose, atol=1e-15)
        np.testing.assert_allclose(s.vel, 0.0, atol=1e-15)
        np.testing.assert_allclose(s.acc, 0.0, atol=1e-15)
    mid = traj.sample(1.0)
    delta = np.subtract(END, START)
    np.testing.assert_allclose(mid.pose, np.add(START, END) / 2, atol=1e-15)  # s(1/2) = 1/2
    np.testing.assert_allclose(mid.vel, 1.875 * delta / 2.0, atol=1e-15)  # peak speed 15/8 * D/T
    np.testing.assert_allclose(mid.acc, 0.0, atol=1e-12)  # acceleration changes sign at mid-time
    # peak acceleration 10 / sqrt(3) * D / T^2 at tau = 1/2 - sqrt(3)/6
    t_peak = 2.0 * (0.5 - math.sqrt(3) / 6)
    np.testing.assert_allclose(traj.sample(t_peak).acc, 10 / math.sqrt(3) * delta / 4.0, rtol=1e-12)


VIA = ViaPoints((0.0, 1.0, 1.5, 3.0), ((0.0, 0.0, 0.0), (0.01, 0.0, 0.1), (0.01, 0.01, 0.0),
                                       (-0.01, 0.0, -0.2)))


def spline() -> Spline:
    t = np.linspace(0.0, 2.0, 9)
    return Spline(t, np.stack([0.01 * np.sin(t), 0.005 * t**2, 0.1 * np.cos(3 * t)], axis=1))


TRAJS: dict[str, Trajectory] = {
    "line": Line(START, END, 2.0),
    "circle": Circle((0.0, 0.01), 0.01, -math.pi / 2, math.pi, 2.0, 0.0, 0.5),
    "via": VIA,
    "spline": spline(),
    "rescaled": Rescaled(Circle((0.0, 0.01), 0.01, -math.pi / 2, math.pi, 2.0), 0.5, 0.4),
}


@pytest.mark.parametrize("name", sorted(TRAJS))
def test_derivatives_match_finite_differences(name: str) -> None:
    traj = TRAJS[name]
    rng = np.random.default_rng(7)
    h = 1e-5
    for t in rng.uniform(0.05, traj.duration_s - 0.05, 25):
        p0, v0, a0 = traj.evaluate(np.array([t - h, t, t + h]))
        np.testing.assert_allclose((p0[2] - p0[0]) / (2 * h), v0[1], atol=1e-8)
        np.testing.assert_allclose((v0[2] - v0[0]) / (2 * h), a0[1], atol=1e-6)
        np.testing.assert_allclose((p0[2] - 2 * p0[1] + p0[0]) / h**2, a0[1], atol=2e-4)


@pytest.mark.parametrize("name", sorted(TRAJS))
def test_continuous_everywhere(name: str) -> None:
    """Pose, velocity and acceleration have no jumps (via-points and spline knots included): the largest
    step between neighbouring samples halves when the sampling is twice as fine, as it does for a
    continuous function, while a jump would keep it constant."""
    traj = TRAJS[name]
    steps = []
    for n in (20001, 40001):
        p, v, a = traj.evaluate(np.linspace(0.0, traj.duration_s, n))
        steps.append([float(np.max(np.abs(np.diff(x, axis=0)))) for x in (p, v, a)])
    for coarse, fine in zip(steps[0], steps[1], strict=True):
        assert fine <= 0.55 * coarse + 1e-15


def test_via_points_pass_through_and_stop_at_each_knot() -> None:
    for t, pose in zip(VIA.times_s, VIA.poses, strict=True):
        s = VIA.sample(t)
        np.testing.assert_allclose(s.pose, pose, atol=1e-15)
        np.testing.assert_allclose(s.vel, 0.0, atol=1e-15)
        np.testing.assert_allclose(s.acc, 0.0, atol=1e-15)
        for eps in (-1e-7, 1e-7):  # both sides of the knot agree
            np.testing.assert_allclose(VIA.sample(min(max(t + eps, 0.0), 3.0)).pose, pose, atol=1e-12)


def test_circle_stays_on_its_circle_and_ends_at_the_right_angles() -> None:
    c = Circle((0.005, -0.003), 0.012, 0.2, 1.5, 1.0, theta0_rad=0.1, theta_sweep_rad=-0.4)
    p, _, _ = c.evaluate(np.linspace(0, 1, 101))
    np.testing.assert_allclose(np.hypot(p[:, 0] - 0.005, p[:, 1] + 0.003), 0.012, atol=1e-15)
    for t, phi, theta in ((0.0, 0.2, 0.1), (1.0, 1.7, -0.3)):
        expected = [0.005 + 0.012 * math.cos(phi), -0.003 + 0.012 * math.sin(phi), theta]
        np.testing.assert_allclose(c.sample(t).pose, expected, atol=1e-15)


def test_rescaled_starts_where_the_base_is_and_scales_the_motion() -> None:
    base = Line(START, END, 2.0)
    r = Rescaled(base, 0.5, 0.5)
    p_from = base.sample(0.5).pose
    np.testing.assert_allclose(r.sample(0.0).pose, p_from, atol=1e-15)
    np.testing.assert_allclose(r.sample(1.5).pose, p_from + 0.5 * (np.asarray(END) - p_from), atol=1e-15)
    assert r.duration_s == pytest.approx(1.5)
    np.testing.assert_allclose(Hold((0.1, 0.2, 0.3), 1.0).sample(0.4).pose, [0.1, 0.2, 0.3])


def test_host_ticks_every_20_ms() -> None:
    t = Line(START, END, 1.0).times()
    assert len(t) == 51
    np.testing.assert_allclose(np.diff(t), 0.02, atol=1e-15)
    assert t[-1] == pytest.approx(1.0)


def test_file_csv_and_jsonl_give_the_same_spline_through_the_samples(tmp_path: Path) -> None:
    rows = [(0.0, 0.0, 0.0, 0.0), (0.5, 0.01, 0.002, 0.1), (1.0, 0.015, 0.0, 0.0), (2.0, 0.0, -0.01, -0.2)]
    csv_path = tmp_path / "traj.csv"
    csv_path.write_text("t,x,y,theta\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    jl_path = tmp_path / "traj.jsonl"
    jl_path.write_text("\n".join(f'{{"t": {r[0]}, "x": {r[1]}, "y": {r[2]}, "theta": {r[3]}}}' for r in rows))
    a, b = load_trajectory(csv_path), load_trajectory(jl_path)
    for r in rows:
        np.testing.assert_allclose(a.sample(r[0]).pose, r[1:], atol=1e-15)
        np.testing.assert_allclose(b.sample(r[0]).pose, r[1:], atol=1e-15)
    np.testing.assert_allclose(a.sample(0.0).vel, 0.0, atol=1e-15)  # clamped ends
    np.testing.assert_allclose(a.sample(2.0).vel, 0.0, atol=1e-15)


@pytest.mark.parametrize(("name", "text", "match"), [
    ("a.csv", "t,x,y\n0,0,0\n", "header"),
    ("b.csv", "t,x,y,theta\n0,0,0,0\n0.1,abc,0,0\n", r"b\.csv:3 field 'x'"),
    ("c.csv", "t,x,y,theta\n0,0,0,0\n0.1,0,0\n", r"c\.csv:3: expected 4 fields"),
    ("d.csv", "t,x,y,theta\n0,0,0,0\n0,0,0,0\n", "field 't': times must increase"),
    ("e.csv", "t,x,y,theta\n0,0,0,0\n", "at least 2"),
    ("f.jsonl", '{"t": 0, "x": 0, "y": 0, "theta": 0}\n{"t": 1, "x": 0, "y": 0}\n',
     r"f\.jsonl:2 field 'theta'"),
    ("g.jsonl", '{"t": 0, "x": 0, "y": 0, "theta": 0}\nnot json\n', r"g\.jsonl:2: not JSON"),
    ("h.csv", "t,x,y,theta\n0,0,0,0\n1,nan,0,0\n", r"h\.csv:3 field 'x': expected a finite"),
])
def test_bad_files_name_file_line_and_field(tmp_path: Path, name: str, text: str, match: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=match):
        load_trajectory(path)


def test_bad_arguments_say_what() -> None:
    with pytest.raises(TrajectoryError, match=r"Line\.duration_s"):
        Line(START, END, 0.0)
    with pytest.raises(TrajectoryError, match=r"Line\.end"):
        Line(START, (0.0, 0.0), 1.0)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="knot 2"):
        ViaPoints((0.0, 1.0, 1.0), (START, END, START))
    with pytest.raises(TrajectoryError, match="cannot read"):
        load_trajectory("/nonexistent/traj.csv")


def test_rescaled_evaluates_to_its_formula_on_every_call() -> None:
    """r(t) = about + scale (r_base(t_from + t) - about) + shift, bit for bit, before and after the pose it
    scales about is cached, and the same on a copy."""
    import copy

    from cangrip.host.trajectory import Line, Rescaled

    base = Line(start=(0.0, 0.0, 0.0), end=(0.018, -0.004, 0.2), duration_s=3.0)
    t = np.linspace(0.0, 2.0, 9)
    for about in (None, (0.001, 0.002, 0.05)):
        r = Rescaled(base, t_from_s=0.7, scale=0.4, about=about, shift_m=(0.003, -0.001))
        a = base.sample(0.7).pose if about is None else np.asarray(about)
        p, v, acc = base.evaluate(t + 0.7)
        want = a + 0.4 * (p - a) + np.array([0.003, -0.001, 0.0])
        for rr in (r, r, copy.deepcopy(r)):
            got = rr.evaluate(t)
            assert np.array_equal(got[0], want)
            assert np.array_equal(got[1], 0.4 * v) and np.array_equal(got[2], 0.4 * acc)
        assert r == Rescaled(base, t_from_s=0.7, scale=0.4, about=about, shift_m=(0.003, -0.001))


def test_a_trajectory_file_is_read_within_a_bound_never_whole(tmp_path: Path) -> None:
    """/dev/zero (endless) and a file over the bound are refused after reading at most the bound + 1 byte;
    a file that is not UTF-8 is refused with its line."""
    from cangrip.host.trajectory import MAX_TRAJECTORY_BYTES

    with pytest.raises(TrajectoryError, match=r"/dev/zero: larger than the \d+ bytes"):
        load_trajectory("/dev/zero")
    big = tmp_path / "big.csv"
    big.write_bytes(b"t,x,y,theta\n" + b"0,0,0,0\n" * (MAX_TRAJECTORY_BYTES // 8))
    with pytest.raises(TrajectoryError, match="larger than"):
        load_trajectory(big)
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"t,x,y,theta\n0,0,0,0\n\xff1,0,0,0\n")
    with pytest.raises(TrajectoryError, match=r"bad.csv:3: not UTF-8"):
        load_trajectory(bad)


def test_line_and_via_points_evaluate_the_min_jerk_formula_bit_for_bit_and_leave_their_inputs_writable() -> None:
    """Their arrays are made once at construction: the poses are still start + s(tau) (end - start), per
    segment for via-points, to the bit, and arrays handed in stay the caller's (writable, unchanged)."""
    t = np.linspace(-0.5, 4.5, 501)
    start, end = np.array([0.01, -0.02, 0.3]), np.array([0.03, 0.01, -0.2])
    line = Line(start, end, 2.0)  # type: ignore[arg-type]
    u = np.clip(t / 2.0, 0.0, 1.0)
    s = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u**2 * (1.0 - u) ** 2
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    want = (start + s[:, None] * (end - start), (ds / 2.0)[:, None] * (end - start),
            (dds / 2.0**2)[:, None] * (end - start))
    for got, w in zip(line.evaluate(t), want, strict=True):
        assert got.tobytes() == w.tobytes()
    start[0] = 5.0  # still the caller's array
    assert line.evaluate(np.array([0.0]))[0][0, 0] == 0.01
    knots = np.array([0.0, 1.0, 2.5])
    poses = np.array([[0.0, 0.0, 0.0], [0.02, 0.01, 0.1], [0.0, 0.03, -0.2]])
    via = ViaPoints(knots, poses)  # type: ignore[arg-type]
    p, _, _ = via.evaluate(t)
    for i, ti in enumerate(t):
        seg = 0 if ti < 1.0 else 1
        tc = min(max(ti, 0.0), 2.5)
        dur = knots[seg + 1] - knots[seg]
        ui = np.clip(np.array([(tc - knots[seg]) / dur]), 0.0, 1.0)
        si = ui**3 * (10.0 + ui * (-15.0 + 6.0 * ui))
        assert p[i].tobytes() == (poses[seg] + si[:, None] * (poses[seg + 1] - poses[seg]))[0].tobytes()
    poses[1, 0] = 9.0
    assert poses.flags.writeable and via.evaluate(np.array([1.0]))[0][0, 0] == 0.02
