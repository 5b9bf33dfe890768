"""`cangrip workspace`: draw the tip's reachable set for all 8 blocking statuses into one PNG (axes in mm)."""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import argparse
import sys

import numpy as np

from cangrip.firmware_py.ik_cli import add_angles_argument, add_limit_argument, add_link_argument, flag_limits
from cangrip.firmware_py.kinematics import fk
from cangrip.firmware_py.kinematics.workspace import MASKS, grid, mask_blocked, reachable_mask, single_joint_curve

HELP = "draw the reachable workspace of a finger for every blocking status (8 panels, PNG) and print areas"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the `cangrip workspace` arguments."""
    add_link_argument(parser)
    add_angles_argument(parser, "--q", [0.3, 0.8, 0.6], "current")
    add_limit_argument(parser)
    parser.add_argument("--grid", type=int, default=400, help="grid points per axis (default 400)")
    parser.add_argument("--out", default="workspace.png", help="PNG file to write (default workspace.png)")


def main(args: argparse.Namespace) -> int:
    """Draw the 8 panels into args.out and print each status's area; 2 on bad input."""
    try:
        lims = flag_limits(args.limit)
        if not (args.l > 0 and args.grid >= 10):
            raise ValueError(f"--l must be > 0 and --grid >= 10, got {args.l}, {args.grid}")
        for j in range(3):
            lim = lims[j]
            if lim is not None and (
                (lim[0] is not None and args.q[j] < lim[0]) or (lim[1] is not None and args.q[j] > lim[1])
            ):
                raise ValueError(f"--q: joint {j + 1} = {args.q[j]} is outside its stops {lim}")
    except ValueError as exc:
        print(f"cangrip workspace: {exc}", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    l = args.l
    q = list(args.q)
    xg, yg, cell = grid(l, args.grid)
    mm = 1e3
    half = float(xg.max()) * mm
    m1, m2, m3 = fk(q, l)
    fig, axes = plt.subplots(2, 4, figsize=(16, 8.4), constrained_layout=True)
    print(
        f"reachable area per blocking status (A free, B blocked), l = {l} m, q = {q} rad, grid {args.grid}^2"
    )
    for ax, m in zip(axes.ravel(), MASKS, strict=True):
        bl = mask_blocked(m)
        mask = reachable_mask(q, l, bl, xg, yg, limits=lims)
        area = float(mask.sum() * cell * 1e6)
        ax.imshow(
            mask,
            origin="lower",
            extent=(-half, half, -half, half),
            cmap="Blues",
            vmin=0,
            vmax=1.6,
            interpolation="nearest",
        )
        free = [j for j in range(3) if not bl[j]]
        if len(free) == 1:
            c = single_joint_curve(q, l, free[0], limits=lims) * mm
            ax.plot(c[:, 0], c[:, 1], color="tab:blue", lw=2)
        t = np.linspace(0, 2 * np.pi, 361)
        ax.plot(3 * l * mm * np.sin(t), 3 * l * mm * np.cos(t), color="0.7", lw=0.8, ls="--")
        xs = [0.0, m1[0] * mm, m2[0] * mm, m3[0] * mm]
        ys = [0.0, m1[1] * mm, m2[1] * mm, m3[1] * mm]
        ax.plot(xs, ys, color="tab:orange", lw=3, marker="o", ms=5, zorder=3)
        for k in range(3):
            ax.plot(
                xs[k],
                ys[k],
                marker="s" if bl[k] else "o",
                color="black" if bl[k] else "tab:orange",
                ms=8,
                zorder=4,
            )
        ax.plot(xs[3], ys[3], marker="*", color="red", ms=12, zorder=5)
        ax.set_title(f"{m}: {area:.0f} mm²" + ("" if len(free) > 1 else " (curve/point)"))
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.grid(True, lw=0.3)
        print(f"  {m}  {area:10.1f} mm²")
    stops = ", ".join(f"L{j + 1} {lims[j]}" for j in range(3) if lims[j] is not None) or "none"
    fig.suptitle(f"tip workspace per blocking status (blocked joints: black squares), stops: {stops}")
    fig.savefig(args.out, dpi=90)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
