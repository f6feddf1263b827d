"""The figure and the summary of the planned-against-random study (:mod:`bench.tasks.plan_study`), pure functions
of its study.csv: columns ``robot``, ``seed``, ``N``, ``selection`` (:data:`PLANNED`, the study's design;
:data:`RANDOM`; any other design by its name, e.g. ``d-optimal``), ``error_mm`` (the gauge-free position error over
the held-out poses) and ``status``.

One panel per robot: the median over the seeds of the error against ``N``, with the interquartile band, for each
selection; a logarithmic error axis. The summary gives, per robot and ``N``, the medians and each design's ratio
over random: the study's acceptance bar is a planned-over-random ratio of at most 0.7 at ``N`` = 30.
"""

from __future__ import annotations

import math

import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure

from bench.reporting.figures import plain_log_labels

PLANNED, RANDOM = "planned", "random"
LABELS = {PLANNED: "planned (I-optimal, greedy + exchange)", "d-optimal": "D-optimal, greedy + exchange",
          "i-optimal": "I-optimal, greedy + exchange", RANDOM: "random from the same candidates"}
"""The legend's words for each selection of study.csv (another selection is shown by its own name)."""
COLORS = {PLANNED: "tab:blue", "d-optimal": "tab:green", "i-optimal": "tab:purple", RANDOM: "tab:orange"}
REPORTED_N = 30
"""The ``N`` a panel's title quotes (the acceptance bar's)."""


def study_quantiles(frame: pd.DataFrame) -> pd.DataFrame:
    """Per robot, ``N`` and selection: the median and the quartiles of ``error_mm`` over the seeds (failed fits,
    NaN, left out) and the count of seeds behind them."""
    grouped = frame.dropna(subset=["error_mm"]).groupby(["robot", "N", "selection"], sort=False)["error_mm"]
    out = grouped.agg(median="median", q1=lambda v: v.quantile(0.25), q3=lambda v: v.quantile(0.75),
                      seeds="count")
    return out.reset_index()


def selections(frame: pd.DataFrame) -> list[str]:
    """The selections of study.csv's rows ``frame`` in the order shown: planned, the other designs (in the file's
    order), random."""
    found = list(dict.fromkeys(frame["selection"]))
    return [s for s in (PLANNED,) if s in found] + [s for s in found if s not in (PLANNED, RANDOM)] + \
        [s for s in (RANDOM,) if s in found]


def study_summary(frame: pd.DataFrame) -> dict:
    """``{robot: {N: {...}}}`` (JSON keys: ``N`` as text): ``planned_median_mm``, ``random_median_mm``, ``ratio``
    (planned over random), then for every other design ``<selection>_median_mm`` and ``<selection>_ratio`` (over
    random), and ``seeds`` (the fewest seeds behind a median)."""
    quantiles = study_quantiles(frame)
    shown = selections(frame)
    out: dict = {}
    for (robot, n), group in quantiles.groupby(["robot", "N"], sort=False):
        medians = dict(zip(group["selection"], group["median"]))
        random = medians.get(RANDOM, math.nan)

        def ratio(value: float) -> float:
            return value / random if random and math.isfinite(random) else math.nan

        entry: dict = {"random_median_mm": random}
        if PLANNED in medians:
            entry = {"planned_median_mm": medians[PLANNED], **entry, "ratio": ratio(medians[PLANNED])}
        for selection in shown:
            if selection not in (PLANNED, RANDOM) and selection in medians:
                entry[f"{selection}_median_mm"] = medians[selection]
                entry[f"{selection}_ratio"] = ratio(medians[selection])
        out.setdefault(str(robot), {})[str(int(n))] = {**entry, "seeds": int(group["seeds"].min())}
    return out


def panel_note(at: dict) -> str:
    """A panel title's last lines: the medians at :data:`REPORTED_N` over random's, planned first."""
    words = [f"{LABELS.get(key[:-len('_ratio')], key[:-len('_ratio')]).split(',')[0]} {value:.2f}x"
             for key, value in at.items() if key.endswith("_ratio") and math.isfinite(value)]
    lines = [f"median at N = {REPORTED_N} over random's ({at['random_median_mm']:.3g} mm):"]
    if "ratio" in at:
        words.insert(0, f"planned {at['ratio']:.2f}x ({at['planned_median_mm']:.3g} mm)")
    lines.append(", ".join(words))
    return "\n".join(lines)


def figure_plan_study(frame: pd.DataFrame) -> Figure:
    """The study's figure (module docstring) from study.csv's rows ``frame``."""
    quantiles = study_quantiles(frame)
    summary = study_summary(frame)
    robots = list(dict.fromkeys(frame["robot"]))
    with sns.axes_style("whitegrid"), sns.plotting_context("notebook", font_scale=0.85):
        fig = Figure(figsize=(5.6 * len(robots), 4.6), layout="constrained")
        axes = fig.subplots(1, len(robots), squeeze=False)[0]
        for ax, robot in zip(axes, robots):
            for selection in selections(frame):
                rows = quantiles[(quantiles["robot"] == robot) & (quantiles["selection"] == selection)]
                rows = rows.sort_values("N")
                color = COLORS.get(selection)
                ax.fill_between(rows["N"], rows["q1"], rows["q3"], color=color, alpha=0.15, linewidth=0)
                ax.plot(rows["N"], rows["median"], marker="o", markersize=4, color=color,
                        label=LABELS.get(selection, selection))
            ax.set_yscale("log")
            plain_log_labels(ax.yaxis)
            ax.set_xlabel("poses measured, N")
            ax.set_ylabel("gauge-free position error (mm)")
            at = summary.get(str(robot), {}).get(str(REPORTED_N))
            title = str(robot)
            if at is not None:
                title += "\n" + panel_note(at)
            ax.set_title(title)
            ax.legend(loc="upper right", fontsize="small")
        seeds = int(frame["seed"].nunique())
        fig.suptitle(f"Calibration error against the number of poses, by how the poses were chosen\n(median and "
                     f"interquartile band over {seeds} seeds; RMS error over held-out poses after rigid alignment)",
                     fontsize="medium")
    return fig
