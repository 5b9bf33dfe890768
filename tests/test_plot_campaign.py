"""campaign.png's content, read from the figure's artists (real matplotlib, Agg): each cell coloured by its
case's worst tip error on one colour bar (mm) spanning the campaign's errors, its outcome a mark that the
legend names. The rows are campaign rows (the dicts `cangrip campaign` writes to campaign.json) made here, so
that every outcome and an error row occur (tests/test_campaign.py runs a real campaign and checks its PNG)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.image import AxesImage
from matplotlib.lines import Line2D

from cangrip.hil_sim.campaign import BUS_KINDS, OUTCOMES, heatmap_figure, plot_heatmap


def _rows() -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for k, (f, j, t) in enumerate(itertools.product((1, 2, 3), (1, 2, 3), (0.5, 1.2))):
        outcome = OUTCOMES[k % (len(OUTCOMES) - 1)]
        rows.append({"case": f"seize F{f} J{j} @ {t:.2f} s", "kind": "seize", "finger": f, "joint": j, "at_s": t,
                     "rate": 0.0, "outcome": outcome, "decisions": "continue" if k % 3 else "",
                     "tip_err_max_m": 1e-4 * (1 + k) + 1e-6 * k * k, "error": ""})
    for k, (kind, rate) in enumerate(itertools.product(BUS_KINDS, (0.02, 0.1))):
        broken = k == 3
        rows.append({"case": f"{kind} {rate:g}", "kind": kind, "finger": 0, "joint": 0, "at_s": 0.0, "rate": rate,
                     "outcome": "error" if broken else "carried", "decisions": "",
                     "tip_err_max_m": math.nan if broken else 2.5e-4 + 7e-5 * k, "error": "boom" if broken else ""})
    return rows


@pytest.fixture(scope="module")
def figure() -> Any:
    return heatmap_figure(_rows())


def _panels(fig: Any) -> list[Any]:
    return [ax for ax in fig.axes if ax.images]


def test_one_colour_bar_in_mm_over_the_campaigns_errors(figure: Any) -> None:
    errs_mm = [r["tip_err_max_m"] * 1e3 for r in _rows() if math.isfinite(r["tip_err_max_m"])]
    bars = [ax for ax in figure.axes if ax not in _panels(figure)]
    assert len(bars) == 1
    assert "mm" in bars[0].get_ylabel() and "tip error" in bars[0].get_ylabel()
    lo, hi = bars[0].get_ylim()
    assert lo == pytest.approx(min(errs_mm)) and hi == pytest.approx(max(errs_mm))
    images: list[AxesImage] = [ax.images[0] for ax in _panels(figure)]
    assert len(images) == 2 and all(im.norm is images[0].norm for im in images)  # one scale for both panels


def test_each_cell_is_its_cases_error(figure: Any) -> None:
    rows = _rows()
    seize_ax, bus_ax = _panels(figure)
    for ax, sel in ((seize_ax, [r for r in rows if r["kind"] == "seize"]),
                    (bus_ax, [r for r in rows if r["kind"] != "seize"])):
        grid = np.ma.filled(ax.images[0].get_array().astype(float), np.nan)
        ylabels = [t.get_text() for t in ax.get_yticklabels()]
        xlabels = [t.get_text() for t in ax.get_xticklabels()]
        for r in sel:
            row = f"F{r['finger']} J{r['joint']}" if r["kind"] == "seize" else r["kind"]
            col = f"{r['at_s']:.2f} s" if r["kind"] == "seize" else f"{r['rate']:g}"
            cell = grid[ylabels.index(row), xlabels.index(col)]
            want = r["tip_err_max_m"] * 1e3
            assert (math.isnan(cell) and math.isnan(want)) or cell == pytest.approx(want), (r["case"], cell)
    # the colours differ with the error: the least and the largest error are not the same colour
    im = seize_ax.images[0]
    colours = im.cmap(im.norm(np.array([im.norm.vmin, im.norm.vmax])))
    assert not np.allclose(colours[0], colours[1])


def test_each_outcome_is_a_mark_the_legend_names(figure: Any) -> None:
    (legend,) = figure.legends
    names = {h.get_marker(): t.get_text() for h, t in zip(legend.legend_handles, legend.get_texts(), strict=True)}
    assert sorted(names.values()) == sorted(OUTCOMES) and len(names) == len(OUTCOMES)  # one distinct mark each
    rows = _rows()
    seize_ax, bus_ax = _panels(figure)
    for ax, sel in ((seize_ax, [r for r in rows if r["kind"] == "seize"]),
                    (bus_ax, [r for r in rows if r["kind"] != "seize"])):
        ylabels = [t.get_text() for t in ax.get_yticklabels()]
        xlabels = [t.get_text() for t in ax.get_xticklabels()]
        marks: list[Line2D] = [ln for ln in ax.lines if ln.get_marker() in names]
        for r in sel:
            row = f"F{r['finger']} J{r['joint']}" if r["kind"] == "seize" else r["kind"]
            col = f"{r['at_s']:.2f} s" if r["kind"] == "seize" else f"{r['rate']:g}"
            i, j = ylabels.index(row), xlabels.index(col)
            here = [m for m in marks if abs(np.asarray(m.get_xdata(), dtype=float)[0] - j) < 0.5
                    and abs(np.asarray(m.get_ydata(), dtype=float)[0] - i) < 0.5]
            assert len(here) == 1, r["case"]
            assert names[here[0].get_marker()] == r["outcome"], r["case"]


def test_plot_heatmap_writes_a_png(tmp_path: Path) -> None:
    plot_heatmap(_rows(), tmp_path / "campaign.png")
    assert (tmp_path / "campaign.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
