"""run.png's content, read from the figure's artists (real matplotlib, Agg; no pixel snapshots): every fault
injected, detection and decision of the report as a legible text, the object's outline at the start and end
pose of the plant's truth (series.csv), the final fingertips on the final outline, the plan in force after
HOLD."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon
from matplotlib.text import Text

from cangrip.hil_sim import cli
from cangrip.hil_sim.plot import MAX_EVENT_LABELS, run_figure
from cangrip.hil_sim.report import LogData, read_run_log, read_series
from cangrip.hil_sim.scenario import Scenario, load_scenario

BOX = """\
name: box
description: a box moved and turned, no fault
duration_s: 1.2
seed: 3
object: {shape: box, size_m: [0.05, 0.04]}
trajectory: {kind: line, delta: [0.006, -0.004, 0.05], start_s: 0.2, end_s: 1.0}
"""

Run = tuple[Scenario, LogData, dict[str, Any], dict[str, np.ndarray], Path]


def _run(root: Path, scenario: str, *extra: str) -> Run:
    out = root / Path(scenario).stem
    assert cli.main(["run", scenario, "--out", str(out), "--no-progress", *extra]) == 0
    sc = load_scenario(out / "scenario.yaml")
    report = json.loads((out / "report.json").read_text())
    return sc, read_run_log(out / "run.log", sc), report, read_series(out / "series.csv"), out


@pytest.fixture(scope="module")
def hold(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """The shipped HOLD scenario, run.png included: two seizures, three detections and a decision in 40 ms."""
    return _run(tmp_path_factory.mktemp("plot"), "hold")


@pytest.fixture(scope="module")
def box(tmp_path_factory: pytest.TempPathFactory) -> Run:
    root = tmp_path_factory.mktemp("plot-box")
    (root / "box.yaml").write_text(BOX)
    return _run(root, str(root / "box.yaml"), "--no-plot")


def _plan(series: dict[str, np.ndarray]) -> list[list[float]]:
    ok = ~np.isnan(series["plan_x_m"])
    return np.stack([series[c][ok] for c in ("t_s", "plan_x_m", "plan_y_m", "plan_theta_rad")], axis=1).tolist()


def _figure(run: Run, with_plan: bool = True) -> Any:
    sc, log, report, series, _ = run
    return run_figure(sc, log, report, plan=_plan(series) if with_plan else None)


def _axes(fig: Any) -> dict[str, Axes]:
    return dict(zip(("path", "err", "tip", "q", "terr"), fig.axes[:5], strict=True))


def _event_texts(ax: Axes) -> list[Text]:
    return [t for t in ax.texts if t.get_text()[:1].isdigit() and " s " in t.get_text()]


def _xs(line: Line2D) -> np.ndarray:
    return np.asarray(line.get_xdata(), dtype=float)


def _vlines(ax: Axes) -> set[float]:
    """The times of the vertical marker lines (two points at one x) on ``ax``."""
    return {round(float(_xs(ln)[0]), 6) for ln in ax.lines if len(_xs(ln)) == 2 and _xs(ln)[0] == _xs(ln)[1]}


def _outline(ax: Axes, label: str) -> Any:
    found = [p for p in ax.patches if p.get_label() == label]
    assert len(found) == 1, f"{label}: {[p.get_label() for p in ax.patches]}"
    return found[0]


def _last_row(series: dict[str, np.ndarray], *cols: str) -> np.ndarray:
    ok = ~np.isnan(series[cols[0]])
    return np.array([series[c][ok][-1] for c in cols])


def test_run_png_is_written(hold: Run) -> None:
    out = hold[-1]
    assert (out / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_event_is_a_text_with_finger_joint_and_action(hold: Run) -> None:
    report = hold[2]
    fig = _figure(hold)
    texts = [t.get_text() for t in _event_texts(_axes(fig)["q"])]
    injected, detected, decisions = report["faults_injected"], report["faults_detected"], report["decisions"]
    assert len(injected) == 2 and len(detected) == 3 and len(decisions) == 1  # the shipped scenario's story
    assert len(texts) == len(injected) + len(detected) + len(decisions)
    for e in injected:
        assert sum(t.startswith(f"{e['t_s']:.2f} s injected") and f"finger {e['finger']} joint {e['joint']}" in t
                   and e["kind"] in t for t in texts) == 1, (e, texts)
    for d in detected:
        what = f"finger {d['finger']} joint {d['joint']}: blocked" if d.get("joint") else d["fault"]
        assert sum(t.startswith(f"{d['t_s']:.2f} s detected") and what in t for t in texts) == 1, (d, texts)
    assert any(t.startswith(f"{decisions[0]['t_s']:.2f} s decision") and "HOLD" in t for t in texts)
    # and a vertical line at each event's time on the joint-angle axes
    assert _vlines(_axes(fig)["q"]) == {round(float(e["t_s"]), 6) for e in [*injected, *detected, *decisions]}


def test_event_texts_are_legible(hold: Run) -> None:
    """Six events within 40 ms: no two texts overlap, and none covers a joint-angle curve."""
    fig = _figure(hold)
    ax = _axes(fig)["q"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(renderer) for t in _event_texts(ax)]
    assert len(boxes) == 6
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b), (a, b)
    curves = [ln for ln in ax.lines if len(_xs(ln)) > 2]
    top = max(float(np.max(ax.transData.transform(np.asarray(ln.get_xydata()))[:, 1])) for ln in curves)
    axes_box = ax.get_window_extent(renderer)
    for b in boxes:
        assert b.y0 > top and b.y1 <= axes_box.y1 and axes_box.x0 <= b.x0 and b.x1 <= axes_box.x1, (b, top)


def test_object_at_start_and_end_of_the_plants_truth(hold: Run) -> None:
    sc, _log, report, series, _ = hold
    tip = _axes(_figure(hold))["tip"]
    start, end = _outline(tip, "object at start"), _outline(tip, "object at end")
    assert isinstance(start, Circle) and isinstance(end, Circle)
    r_mm = sc.object.radius_m * 1e3
    assert start.get_radius() == pytest.approx(r_mm) and end.get_radius() == pytest.approx(r_mm)
    truth0 = np.array([series["object_x_m"][0], series["object_y_m"][0]]) * 1e3
    truth1 = _last_row(series, "object_x_m", "object_y_m") * 1e3
    assert np.allclose(start.center, truth0, atol=0.02)  # the logged pose's resolution is 0.01 mm
    assert np.allclose(end.center, truth1, atol=0.02)
    assert np.allclose(end.center, np.array(report["object"]["final_pose"][:2]) * 1e3, atol=1e-9)


def test_final_tips_on_the_final_outline(hold: Run) -> None:
    sc, _log, _report, series, _ = hold
    tip = _axes(_figure(hold))["tip"]
    centre = np.array(_outline(tip, "object at end").center)
    start_centre = np.array(_outline(tip, "object at start").center)
    r_mm = sc.object.radius_m * 1e3
    for i in range(1, sc.fingers.count + 1):
        (chain,) = [ln for ln in tip.lines if ln.get_gid() == f"finger {i} end"]
        drawn = np.asarray(chain.get_xydata())[-1]
        truth = _last_row(series, f"f{i}_tip_x_m", f"f{i}_tip_y_m") * 1e3
        assert np.hypot(*(drawn - truth)) < 0.2, (i, drawn, truth)  # encoder FK vs the plant's truth
        assert abs(np.hypot(*(drawn - centre)) - r_mm) < 0.2, i  # on the final outline, not inside it
    assert np.hypot(*(centre - start_centre)) > 1.0  # HOLD: the object still moved ~2 mm before it stopped


def test_plan_in_force_after_hold(hold: Run) -> None:
    _sc, _log, _report, series, _ = hold
    axes = _axes(_figure(hold))
    plan = np.array(_plan(series))
    (line,) = [ln for ln in axes["path"].lines if str(ln.get_label()).startswith("plan in force")]
    assert np.allclose(np.asarray(line.get_xydata()), plan[:, 1:3] * 1e3)
    held = _outline(axes["tip"], "plan in force at the end")
    assert np.allclose(held.center, plan[-1, 1:3] * 1e3)
    scenario_end = np.array(_outline(axes["tip"], "object at end").center)
    assert np.hypot(*(np.array(held.center) - scenario_end)) < 0.5  # the object held where the plan held it
    # without the host's plan (e.g. a process-mode host that did not record it) nothing of it is drawn
    bare = _axes(_figure(hold, with_plan=False))
    assert not [ln for ln in bare["path"].lines if str(ln.get_label()).startswith("plan in force")]
    assert not [p for p in bare["tip"].patches if p.get_label() == "plan in force at the end"]


def test_box_outlines_at_start_and_end_pose(box: Run) -> None:
    sc, _log, _report, series, _ = box
    tip = _axes(_figure(box))["tip"]
    hx, hy = (s / 2 * 1e3 for s in sc.object.size_m)
    for label, k in (("object at start", 0), ("object at end", -1)):
        patch = _outline(tip, label)
        assert isinstance(patch, Polygon)
        ok = ~np.isnan(series["object_x_m"])
        x, y, th = (series[c][ok][k] for c in ("object_x_m", "object_y_m", "object_theta_rad"))
        # the corners of a hx x hy box turned by θ about (x, y), built here from the truth
        c, s = math.cos(th), math.sin(th)
        want = [(x * 1e3 + c * u - s * v, y * 1e3 + s * u + c * v) for u, v in
                ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
        got = np.asarray(patch.get_xy())[:4]
        assert np.allclose(got, want, atol=0.05), (label, got, want)
    assert series["object_theta_rad"][-1] > 0.03  # the box did turn (its plan: 0.05 rad), so the corners tell
    end = _outline(tip, "object at end")
    corners = np.asarray(end.get_xy())[:4]
    centre, u_axis = corners.mean(axis=0), (corners[1] - corners[0]) / np.hypot(*(corners[1] - corners[0]))
    v_axis = np.array([-u_axis[1], u_axis[0]])
    for i in range(1, sc.fingers.count + 1):
        (chain,) = [ln for ln in tip.lines if ln.get_gid() == f"finger {i} end"]
        p = np.asarray(chain.get_xydata())[-1] - centre
        gap = max(abs(p @ u_axis) - hx, abs(p @ v_axis) - hy)  # distance outside the box (< 0: inside)
        assert abs(gap) < 0.2, (i, gap)


def test_many_events_are_capped_and_counted(hold: Run) -> None:
    sc, log, report, series, _ = hold
    many = dict(report, faults_injected=[{"t_s": 0.5 + 0.001 * k, "event": "fault_applied", "finger": 1 + k % 3,
                                          "joint": 1 + k % 3, "kind": "seize"} for k in range(14)],
                faults_detected=[], decisions=[])
    ax = _axes(run_figure(sc, log, many, plan=_plan(series)))["q"]
    assert len(_event_texts(ax)) == MAX_EVENT_LABELS
    assert [t.get_text() for t in ax.texts if "more events" in t.get_text()] == [
        f"+{14 - MAX_EVENT_LABELS} more events (report.json)"]


def test_a_run_without_events_has_no_event_texts(box: Run) -> None:
    ax = _axes(_figure(box))["q"]
    assert _event_texts(ax) == [] and _vlines(ax) == set()


def test_a_link_collision_is_a_crimson_line_a_text_and_a_cross_on_its_link(hold: Run) -> None:
    sc, log, report, series, _ = hold
    col = {"tick": 375, "t_s": 1.5, "finger": 2, "link": 2, "other": "object", "depth_m": 5e-4, "ticks": 3}
    fig = run_figure(sc, log, dict(report, collisions=[col]), plan=_plan(series))
    ax = _axes(fig)
    texts = [t.get_text() for t in _event_texts(ax["q"])]
    assert "1.50 s collision: finger 2 link 2 into object, 0.50 mm deep" in texts
    assert 1.5 in _vlines(ax["q"]) and 1.5 in _vlines(ax["terr"])
    (cross,) = [ln for ln in ax["tip"].lines if ln.get_marker() == "x"]
    # where it began: finger 2's encoders at 1.5 s, link 2's midpoint (the joint points written out here)
    s = log.fingers[2]
    q = s.q_meas[int(np.searchsorted(np.asarray(s.t_enc), 1.5))]
    a1, a2 = q[0], q[0] + q[1]
    link = sc.fingers.link_length_m
    m1 = np.array([link * np.sin(a1), link * np.cos(a1)])
    m2 = m1 + np.array([link * np.sin(a2), link * np.cos(a2)])
    from cangrip.hil_sim.geometry import grasp_from_scenario

    want = grasp_from_scenario(sc).bases[1].to_world(0.5 * (m1 + m2)) * 1e3
    assert np.allclose([_xs(cross)[0], float(np.asarray(cross.get_ydata())[0])], want, atol=1e-9)
    assert "1 link collision(s)" in ax["tip"].get_title()
