"""Workspace analysis: areas against the closed-form sets of §4.2, masks with stops against the exact
nearest-point reference, and the `cangrip workspace` PNG."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
from ik_exact import min_distance

from cangrip.firmware_py import workspace_cli
from cangrip.firmware_py.kinematics import fk
from cangrip.firmware_py.kinematics.workspace import MASKS, mask_blocked, reachable_area, reachable_mask

L = 0.04
Q = (0.3, 0.8, 0.6)
LIMS = [(-0.5, 1.2), (0.0, 1.5), (-1.0, 1.0)]


def test_areas_without_stops_match_closed_forms() -> None:
    l23 = 2 * L * abs(math.cos(Q[2] / 2))
    l12 = 2 * L * abs(math.cos(Q[1] / 2))
    truth = {
        "AAA": math.pi * (3 * L) ** 2,  # the 3l disk
        "AAB": math.pi * ((l23 + L) ** 2 - (l23 - L) ** 2),  # 110 annulus
        "ABA": math.pi * ((l12 + L) ** 2 - (l12 - L) ** 2),  # 101 annulus
        "BAA": math.pi * (2 * L) ** 2,  # 011 disk
    }
    for m, area in truth.items():
        got = reachable_area(Q, L, mask_blocked(m), n=500)
        assert got == pytest.approx(area, rel=3e-3), m  # grid counting error ~ perimeter x cell
    for m in ("ABB", "BAB", "BBA", "BBB"):
        assert reachable_area(Q, L, mask_blocked(m), n=200) == 0.0  # circles and a point


LIMS_FREE_T1 = [(-np.inf, np.inf), (0.0, 1.5), (-1.0, 1.0)]  # joint 1 without stops


@pytest.mark.parametrize(
    ("mask", "lims"),
    [("AAA", LIMS), ("AAB", LIMS), ("ABA", LIMS), ("BAA", LIMS), ("AAA", LIMS_FREE_T1), ("ABA", LIMS_FREE_T1)],
)
def test_mask_with_stops_agrees_with_the_exact_reference(mask: str, lims: list[tuple[float, float]]) -> None:
    rng = np.random.default_rng(5)
    n = 600
    blocked = mask_blocked(mask)
    free = tuple(j for j in range(3) if not blocked[j])
    # half the points from FK of random admissible configurations (reachable), half uniform
    qs = np.tile(np.array(Q), (n, 1))
    for j in free:
        a, b = max(lims[j][0], Q[j] - 4.0), min(lims[j][1], Q[j] + 4.0)
        qs[: n // 2, j] = rng.uniform(a, b, n // 2)
    a1 = qs[:, 0]
    a2 = a1 + qs[:, 1]
    a3 = a2 + qs[:, 2]
    pts = np.stack([L * (np.sin(a1) + np.sin(a2) + np.sin(a3)), L * (np.cos(a1) + np.cos(a2) + np.cos(a3))], 1)
    pts[n // 2 :] = rng.uniform(-3.1 * L, 3.1 * L, (n - n // 2, 2))
    limits = [(a if math.isfinite(a) else None, b if math.isfinite(b) else None) for a, b in lims]
    got = reachable_mask(Q, L, blocked, pts[:, 0], pts[:, 1], limits=limits)
    lo = np.tile([s[0] for s in lims], (n, 1))
    hi = np.tile([s[1] for s in lims], (n, 1))
    d, _ = min_distance(np.full(n, L), np.tile(np.array(Q), (n, 1)), lo, hi, pts, free)
    # reachable_mask decides with tol·l = 1e-9·l; leave out the knife edges within 10x of it
    decided = (d <= 1e-10 * L) | (d >= 1e-8 * L)
    assert decided.sum() >= n - 2
    assert np.array_equal(got[decided], d[decided] <= 1e-10 * L)
    assert got[: n // 2].all()  # FK of admissible configurations is always inside


def test_workspace_cli_writes_png_and_prints_areas(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    workspace_cli.configure(parser)
    out = tmp_path / "ws.png"
    ns = parser.parse_args(["--grid", "120", "--out", str(out), "--limit", "2", "0", "1.5"])
    assert workspace_cli.main(ns) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    for m in MASKS:
        assert f"  {m} " in text
    # the printed AAA area equals the mask's (same grid), and BBB is a point (0)
    area = float(text.split("AAA")[1].split("mm")[0])
    assert area == pytest.approx(reachable_area(Q, L, (False,) * 3, limits=[None, (0.0, 1.5), None], n=120) * 1e6)
    assert " BBB         0.0 mm²" in text


def test_workspace_cli_rejects_q_outside_stops() -> None:
    parser = argparse.ArgumentParser()
    workspace_cli.configure(parser)
    assert workspace_cli.main(parser.parse_args(["--limit", "1", "1.0", "2.0"])) == 2


def test_fk_of_the_drawn_finger_is_the_tip() -> None:
    m3 = fk(Q, L)[2]
    assert reachable_mask(Q, L, (False,) * 3, np.array([m3[0]]), np.array([m3[1]]), limits=LIMS)[0]
