"""``calbench diagnose``'s figures, drawn to be read where diagnose.md embeds them (a reader sees them 800–1000 px
wide): :data:`WIDTH_IN` inches wide, so that each text keeps about its set size there, and no text under
:data:`MIN_FONT_PT`.

- ``diagnose-order``: the residuals of the paper's model against the row (file order), the sessions shaded
  alternately and each session's mean drawn over its rows (the Ljung–Box, runs and Kruskal–Wallis tests).
- ``diagnose-joints``: small multiples on one residual axis, :data:`COLUMNS` a row: the residuals against each joint
  angle and against the measured length, each with its medians in :data:`TREND_BINS` bins of equal counts (the
  trend a rank correlation sees) and its Spearman ρ and p (diagnose.md's tests; bold where ``p < alpha``), and a
  last panel with the residuals' distribution.

:func:`write_diagnose_figures` writes both (:func:`bench.reporting.figure_files.save`: only where their content
changed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.artist import Artist
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from scipy import stats

from bench.reporting.figure_files import save

WIDTH_IN = 9.0
"""The figures' width (inches): 1350 px at the saved 150 dpi, shown at about its own size in a report."""
MIN_FONT_PT = 9.0
"""The smallest text of these figures (the tick labels are 9.35 pt)."""
COLUMNS = 4
PANEL_HEIGHT_IN = 2.7
ORDER_HEIGHT_IN = 4.8
TREND_BINS = 10
ALPHA = 0.01
"""Where a test finds structure (``bench.tasks.diagnose.ALPHA``)."""
POINTS, TREND, SHADE = "tab:blue", "tab:orange", "0.9"
ORDER_TITLE = "{}: residuals of the paper's model against the sample order"
JOINTS_TITLE = "{}: residuals against each joint and the length"
RESIDUAL = "residual ΔL (mm)"


def _style():
    """Figs. 3–8's style (:mod:`bench.reporting.figures`): whitegrid, seaborn's notebook sizes × 0.85."""
    return sns.axes_style("whitegrid"), sns.plotting_context("notebook", font_scale=0.85)


def session_runs(sessions: tuple[str, ...], n: int) -> list[tuple[int, int, str]]:
    """``(start, stop, session)`` of each run of consecutive rows of one session; one run ``"all"`` without
    sessions."""
    if not sessions:
        return [(0, n, "all")]
    labels = np.asarray(sessions, dtype=object)
    starts = [0, *(np.flatnonzero(labels[1:] != labels[:-1]) + 1).tolist()]
    return [(start, stop, str(labels[start])) for start, stop in zip(starts, [*starts[1:], n])]


def figure_residual_order(residuals: np.ndarray, sessions: tuple[str, ...], title: str) -> Figure:
    """``calbench diagnose``: residuals against the sample order, the sessions shaded alternately with each session's
    mean over its rows (module docstring)."""
    n = len(residuals)
    runs = session_runs(sessions, n)
    means = pd.Series(residuals).groupby(list(sessions) if sessions else [0] * n).mean()
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(WIDTH_IN, ORDER_HEIGHT_IN), layout="constrained")
        ax = fig.subplots()
        for k, (start, stop, session) in enumerate(runs):
            if k % 2:
                ax.axvspan(start - 0.5, stop - 0.5, color=SHADE, linewidth=0, zorder=0)
            ax.hlines(means[session if sessions else 0], start - 0.5, stop - 0.5, color=TREND, linewidth=2.0,
                      zorder=3)
        ax.scatter(np.arange(n), residuals, s=8, linewidth=0, color=POINTS, alpha=0.7, zorder=2)
        ax.axhline(0.0, color="0.3", linewidth=0.8, zorder=1)
        ax.set(xlim=(-0.5, n - 0.5), xlabel="row (file order)", ylabel=RESIDUAL)
        ax.set_title(title)
        count = len(dict.fromkeys(sessions)) if sessions else 0
        handles: list[Artist] = [
            Line2D([], [], linestyle="none", marker="o", markersize=4, color=POINTS, label="a row"),
            Line2D([], [], color=TREND, linewidth=2.0, label="its session's mean" if count else "mean")]
        if count:
            handles.append(Patch(color=SHADE, label=f"{count} sessions, shaded alternately"))
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    return fig


def binned_medians(x: np.ndarray, y: np.ndarray, bins: int = TREND_BINS) -> tuple[np.ndarray, np.ndarray]:
    """The medians of ``x`` and of ``y`` in up to ``bins`` bins of ``x`` of about equal counts (bins that tied
    values of ``x`` would make empty merged); empty where ``x`` has fewer than three distinct values."""
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, bins + 1)))
    if len(np.unique(x)) < 3 or len(edges) < 3:
        return np.zeros(0), np.zeros(0)
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2)
    kept = [k for k in range(len(edges) - 1) if np.any(which == k)]
    return (np.array([np.median(x[which == k]) for k in kept]), np.array([np.median(y[which == k]) for k in kept]))


def _correlation_label(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[str, str]:
    """Spearman's ρ and p of ``y`` against ``x`` as a panel's label, and its weight (bold where ``p < alpha``)."""
    rho, p = stats.spearmanr(x, y)
    if not np.isfinite(rho):
        return "ρ undefined", "normal"
    p_text = "p < 1e-300" if p < 1e-300 else f"p = {p:.2g}"
    return f"ρ = {rho:+.2f}, {p_text}".replace("-", "\N{MINUS SIGN}"), "bold" if p < alpha else "normal"


def _scatter_panel(ax, x: np.ndarray, residuals: np.ndarray, label: str, alpha: float) -> None:
    ax.scatter(x, residuals, s=5, linewidth=0, color=POINTS, alpha=0.5)
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    centres, medians = binned_medians(x, residuals)
    ax.plot(centres, medians, color=TREND, marker="o", markersize=3.5, linewidth=1.6)
    text, weight = _correlation_label(x, residuals, alpha)
    ax.text(0.03, 0.97, text, transform=ax.transAxes, ha="left", va="top", fontsize=MIN_FONT_PT, fontweight=weight,
            bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "edgecolor": "none", "alpha": 0.85})
    ax.set_xlabel(label)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4))


def _distribution_panel(ax, residuals: np.ndarray) -> None:
    ax.hist(residuals, bins=30, orientation="horizontal", color=POINTS, alpha=0.7)
    ax.axhline(0.0, color="0.3", linewidth=0.8)
    ax.text(0.97, 0.97, f"RMS {math.sqrt(float(np.mean(residuals**2))):.3f} mm", transform=ax.transAxes, ha="right",
            va="top", fontsize=MIN_FONT_PT)
    ax.set_xlabel("rows")


def figure_residual_joints(residuals: np.ndarray, angles_deg: np.ndarray, lengths: np.ndarray, title: str,
                           alpha: float = ALPHA) -> Figure:
    """``calbench diagnose``: residuals against each joint angle and the measured length, small multiples on one
    residual axis with the residuals' distribution last (module docstring)."""
    columns = [(f"q{j + 1} (°)", angles_deg[:, j]) for j in range(angles_deg.shape[1])] + [("L (mm)", lengths)]
    panels = len(columns) + 1
    width = min(COLUMNS, panels)
    rows = math.ceil(panels / width)
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(WIDTH_IN, PANEL_HEIGHT_IN * rows + 0.6), layout="constrained")
        axes = fig.subplots(rows, width, sharey=True, squeeze=False)
        flat = axes.ravel()
        for ax, (label, values) in zip(flat, columns):
            _scatter_panel(ax, np.asarray(values, dtype=float), residuals, label, alpha)
        _distribution_panel(flat[len(columns)], residuals)
        for ax in flat[panels:]:
            fig.delaxes(ax)
        for ax in axes[:, 0]:
            ax.set_ylabel(RESIDUAL)
        fig.suptitle(title)
        handles = [Line2D([], [], linestyle="none", marker="o", markersize=4, color=POINTS, label="a row"),
                   Line2D([], [], color=TREND, marker="o", markersize=3.5, label=f"median in {TREND_BINS} bins"),
                   Line2D([], [], linestyle="none", label=f"Spearman ρ (bold: p < {alpha:g})")]
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
    return fig


def write_diagnose_figures(out: Path, name: str, residuals: np.ndarray, sessions: tuple[str, ...],
                           angles_deg: np.ndarray, lengths: np.ndarray) -> list[Path]:
    """``diagnose-order`` and ``diagnose-joints`` (PNG and SVG) of the data set ``name`` into ``out``; returns the
    paths."""
    return [*save(figure_residual_order(residuals, sessions, ORDER_TITLE.format(name)), out / "diagnose-order"),
            *save(figure_residual_joints(residuals, angles_deg, lengths, JOINTS_TITLE.format(name)),
                  out / "diagnose-joints")]
