"""run.png: the object's path and pose error, each finger's tip path and joint angles, faults and decisions.

The faults injected, their detections, the coordinator's decisions and the plant's link collisions are
vertical lines on the time axes (red dashed, orange dotted, purple dash-dotted, crimson solid) and, on the
joint-angle axes, one text per event (its time, the finger, joint and action), stacked above the curves so
that events a few ms apart stay legible. The
finger panel draws the object at its start pose and its end pose (and where the plan in force ended, when a
HOLD or a REPLAN changed the plan), so the final fingertips sit on the final outline; a link collision also
draws its finger where it began, with a crimson cross on the colliding link.

``python -m cangrip.hil_sim.plot`` is the drawing process of ``cangrip run`` (:func:`serve`): started before the
run, it imports matplotlib while the simulation runs, then draws the figure it is sent on standard input.
"""

from __future__ import annotations

import os
import pickle
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.transforms import blended_transform_factory, offset_copy

from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim.geometry import grasp_from_scenario, rot_ccw
from cangrip.hil_sim.report import LogData, desired_pose
from cangrip.hil_sim.scenario import ObjectSetup, Scenario

_COLOURS = plt.rcParams["axes.prop_cycle"].by_key()["color"]
#: marker colour and line style per event kind
_EVENT_STYLE = {"injected": ("tab:red", "--"), "detected": ("tab:orange", ":"), "decision": ("tab:purple", "-."),
                "collision": ("crimson", "-")}
#: at most this many event texts on the joint-angle axes; the rest are counted in one more line
MAX_EVENT_LABELS = 10
#: a plan in force this far (m) from the scenario's plan somewhere counts as changed (HOLD / REPLAN)
_PLAN_CHANGED_M = 1e-5


def _events(report: dict[str, Any]) -> list[tuple[float, str, str]]:
    """(t_s, kind, text) of every fault injected, detection and decision, in time order."""
    out: list[tuple[float, str, str]] = []
    for e in report.get("faults_injected", []):
        if e.get("event") == "bus_fault":
            what = f"{e.get('kind', 'bus fault')} on {e.get('node', '?')}"
        else:
            what = f"finger {e.get('finger')} joint {e.get('joint')}: {e.get('kind', 'fault')}"
        out.append((float(e["t_s"]), "injected", what))
    for d in report.get("faults_detected", []):
        if d.get("joint"):
            what = f"finger {d['finger']} joint {d['joint']}: blocked"
        else:
            what = f"finger {d['finger']}: {d['fault']}"
        out.append((float(d["t_s"]), "detected", what))
    for d in report.get("decisions", []):
        action = str(d.get("action", "?")).upper()
        if action == "REPLAN" and d.get("scale") is not None:
            action += f" (scale {float(d['scale']):.2f})"
        trigger = str(d.get("trigger", ""))
        out.append((float(d.get("t_s", 0.0)), "decision", f"{action}{' after ' + trigger if trigger else ''}"))
    for c in report.get("collisions", []):
        depth = "" if c.get("depth_m") is None else f", {float(c['depth_m']) * 1e3:.2f} mm deep"
        out.append((float(c["t_s"]), "collision", f"finger {c['finger']} link {c['link']} into {c['other']}{depth}"))
    order = {"injected": 0, "detected": 1, "decision": 2, "collision": 3}
    return sorted(out, key=lambda ev: (ev[0], order[ev[1]]))


def _markers(ax: Any, events: list[tuple[float, str, str]]) -> None:
    for t, kind, _text in events:
        colour, ls = _EVENT_STYLE[kind]
        ax.axvline(t, color=colour, ls=ls, lw=1)


def _event_labels(ax: Any, events: list[tuple[float, str, str]], t_end: float) -> None:
    """One text per event, stacked top-down above the curves (the y range grows to make room). Events
    within 3 % of the run of each other form a group whose texts share one edge: right of the group's last
    line in the first half of the run, left of its first line in the second half."""
    if not events:
        return
    shown = events[:MAX_EVENT_LABELS]
    rows = len(shown) + (len(events) > len(shown))
    lo, hi = ax.get_ylim()
    step = 0.055 * (hi - lo)  # a line of 7-pt text on these axes, in data units
    ax.set_ylim(lo, hi + step * (rows + 0.5))
    shift = {side: offset_copy(ax.transData, ax.figure, x=-4 if side else 4, units="points")
             for side in (False, True)}  # 4 pt off the line, to its left (True) or right
    groups: list[list[int]] = []
    for k, (t, _kind, _text) in enumerate(shown):
        if groups and t - shown[groups[-1][-1]][0] <= 0.03 * t_end:
            groups[-1].append(k)
        else:
            groups.append([k])
    for group in groups:
        first, last = shown[group[0]][0], shown[group[-1]][0]
        right = first > 0.5 * t_end
        for k in group:
            t, kind, text = shown[k]
            ax.text(first if right else last, hi + step * (rows - k), f"{t:.2f} s {kind}: {text}",
                    transform=shift[right], ha="right" if right else "left", va="center", fontsize=7,
                    color=_EVENT_STYLE[kind][0], in_layout=False,
                    bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.8})
    if len(events) > len(shown):
        ax.text(0.01, hi + step * 0.5, f"+{len(events) - len(shown)} more events (report.json)",
                transform=blended_transform_factory(ax.transAxes, ax.transData), fontsize=7, va="center",
                in_layout=False)


def object_outline(ax: Any, obj: ObjectSetup, pose: Sequence[float] | np.ndarray, *, label: str,
                   **style: Any) -> Any:
    """Draw ``obj`` at ``pose`` (x, y, θ in m, m, rad) on ``ax`` in mm: a disc (and a radius along θ, so
    a turn shows) or a box; returns the outline patch (its label is ``label``)."""
    x, y, th = (float(v) for v in pose)
    c = np.array([x, y]) * 1e3
    patch: Any
    if obj.shape == "disc":
        r = obj.radius_m * 1e3
        patch = Circle((float(c[0]), float(c[1])), r, fill=False, label=label, **style)
        ax.plot([c[0], c[0] + r * np.cos(th)], [c[1], c[1] + r * np.sin(th)], lw=0.8,
                color=style.get("color", "grey"), ls=style.get("ls", "-"), alpha=style.get("alpha", 1.0))
    else:
        hx, hy = obj.size_m[0] / 2 * 1e3, obj.size_m[1] / 2 * 1e3
        corners = np.array([(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]) @ rot_ccw(th).T + c
        patch = Polygon(corners, closed=True, fill=False, label=label, **style)
    ax.add_patch(patch)
    return patch


def _plan_array(plan: Sequence[Sequence[float]] | None) -> np.ndarray | None:
    if not plan:
        return None
    arr = np.asarray(plan, dtype=float)
    return arr if arr.ndim == 2 and arr.shape[1] == 4 else None


def plot_run(scenario: Scenario, log: LogData, report: dict[str, Any], path: str | Path, *,
             plan: Sequence[Sequence[float]] | None = None) -> None:
    """Write :func:`run_figure` to ``path`` (PNG)."""
    fig = run_figure(scenario, log, report, plan=plan)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_figure(scenario: Scenario, log: LogData, report: dict[str, Any], *,
               plan: Sequence[Sequence[float]] | None = None) -> Figure:
    """The run figure (Agg). ``plan``: the host's plan in force, rows (t_s, x_m, y_m, θ_rad)
    (``host.plan_in_force`` of the node summaries, series.csv's plan columns); drawn where a HOLD or a
    REPLAN made it differ from the scenario's plan. Its axes, in order: object path, pose error, fingers
    and object, joint angles (with the event texts), fingertip error, then the θ-error twin."""
    grasp = grasp_from_scenario(scenario)
    n = scenario.fingers.count
    events = _events(report)
    # fixed margins, not constrained_layout: the layout engine's passes were half the figure's CPU
    fig = plt.figure(figsize=(15, 9))
    grid = fig.add_gridspec(2, 3, left=0.05, right=0.985, bottom=0.06, top=0.925, wspace=0.35, hspace=0.22)
    ax_path = fig.add_subplot(grid[0, 0])
    ax_err = fig.add_subplot(grid[0, 1])
    ax_tip = fig.add_subplot(grid[0, 2])
    ax_q = fig.add_subplot(grid[1, :2])
    ax_terr = fig.add_subplot(grid[1, 2])
    fig.suptitle(f"cangrip run: {scenario.name} (seed {scenario.seed}) — {scenario.description}", fontsize=11)

    # object path, desired vs measured (mm); the plan in force where it left the scenario's plan
    pl = _plan_array(plan)
    changed = False
    if pl is not None:
        changed = bool(np.max(np.hypot(*(pl[:, 1:3] - desired_pose(scenario, pl[:, 0])[:, :2]).T))
                       > _PLAN_CHANGED_M)
    if log.pose:
        t = np.asarray(log.t_pose)
        actual = np.asarray(log.pose)
        want = desired_pose(scenario, t)
        ax_path.plot(want[:, 0] * 1e3, want[:, 1] * 1e3, "k--", lw=1, label="planned (scenario)")
        if pl is not None and changed:
            ax_path.plot(pl[:, 1] * 1e3, pl[:, 2] * 1e3, color="tab:purple", ls="-.", lw=1.5,
                         label="plan in force (after the decision)")
        ax_path.plot(actual[:, 0] * 1e3, actual[:, 1] * 1e3, "tab:blue", lw=2, label="object (plant)")
        ax_path.plot(actual[-1, 0] * 1e3, actual[-1, 1] * 1e3, "o", color="tab:blue")
        err = np.hypot(actual[:, 0] - want[:, 0], actual[:, 1] - want[:, 1]) * 1e3
        ax_err.plot(t, err, "tab:blue", label="position vs the scenario's plan")
        if pl is not None and changed:
            live = t >= pl[0, 0]
            ref = np.stack([np.interp(t[live], pl[:, 0], pl[:, k]) for k in (1, 2)], axis=1)
            ax_err.plot(t[live], np.hypot(*(actual[live, :2] - ref).T) * 1e3, color="tab:purple", lw=1,
                        label="position vs the plan in force")
            ax_err.legend(fontsize=7, loc="upper left")  # two curves: say which is which
        ax_err2 = ax_err.twinx()
        dth = np.degrees(np.angle(np.exp(1j * (actual[:, 2] - want[:, 2]))))
        ax_err2.plot(t, dth, "tab:green", lw=1, label="θ error (deg)")
        ax_err2.set_ylabel("θ error, deg", color="tab:green")
    ax_path.set(title="object path", xlabel="x, mm", ylabel="y, mm")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(fontsize=8)
    ax_err.set(title="object pose error vs the scenario's plan", xlabel="t, s", ylabel="position error, mm")
    _markers(ax_err, events)

    # the object at its start and end pose (and the plan's end), the fingers at the start and the end
    if log.pose:
        obj = scenario.object
        object_outline(ax_tip, obj, log.pose[0], label="object at start", color="grey", ls="--", lw=1)
        if pl is not None and changed:
            object_outline(ax_tip, obj, pl[-1, 1:], label="plan in force at the end", color="tab:purple",
                           ls="-.", lw=1)
        object_outline(ax_tip, obj, log.pose[-1], label="object at end", color="black", lw=1.5)
    for i in range(1, n + 1):
        s = log.fingers.get(i)
        base = grasp.bases[i - 1]
        bx, by = np.asarray(base.position_m) * 1e3
        c = _COLOURS[(i - 1) % len(_COLOURS)]
        ax_tip.plot(bx, by, "s", color=c)
        if s and s.q_meas:
            for q, alpha, when in ((s.q_meas[0], 0.35, "start"), (s.q_meas[-1], 0.9, "end")):
                pts = np.vstack([(0.0, 0.0), *fk(q, scenario.fingers.link_length_m)])
                w_pts = base.to_world(pts) * 1e3
                (line,) = ax_tip.plot(w_pts[:, 0], w_pts[:, 1], "-o", color=c, alpha=alpha, lw=3, ms=3)
                line.set_gid(f"finger {i} {when}")
        if s and s.tip_meas:
            w = base.to_world(np.asarray(s.tip_meas)) * 1e3
            g = base.to_world(np.asarray(s.tip_target)) * 1e3
            ax_tip.plot(g[:, 0], g[:, 1], "--", color=c, lw=1)
            ax_tip.plot(w[:, 0], w[:, 1], color=c, lw=2, label=f"finger {i} tip")
            t_h = np.asarray(s.t_host)
            e = np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_goal)).T) * 1e3
            d = np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_target)).T) * 1e3
            ax_terr.plot(t_h, e, color=c, lw=1.5, label=f"F{i} vs reachable goal")
            ax_terr.plot(t_h, d, color=c, lw=1, ls=":", label=f"F{i} vs host target")
        if s and s.q_meas:
            q = np.degrees(np.asarray(s.q_meas))
            for j, ls in enumerate(("-", "--", ":")):
                ax_q.plot(s.t_enc, q[:, j], color=c, ls=ls, lw=1.2, label=f"F{i} q{j + 1}")
    collisions = report.get("collisions", [])
    for k, col in enumerate(collisions[:MAX_EVENT_LABELS]):
        i = int(col["finger"])
        s = log.fingers.get(i)
        if not (s and s.q_meas and 1 <= i <= n and 1 <= int(col["link"]) <= 3):
            continue
        j = min(int(np.searchsorted(np.asarray(s.t_enc), float(col["t_s"]))), len(s.q_meas) - 1)
        pts = grasp.bases[i - 1].to_world(np.vstack([(0.0, 0.0), *fk(s.q_meas[j], scenario.fingers.link_length_m)]))
        mid = 0.5 * (pts[int(col["link"]) - 1] + pts[int(col["link"])]) * 1e3
        ax_tip.plot(pts[:, 0] * 1e3, pts[:, 1] * 1e3, "-", color="crimson", lw=1, alpha=0.6)
        ax_tip.plot(mid[0], mid[1], "x", color="crimson", ms=9, mew=2,
                    label="link collision (where it began)" if k == 0 else None)
    ax_tip.set(title="fingers, object: start (faint, dashed), end"
               + (f"\n{len(collisions)} link collision(s): crimson" if collisions else ""),
               xlabel="x, mm", ylabel="y, mm")
    ax_tip.set_aspect("equal", adjustable="datalim")
    ax_tip.legend(fontsize=7)
    ax_q.set(title="joint angles (encoders); red --: fault injected, orange: detected, purple: decision"
             + (", crimson: link collision" if collisions else ""),
             xlabel="t, s", ylabel="deg")
    _markers(ax_q, events)
    _event_labels(ax_q, events, log.ticks / log.rate_hz if log.ticks else 1.0)
    ax_q.legend(fontsize=7, ncol=n, loc="lower left")
    ax_terr.set(title="fingertip error", xlabel="t, s", ylabel="mm")
    ax_terr.set_yscale("symlog", linthresh=0.01)
    ax_terr.legend(fontsize=7)
    _markers(ax_terr, events)
    return fig


def serve() -> int:
    """The drawing process of ``cangrip run`` (``python -m cangrip.hil_sim.plot``, this module already
    imported): read one pickled ``(scenario, log, report, path, plan)`` from standard input and
    :func:`plot_run` it. End of input without a job (the run failed or was interrupted): exit 0, nothing
    drawn. A failure: the traceback on standard error, exit 1 (the run says so)."""
    data = sys.stdin.buffer.read()
    if not data:
        return 0
    scenario, log, report, path, plan = pickle.loads(data)
    plot_run(scenario, log, report, path, plan=plan)
    return 0


if __name__ == "__main__":
    rc = serve()  # an exception: Python prints its traceback, exit status 1
    sys.stdout.flush()
    sys.stderr.flush()
    # run.png is written and closed: skip the interpreter's teardown of matplotlib and numpy (~0.3 s that
    # `cangrip run` would wait for)
    os._exit(rc)
