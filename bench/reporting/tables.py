"""The paper's tables (5, 6, 7) and a Friedman test, as pure functions of a run folder.

A run folder (written by the harness) holds ``records.csv`` (one row per method ×
case), ``params.csv``, ``traces.csv``, ``residuals.csv``, ``cases.csv`` and
``env.json``; :func:`load_run` reads them. Each table is a pandas DataFrame of
numbers (written as CSV at full precision) and a Markdown rendering of it (rounded
for reading; written by :func:`markdown_table`, no ``tabulate`` dependency).

Conventions shared by every table:

- A record is *failed* when its status is ``"failed"``, ``"timeout"`` or ``"out_of_bounds"``
  or its validation RMSE is not finite; failed records are excluded from every mean, spread and test and are
  counted in the ``failed`` column (the report lists them with their messages).
- Spread over cases is the sample standard deviation (``ddof = 1``); with a single
  successful case it is undefined (NaN, printed as the mean alone).
- Methods are ordered ``before`` first, then the paper's methods M1..M9, then any
  other method in the order it first appears in ``records.csv``.
- ``mae`` is what the paper calls "Std" (its eq. 32 is the mean absolute error);
  ``std`` is the true (population) standard deviation of the validation residuals.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from bench.records import OWN_BOX, first_repeat, read_raw, reported_mask
from bench.reporting import stats
from bench.reporting.stop_rule_robustness import best_known, with_objective_ratio
from kinematics import DHTable

BEFORE = "before"
PAPER_RULE = "paper"
SPREAD = ("rmse", "mae", "std", "max", "train_rmse", "seconds")  # mean and sd over cases in Table 6
COUNTS = ("iterations", "residual_evals", "jacobian_evals", "pose_evals")  # mean over cases
TRUTH = ("noise_free_rmse_mm", "dist_err_workspace_mm", "pos_err_rmse_mm", "pos_err_aligned_mm",
         "param_err_length_mm", "param_err_ident_length_mm", "param_err_angle_deg", "param_err_ident_angle_deg")
DH_SYMBOLS = ("a", "d", "alpha", "theta")
ANCHOR = ("PEx", "PEy", "PEz")
NOMINAL_KEYS = {"a": "a", "d": "d", "alpha": "alpha_deg", "theta": "theta_offset_deg"}
DASH = "—"


@dataclass(frozen=True)
class Run:
    """The raw records of one run folder. ``records``, ``params``, ``traces`` and ``residuals`` hold
    the cells of the primary stop rule (every table and figure of the paper is built from them);
    ``all_records`` and ``all_traces`` those of every rule the run used (the rankings)."""

    path: Path
    env: dict
    records: pd.DataFrame
    params: pd.DataFrame
    traces: pd.DataFrame
    residuals: pd.DataFrame
    cases: pd.DataFrame
    optimum: pd.DataFrame  # the reference optimum per case (optimum.csv; empty in older folders)
    identify: pd.DataFrame  # identifiability per case, point and parameter (identify.csv; empty in older folders)
    all_records: pd.DataFrame  # every stop rule's records (``records``: the primary rule's only)
    all_traces: pd.DataFrame
    repeats: pd.DataFrame  # the primary rule's records of every repeat (``--repeats``; the verdicts read them)
    box_optima: pd.DataFrame = field(default_factory=pd.DataFrame)  # the box study's optima (optimum.csv's variants)


def stop_rules(env: dict) -> list[dict]:
    """The stop rules a run used, as env.json describes them: the primary one (Tables 5–7) first,
    then the rankings' (a folder from before the rules were recorded: the paper rule)."""
    return [{"rule": PAPER_RULE, **env.get("stop", {})}, *env.get("rankings", [])]


REQUIRED_RUN_FILES = ("records.csv", "params.csv", "traces.csv", "residuals.csv", "cases.csv", "env.json")
RUN_FILES = REQUIRED_RUN_FILES + ("optimum.csv", "identify.csv")
"""The files of a run folder :func:`load_run` reads: :data:`REQUIRED_RUN_FILES`, and two it reads where present."""


def load_run(run_dir: str | Path) -> Run:
    """Reads a run folder (:data:`RUN_FILES`); ``paper_id`` and ``message`` become strings ("" when empty). The
    records, parameters, traces and residuals are those of repeat 0 (:func:`bench.records.first_repeat`): the
    paper's tables and tests of a report are those of the seeds of a run without ``--repeats``; ``repeats`` holds
    every repeat of the primary rule, for the verdicts (:mod:`bench.reporting.verdicts`), which take each case's
    median over them."""
    path = Path(run_dir)
    missing = [n for n in REQUIRED_RUN_FILES if not (path / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{path}: not a complete run folder, missing {', '.join(missing)}")
    keyed = ("method", "case")
    every_repeat = read_raw(path / "records.csv", (*keyed, "status"),
                            {"method": str, "paper_id": str, "status": str, "message": str, "stop_rule": str})
    every_repeat[["paper_id", "message"]] = every_repeat[["paper_id", "message"]].fillna("")
    records = first_repeat(every_repeat).reset_index(drop=True)
    env = json.loads((path / "env.json").read_text())
    primary = stop_rules(env)[0]["rule"]
    kept = (("params", keyed), ("traces", (*keyed, "iteration", "val_rmse")),
            ("residuals", (*keyed, "sample", "residual")))
    frames = {name: first_repeat(read_raw(path / f"{name}.csv", keys, {"method": str, "stop_rule": str}))
              .reset_index(drop=True) for name, keys in kept}
    under = lambda frame: frame[frame["stop_rule"] == primary].reset_index(drop=True) \
        if "stop_rule" in frame.columns else frame
    optimum = read_raw(path / "optimum.csv", ("case", "loss"), {"variant": str}) if (path / "optimum.csv").is_file() \
        else pd.DataFrame(columns=["case", "loss", "train_rmse", "rmse"])
    variant = optimum["variant"].fillna(OWN_BOX) if "variant" in optimum.columns else pd.Series(OWN_BOX, optimum.index)
    optimum, box_optima = (optimum[variant == OWN_BOX].reset_index(drop=True),
                           optimum[variant != OWN_BOX].reset_index(drop=True))
    identify = read_raw(path / "identify.csv", ("case", "point", "parameter"),
                        {"role": str, "combination": str, "max_corr_with": str}).fillna(
        {"combination": "", "max_corr_with": ""}) if (path / "identify.csv").is_file() else pd.DataFrame()
    records = with_objective_ratio(records, best_known(records, optimum))
    return Run(
        path=path,
        env=env,
        records=under(records),
        params=under(frames["params"]),
        traces=under(frames["traces"]),
        residuals=under(frames["residuals"]),
        cases=read_raw(path / "cases.csv", ("case", "sample", "role")),
        optimum=optimum,
        identify=identify,
        all_records=records,
        all_traces=frames["traces"],
        repeats=under(every_repeat.reset_index(drop=True)),
        box_optima=box_optima,
    )


def failed_mask(records: pd.DataFrame) -> pd.Series:
    """True for the records left out of the tables: status ``failed``, ``timeout`` or ``out_of_bounds``
    (anything but a method's own stop or the baseline), or no finite RMSE."""
    return ~reported_mask(records)


def successful(records: pd.DataFrame) -> pd.DataFrame:
    return records[~failed_mask(records)]


def paper_ids(records: pd.DataFrame) -> dict[str, str]:
    """Method → paper id ("" when the method is not one of the paper's)."""
    return records.drop_duplicates("method").set_index("method")["paper_id"].to_dict()


def method_order(records: pd.DataFrame) -> list[str]:
    """``before``, then the paper's methods M1..M9, then the others in order of first appearance."""
    ids = paper_ids(records)
    methods = [m for m in ids if m != BEFORE]
    paper = sorted((m for m in methods if ids[m]), key=lambda m: int(ids[m][1:]))
    return ([BEFORE] if BEFORE in ids else []) + paper + [m for m in methods if not ids[m]]


def method_label(method: str, paper_id: str) -> str:
    """``"M9 amlm-bipso"`` for the paper's methods, the spec otherwise; ``"Before"`` for the baseline."""
    if method == BEFORE:
        return "Before"
    return f"{paper_id} {method}" if paper_id else method


def labels(records: pd.DataFrame) -> dict[str, str]:
    return {m: method_label(m, pid) for m, pid in paper_ids(records).items()}


def metric_table(records: pd.DataFrame, metric: str = "rmse") -> pd.DataFrame:
    """``(cases, methods)`` table of one metric, methods in :func:`method_order`, NaN where failed."""
    ok = successful(records)
    table = ok.pivot(index="case", columns="method", values=metric)
    return table.reindex(index=sorted(records["case"].unique()), columns=method_order(records))


def calibrated_methods(records: pd.DataFrame) -> list[str]:
    return [m for m in method_order(records) if m != BEFORE]


def best_method(records: pd.DataFrame) -> str:
    """The calibrated method with the lowest mean validation RMSE over its successful cases."""
    means = metric_table(records)[calibrated_methods(records)].mean()
    if means.isna().all():
        raise ValueError("no calibrated method succeeded on any case")
    return str(means.idxmin())


def resolve_reference(records: pd.DataFrame, reference: str) -> tuple[str, str]:
    """The reference method for Table 7 and a note; falls back to :func:`best_method` if it has no success."""
    if reference != BEFORE and reference in set(successful(records)["method"]):
        return reference, ""
    fallback = best_method(records)
    if reference == BEFORE:
        why = "is the uncalibrated baseline"
    else:
        why = "is not in the records" if reference not in set(records["method"]) else "has no successful case"
    return fallback, (f"The requested reference method {reference!r} {why}; the comparisons use "
                      f"{fallback!r}, the method with the lowest mean validation RMSE, instead.")


# --- Table 6 -------------------------------------------------------------------------------------


def present_truth_columns(records: pd.DataFrame) -> list[str]:
    """The known-truth error columns that hold at least one number (synthetic data only)."""
    return [c for c in TRUTH if c in records.columns and records[c].notna().any()]


def table6(records: pd.DataFrame) -> pd.DataFrame:
    """Per method: successful and failed cases, mean and sd over cases of every metric and cost.

    Columns ``method, paper_id, label, cases, failed`` then ``<metric>_mean, <metric>_sd`` for
    rmse, mae, std, max, train_rmse, seconds, the known-truth errors when present, and
    ``<count>_mean`` for iterations and evaluations. Rows in :func:`method_order`.
    """
    ok = successful(records)
    order = method_order(records)
    grouped = ok.groupby("method")
    frame = pd.DataFrame(index=pd.Index(order, name="method"))
    frame["paper_id"] = pd.Series(paper_ids(records))
    frame["label"] = pd.Series(labels(records))
    frame["cases"] = grouped.size().reindex(order).fillna(0).astype(int)
    frame["failed"] = records[failed_mask(records)].groupby("method").size().reindex(order).fillna(0).astype(int)
    gap = ["objective_ratio"] if "objective_ratio" in records.columns and records["objective_ratio"].notna().any() \
        else []
    for column in (*SPREAD, *gap, *present_truth_columns(records)):
        frame[f"{column}_mean"] = grouped[column].mean()
        frame[f"{column}_sd"] = grouped[column].std(ddof=1)
    for column in COUNTS:
        frame[f"{column}_mean"] = grouped[column].mean()
    return frame.reset_index()


ACCURACY_COLUMNS = {  # column → (header, decimals): the paper's Table 6 columns and the true Std
    "rmse": ("RMSE (mm)", 3),
    "mae": ('MAE = paper "Std" (mm)', 3),
    "std": ("true Std (mm)", 3),
    "max": ("Max (mm)", 3),
    "seconds": ("Time (s)", 3),
}
DETAIL_COLUMNS = {
    "train_rmse": ("train RMSE (mm)", 3),
    "objective_ratio": ("objective / best known", 4),
}
TRUTH_COLUMNS = {  # kinematics.truth: raw and gauge-free errors against a known truth
    "noise_free_rmse_mm": ("noise-free length RMSE, validation (mm)", 3),
    "dist_err_workspace_mm": ("distance error, workspace (mm)", 3),
    "pos_err_rmse_mm": ("position error, raw (mm)", 3),
    "pos_err_aligned_mm": ("position error, rigidly aligned (mm)", 3),
    "param_err_length_mm": ("length param. error, raw (mm)", 3),
    "param_err_ident_length_mm": ("length param. error, identifiable (mm)", 3),
    "param_err_angle_deg": ("angle param. error, raw (°)", 4),
    "param_err_ident_angle_deg": ("angle param. error, identifiable (°)", 4),
}
COUNT_HEADERS = {"iterations": "iterations", "residual_evals": "residual evals",
                 "jacobian_evals": "Jacobian evals", "pose_evals": "pose evals"}


def table6_markdown(frame: pd.DataFrame) -> str:
    """Table 6 as Markdown tables, mean ± sd: the paper's columns; training and cost; and, where a
    truth is known, the errors against it (raw and gauge-free, :mod:`kinematics.truth`)."""
    accuracy, detail, truth = [], [], []
    for row in frame.itertuples(index=False):
        row = row._asdict()
        baseline = row["method"] == BEFORE
        cells = {"Method": row["label"], "cases (failed)": f"{row['cases']} ({row['failed']})"}
        for column, (header, decimals) in ACCURACY_COLUMNS.items():
            cells[header] = DASH if baseline and column == "seconds" else mean_sd(
                row[f"{column}_mean"], row[f"{column}_sd"], decimals)
        accuracy.append(cells)
        cells = {"Method": row["label"]}
        for column, (header, decimals) in DETAIL_COLUMNS.items():
            if f"{column}_mean" in row:
                cells[header] = mean_sd(row[f"{column}_mean"], row[f"{column}_sd"], decimals)
        for column, header in COUNT_HEADERS.items():
            cells[header] = DASH if baseline else number(row[f"{column}_mean"], 1 if column == "iterations" else 0)
        detail.append(cells)
        cells = {"Method": row["label"]}
        for column, (header, decimals) in TRUTH_COLUMNS.items():
            if f"{column}_mean" in row:
                cells[header] = mean_sd(row[f"{column}_mean"], row[f"{column}_sd"], decimals)
        truth.append(cells)
    tables = [accuracy, detail] + ([truth] if len(truth[0]) > 1 else [])
    return "\n\n".join(markdown_table(pd.DataFrame(rows)) for rows in tables)


# --- Table 7 and Friedman ------------------------------------------------------------------------


def table7(records: pd.DataFrame, reference: str) -> pd.DataFrame:
    """Wilcoxon signed-rank of ``reference`` against every other calibrated method (:mod:`bench.reporting.stats`)."""
    table = metric_table(records)[calibrated_methods(records)]
    family = stats.wilcoxon_family(table, reference)
    ids = paper_ids(records)
    family.insert(2, "reference_paper_id", family["reference"].map(ids))
    family.insert(3, "other_paper_id", family["other"].map(ids))
    return family


def table7_markdown(frame: pd.DataFrame, records: pd.DataFrame) -> str:
    names = labels(records)
    rows = [{
        "Comparison": f"{names[r.reference]} versus {names[r.other]}",
        "cases (non-zero)": f"{r.n_pairs} ({r.n_nonzero})",
        "R+": number(r.r_plus, 1),
        "R−": number(r.r_minus, 1),
        "p (two-sided)": p_value(r.p),
        "p method": r.p_method,
        "Holm p": p_value(r.p_holm),
        "median Δ RMSE (mm)": number(r.median_difference, 4),
    } for r in frame.itertuples(index=False)]
    return markdown_table(pd.DataFrame(rows, columns=["Comparison", "cases (non-zero)", "R+", "R−", "p (two-sided)",
                                                      "p method", "Holm p", "median Δ RMSE (mm)"]))


def table7_caption(reference_label: str, n_comparisons: int) -> str:
    return (f"Wilcoxon signed-rank test of {reference_label} versus each other method on the per-case validation "
            f"RMSE, paired by case on the cases where both succeeded. R+ = sum of the ranks of the cases where "
            f"{reference_label} is better (the other method's RMSE is larger), R− = where it is worse (the paper's "
            f"convention: 55 / 0 means better in all ten cases). Zero differences are dropped, ties share their "
            f"mid-rank; p is two-sided, from the exact null distribution (\"exact\"), from all 2^n sign flips of "
            f"the mid-ranks when there are ties (\"exact permutation\") or from the tie-corrected normal "
            f"(\"asymptotic\", ties and n > {stats.MAX_PERMUTATION_N}); Holm's adjustment is over the "
            f"{n_comparisons} comparisons; Δ = other − reference.")


def friedman_table(records: pd.DataFrame) -> tuple[pd.DataFrame, stats.Friedman]:
    """Friedman test over the calibrated methods (the baseline is left out) and their average ranks."""
    result = stats.friedman(metric_table(records)[calibrated_methods(records)])
    frame = result.average_ranks.rename_axis("method").reset_index()
    frame.insert(1, "paper_id", frame["method"].map(paper_ids(records)))
    frame["n_cases"] = result.n_cases
    frame["chi_square"], frame["dof"], frame["p"] = result.statistic, result.dof, result.p
    return frame.sort_values("average_rank", kind="stable").reset_index(drop=True), result


def friedman_markdown(frame: pd.DataFrame, result: stats.Friedman, records: pd.DataFrame) -> str:
    names = labels(records)
    summary = (f"Friedman χ² = {number(result.statistic, 3)} (dof {result.dof}), p = {p_value(result.p)}; "
               f"{result.note}. Rank 1 = lowest validation RMSE in a case.")
    table = pd.DataFrame({"Method": frame["method"].map(names), "average rank": frame["average_rank"].map(
        lambda v: number(v, 2))})
    return summary + "\n\n" + markdown_table(table)


# --- Table 5 -------------------------------------------------------------------------------------


def nominal_kinematics(robot) -> dict:
    """What env.json records of the nominal robot: ``nominal_dh`` (a, d mm; α, θ offset degrees) for a DH table;
    for a chain (:mod:`kinematics.chain`) ``kinematics`` (its steps) and ``nominal_parameters`` (each parameter's
    nominal value, mm or degrees, what Table 5 adds the deviations to)."""

    if isinstance(robot, DHTable):
        return {"nominal_dh": {"a": list(robot.a), "d": list(robot.d),
                               "alpha_deg": [math.degrees(v) for v in robot.alpha],
                               "theta_offset_deg": [math.degrees(v) for v in robot.theta_offset]}}
    nominal = {s.parameter: math.degrees(s.value) if s.is_rotation else s.value
               for s in robot.steps if s.parameter is not None}
    return {"kinematics": robot.describe(), "nominal_parameters": {name: nominal[name] for name in robot.order}}


def table5(params: pd.DataFrame, records: pd.DataFrame, env: dict, method: str) -> pd.DataFrame:
    """The calibrated DH table of ``method``: nominal + identified deviation, averaged over its successful cases.

    One row per parameter (``da1..dtheta6, PEx..PEz``): ``kind`` (a, d, alpha, theta,
    anchor), ``joint``, ``nominal`` (from ``env.json``; 0 for the anchor),
    ``deviation_mean`` and ``deviation_sd`` over cases, ``value = nominal + deviation_mean``
    (θ: the offset added to ``q_i``), ``n_cases``. Lengths mm, angles degrees.

    Averaged rather than taken from the best case: every case identifies its own
    vector from 96 samples, the mean is the across-case estimate and the sd shows
    which parameters the data do not determine (the problem is rank-deficient).
    The mean vector itself was not validated by the run.
    """
    cases = successful(records).query("method == @method")["case"]
    rows = params[(params["method"] == method) & params["case"].isin(cases)]
    if rows.empty:
        raise ValueError(f"no successful parameters of method {method!r} in params.csv")
    out: list[tuple[str, str, float, float]] = []
    if "nominal_dh" in env:
        for symbol in DH_SYMBOLS:
            for joint, nominal in enumerate(env["nominal_dh"][NOMINAL_KEYS[symbol]], start=1):
                out.append((f"d{symbol}{joint}", symbol, joint, float(nominal)))
    else:  # a chain (kinematics.chain): its parameters in vector order, kind "chain"
        out += [(name, "chain", math.nan, float(nominal)) for name, nominal in env["nominal_parameters"].items()]
    out += [(name, "anchor", math.nan, 0.0) for name in ANCHOR if name in params.columns]  # cable model only
    frame = pd.DataFrame(out, columns=["parameter", "kind", "joint", "nominal"])
    frame["deviation_mean"] = frame["parameter"].map(rows[frame["parameter"]].mean())
    frame["deviation_sd"] = frame["parameter"].map(rows[frame["parameter"]].std(ddof=1))
    frame["value"] = frame["nominal"] + frame["deviation_mean"]
    frame["n_cases"] = len(rows)
    frame.insert(0, "method", method)
    return frame


def theta_cell(joint: int, offset: str) -> str:
    """``q2 − 87.023`` style θ entry (the paper's "q_i + offset")."""
    sign = "−" if offset.startswith(("-", "−")) else "+"
    return f"q{joint} {sign} {offset.lstrip('-−')}"


def table5_markdown(frame: pd.DataFrame) -> str:
    """Paper-layout DH table (value ± sd over cases) and the anchor below it; for a chain, one row per parameter
    (nominal, deviation, value: what its step turns or moves by, mm or degrees)."""
    if (frame["kind"] == "chain").any():
        chain = frame[frame["kind"] == "chain"]
        text = markdown_table(pd.DataFrame({
            "parameter": chain["parameter"], "nominal": chain["nominal"].map(lambda v: number(v, 3)),
            "deviation": [mean_sd(m, sd, 4) for m, sd in zip(chain["deviation_mean"], chain["deviation_sd"])],
            "value": chain["value"].map(lambda v: number(v, 4))}))
        return text + _anchor_line(frame)
    dh = frame[frame["kind"] != "anchor"].set_index(["kind", "joint"])
    rows = []
    for joint in sorted(dh.index.get_level_values("joint").unique()):
        cell = {s: mean_sd(dh.loc[(s, joint), "value"], dh.loc[(s, joint), "deviation_sd"], 3) for s in DH_SYMBOLS}
        rows.append({"Joint i": str(int(joint)), "a_i (mm)": cell["a"], "d_i (mm)": cell["d"],
                     "α_i (°)": cell["alpha"], "θ_i (°)": theta_cell(int(joint), cell["theta"])})
    return markdown_table(pd.DataFrame(rows)) + _anchor_line(frame)


def _anchor_line(frame: pd.DataFrame) -> str:
    anchor = frame[frame["kind"] == "anchor"]
    if anchor.empty:
        return ""
    return "\n\nEncoder port P_E (mm, base frame): " + ", ".join(
        f"{r.parameter} = {mean_sd(r.value, r.deviation_sd, 3)}" for r in anchor.itertuples())


# --- formatting ----------------------------------------------------------------------------------


def number(value: float, decimals: int) -> str:
    """Fixed-point text, ``—`` for a missing value; Unicode minus sign."""
    if value is None or not np.isfinite(value):
        return DASH
    text = f"{value:.{decimals}f}"
    return "−" + text[1:] if text.startswith("-") else text


def mean_sd(mean: float, sd: float, decimals: int) -> str:
    """``0.452 ± 0.031``; the mean alone when the spread is undefined."""
    if mean is None or not np.isfinite(mean):
        return DASH
    if sd is None or not np.isfinite(sd):
        return number(mean, decimals)
    return f"{number(mean, decimals)} ± {number(sd, decimals)}"


def p_value(p: float) -> str:
    """Four significant digits (``0.001953``), ``—`` when undefined."""
    if p is None or not np.isfinite(p):
        return DASH
    return f"{p:.4g}"


_NUMERIC_CELL = re.compile(r"^([−+-]?\d|—$|$)")


def markdown_table(frame: pd.DataFrame) -> str:
    """GitHub-flavoured Markdown of a frame of cells; columns whose cells all read as numbers align right."""

    def cell(value) -> str:
        return str(value).replace("|", "\\|").replace("\n", " ")

    header = [cell(c) for c in frame.columns]
    body = [[cell(v) for v in row] for row in frame.itertuples(index=False)]
    rule = ["---:" if body and all(_NUMERIC_CELL.match(r[i]) for r in body) else ":---" for i in range(len(header))]
    lines = [header, rule, *body]
    return "\n".join("| " + " | ".join(line) + " |" for line in lines)


# --- writing -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tables:
    """The computed tables (frames) and their Markdown, as written into the run folder."""

    reference: str
    reference_note: str
    table5_method: str
    table5: pd.DataFrame
    table6: pd.DataFrame
    table7: pd.DataFrame
    friedman: pd.DataFrame
    friedman_result: stats.Friedman
    markdown: dict[str, str]


def shared_cores_note(env: dict) -> str:
    """What Table 6's seconds measured, where the run computed several cells at once (``env.json``'s ``jobs``):
    those cells shared the machine's cores, which makes each one slower than alone (about 15 % with two jobs on
    two cores); ``""`` for one job."""
    jobs = int(env.get("jobs") or 1)
    if jobs <= 1:
        return ""
    return (f" The times are of {jobs} cells computed at once in worker processes, which shared the cores "
            f"(`--jobs 1` measures each cell alone).")


def build_tables(run: Run, reference: str = "amlm-bipso", table5_method: str | None = None) -> Tables:
    """Computes every table; Table 5 shows ``table5_method`` (default: the best method by mean RMSE)."""
    records = run.records
    reference, note = resolve_reference(records, reference)
    names = labels(records)
    t5_method = table5_method or best_method(records)
    t5, t6, t7 = table5(run.params, records, run.env, t5_method), table6(records), table7(records, reference)
    fr, fr_result = friedman_table(records)
    markdown = {
        "table5": (f"Table 5. DH parameters of the robot after calibration by {names[t5_method]}: nominal + identified "
                   f"deviation, mean ± sd over its {int(t5['n_cases'].iloc[0])} successful cases (lengths mm, "
                   f"angles degrees).\n\n{table5_markdown(t5)}\n"),
        "table6": ("Table 6. Validation accuracy and time per method, mean ± sd over the successful cases "
                   "(failed cases excluded, counted in brackets). MAE is the paper's \"Std\" (eq. 32); true Std is "
                   "the standard deviation of the validation residuals. Below it: training RMSE, "
                   + ("the errors against the known truth (validation cable lengths without noise, identified "
                      "parameters by kind, flange positions), "
                      if present_truth_columns(records) else "")
                   + f"the mean iterations and evaluations per case.{shared_cores_note(run.env)}\n\n"
                   f"{table6_markdown(t6)}\n"),
        "table7": (f"Table 7. {table7_caption(names[reference], len(t7))}\n\n{table7_markdown(t7, records)}\n"),
        "friedman": f"Friedman test on the validation RMSE.\n\n{friedman_markdown(fr, fr_result, records)}\n",
    }
    return Tables(reference, note, t5_method, t5, t6, t7, fr, fr_result, markdown)


def write_tables(tables: Tables, out_dir: str | Path) -> list[Path]:
    """Writes ``table5/6/7`` and ``friedman`` as ``.md`` and ``.csv``; returns the paths."""
    out_dir = Path(out_dir)
    frames = {"table5": tables.table5, "table6": tables.table6, "table7": tables.table7, "friedman": tables.friedman}
    written = []
    for name, frame in frames.items():
        frame.to_csv(out_dir / f"{name}.csv", index=False)
        (out_dir / f"{name}.md").write_text(tables.markdown[name])
        written += [out_dir / f"{name}.csv", out_dir / f"{name}.md"]
    return written
