"""The figure and the summary of the planned-against-random study (:mod:`bench.tasks.plan_study`), pure functions
of its study.csv: columns ``robot``, ``seed``, ``N``, ``selection`` (:data:`PLANNED` or :data:`RANDOM`),
``error_mm`` (the gauge-free position error over the held-out poses) and ``status``.

One panel per robot: the median over the seeds of the error against ``N``, with the interquartile band, for the
planned and for the random poses; a logarithmic error axis. The summary gives, per robot and ``N``, both medians
and their ratio (planned over random): the study's acceptance bar is a ratio of at most 0.7 at ``N`` = 30.
"""

from __future__ import annotations

import math

import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from bench.reporting.figures import plain_log_labels

PLANNED, RANDOM = "planned", "random"
LABELS = {PLANNED: "planned (D-optimal, greedy + exchange)", RANDOM: "random from the same candidates"}
COLORS = {PLANNED: "tab:blue", RANDOM: "tab:orange"}
REPORTED_N = 30
"""The ``N`` a panel's title quotes (the acceptance bar's)."""


def study_quantiles(frame: pd.DataFrame) -> pd.DataFrame:
    """Per robot, ``N`` and selection: the median and the quartiles of ``error_mm`` over the seeds (failed fits,
    NaN, left out) and the count of seeds behind them."""
    grouped = frame.dropna(subset=["error_mm"]).groupby(["robot", "N", "selection"], sort=False)["error_mm"]
    out = grouped.agg(median="median", q1=lambda v: v.quantile(0.25), q3=lambda v: v.quantile(0.75),
                      seeds="count")
    return out.reset_index()


def study_summary(frame: pd.DataFrame) -> dict:
    """``{robot: {N: {"planned_median_mm", "random_median_mm", "ratio", "seeds"}}}`` (JSON keys: ``N`` as text)."""
    quantiles = study_quantiles(frame)
    out: dict = {}
    for (robot, n), group in quantiles.groupby(["robot", "N"], sort=False):
        medians = dict(zip(group["selection"], group["median"]))
        planned, random = medians.get(PLANNED, math.nan), medians.get(RANDOM, math.nan)
        out.setdefault(str(robot), {})[str(int(n))] = {
            "planned_median_mm": planned, "random_median_mm": random,
            "ratio": planned / random if random and math.isfinite(random) else math.nan,
            "seeds": int(group["seeds"].min())}
    return out


def figure_plan_study(frame: pd.DataFrame) -> Figure:
    """The study's figure (module docstring) from study.csv's rows ``frame``."""
    quantiles = study_quantiles(frame)
    summary = study_summary(frame)
    robots = list(dict.fromkeys(frame["robot"]))
    with sns.axes_style("whitegrid"), sns.plotting_context("notebook", font_scale=0.85):
        fig = Figure(figsize=(5.2 * len(robots), 4.2), layout="constrained")
        axes = fig.subplots(1, len(robots), squeeze=False)[0]
        for ax, robot in zip(axes, robots):
            for selection in (PLANNED, RANDOM):
                rows = quantiles[(quantiles["robot"] == robot) & (quantiles["selection"] == selection)]
                rows = rows.sort_values("N")
                ax.fill_between(rows["N"], rows["q1"], rows["q3"], color=COLORS[selection], alpha=0.2, linewidth=0)
                ax.plot(rows["N"], rows["median"], marker="o", markersize=4, color=COLORS[selection],
                        label=LABELS[selection])
            ax.set_yscale("log")
            plain_log_labels(ax.yaxis)
            ax.set_xlabel("poses measured, N")
            ax.set_ylabel("gauge-free position error (mm)")
            at = summary.get(str(robot), {}).get(str(REPORTED_N))
            title = str(robot)
            if at is not None:
                title += (f"\nmedian at N = {REPORTED_N}: {at['planned_median_mm']:.3g} vs "
                          f"{at['random_median_mm']:.3g} mm ({at['ratio']:.2f}x)")
            ax.set_title(title)
            ax.legend(loc="upper right", fontsize="small")
        seeds = int(frame["seed"].nunique())
        fig.suptitle(f"Calibration error against the number of poses, planned and random\n(median and "
                     f"interquartile band over {seeds} seeds; RMS error over held-out poses after rigid alignment)",
                     fontsize="medium")
    return fig
