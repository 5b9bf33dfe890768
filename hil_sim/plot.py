"""run.png: the object's path and pose error, each finger's tip path and joint angles, faults and decisions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from cangrip.firmware_py.kinematics import fk
from cangrip.hil_sim.report import LogData, desired_pose
from cangrip.hil_sim.scenario import Scenario

_COLOURS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _markers(ax: Any, report: dict[str, Any]) -> None:
    for e in report["faults_injected"]:
        ax.axvline(e["t_s"], color="tab:red", ls="--", lw=1)
    for d in report["faults_detected"]:
        ax.axvline(d["t_s"], color="tab:orange", ls=":", lw=1)
    for d in report["decisions"]:
        ax.axvline(float(d.get("t_s", 0.0)), color="tab:purple", ls="-.", lw=1)


def plot_run(scenario: Scenario, log: LogData, report: dict[str, Any], path: str | Path) -> None:
    """Write the run figure to ``path`` (PNG)."""
    from cangrip.hil_sim.geometry import grasp_from_scenario

    grasp = grasp_from_scenario(scenario)
    n = scenario.fingers.count
    fig = plt.figure(figsize=(15, 9), constrained_layout=True)
    grid = fig.add_gridspec(2, 3)
    ax_path = fig.add_subplot(grid[0, 0])
    ax_err = fig.add_subplot(grid[0, 1])
    ax_tip = fig.add_subplot(grid[0, 2])
    ax_q = fig.add_subplot(grid[1, :2])
    ax_terr = fig.add_subplot(grid[1, 2])
    fig.suptitle(f"cangrip run: {scenario.name} (seed {scenario.seed}) — {scenario.description}", fontsize=11)

    # object path, desired vs measured (mm)
    if log.pose:
        t = np.asarray(log.t_pose)
        actual = np.asarray(log.pose)
        want = desired_pose(scenario, t)
        ax_path.plot(want[:, 0] * 1e3, want[:, 1] * 1e3, "k--", lw=1, label="planned")
        ax_path.plot(actual[:, 0] * 1e3, actual[:, 1] * 1e3, "tab:blue", lw=2, label="object (plant)")
        ax_path.plot(actual[-1, 0] * 1e3, actual[-1, 1] * 1e3, "o", color="tab:blue")
        err = np.hypot(actual[:, 0] - want[:, 0], actual[:, 1] - want[:, 1]) * 1e3
        ax_err.plot(t, err, "tab:blue", label="position error (mm)")
        ax_err2 = ax_err.twinx()
        dth = np.degrees(np.angle(np.exp(1j * (actual[:, 2] - want[:, 2]))))
        ax_err2.plot(t, dth, "tab:green", lw=1, label="θ error (deg)")
        ax_err2.set_ylabel("θ error, deg", color="tab:green")
    ax_path.set(title="object path", xlabel="x, mm", ylabel="y, mm")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.legend(fontsize=8)
    ax_err.set(title="object pose error", xlabel="t, s", ylabel="position error, mm")
    _markers(ax_err, report)

    # fingertip paths in the world frame, with the bases and the object outline
    for i in range(1, n + 1):
        s = log.fingers.get(i)
        base = grasp.bases[i - 1]
        bx, by = np.asarray(base.position_m) * 1e3
        c = _COLOURS[(i - 1) % len(_COLOURS)]
        ax_tip.plot(bx, by, "s", color=c)
        if s and s.q_meas:
            for q, alpha in ((s.q_meas[0], 0.35), (s.q_meas[-1], 0.9)):  # the finger at the start and the end
                pts = np.vstack([(0.0, 0.0), *fk(q, scenario.fingers.link_length_m)])
                w_pts = base.to_world(pts) * 1e3
                ax_tip.plot(w_pts[:, 0], w_pts[:, 1], "-o", color=c, alpha=alpha, lw=3, ms=3)
        if s and s.tip_meas:
            w = base.to_world(np.asarray(s.tip_meas)) * 1e3
            g = base.to_world(np.asarray(s.tip_target)) * 1e3
            ax_tip.plot(g[:, 0], g[:, 1], "--", color=c, lw=1)
            ax_tip.plot(w[:, 0], w[:, 1], color=c, lw=2, label=f"finger {i}")
            t_h = np.asarray(s.t_host)
            e = np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_goal)).T) * 1e3
            d = np.hypot(*(np.asarray(s.tip_meas) - np.asarray(s.tip_target)).T) * 1e3
            ax_terr.plot(t_h, e, color=c, lw=1.5, label=f"F{i} vs reachable goal")
            ax_terr.plot(t_h, d, color=c, lw=1, ls=":", label=f"F{i} vs host target")
        if s and s.q_meas:
            q = np.degrees(np.asarray(s.q_meas))
            for j, ls in enumerate(("-", "--", ":")):
                ax_q.plot(s.t_enc, q[:, j], color=c, ls=ls, lw=1.2, label=f"F{i} q{j + 1}")
    if log.pose:
        p0 = np.asarray(log.pose[0]) * 1e3
        if scenario.object.shape == "disc":
            ax_tip.add_patch(plt.Circle((p0[0], p0[1]), scenario.object.radius_m * 1e3, fill=False, color="grey"))
    ax_tip.set(title="fingers: start (faint), end; tip paths",
               xlabel="x, mm", ylabel="y, mm")
    ax_tip.set_aspect("equal", adjustable="datalim")
    ax_tip.legend(fontsize=8)
    ax_q.set(title="joint angles (encoders); red --: fault injected, orange: detected, purple: decision",
             xlabel="t, s", ylabel="deg")
    ax_q.legend(fontsize=7, ncol=n, loc="upper left")
    _markers(ax_q, report)
    ax_terr.set(title="fingertip error", xlabel="t, s", ylabel="mm")
    ax_terr.set_yscale("symlog", linthresh=0.01)
    ax_terr.legend(fontsize=7)
    _markers(ax_terr, report)
    fig.savefig(path, dpi=90)
    plt.close(fig)
