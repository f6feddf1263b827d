"""The paper's Figs. 3–5 and Figs. 6–8 beyond it, from a run folder's raw records, drawn by
seaborn into PNG and SVG.

- Fig. 3: validation RMSE, MAE (the paper's "Std", eq. 32), Max and time per method (four
  panels); diamond = mean over the successful cases, bar = their sample sd (seaborn's
  ``errorbar="sd"``, ddof = 1, as in Table 6), dots = the cases, on axes that span the data.
  Figs. 4, 6 and 7 give each method its own dash as well as its colour, so no line hides another.
- Fig. 4: validation RMSE of the best-so-far parameters against the iteration, mean
  over the successful cases, one line per method. A case that stopped early holds
  its final value afterwards (its best-so-far does not change), so the mean does not
  jump when cases drop out. Logarithmic y axis by default.
- Fig. 5: validation residuals ΔL per method pooled over the successful cases, the
  uncalibrated baseline first: box (quartiles, whiskers 1.5 IQR) with every residual
  as a dot; panel (a) baseline and methods on one scale, panel (b) the calibrated
  methods alone so their spread stays readable.

- Fig. 6: the optimality gap ``f / f* − 1`` of the best-so-far training objective against the evaluations spent (a
  Jacobian row counted as its ``p`` columns, the budget rule's unit) and against the CPU seconds (the work, which
  an iteration measures differently per method), median over cases, log-log. The accuracy against the validation
  rows (Fig. 4) and against a known truth (the records) are apart from it: a profile of the objective measures the
  optimizer, not the model.
- Fig. 7: COCO's runtime ECDF: the share of (case, target) pairs whose gap target (1 … 1e-6) the best-so-far
  objective has reached, against the evaluations spent.
- Fig. 8: critical-difference diagram (Friedman + Nemenyi post-hoc, scikit-posthocs).

``calbench identify`` and ``calbench calibrate`` draw the correlation matrix of the estimates as a
heat map (:func:`figure_correlation`); ``calbench diagnose`` the residuals against the sample order
and against each joint (:func:`figure_residual_order`, :func:`figure_residual_joints`, drawn in
:mod:`bench.reporting.diagnose_figures` and named here too).

Figures are built on :class:`matplotlib.figure.Figure` objects (no pyplot state, the
Agg renderer for PNG), styled inside seaborn context managers so nothing global changes.
"""

from __future__ import annotations

import functools
import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter, LogFormatter, LogLocator, NullFormatter

from bench.reporting.diagnose_figures import figure_residual_joints as figure_residual_joints
from bench.reporting.diagnose_figures import figure_residual_order as figure_residual_order
from bench.reporting.figure_files import DPI as DPI
from bench.reporting.figure_files import save as save
from bench.reporting.stop_rule_robustness import best_known
from bench.reporting.tables import BEFORE, RUN_FILES, Run, labels, load_run, method_order, successful
from bench.reporting.verdicts import EQUIVALENT, UNDECIDED, Verdicts, verdict_of

BASELINE_COLOR = (0.85, 0.85, 0.85)  # lighter than tab10's grey
FIG3_PANELS = (("rmse", "(a) RMSE (mm)"), ("mae", '(b) MAE = paper "Std" (mm)'),
               ("max", "(c) Max (mm)"), ("seconds", "(d) Time per case (s)"))


def palette(records: pd.DataFrame) -> dict[str, tuple]:
    """Method label → colour, the same in every figure; the baseline light grey."""
    names = labels(records)
    calibrated = [names[m] for m in method_order(records) if m != BEFORE]
    colors = sns.color_palette("tab10" if len(calibrated) <= 10 else "husl", len(calibrated))
    return {names[BEFORE]: BASELINE_COLOR, **dict(zip(calibrated, colors))}


def _style():
    return sns.axes_style("whitegrid"), sns.plotting_context("notebook", font_scale=0.85)


SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


class PlainLogFormatter(LogFormatter):
    """Labels of a log axis in plain text: the ticks matplotlib's default (``LogFormatterSciNotation``) labels,
    a power of ten from 10² up or 10⁻² down written as ``10`` with a superscript exponent, any other value as
    ``%g``. The default writes mathtext (``$\\mathdefault{2.1\\times10^{0}}$``), whose parser was 40 % of the time
    of drawing Figs. 6 and 7."""

    def _num_to_string(self, x, vmin, vmax):
        exponent = round(math.log10(x)) if x > 0 else 0
        if abs(exponent) >= 2 and math.isclose(x, 10.0**exponent):
            return "10" + str(exponent).translate(SUPERSCRIPT)
        return f"{x:g}"


def plain_log_labels(*axes) -> None:
    """:class:`PlainLogFormatter` on the major and minor ticks of each log ``axes`` (``ax.xaxis``, ``ax.yaxis``)."""
    for axis in axes:
        axis.set_major_formatter(PlainLogFormatter())
        axis.set_minor_formatter(PlainLogFormatter(labelOnlyBase=False))


def top_title(ax, title: str) -> None:
    """``title`` at the top of ``ax`` (``y = 1``, matplotlib's place for it above an axes with nothing drawn on
    top), not placed automatically: the automatic placement measures every tick label of the axes at each draw
    (results/README.md); Figs. 3–7 come out the same bytes. Fig. 8, whose axis is on top, keeps it."""
    ax.set_title(title, y=1.0)


def figure3(records: pd.DataFrame) -> Figure:
    """Four panels of RMSE, MAE, Max and time per calibrated method: a diamond at the mean over the cases, a bar of
    ± 1 sd (ddof = 1) and the cases as dots, on an axis that spans the data rather than starting at 0 (bars from 0
    hid differences of hundredths of a mm between methods of about 2 mm)."""
    names, colors = labels(records), palette(records)
    ok = successful(records[records["method"] != BEFORE]).assign(label=lambda f: f["method"].map(names))
    order = [names[m] for m in method_order(records) if m != BEFORE]
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(11, 1.6 + 0.75 * len(order)), layout="constrained")
        axes = fig.subplots(2, 2, sharey=True)
        for ax, (metric, title) in zip(axes.flat, FIG3_PANELS):
            sns.stripplot(data=ok, y="label", x=metric, order=order, color="black", size=3, alpha=0.45,
                          jitter=0.15, ax=ax)
            sns.pointplot(data=ok, y="label", x=metric, hue="label", order=order, hue_order=order, palette=colors,
                          errorbar="sd", capsize=0.3, markers="D", markersize=7, linestyle="none",
                          err_kws={"linewidth": 1.6}, legend=False, ax=ax)
            ax.set(xlabel="", ylabel="")
            top_title(ax, title)
        fig.suptitle("Fig. 3. Validation accuracy and time per method "
                     "(diamond: mean over cases, bar: ± sd, dots: cases; axes span the data)")
    return fig


def convergence_curves(traces: pd.DataFrame, records: pd.DataFrame) -> pd.DataFrame:
    """Mean validation RMSE per method and iteration over the successful cases.

    Returns ``method, iteration, val_rmse, cases`` (``cases``: how many were still
    running at that iteration); each case's trace is held at its last value up to the
    method's longest trace. Raises if an iteration repeats within a case (the harness
    numbers iterations across the stages of a cascade).
    """
    ok = successful(records)[["method", "case"]]
    traces = traces.merge(ok, on=["method", "case"])
    repeated = traces.duplicated(["method", "case", "iteration"])
    if repeated.any():
        first = traces[repeated].iloc[0]
        raise ValueError(f"traces.csv: iteration {first['iteration']} repeats for method {first['method']!r}, "
                         f"case {first['case']}; expected one row per iteration, numbered across stages")
    curves = []
    for method, trace in traces.groupby("method", sort=False):
        by_case = trace.pivot(index="iteration", columns="case", values="val_rmse")  # (iterations, cases)
        steps = pd.RangeIndex(0, int(by_case.index.max()) + 1, name="iteration")
        running = by_case.reindex(steps).notna().sum(axis=1)
        held = by_case.reindex(steps).ffill()
        curves.append(pd.DataFrame({"method": method, "iteration": steps, "val_rmse": held.mean(axis=1).to_numpy(),
                                    "cases": running.to_numpy()}))
    columns = ["method", "iteration", "val_rmse", "cases"]
    return pd.concat(curves, ignore_index=True)[columns] if curves else pd.DataFrame(columns=columns)


def figure4(traces: pd.DataFrame, records: pd.DataFrame, log_y: bool = True) -> Figure:
    """Mean validation RMSE of the best-so-far parameters against the iteration, one line per method."""
    names, colors = labels(records), palette(records)
    curves = convergence_curves(traces, records).assign(label=lambda f: f["method"].map(names))
    order = [names[m] for m in method_order(records) if m != BEFORE and names[m] in set(curves["label"])]
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(9, 5.2), layout="constrained")
        ax = fig.subplots()
        sns.lineplot(data=curves, x="iteration", y="val_rmse", hue="label", hue_order=order, palette=colors,
                     style="label", style_order=order, linewidth=1.8, ax=ax)  # dashes: no line hides another
        if log_y and len(curves):
            ax.set_yscale("log")
            decades = np.log10(curves["val_rmse"].max() / curves["val_rmse"].min())
            ticks = (1.0, 1.5, 2.0, 3.0, 5.0, 7.0) if decades < 1.5 else (1.0, 2.0, 5.0)  # labelled ticks per decade
            ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=ticks))
            ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set(xlabel="iteration", ylabel="validation RMSE (mm)")
        top_title(ax, "Fig. 4. Training progress: validation RMSE of the best-so-far parameters (mean over cases)")
        ax.legend(title="method", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return fig


def figure5(residuals: pd.DataFrame, records: pd.DataFrame) -> Figure:
    """Validation residuals per method: (a) baseline and methods on one scale, (b) the methods zoomed."""
    names, colors = labels(records), palette(records)
    ok = successful(records)[["method", "case"]]
    data = residuals.merge(ok, on=["method", "case"]).assign(label=lambda f: f["method"].map(names))
    order = [names[m] for m in method_order(records) if names[m] in set(data["label"])]
    calibrated = [label for label in order if label != names[BEFORE]]
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(max(7.0, 1.5 + 0.85 * len(order)), 9.0), layout="constrained")
        axes = fig.subplots(2, 1)
        panels = (("(a) before and after, one scale", data, order),
                  ("(b) after calibration, zoomed", data[data["label"].isin(calibrated)], calibrated))
        for ax, (title, frame, panel_order) in zip(axes, panels):
            with warnings.catch_warnings():  # seaborn 0.13 passes matplotlib >= 3.11 the deprecated ``vert``
                warnings.filterwarnings("ignore", message="vert: bool was deprecated", category=DeprecationWarning)
                sns.boxplot(data=frame, x="label", y="residual", hue="label", order=panel_order,
                            hue_order=panel_order, palette=colors, showfliers=False, width=0.6, legend=False, ax=ax)
            sns.stripplot(data=frame, x="label", y="residual", order=panel_order, color="black", size=2.5,
                          alpha=0.5, jitter=0.2, ax=ax)
            ax.axhline(0.0, color="black", linewidth=0.8)
            ax.set(xlabel="", ylabel="validation residual ΔL (mm)")
            top_title(ax, title)
            ax.tick_params(axis="x", labelrotation=35)
            for tick in ax.get_xticklabels():
                tick.set_horizontalalignment("right")
        fig.suptitle("Fig. 5. Validation residuals ΔL per method, all successful cases "
                     "(box: quartiles, dots: residuals)")
    return fig


def best_so_far_gaps(traces: pd.DataFrame, records: pd.DataFrame, best: pd.Series) -> pd.DataFrame:
    """The traces of the successful cells with ``gap``: the optimality gap ``f / f* − 1`` of the best-so-far training
    objective (``best``: the case's best known ``f*``, :func:`bench.reporting.stop_rule_robustness.best_known`),
    at least :data:`GAP_FLOOR`."""
    ok = successful(records)[["method", "case"]]
    traces = traces.merge(ok, on=["method", "case"]).sort_values(["method", "case", "iteration"])
    so_far = traces.groupby(["method", "case"], sort=False)["train_loss"].cummin()
    gap = so_far / traces["case"].map(best).astype(float) - 1
    return traces.assign(gap=gap.clip(lower=GAP_FLOOR)).dropna(subset=["gap"])


def work_curves(traces: pd.DataFrame, records: pd.DataFrame, work: str = "cost", value: str = "val_rmse"
                ) -> pd.DataFrame:
    """``value`` (a column of ``traces``: the validation RMSE of the best-so-far parameters, or their ``gap``) against
    the work done, per method: ``work`` is ``"cost"`` (evaluations spent, a Jacobian row counted as its ``p``
    columns) or ``"seconds"`` (CPU time). The median over the successful cases on a common log-spaced grid (each
    case held at its last value past its end, and at its start before its first iteration). Returns ``method,
    <work>, <value>``; methods that kept no such trace are left out."""
    empty = pd.DataFrame(columns=["method", work, value])
    if work not in traces.columns:  # a folder written before the work traces existed
        return empty
    ok = successful(records)[["method", "case"]]
    traces = traces.merge(ok, on=["method", "case"]).dropna(subset=[work, value])
    traces = traces[traces[work] > 0]
    if traces.empty:
        return empty
    grid = np.geomspace(traces[work].min(), traces[work].max(), 60)
    curves = []
    for method, trace in traces.groupby("method", sort=False):
        per_case = []
        for _, one in trace.groupby("case"):
            one = one.sort_values(work)
            at = np.searchsorted(one[work].to_numpy(), grid, side="right") - 1
            per_case.append(one[value].to_numpy()[np.clip(at, 0, None)])
        curves.append(pd.DataFrame({"method": method, work: grid, value: np.median(per_case, axis=0)}))
    return pd.concat(curves, ignore_index=True)


def figure_work(traces: pd.DataFrame, records: pd.DataFrame, best: pd.Series) -> Figure:
    """Fig. 6: the optimality gap of the best-so-far training objective against the work done, (a) evaluations (a
    Jacobian row counted as its ``p`` columns, the budget rule's unit) and (b) CPU seconds, not iterations."""
    names, colors = labels(records), palette(records)
    gaps = best_so_far_gaps(traces, records, best)
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(13, 5.2), layout="constrained")
        axes = fig.subplots(1, 2, sharey=True)
        panels = (("cost", "(a) evaluations spent (a Jacobian row counted as its p columns)"),
                  ("seconds", "(b) CPU time (s)"))
        for ax, (work, xlabel) in zip(axes, panels):
            curves = work_curves(gaps, records, work, "gap").assign(label=lambda f: f["method"].map(names))
            order = [names[m] for m in method_order(records) if m != BEFORE and names[m] in set(curves["label"])]
            if len(curves):
                sns.lineplot(data=curves, x=work, y="gap", hue="label", hue_order=order, palette=colors,
                             style="label", style_order=order, linewidth=1.8, ax=ax, legend=work == "seconds")
                ax.set_xscale("log")
                ax.set_yscale("log")
                plain_log_labels(ax.xaxis, ax.yaxis)
            ax.set(xlabel=xlabel, ylabel=f"optimality gap f / f* − 1 (≤ {GAP_FLOOR:g} drawn at it)")
            if work == "seconds" and len(curves):
                ax.legend(title="method", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        fig.suptitle("Fig. 6. Optimality gap of the best-so-far training objective against the work done "
                     "(median over cases)")
    return fig


def method_legend_outside(ax) -> None:
    """The seaborn legend of ``ax`` titled "method", outside the axes on the right, without a frame."""
    legend = ax.get_legend()
    if legend is not None:
        legend.set_title("method")
        legend.set_bbox_to_anchor((1.01, 1.0))
        legend.set_loc("upper left")
        legend.set_frame_on(False)


GAP_FLOOR = 1e-9  # objective ratios within this of 1 are drawn at it (a log axis has no 0)
GAP_TARGETS = tuple(10.0 ** -k for k in range(7))
"""Fig. 7's targets of the optimality gap ``f / f* − 1``: 1, 0.1, …, 1e-6 (COCO's runtime ECDF takes a ladder of
targets per problem; 1e-6 is where the objective's own rounding and the stop rules' tolerances begin)."""


def target_runtimes(gaps: pd.DataFrame) -> pd.DataFrame:
    """Per method, case and target of :data:`GAP_TARGETS`: ``cost``, the evaluations (a Jacobian row as its ``p``
    columns) after which its best-so-far gap first reached the target, ``inf`` if it never did (``gaps``: of
    :func:`best_so_far_gaps`)."""
    rows: list[dict] = []
    if "cost" not in gaps.columns:  # a folder written before the work traces existed
        return pd.DataFrame(rows, columns=["method", "case", "target", "cost"])
    for (method, case), trace in gaps.dropna(subset=["cost"]).groupby(["method", "case"], sort=False):
        trace = trace.sort_values("cost")
        for target in GAP_TARGETS:
            reached = trace.loc[trace["gap"] <= target, "cost"]
            rows.append({"method": method, "case": case, "target": target,
                         "cost": float(reached.iloc[0]) if len(reached) else math.inf})
    return pd.DataFrame(rows, columns=["method", "case", "target", "cost"])


def figure_runtime_ecdf(traces: pd.DataFrame, records: pd.DataFrame, best: pd.Series) -> Figure:
    """Fig. 7: COCO's runtime ECDF: per method, the share of its (case, target) pairs (:data:`GAP_TARGETS`) whose
    target gap the best-so-far training objective has reached, against the evaluations spent (a Jacobian row as its
    ``p`` columns); a pair never reached (or a failed case) never counts."""
    names, colors = labels(records), palette(records)
    gaps = best_so_far_gaps(traces, records, best)
    runtimes = target_runtimes(gaps)
    spent = gaps.loc[gaps["cost"] > 0, "cost"] if "cost" in gaps.columns else pd.Series(dtype=float)
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(9, 5.2), layout="constrained")
        ax = fig.subplots()
        if len(runtimes) and len(spent):
            grid = np.geomspace(spent.min(), spent.max(), 200)  # the whole range of the work the methods spent
            pairs = len(GAP_TARGETS) * records.loc[records["method"] != BEFORE, "case"].nunique()
            curves = pd.concat([pd.DataFrame({"label": names[m], "cost": grid,
                                              "share": (one["cost"].to_numpy()[None] <= grid[:, None]).sum(1) / pairs})
                                for m, one in runtimes.groupby("method", sort=False)], ignore_index=True)
            order = [names[m] for m in method_order(records) if m != BEFORE and names[m] in set(curves["label"])]
            sns.lineplot(data=curves, x="cost", y="share", hue="label", hue_order=order, palette=colors,
                         style="label", style_order=order, linewidth=1.8, drawstyle="steps-post", ax=ax)
            ax.set_xscale("log")
            plain_log_labels(ax.xaxis)
            method_legend_outside(ax)
        ax.set(xlabel="evaluations spent (a Jacobian row counted as its p columns)", ylim=(0, 1.02),
               ylabel="share of (case, target) pairs reached")
        top_title(ax, f"Fig. 7. Runtime ECDF: {len(GAP_TARGETS)} targets of f / f* − 1 (1 … {GAP_TARGETS[-1]:g}) "
                      f"per case, reached against the evaluations")
    return fig


CD_TITLE = ("Fig. 8. Critical difference: average rank by validation RMSE (1 = best);\n"
            "a bar joins methods not significantly different (Friedman + Nemenyi, α = 0.05)")


def figure_critical_difference(records: pd.DataFrame, title: str = CD_TITLE, verdicts: Verdicts | None = None
                               ) -> Figure:
    """Fig. 8: critical-difference diagram of the calibrated methods' average ranks by validation RMSE (cases where
    all succeeded). With ``verdicts`` (a run's :class:`bench.reporting.verdicts.Verdicts`) the ranks are those of the
    case medians over the repeats and a bar joins methods that no verdict at the practical margin tells apart (each
    pair of the group equivalent or undecided): the groups of report.md's verdict section. Without (a sweep, which
    passes its problems as ``case``), a bar joins methods the Nemenyi post-hoc test of the Friedman test does not
    tell apart at α = 0.05 (scikit-posthocs)."""
    # deferred: scikit-posthocs (and statsmodels) only for the critical-difference diagram
    import scikit_posthocs as sp

    names, colors = labels(records), palette(records)
    methods = [m for m in method_order(records) if m != BEFORE]
    table = successful(records).pivot(index="case", columns="method", values="rmse").reindex(columns=methods)
    table = table.dropna().rename(columns=names)
    if verdicts is not None:
        ranks, apart = _verdict_groups(verdicts, [m for m in methods if m in verdicts.ranks.index], names)
        title = (f"Fig. 8. Average rank by validation RMSE (1 = best; case medians over the repeats);\n"
                 f"a bar joins methods no verdict at δ = {verdicts.margin.mm * 1000:.1f} µm tells apart "
                 f"(equivalent or undecided)")
    else:
        ranks = table.rank(axis=1).mean()
        apart = sp.posthoc_nemenyi_friedman(table.to_numpy()) if table.shape[0] >= 2 and table.shape[1] >= 3 else None
        if apart is not None:
            apart.index = apart.columns = table.columns
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(9, 3.6), layout="constrained")
        ax = fig.subplots()
        if apart is not None and len(ranks) >= 3 and table.shape[0] >= 2:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sp.critical_difference_diagram(ranks, apart, ax=ax, label_fmt_left="{label} ({rank:.2f})",
                                               label_fmt_right="({rank:.2f}) {label}",
                                               color_palette={label: colors[label] for label in ranks.index})
        else:
            ax.text(0.5, 0.5, "needs at least three methods and two cases where all succeeded", ha="center")
            ax.set_axis_off()
        ax.set_title(title)
    return fig


def _verdict_groups(verdicts: Verdicts, methods: list[str],
                    names: dict[str, str]) -> tuple[pd.Series, pd.DataFrame | None]:
    """The average ranks of ``methods`` (labelled) and a matrix in the form of p-values that
    ``scikit_posthocs.critical_difference_diagram`` joins: 1 for a pair no verdict decides, 0 for a decided one."""
    ranks = verdicts.ranks["rank"].reindex(methods).rename(index=names)
    if len(methods) < 3:
        return ranks, None
    undecided = [[1.0 if a == b or verdict_of(verdicts.pairs, a, b) in (EQUIVALENT, UNDECIDED) else 0.0
                  for b in methods] for a in methods]
    labelled = [names[m] for m in methods]
    return ranks, pd.DataFrame(undecided, index=labelled, columns=labelled)


def figure_correlation(ident, title: str) -> Figure:
    """The correlation matrix of the estimates (``ident``: a
    :class:`kinematics.identifiability.Identifiability`) as a heat map, −1 blue to +1 red;
    unidentifiable parameters (no variance) left blank."""
    corr = pd.DataFrame(ident.correlation, index=list(ident.names), columns=list(ident.names))
    with sns.axes_style("white"), sns.plotting_context("notebook", font_scale=0.85):
        size = 3.0 + 0.28 * ident.p
        fig = Figure(figsize=(size + 1.0, size), layout="constrained")
        ax = fig.subplots()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PendingDeprecationWarning)  # seaborn's cmap.set_bad
            sns.heatmap(corr, ax=ax, vmin=-1.0, vmax=1.0, center=0.0, cmap="vlag", square=True, mask=corr.isna(),
                        cbar_kws={"label": "correlation", "shrink": 0.7}, xticklabels=True, yticklabels=True)
        ax.set_title(title)
    return fig


RUN_FIGURES = ("fig3", "fig4", "fig5", "fig6", "fig7", "fig8")
"""The figures of a run folder, in the order they are drawn (:func:`draw`)."""
FIGURE_SEED = 0
"""Seeds the jitter of the strip plots (:func:`draw`)."""


def draw(run: Run, name: str, log_y: bool = True, margin: float | None = None) -> Figure:
    """One of :data:`RUN_FIGURES` of ``run``; ``margin``: Fig. 8's practical margin in mm (default: the run's, as
    report.md's verdicts). The strip plots' jitter (seaborn draws it from numpy's global generator) is seeded per
    figure and the generator restored, so a figure is the same wherever it is drawn."""
    state = np.random.get_state()
    np.random.seed(FIGURE_SEED)
    try:
        return _builders(run, log_y, margin)[name]()
    finally:
        np.random.set_state(state)


def _builders(run: Run, log_y: bool, margin: float | None) -> dict:
    return {"fig3": lambda: figure3(run.records),
            "fig4": lambda: figure4(run.traces, run.records, log_y),
            "fig5": lambda: figure5(run.residuals, run.records),
            "fig6": lambda: figure_work(run.traces, run.records, best_known(run.all_records, run.optimum)),
            "fig7": lambda: figure_runtime_ecdf(run.traces, run.records, best_known(run.all_records, run.optimum)),
            "fig8": lambda: figure_critical_difference(run.records, verdicts=Verdicts.of(run, margin))}


def write_figures(run: Run, out_dir: str | Path, log_y: bool = True, margin: float | None = None) -> list[Path]:
    """Writes Figs. 3–8 as PNG and SVG into ``out_dir`` (``margin``: as for :func:`draw`); returns the paths."""
    return [path for name in RUN_FIGURES for path in save(draw(run, name, log_y, margin), Path(out_dir) / name)]


def write_figure(run_dir: str | Path, name: str, log_y: bool = True) -> list[Path]:
    """Reads the run folder ``run_dir`` and writes its figure ``name`` into it (a task for a figure worker,
    :class:`bench.experiment.processes.FigureWorkers`). A worker that draws several figures of a run reads it once, as
    :func:`write_figures` does (:func:`_read_run`)."""
    folder = Path(run_dir)
    return save(draw(_read_run(folder, _stamp(folder)), name, log_y), folder / name)


def _stamp(folder: Path) -> tuple:
    """The size and modification time of each file of ``folder`` that :func:`bench.reporting.tables.load_run` reads: a
    rewritten one is another run (the figures and tables written meanwhile are not)."""

    stats = [(folder / name).stat() if (folder / name).is_file() else None for name in RUN_FILES]
    return tuple((stat.st_size, stat.st_mtime_ns) if stat is not None else None for stat in stats)


@functools.lru_cache(maxsize=1)
def _read_run(folder: Path, stamp: tuple) -> Run:
    """:func:`bench.reporting.tables.load_run`, kept for the next figure of the same files (``stamp``)."""

    return load_run(folder)

