"""The report of a sweep folder: per-scenario tables, accuracy against sample size and noise,
performance profiles and the ranking across scenarios, all pure functions of the Parquet store.

* :func:`scenario_tables` — per scenario × train fraction × stop rule, methods × case size: the
  median validation RMSE over seeds and cases with its interquartile range, the failed count,
  and the same for the aligned position error where a truth is known (synthetic data).
* :func:`figure_sample_size` — validation RMSE (and the aligned position error where known) against the
  training rows, one panel per scenario, mean with a 95 % bootstrap confidence band (seaborn
  ``errorbar=("ci", 95)``, ``n_boot=1000``, ``seed=0``) over seeds and cases.
* :func:`figure_noise` — the same against the synthetic noise level, one panel per case size.
* :func:`performance_profiles` / :func:`figure_profiles` — Dolan–Moré performance profiles over
  problems (a problem: one case of one scenario under one protocol point,
  :data:`bench.sweeps.spec.PROBLEM_COLUMNS`): the share of problems on which a method is within a factor τ
  of the best method there, for the validation RMSE, for the training objective against the best
  known (the reference optimum included) and for the seconds. A failed cell never counts as within.
* :func:`cross_ranking` — average rank by validation RMSE over every problem where all methods
  reported (rank 1 best, ties share their mid-rank), overall and per scenario, with the number of
  wins; the Friedman test over the problems; and the critical-difference diagram (Nemenyi post-hoc,
  scikit-posthocs).

Dolan, E. D., Moré, J. J. (2002). Benchmarking optimization software with performance profiles.
Math. Program. 91, 201–213.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from bench.records import first_repeat, reported_mask
from bench.reporting import stats
from bench.reporting.tables import labels, markdown_table, method_order, number, p_value
from bench.storage.run_folder import RunFolderError, write_atomically
from bench.sweeps.spec import BEFORE, PROBLEM_COLUMNS
from bench.sweeps.store import ENV, PLAN, SWEEP_JSON, SweepStore

FIGURES = "figures"
REPORT = "report.md"
TRUTH_METRIC = "pos_err_aligned_mm"
PROFILE_MEASURES = (("rmse", "validation RMSE"), ("objective", "training objective f / f*"),
                    ("seconds", "seconds"))
TAU_MAX = 16.0  # the profiles' right end: within a factor 16 of the best


def in_plan(tables: dict[str, pd.DataFrame], plan: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The store's rows of the cells the sweep file plans (a store may hold cells of an earlier, wider grid), of
    repeat 0 (:func:`bench.records.first_repeat`: the report's tables and figures are those of a sweep without
    ``repeats``; the other repeats stay in the store for the statistics that use them)."""
    ids = set(plan["cell"])
    return {name: first_repeat(frame[frame["cell"].isin(ids)]) if "cell" in frame.columns else frame
            for name, frame in tables.items()}


def _iqr_cell(values: pd.Series, decimals: int = 3) -> str:
    values = values.dropna().astype(float)
    if values.empty:
        return "—"
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    return f"{number(median, decimals)} [{number(q1, decimals)}–{number(q3, decimals)}]"


def scenario_tables(records: pd.DataFrame, metric: str = "rmse") -> dict[tuple, pd.DataFrame]:
    """(scenario, train fraction, stop rule) → a frame: one row per method (``before`` first), one
    column per case size, cells ``median [q1–q3]`` of ``metric`` over the reported cells, and
    ``failed``, the cells without a reported result."""
    names = labels(records)
    order = method_order(records)
    out = {}
    for group, frame in records.groupby(["scenario", "train_fraction", "stop_rule"], sort=True):
        ok = frame[reported_mask(frame)]
        sizes = sorted(frame["case_size"].unique())
        rows = []
        for method in (m for m in order if m in set(frame["method"])):
            mine = ok[ok["method"] == method]
            row: dict[str, object] = {"method": names[method]}
            for size in sizes:
                row[f"n={size}"] = _iqr_cell(mine.loc[mine["case_size"] == size, metric])
            row["failed"] = int(((frame["method"] == method) & ~reported_mask(frame)).sum())
            rows.append(row)
        out[group] = pd.DataFrame(rows)
    return out


def problem_index(records: pd.DataFrame) -> pd.Series:
    """A problem number per row: the rows of one case of one scenario under one protocol point share it."""
    return records.groupby(list(PROBLEM_COLUMNS), sort=True).ngroup()


def _objective(records: pd.DataFrame, optimum: pd.DataFrame) -> pd.Series:
    """Training objective over the best known of the row's problem (reference optimum or any method)."""
    loss = records["train_rmse"].astype(float) ** 2
    loss = loss.where(reported_mask(records))
    keys = list(PROBLEM_COLUMNS)
    best = loss.groupby([records[k] for k in keys]).transform("min")
    if len(optimum):
        reference = optimum.set_index(keys)["loss"].astype(float)
        joined = pd.MultiIndex.from_frame(records[keys]).map(reference.to_dict().get)
        best = np.fmin(best.to_numpy(), np.asarray(list(joined), dtype=float))
    return loss / best


def performance_ratios(records: pd.DataFrame, optimum: pd.DataFrame) -> pd.DataFrame:
    """Per method cell (``before`` left out) its problem and the ratios of each profile measure to
    the best method on that problem (training objective: to the best known); failures ``inf``."""
    methods = records[records["method"] != BEFORE].copy()
    methods["problem"] = problem_index(methods)
    ok = reported_mask(methods)
    out = methods[["problem", "method", *PROBLEM_COLUMNS]].copy()
    for measure, _ in PROFILE_MEASURES:
        if measure == "objective":
            value = _objective(methods, optimum)
            out[measure] = value.where(ok, np.inf).fillna(np.inf)
            continue
        value = methods[measure].astype(float).where(ok)
        best = value.groupby(methods["problem"]).transform("min")
        if measure == "seconds":  # a cell timed at 0 (a cached answer) would make every ratio infinite
            best = best.clip(lower=1e-6)
            value = value.clip(lower=1e-6)
        out[measure] = (value / best).where(ok, np.inf).fillna(np.inf)
    return out


def performance_profiles(ratios: pd.DataFrame, taus: np.ndarray) -> dict[str, pd.DataFrame]:
    """measure → frame ``(tau, method)`` of ρ(τ), the share of problems with ratio ≤ τ."""
    out = {}
    problems = ratios["problem"].nunique()
    for measure, _ in PROFILE_MEASURES:
        columns = {}
        for method, frame in ratios.groupby("method", sort=False):
            values = np.sort(frame[measure].to_numpy(dtype=float))
            columns[method] = np.searchsorted(values, taus * (1 + 1e-12), side="right") / max(problems, 1)
        out[measure] = pd.DataFrame(columns, index=pd.Index(taus, name="tau"))
    return out


def profile_value(profile: pd.DataFrame, method: str, tau: float) -> float:
    """ρ(τ) of ``method`` at the largest tabulated τ not above ``tau``."""
    return float(profile[method].iloc[int(np.searchsorted(profile.index, tau * (1 + 1e-12), side="right")) - 1])


def cross_ranking(records: pd.DataFrame) -> tuple[pd.DataFrame, dict]:
    """The ranking across every problem (see the module docstring): a frame with one row per method
    (best first) and the Friedman test."""
    methods = records[records["method"] != BEFORE].copy()
    methods["problem"] = problem_index(methods)
    ok = methods[reported_mask(methods)]
    table = ok.pivot_table(index="problem", columns="method", values="rmse", aggfunc="first")
    never = [m for m in method_order(records) if m != BEFORE and m not in table.columns]  # failed everywhere
    order = [m for m in method_order(records) if m != BEFORE and m in table.columns]
    table = table.reindex(columns=order)
    complete = table.dropna()
    ranks = complete.rank(axis=1, method="average")
    scenario_of = methods.drop_duplicates("problem").set_index("problem")["scenario"]
    wins = ranks.eq(ranks.min(axis=1), axis=0)  # tied winners win too
    frame = pd.DataFrame({"method": order, "average_rank": ranks.mean().reindex(order).to_numpy(),
                          "wins": wins.sum().reindex(order).to_numpy()})
    for scenario in sorted(scenario_of.unique()):
        rows = ranks.index[scenario_of.reindex(ranks.index) == scenario]
        frame[f"rank: {scenario}"] = ranks.loc[rows].mean().reindex(order).to_numpy()
    friedman = stats.friedman(table)
    test = {"statistic": friedman.statistic, "p": friedman.p, "dof": friedman.dof, "problems": friedman.n_cases,
            "left_out": len(table) - len(complete), "note": friedman.note, "never_reported": never}
    return frame.sort_values("average_rank", kind="stable").reset_index(drop=True), test


# --- figures -----------------------------------------------------------------------------------


def _plot_data(records: pd.DataFrame) -> pd.DataFrame:
    names = labels(records)
    ok = records[reported_mask(records)].copy()
    ok["label"] = ok["method"].map(names)
    ok["n_train"] = (ok["train_fraction"] * ok["case_size"]).round().astype(int)
    return ok


def _line_panels(records: pd.DataFrame, x: str, panel: str, xlabel: str, title: str, log_x: bool):
    """Rows: validation RMSE, then the aligned position error where known; columns: values of ``panel``."""
    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    import seaborn as sns
    from matplotlib.figure import Figure

    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    from bench.reporting.figures import _style, method_legend_outside, palette

    data = _plot_data(records)
    if data["stop_rule"].nunique() > 1 or data["train_fraction"].nunique() > 1:  # never pool protocols
        data[panel] = (data[panel].astype(str) + " · " + data["stop_rule"] + " rule, train "
                       + data["train_fraction"].map("{:g}".format))
    colors = palette(records)
    names = labels(records)
    order = [names[m] for m in method_order(records) if names[m] in set(data["label"])]
    metrics = [("rmse", "validation RMSE (mm)")]
    if TRUTH_METRIC in data and np.isfinite(data[TRUTH_METRIC].astype(float)).any():
        metrics.append((TRUTH_METRIC, "position error after rigid alignment (mm)"))
    panels = sorted(data[panel].unique())
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(4.2 * len(panels) + 2.4, 3.4 * len(metrics)), layout="constrained")
        axes = np.atleast_2d(fig.subplots(len(metrics), len(panels), squeeze=False))
        for row, (metric, ylabel) in enumerate(metrics):
            for col, value in enumerate(panels):
                ax = axes[row, col]
                part = data[(data[panel] == value) & np.isfinite(data[metric].astype(float))]
                if part.empty:
                    ax.text(0.5, 0.5, "no truth known", ha="center", transform=ax.transAxes)
                    ax.set_axis_off()
                    continue
                sns.lineplot(data=part, x=x, y=metric, hue="label", hue_order=order, palette=colors,
                             errorbar=("ci", 95), n_boot=1000, seed=0, marker="o", markersize=4, ax=ax,
                             legend=(row == 0 and col == len(panels) - 1))
                _log_axes(ax, sorted(part[x].unique()) if log_x else None)
                ax.set(xlabel=xlabel, ylabel=ylabel, title=str(value) if panel == "scenario" else
                       f"{panel.replace('_', ' ')} {value}")
                if row == 0 and col == len(panels) - 1:
                    method_legend_outside(ax)
        fig.suptitle(title)
    return fig


def _log_axes(ax, x_values: list | None) -> None:
    """Log y (ticks at 1, 2, 5 per decade, plain numbers) and, given ``x_values``, log x ticked at them."""
    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    if x_values is not None:
        ax.set_xscale("log")
        ax.set_xticks(x_values)
        ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(NullFormatter())


def figure_sample_size(records: pd.DataFrame):
    """Accuracy against the training rows, a panel per scenario (mean, 95 % bootstrap band)."""
    return _line_panels(records, "n_train", "scenario", "training rows per case",
                        "Accuracy against sample size (mean over seeds and cases, 95 % bootstrap band)", log_x=True)


def figure_noise(records: pd.DataFrame):
    """Accuracy against the synthetic noise level, a panel per case size."""
    synthetic = records[records["data"] == "synthetic"]  # the noise axis applies to it alone
    return _line_panels(synthetic, "noise_mm", "case_size", "cable noise σ (mm)",
                        "Accuracy against measurement noise (synthetic; mean, 95 % bootstrap band)", log_x=True)


def figure_profiles(records: pd.DataFrame, profiles: dict[str, pd.DataFrame]):
    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    import seaborn as sns  # noqa: F401 - the style
    from matplotlib.figure import Figure

    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    from bench.reporting.figures import _style, palette

    colors, names = palette(records), labels(records)
    style, context = _style()
    with style, context:
        fig = Figure(figsize=(15, 4.6), layout="constrained")
        axes = fig.subplots(1, len(PROFILE_MEASURES))
        for letter, ax, (measure, title) in zip("abc", axes, PROFILE_MEASURES):
            frame = profiles[measure]
            for method in [m for m in method_order(records) if m in frame.columns]:
                ax.step(frame.index, frame[method], where="post", color=colors[names[method]], label=names[method],
                        linewidth=1.6)
            ax.set_xscale("log", base=2)
            ax.set(xlim=(1, TAU_MAX), ylim=(0, 1.02), xlabel="τ (ratio to the best on the problem)",
                   ylabel="share of problems within τ", title=f"({letter}) {title}")
        axes[-1].legend(title="method", bbox_to_anchor=(1.01, 1.0), loc="upper left", frameon=False)
        fig.suptitle("Performance profiles (Dolan–Moré) over all problems; a failure is never within τ")
    return fig


# --- the report --------------------------------------------------------------------------------


def _save(draw, folder: Path, stem: str, figures: bool = True) -> list[str]:
    """Draws ``draw()`` into ``figures/<stem>.png`` and ``.svg`` (with ``figures``) and returns their paths."""
    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    from bench.reporting.figures import save

    if figures:
        (folder / FIGURES).mkdir(exist_ok=True)
        save(draw(), folder / FIGURES / stem)
    return [f"{FIGURES}/{stem}.png", f"{FIGURES}/{stem}.svg"]


def load_sweep_tables(folder: Path) -> tuple[dict[str, pd.DataFrame], pd.DataFrame]:
    plan_path = folder / PLAN
    if not plan_path.is_file():
        raise RunFolderError(f"{folder}: not a sweep folder (no {PLAN}); run 'calbench sweep' into it first")
    plan = pd.read_parquet(plan_path)
    return in_plan(SweepStore(folder).tables(), plan), plan


def build_sweep_report(folder: str | Path, allow_partial: bool = False) -> Path:
    """Writes ``report.md`` and ``figures/`` into the sweep folder from its store; checkpoints left by an
    interrupted sweep are merged into the store first. A sweep with cells still to run is refused unless
    ``allow_partial`` (the report then says how many are missing)."""
    folder = Path(folder)
    with SweepStore(folder) as store:
        store.compact()
        tables, plan = load_sweep_tables(folder)
        records = tables["records"]
        missing = len(set(plan["cell"]) - store.stored_ids())  # every repeat, not only the report's
        if missing and not allow_partial:
            raise RunFolderError(f"{folder}: {missing} of {len(plan)} planned cells are not computed; rerun the "
                                 f"same 'calbench sweep' to finish them, or report with --allow-partial")
        if records.empty:
            raise RunFolderError(f"{folder}: the store holds no cell of the plan yet")
        text = report_markdown(folder, tables, plan)
        write_atomically(folder / REPORT, text.encode())
    return folder / REPORT


def report_markdown(folder: Path, tables: dict[str, pd.DataFrame], plan: pd.DataFrame, figures: bool = True) -> str:
    """The text of ``report.md``; with ``figures`` the figures it links are drawn into ``folder/figures``."""
    records = tables["records"]
    sweep = json.loads((folder / SWEEP_JSON).read_text()) if (folder / SWEEP_JSON).is_file() else {}
    env = json.loads((folder / ENV).read_text()) if (folder / ENV).is_file() else {}
    names = labels(records)
    failed = records[~reported_mask(records)]
    lines = [f"# Sweep {sweep.get('name', folder.name)}", ""]
    lines += [f"{len(records)} of {len(plan)} planned cells are in the store "
              f"({records['scenario'].nunique()} scenario(s), {records['method'].nunique() - 1} method(s) and the "
              f"baseline, {problem_index(records).nunique()} problems); {len(failed)} failed. Every number below "
              f"is computed from `store/*.parquet` (pandas: `pd.read_parquet('store/records.parquet')`; DuckDB: "
              f"`SELECT * FROM 'store/records.parquet'`)."]
    runs = env.get("invocations", [])
    if runs:
        lines += ["", "| started | backend | workers | computed | failed | seconds |",
                  "|:---|:---|---:|---:|---:|---:|"]
        lines += [f"| {r['started']} | {r['backend']} | {r['workers']} | {r['computed']} | {r['failed']} | "
                  f"{r['seconds']:.1f} |" for r in runs]
    missing = len(set(plan["cell"]) - set(records["cell"]))
    if missing:
        lines += ["", f"**Partial:** {missing} planned cells are not computed yet."]
    lines += ["", "## Per-scenario tables", "",
              "Median validation RMSE (mm) over seeds and cases, [interquartile range]; `failed`: cells without a "
              "reported result (left out of every statistic)."]
    truth = TRUTH_METRIC in records and np.isfinite(records[TRUTH_METRIC].astype(float)).any()
    aligned = scenario_tables(records, TRUTH_METRIC) if truth else {}
    for group, frame in scenario_tables(records).items():
        scenario, fraction, rule = group
        lines += ["", f"### {scenario} (train fraction {fraction:g}, {rule} stop rule)", "", markdown_table(frame)]
        if group in aligned and (aligned[group].drop(columns=["method", "failed"]) != "—").any().any():
            lines += ["", "Position error after the best rigid alignment (mm, gauge-free; truth known):", "",
                      markdown_table(aligned[group].drop(columns=["failed"]))]
    lines += ["", "## Accuracy against sample size and noise", ""]
    if records["case_size"].nunique() > 1:
        files = _save(lambda: figure_sample_size(records), folder, "sample-size", figures)
        lines += [f"![accuracy against sample size]({files[0]})", ""]
    if records.loc[records["data"] == "synthetic", "noise_mm"].nunique() > 1:
        files = _save(lambda: figure_noise(records), folder, "noise", figures)
        lines += [f"![accuracy against noise]({files[0]})", ""]
    lines += profile_section(folder, records, tables["optimum"], figures)
    ranking, test = cross_ranking(records)
    lines += ["", "## Ranking across scenarios", ""] + ranking_lines(records, ranking, test, "problems")
    lines += critical_difference_lines(folder, records, ranking, test, "all problems", figures)
    if len(failed):
        lines += ["", "## Failed cells", "", "| scenario | method | case size | seed | case | status | message |",
                  "|:---|:---|---:|---:|---:|:---|:---|"]
        for r in failed.head(50).itertuples():
            lines.append(f"| {r.scenario} | {names[r.method]} | {r.case_size} | {r.seed} | {r.case} | {r.status} | "
                         f"{str(r.message)[:120]} |")
        if len(failed) > 50:
            lines.append(f"| … {len(failed) - 50} more in store/records.parquet | | | | | | |")
    return "\n".join(lines) + "\n"


def profile_section(folder: Path, records: pd.DataFrame, optimum: pd.DataFrame, figures: bool = True) -> list[str]:
    """The performance-profile section: the figure and, per method, ρ at the telling τ."""
    names = labels(records)
    ratios = performance_ratios(records, optimum)
    taus = np.unique(np.concatenate([[1.0, 1.01, 1.1], np.geomspace(1.0, TAU_MAX, 400)]))
    profiles = performance_profiles(ratios, taus)
    files = _save(lambda: figure_profiles(records, profiles), folder, "profiles", figures)
    lines = ["## Performance profiles", "",
             "ρ(τ): the share of problems on which a method is within a factor τ of the best method there "
             "(training objective: of the best known, reference optimum included). ρ(1) is the share it wins.", "",
             f"![performance profiles]({files[0]})", "",
             "| method | wins: validation RMSE ρ(1) | within 10 %: ρ(1.1) | training objective within 1 % of f*: "
             "ρ(1.01) | fastest: seconds ρ(1) |", "|:---|---:|---:|---:|---:|"]
    for method in [m for m in method_order(records) if m in profiles["rmse"].columns]:
        cells = [profile_value(profiles["rmse"], method, 1.0), profile_value(profiles["rmse"], method, 1.1),
                 profile_value(profiles["objective"], method, 1.01), profile_value(profiles["seconds"], method, 1.0)]
        lines.append(f"| {names[method]} | " + " | ".join(f"{v:.2f}" for v in cells) + " |")
    return lines


def critical_difference_lines(folder: Path, records: pd.DataFrame, ranking: pd.DataFrame, test: dict, what: str,
                              figures: bool = True) -> list[str]:
    """The critical-difference diagram over the problems (``what`` names them), when it can be drawn."""
    # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
    from bench.reporting.figures import figure_critical_difference

    if test["problems"] < 2 or ranking.shape[0] < 3:
        return []
    problems = records.assign(case=problem_index(records))
    title = (f"Critical difference across {what}: average rank by validation RMSE (1 = best);\n"
             f"a bar joins methods not significantly different (Friedman + Nemenyi, α = 0.05)")
    files = _save(lambda: figure_critical_difference(problems, title=title), folder, "critical-difference", figures)
    return ["", f"![critical difference]({files[0]})"]


def ranking_lines(records: pd.DataFrame, ranking: pd.DataFrame, test: dict, what: str) -> list[str]:
    """The ranking table of :func:`cross_ranking` with its sentence; ``what`` names the problems."""
    names = labels(records)
    shown = ranking.assign(method=ranking["method"].map(names))
    for column in shown.columns:
        if column.startswith("rank") or column == "average_rank":
            shown[column] = shown[column].map(lambda v: number(v, 2))
    never = test.get("never_reported", [])
    left = (f" Left out, since they reported on no problem: {', '.join(names[m] for m in never)}." if never else "")
    return [f"Average rank by validation RMSE (1 = best; ties share their mid-rank) over the {test['problems']} "
            f"{what} where every method reported ({test['left_out']} left out); `wins`: problems ranked first "
            f"(ties included). Friedman χ² = {number(test['statistic'], 1)} (dof {test['dof']}), "
            f"p = {p_value(test['p'])}.{left}", "", markdown_table(shown)]


def is_sweep_folder(path: str | Path) -> bool:
    return (Path(path) / SWEEP_JSON).is_file() and (Path(path) / PLAN).is_file()


__all__ = ["build_sweep_report", "cross_ranking", "performance_profiles", "performance_ratios", "scenario_tables",
           "is_sweep_folder"]
