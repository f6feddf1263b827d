"""``report.md``: one page that turns a run folder into the paper's experiment, measured beside published.

:func:`build_report` reads the raw records of a run folder (see :mod:`bench.reporting.tables`),
writes Tables 5–7 and the Friedman test (``.md`` and ``.csv``), Figs. 3–5 (``.png``
and ``.svg``) and ``report.md`` into the same folder. The report states the protocol
from ``env.json``, lists every failed run, prints the paper's Tables 5–7
(:mod:`bench.reporting.published`) beside the measured ones and says in words where they disagree.
Every measured number is computed here from the records; nothing is cached.

Comparisons with the paper are always made against the paper's own proposed method
(M9, AMLM-BIPSO); on the measured side the reference method of Table 7 stands in for
it (``amlm-bipso`` unless told otherwise; if it has no successful case, the best
method by mean validation RMSE, and the report says so).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from bench.experiment.identify import CORRELATION_LIMIT, MEANING, insignificant, on_a_bound
from bench.experiment.parameters import ParameterSelection
from bench.experiment.processes import FigureWorkers
from bench.reporting import published as paper
from bench.reporting.against_paper import disagreements, table5_beside_paper, table6_beside_paper, table7_beside_paper
from bench.reporting.box import bound_counts, box_section, boxed_parameters
from bench.reporting.consistency import consistency
from bench.reporting.protocols import primary_records, sessions_section
from bench.reporting.robust import loss_sentence, robust_section
from bench.reporting.stop_rule_robustness import rank_agreement, rankings, second_stages, verdicts
from bench.reporting.tables import (
    BEFORE,
    Run,
    Tables,
    build_tables,
    failed_mask,
    labels,
    load_run,
    markdown_table,
    nominal_kinematics,
    number,
    stop_rules,
    successful,
    table6,
    write_tables,
)
from bench.reporting.verdicts import Verdicts
from kinematics import IRB120
from kinematics.robot import BASE_PREFIX, TOOL_PREFIX
from optimizers import StopRule
from optimizers.stop import BUDGET, BUDGET_EVALS

FIGURES = {  # file stem → (alt text, caption)
    "fig3": ("Fig. 3: accuracy and time per method",
             "Fig. 3. Validation RMSE, MAE (the paper's \"Std\"), Max and time per method: diamond = mean over the "
             "successful cases, bar = ± sd over cases, dots = cases; the axes span the data, not from 0."),
    "fig4": ("Fig. 4: training progress",
             "Fig. 4. Training progress: validation RMSE of the best-so-far parameters per iteration, mean over the "
             "successful cases (a case that stopped early holds its final value)."),
    "fig5": ("Fig. 5: validation residuals",
             "Fig. 5. Validation residuals ΔL of every successful case, before calibration and after each method."),
    "fig6": ("Fig. 6: optimality gap against work",
             "Fig. 6. Optimality gap f / f* − 1 of the best-so-far training objective (f*: the case's best known) "
             "against (a) the evaluations spent, a Jacobian row counted as its p columns (the budget rule's unit), "
             "and (b) the CPU seconds: the work, which an iteration measures differently per method. Median over "
             "cases. It profiles the optimizer on its objective; the accuracy on the validation rows is Fig. 4's."),
    "fig7": ("Fig. 7: runtime ECDF",
             "Fig. 7. COCO's runtime ECDF: the share of (case, target) pairs, targets f / f* − 1 = 1, 0.1, …, 1e-6, "
             "that each method's best-so-far training objective has reached against the evaluations spent (a "
             "Jacobian row as its p columns)."),
    "fig8": ("Fig. 8: critical-difference diagram",
             "Fig. 8. Average rank by validation RMSE (case medians over the repeats, cases where every method "
             "succeeded); a bar joins methods that no verdict at the practical margin δ tells apart (every pair "
             "equivalent or undecided: the groups of the verdict section)."),
}


MARGIN_FIGURE = "fig8"
"""The figure that draws the verdicts' groups at the practical margin (redrawn here when ``margin`` is given)."""


def build_report(run_dir: str | Path, reference: str = "amlm-bipso", table5_method: str | None = None,
                 log_y: bool = True, problems: list[str] | tuple[str, ...] = (),
                 workers: FigureWorkers | None = None, margin: float | None = None) -> Path:
    """Writes every table, figure and ``report.md`` into ``run_dir``; returns the path of ``report.md``.

    ``reference``: the method Table 7 compares against every other; ``table5_method``:
    the method whose DH table is shown (default: the best by mean validation RMSE);
    ``log_y``: logarithmic RMSE axis in Fig. 4; ``problems``: what :func:`bench.storage.run_folder.validate_run`
    found wrong with the folder (a report built with ``--allow-partial`` lists them up front);
    ``workers``: processes that draw the figures meanwhile (:class:`FigureWorkers`; default: drawn here);
    ``margin``: the verdicts' practical margin in mm (default: the run's ``--margin``, else
    :func:`bench.reporting.verdicts.practical_margin`'s).
    """
    run = load_run(run_dir)
    drawing = workers.submit(run.path, log_y) if workers is not None else {}
    path = _write_tables_and_report(run, reference, table5_method, problems, margin)
    if not drawing:
        # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
        from bench.reporting.figures import write_figures

        write_figures(run, run.path, log_y, margin)
    for name, future in drawing.items():
        try:
            future.result()
            if name != MARGIN_FIGURE or margin is None:
                continue
        except Exception:  # a worker that died or failed: the figure is drawn here, where its error shows
            pass
        # deferred: matplotlib and seaborn only when a figure is drawn (a figure worker draws them otherwise)
        from bench.reporting.figures import draw, save

        save(draw(run, name, log_y, margin), run.path / name)  # a worker draws Fig. 8 at the run's own margin
    return path


def write_report(run_dir: str | Path, reference: str = "amlm-bipso", table5_method: str | None = None) -> Path:
    """The tables and ``report.md`` of the run folder ``run_dir`` (of a run whose folder passed validation), without
    the figures; returns the path of ``report.md``. A task for a figure worker, whose process has the report's
    modules and no torch (:meth:`bench.experiment.processes.FigureWorkers.submit`); :func:`build_report` writes the
    same."""
    return _write_tables_and_report(load_run(run_dir), reference, table5_method, ())


def _write_tables_and_report(run: Run, reference: str, table5_method: str | None,
                             problems: list[str] | tuple[str, ...], margin: float | None = None) -> Path:
    tables = build_tables(run, reference, table5_method)
    write_tables(tables, run.path)
    verdicts_at_margin = Verdicts.of(run, margin)
    verdicts_at_margin.write(run.path)
    path = run.path / "report.md"
    path.write_text(report_markdown(run, tables, problems, verdicts_at_margin))
    return path


def validation_section(problems: list[str] | tuple[str, ...]) -> str:
    if not problems:
        return ("The raw files match their checksums in `run.json`, which lists every expected method × case "
                "record; statuses, metrics and the companion files were checked "
                "(`bench.storage.run_folder.validate_run`).")
    return ("**This report was built with `--allow-partial` from a folder that fails validation**; its numbers "
            "cover only what is there:\n\n" + "\n".join(f"- {problem}" for problem in problems))


def report_markdown(run: Run, tables: Tables, problems: list[str] | tuple[str, ...] = (),
                    verdicts_at_margin: Verdicts | None = None) -> str:
    """report.md of ``run``; ``verdicts_at_margin``: its :class:`Verdicts` (default: computed here, at the run's
    margin)."""
    records, names = run.records, labels(run.records)
    verdicts_at_margin = verdicts_at_margin or Verdicts.of(run)
    sections = [
        "# Calibration benchmark report",
        "Built by `bench.reporting.report` from this folder's raw records (`records.csv`, `params.csv`, `traces.csv`, "
        "`residuals.csv`, `cases.csv`, `env.json`); every measured number below is recomputable from them. "
        "Lengths in mm, angles in degrees, times in seconds of the method's CPU time per case (in its own worker "
        "process, so the worker count does not change them).",
        "## Validation of the run folder",
        validation_section(problems),
        "## Protocol",
        protocol(run),
    ]
    if tables.reference_note:
        sections.append(f"**Reference method.** {tables.reference_note}")
    sections += [
        "## Failed runs",
        failures(records),
        "## Accuracy and cost (Table 6)",
        tables.markdown["table6"],
        *(("### Beside the paper's Table 6",
           "Measured: mean over the successful cases. Paper: Table 6 as published (its \"Std\" is eq. 32, the mean "
           "absolute error, shown under MAE). Ranks by RMSE among the paper's methods present in both.",
           markdown_table(table6_beside_paper(tables.table6)),
           "### Where the measurement disagrees with the paper",
           "\n".join(f"- {line}" for line in disagreements(run, tables))) if on_paper_robot(run) else ()),
        "## Wilcoxon signed-rank tests (Table 7)",
        tables.markdown["table7"],
        *(("### Beside the paper's Table 7", table7_beside_paper(tables)) if on_paper_robot(run) else ()),
        "## Friedman test",
        tables.markdown["friedman"],
        "## Verdicts at a practical margin",
        verdicts_at_margin.markdown(names),
        *beyond_the_paper(run, tables),
        "## Model adequacy",
        model_adequacy_section(run, tables),
        "## Identifiability",
        identifiability_section(run),
        solution_flags(run, tables.table5_method),
        "## Calibrated DH table (Table 5)" if "nominal_dh" in run.env else "## Calibrated parameters (Table 5)",
        tables.markdown["table5"],
        *(("### Beside the paper's Table 5", table5_beside_paper(tables.table5, names[tables.table5_method]))
          if on_paper_robot(run) else ()),
        "## Figures",
        *(f"![{alt}]({name}.png)\n\n{caption} ([SVG]({name}.svg))" for name, (alt, caption) in FIGURES.items()),
        "## Consistency of the raw records",
        "\n".join(f"- {line}" for line in consistency(run)),
    ]
    return "\n\n".join(sections) + "\n"


# --- beyond the paper: optimality, stop rules, second stages -------------------------------------


def beyond_the_paper(run: Run, tables: Tables) -> list[str]:
    """The headings and sections of report.md on what the paper does not measure: optimality, the box, the stop
    rules, the second stages, the held-out sessions and, beside a robust companion, the robust fit."""
    robust = robust_section(run)
    return ["## Optimality gap", optimality_section(run),
            "## The box", box_section(run),
            "## Stop rules: does the ranking survive?", stop_rule_section(run, tables),
            "## Second stages of the two-stage methods", second_stage_section(run),
            "## Held-out sessions", sessions_section(run), *(("## Robust fit", robust) if robust else ())]


def optimality_section(run: Run) -> str:
    records, names = run.records, labels(run.records)
    optimum = run.optimum
    if not len(optimum):
        return "This folder has no `optimum.csv` (written by an older calbench): no optimality gap."
    ok = successful(records)
    ok = ok[ok["method"] != BEFORE]
    per_method = ok.groupby("method", sort=False).agg(
        ratio=("objective_ratio", "mean"), worst=("objective_ratio", "max"), rmse=("rmse", "mean"),
        optimal=("objective_ratio", lambda r: int((r <= 1 + 1e-6).sum())), cases=("case", "size"))
    order = [m for m in labels(records) if m in per_method.index]
    boxed, _ = boxed_parameters(run)
    reported = lambda m: run.params[(run.params["method"] == m)  # noqa: E731
                                    & run.params["case"].isin(ok.loc[ok["method"] == m, "case"])]
    on_box = {m: bound_counts(run, reported(m)) for m in order}
    frame = pd.DataFrame({
        "Method": [names[m] for m in order],
        "objective / best known (mean)": [number(per_method.loc[m, "ratio"], 4) for m in order],
        "worst case": [number(per_method.loc[m, "worst"], 4) for m in order],
        "cases within 1e-6": [f"{per_method.loc[m, 'optimal']}/{per_method.loc[m, 'cases']}" for m in order],
        "validation RMSE (mm)": [number(per_method.loc[m, "rmse"], 3) for m in order],
        **({f"on the box (mean of {len(boxed)})": [number(on_box[m].mean(), 1) for m in order]} if boxed else {}),
    })
    at_optimum = bound_counts(run, optimum)
    box_note = (f" At the reference optimum {number(at_optimum.mean(), 1)} of the {len(boxed)} boxed parameters lie on "
                f"a bound of the box (±5 mm, ±8°, port ±5 mm; {int(at_optimum.min())}–{int(at_optimum.max())} over the "
                f"cases): where that is most of them, the optimum is the box's rather than the arm's, and the "
                f"methods are ranked by how they meet the box (`bench.reporting.box`)."
                if boxed and len(at_optimum) else "")
    solved = optimum["train_rmse"].astype(float)
    beaten = sum(1 for case, loss in optimum.set_index("case")["loss"].items()
                 if (run.all_records[run.all_records["case"] == case]["train_rmse"] ** 2 < loss * (1 - 1e-12)).any())
    return (f"The reference optimum of each case is the best of {int(optimum['starts'].iloc[0])} bound-constrained "
            f"Levenberg–Marquardt solves to tight convergence inside the box (`optimum.csv`, "
            f"`bench.experiment.reference_optimum`): "
            f"training RMSE {solved.mean():.4f} mm on average, validation RMSE "
            f"{optimum['rmse'].astype(float).mean():.3f} mm. The best known objective f* of a case is the smaller "
            f"of it and every method's own result under any stop rule; a method beat the reference in {beaten} "
            f"of {len(optimum)} cases.{box_note}\n\n"
            f"{markdown_table(frame)}")


def stop_rule_section(run: Run, tables: Tables) -> str:

    env, names = run.env, labels(run.all_records)
    described = {rule["rule"]: rule for rule in stop_rules(env)}
    rules = list(described)
    if len(rules) < 2:
        return ("This run used one stop rule only; `calbench table` also runs every method under the relative and "
                "the fixed-budget rule (`--rankings`).")
    methods = [m for m in labels(run.records) if m != BEFORE]
    table = rankings(run.all_records, rules, methods)
    shown = pd.DataFrame({"Method": [names[m] for m in table["method"]]})
    for rule in rules:
        shown[f"{rule}: RMSE (mm)"] = table[f"{rule}_rmse"].map(lambda v: number(v, 3))
        shown[f"{rule}: rank"] = table[f"{rule}_rank"].map(lambda v: number(v, 2))
        shown[f"{rule}: f / f*"] = table[f"{rule}_ratio"].map(lambda v: number(v, 4))
    lines = [f"- **{rule}**: {_rule_sentence(described[rule])}" for rule in rules]
    primary = rules[0]
    agreement = [f"Kendall's τ of the average ranks under the {rule} rule against the {primary} rule: "
                 f"{rank_agreement(table, primary, rule):.2f}" for rule in rules[1:]]
    verdict = verdicts(run.all_records, rules, tables.reference, methods)
    decided = verdict[rules].where(verdict[rules].isin(["better", "worse", "no difference"]))
    changed = verdict[decided.nunique(axis=1) > 1]  # an undefined test (no non-zero difference) is no change
    undefined = verdict[decided.isna().any(axis=1)]
    verdict_frame = verdict.assign(other=verdict["other"].map(names)).rename(columns={"other": "Method"})
    survive = ("Every Wilcoxon verdict of the primary rule survives under the other rules"
               if changed.empty else
               f"{len(changed)} of {len(verdict)} Wilcoxon verdicts change with the stop rule: "
               + ", ".join(names[m] for m in changed["other"]))
    if len(undefined):
        survive += ("; undefined under some rule, where the test has no non-zero difference or no reference, and "
                    "not counted as a change: " + ", ".join(names[m] for m in undefined["other"]))
    survive += "."
    return ("Every method ran on the same cases under each stop rule (one rule for all methods):\n\n"
            + "\n".join(lines) + "\n\n" + markdown_table(shown) + "\n\n"
            + "\n".join(f"- {line}" for line in agreement)
            + f"\n\nWilcoxon verdicts of {names[tables.reference]} against each method (Holm-adjusted p < 0.05: "
              "`better` means the reference is better):\n\n" + markdown_table(verdict_frame) + "\n\n" + survive)


def second_stage_section(run: Run) -> str:

    names = labels(run.records)
    frame = second_stages(run.records)
    if frame.empty:
        return "No two-stage method ran."
    shown = pd.DataFrame({
        "Method": frame["method"].map(names),
        "cases where stage 2 changed the answer": [f"{c}/{n}" for c, n in zip(frame["changed"], frame["cases"])],
        "mean relative fall in stage 2": frame["mean_gain"].map(lambda v: f"{100 * v:.3f} %"),
        "largest": frame["max_gain"].map(lambda v: f"{100 * v:.3f} %"),
    })
    return ("`stage2_gain` in `records.csv`: the relative fall of the training objective in the second stage, "
            "from the point the first stage handed over.\n\n" + markdown_table(shown))


# --- protocol and failures -----------------------------------------------------------------------


DIAGNOSIS_FILE = "diagnose.json"
BASELINE_FILE = "baseline-records.csv"
"""Files ``calbench table --diagnosis/--baseline`` copy into a run folder for the Model adequacy section."""


def model_adequacy_section(run: Run, tables: Tables) -> str:
    """The measurement model of the run, the sessions its validation rows miss, and, when the folder
    holds them, the diagnosis of the plain model (``diagnose.json``) and the plain model's records
    (``baseline-records.csv``), whose Table 6 RMSE stands beside this run's and the paper's."""
    model = run.env.get("model", "cable")
    lines = [f"Measurement model: `{model}`" + (" (paper eq. 1)." if model == "cable" else
                                                " (the paper's eq. 1 with the extensions of `kinematics.extensions`).")]
    cases = run.cases
    if "group" in model.split("+") and "session" in cases.columns:
        sessions = cases.fillna({"session": ""})
        unseen = total = 0
        for _, rows in sessions.groupby("case"):
            seen = set(rows.loc[rows["role"] == "train", "session"])
            validation = rows[rows["role"] == "validation"]
            unseen += int((~validation["session"].isin(seen)).sum())
            total += len(validation)
        lines.append(f"{unseen} of {total} validation rows over the cases belong to a session without training "
                     f"rows; the model predicts them with the mean of the sessions' offsets.")
    diagnosis_path = run.path / DIAGNOSIS_FILE
    if diagnosis_path.is_file():
        lines += diagnosis_lines(json.loads(diagnosis_path.read_text()))
    baseline_path = run.path / BASELINE_FILE
    if baseline_path.is_file():
        baseline = primary_records(baseline_path, run.records["stop_rule"].iloc[0])  # repeat 0, as this Table 6
        plain = table6(baseline).set_index("method")["rmse_mean"]
        published = paper.table6()["rmse"]
        rows = []
        for row in tables.table6.itertuples(index=False):
            item = "Before" if row.method == BEFORE else row.paper_id
            rows.append({"Method": row.label,
                         "paper RMSE (mm)": number(float(published.get(item, float("nan"))), 3),
                         "plain model (mm)": number(float(plain.get(row.method, float("nan"))), 3),
                         f"{model} (mm)": number(row.rmse_mean, 3)})
        lines += [f"Validation RMSE, mean over the cases, beside the plain model's run (`{BASELINE_FILE}`, the same "
                  f"protocol with `--model cable`) and the paper's Table 6:", markdown_table(pd.DataFrame(rows))]
    elif model != "cable":
        lines.append("(`calbench table --baseline DIR` with a run of the plain model puts its Table 6 beside "
                     "this one.)")
    return "\n\n".join(lines)


def diagnosis_lines(doc: dict) -> list[str]:
    """The Model adequacy paragraph and table of a ``diagnose.json``: the residual structure, the two choices with
    the protocol each comes from (``chosen_by``) and the candidates that only help inside known sessions. A file
    written before ``chosen_by`` (its choices by random folds and the paper's random cases) reads as it did."""
    found = [t for t in doc["tests"] if t["finds_structure"]]
    basis = doc.get("chosen_by")
    if basis is None:
        choices = (f". It chooses `{doc['chosen_for_protocol']}` for the paper's experiment (the lowest mean "
                   f"validation RMSE on {doc['protocol_cases']} cases of the protocol) and `{doc['chosen']}` for a "
                   f"calibration on all rows (the lowest {doc['folds']}-fold cross-validated RMSE):")
    else:
        inside = ", ".join(f"`{m}`" for m in doc.get("helps_only_inside_sessions", []))
        choices = (f". It chooses `{doc['chosen_for_protocol']}` for the paper's experiment (by "
                   f"{basis['chosen_for_protocol']['protocol']}) and `{doc['chosen']}` for a calibration on all rows "
                   f"(by {basis['chosen']['protocol']})" + (f"; {inside} only help inside known sessions (a gain on "
                                                            f"random folds, none on session folds)" if inside else "")
                   + ":")
    key = "protocol_rmse" if basis is None else basis["chosen_for_protocol"]["score"]
    rows = []
    for c in sorted(doc["candidates"], key=lambda c: c[key]):
        effective = c.get("effective", c["parameters"])
        row = {"model": c["model"], "parameters (effective)": f"{c['parameters']} ({effective})",
               "paper's protocol (mm)": f"{c['protocol_rmse']:.3f}"}
        if doc.get("session_protocol"):
            row["leave-sessions-out (mm)"] = f"{c['session_protocol_rmse']:.3f}"
        row |= {"CV RMSE, random folds (mm)": f"{c['cv_rmse']:.3f}",
                "CV RMSE, session folds (mm)": f"{c['cv_rmse_grouped']:.3f}", "BIC": f"{c['bic']:.1f}"}
        rows.append(row)
    return [f"`calbench diagnose` of the plain model on all {doc['rows']} rows (`{DIAGNOSIS_FILE}`): RMSE "
            f"{doc['baseline_rmse']:.3f} mm; structure at p < {doc['alpha']} in "
            + (", ".join(f"{t['against']} ({t['test']} {t['statistic']:.3g}, p = {t['p_value']:.2g})" for t in found)
               or "nothing") + choices, markdown_table(pd.DataFrame(rows))]


def solution_flags(run: Run, method: str) -> str:
    """What an engineer must know of ``method``'s solutions (the Table 5 method, paper rule) before
    using them on a controller, from params.csv and identify.csv: DH and port parameters on a bound
    of the default box (±5 mm, ±8°, the port ±5 mm around its pre-fit, a tracker's frame and tool ±200 mm, ±180°,
    :class:`ParameterLayout`),
    parameters whose σ at the reference optimum exceeds their estimate (its change from the start),
    and pairs correlated beyond 0.95 there (:mod:`bench.experiment.identify`)."""
    ident = run.identify
    params = run.params
    if not len(ident) or method not in set(params["method"]):
        return ""
    optimum = ident[ident["point"] == "optimum"]
    starts = params[params["method"] == BEFORE].set_index("case")
    mine = params[params["method"] == method].set_index("case")
    reported = set(successful(run.records).query("method == @method")["case"])
    on_bound: dict[str, int] = {}
    weak: dict[str, int] = {}
    boxed, half = boxed_parameters(run)  # DH deviations and the port (the extensions have boxes of their own)
    for case in sorted(reported & set(starts.index) & set(mine.index)):
        at = optimum[optimum["case"] == case].set_index("parameter")
        start = starts.loc[case, boxed].to_numpy(float)
        value = mine.loc[case, boxed].to_numpy(float)
        for name, bound, change in zip(boxed, on_a_bound(value, start - half, start + half).tolist(),
                                       np.abs(value - start).tolist()):
            if bound:
                on_bound[name] = on_bound.get(name, 0) + 1
            if name in at.index and insignificant(at.loc[name, "role"], float(at.loc[name, "std"]), change):
                weak[name] = weak.get(name, 0) + 1
    pairs = optimum[optimum["max_corr"].abs() > CORRELATION_LIMIT]
    correlated = sorted({tuple(sorted((r.parameter, r.max_corr_with))) for r in pairs.itertuples()})
    cases = len(reported)
    listed = lambda counts: ", ".join(  # noqa: E731
        f"{n} ({k}/{cases})" for n, k in sorted(counts.items(), key=lambda i: -i[1]))
    pair_text = ", ".join(f"{a}~{b}" for a, b in correlated[:12]) + (
        f" and {len(correlated) - 12} more" if len(correlated) > 12 else "")
    framed = any(n.startswith((BASE_PREFIX, TOOL_PREFIX)) for n in boxed)
    frames = ", a tracker's frame and tool ±200 mm, ±180°" if framed else ""
    findings = ((f"on a bound of the box (±5 mm, ±8°, port ±5 mm{frames}), in how many cases", listed(on_bound),
                 "bound"),
                ("σ at the reference optimum exceeds the estimate", listed(weak), "insignificant"),
                (f"correlated beyond {CORRELATION_LIMIT} at the reference optimum (in some case)", pair_text,
                 "correlated"))
    lines = [f"**Before using {labels(run.records)[method]}'s table on a controller** (its {cases} cases, the "
             f"Table 5 method):"]
    lines += [f"- {what}: " + (f"{found}; {MEANING[kind]}." if found else "none.") for what, found, kind in findings]
    return "\n".join(lines)


def identifiability_section(run: Run) -> str:
    """What the cases' training data can identify (``identify.csv``, :mod:`bench.experiment.identify`): rank,
    condition and observability at the start and at the reference optimum, and per parameter its
    role, its standard deviation at the optimum and its strongest correlation."""
    ident = run.identify
    if not len(ident):
        return "This folder has no `identify.csv` (written by an older calbench): no identifiability analysis."
    by_point = {point: frame for point, frame in ident.groupby("point")}
    start, optimum = by_point.get("start", ident.iloc[:0]), by_point.get("optimum", ident.iloc[:0])
    cases = ident["case"].nunique()

    def spread(frame: pd.DataFrame, column: str, fmt: str) -> str:
        values = frame.groupby("case")[column].first().astype(float)
        if values.min() == values.max():
            return format(values.iloc[0], fmt)
        return f"{format(values.median(), fmt)} (median; {format(values.min(), fmt)}–{format(values.max(), fmt)})"

    parameters = list(dict.fromkeys(ident["parameter"]))
    lines = [f"The {run.env.get('model', 'cable')} model's Jacobian on each case's training rows (`identify.csv`; QR "
             f"with column pivoting, columns scaled by the bounds, `kinematics.identifiability`): at the start "
             f"({baseline(run.records)}) "
             f"rank {spread(start, 'rank', 'g')} of {len(parameters)} parameters, condition number "
             f"{spread(start, 'condition', '.3g')}, O1 {spread(start, 'o1', '.3g')}, O3 {spread(start, 'o3', '.3g')} "
             f"mm; at the reference optimum rank {spread(optimum, 'rank', 'g')}, condition number "
             f"{spread(optimum, 'condition', '.3g')}, residual noise σ̂ {spread(optimum, 'sigma_mm', '.3f')} mm "
             f"({cases} cases). The standard deviations below are σ̂·sqrt(diag((JᵀJ)⁺)) at the optimum, median "
             f"over the cases; a role that differs between cases shows how many cases have it."]
    rows = []
    for name in parameters:
        at_start = start[start["parameter"] == name]
        roles = at_start["role"].value_counts()
        role = roles.index[0] + ("" if roles.iloc[0] == len(at_start) else f" ({roles.iloc[0]} of {len(at_start)})")
        combos = at_start["combination"][at_start["combination"] != ""]
        at_optimum = optimum[optimum["parameter"] == name]
        partners = at_optimum["max_corr_with"][at_optimum["max_corr_with"] != ""]
        partner = partners.value_counts().index[0] if len(partners) else ""
        corr = at_optimum["max_corr"][at_optimum["max_corr_with"] == partner].astype(float).median() if partner \
            else float("nan")
        rows.append({"parameter": name, "role at the start": role,
                     "combination (in a case that has one)": combos.iloc[0] if len(combos) else "",
                     "std at the optimum": f"{at_optimum['std'].astype(float).median():.4g}"
                                           + ("°" if (at_optimum["kind"] == "angle").any() else " mm"),
                     "strongest correlation": f"{partner} {corr:+.3f}" if partner else ""})
    lines += ["", markdown_table(pd.DataFrame(rows)), "",
              "A parameter without effect keeps its start value, and the members of a combination split it "
              "arbitrarily: raw parameter errors against a truth measure this as much as the method, so the "
              "truth columns of Table 6 also give gauge-free errors (after the best rigid alignment, and in the "
              "identifiable subspace). `--params base` runs the methods on the base set alone; `calbench identify` "
              "analyses any data file, `calbench calibrate` warns of parameters on a bound, insignificant or "
              "strongly correlated."]
    return "\n".join(lines)


def on_paper_robot(run: Run) -> bool:
    """The paper's experiment: its IRB 120 DH table measured by a cable (only then are Tables 5–7 set beside the
    paper's)."""
    return (run.env.get("nominal_dh") == nominal_kinematics(IRB120)["nominal_dh"]
            and run.env.get("model", "cable").startswith("cable"))


def baseline(records: pd.DataFrame) -> str:
    """What the "Before" rows are: their record's message (the DH cable baseline for a run without them)."""
    before = records.loc[records["method"] == BEFORE, "message"]
    return str(before.iloc[0]) if len(before) else "nominal DH with the anchor fitted on the training set"


def robot_sentence(env: dict) -> str:
    """The nominal kinematics of a run, from env.json: the DH table, or a chain's parameterisation and size."""
    if "nominal_dh" in env:
        dh = env["nominal_dh"]
        return (f"nominal DH a = {dh['a']} mm, d = {dh['d']} mm, α = {dh['alpha_deg']}°, "
                f"θ offset = {dh['theta_offset_deg']}°")
    chain = env["kinematics"]
    return (f"a {chain['parameterisation']} chain of {len(chain['steps'])} elementary transforms with "
            f"{len(env['nominal_parameters'])} kinematic parameters (`env.json` kinematics; Table 5 lists them)")


def _rule_sentence(stop: dict) -> str:
    """The rule env.json records, in :meth:`optimizers.StopRule.sentence`'s words. A ``budget`` rule without a
    ``unit`` was written before the units, when a Jacobian row counted one evaluation: it is worded as
    ``budget-evals``, which is what it was."""
    if not stop:
        return "not recorded"
    if stop.get("rule") == BUDGET and "unit" not in stop:
        stop = {**stop, "rule": BUDGET_EVALS}
    return StopRule.from_description(stop).sentence()


def protocol(run: Run) -> str:
    env, records = run.env, run.records
    data, split, stop = env.get("data", {}), env.get("split", {}), env.get("stop", {})
    selection = ParameterSelection.from_description(env.get("params", {}))
    versions = ", ".join(f"{k} {v}" for k, v in env.get("versions", {}).items()) or "not recorded"
    methods = [m for m in labels(records).values() if m != "Before"]
    lines = [
        f"Command: `{env.get('command', 'not recorded')}`",
        f"Data: {data.get('name', '?')} at `{data.get('path', '?')}`, {data.get('rows', '?')} rows, "
        f"sha256 `{data.get('sha256', '?')}`" + (f", synthetic measurement noise {data['noise_mm']} mm"
                                                 if data.get("noise_mm") is not None else ""),
        *(f"Data warning: {note}" for note in data.get("warnings", [])),
        f"Robot: {env.get('robot', '?')}; " + robot_sentence(env),
        f"Cases: {env.get('cases', records['case'].nunique())}, each {split.get('case_size', '?')} samples drawn "
        f"without replacement, {split.get('train', '?')} for training and {split.get('validation', '?')} for "
        f"validation (`cases.csv`)" + split_sentence(split.get("rows", "random")),
        f"Stop rule (Tables 5–7): {_rule_sentence(stop)}",
        *((f"Loss: {loss_sentence(env)}",) if "loss" in env else ()),
        f"Parameters: {selection.sentence()}" + ("" if selection.is_all else
                                                 " (the `fixed` column of params.csv lists them per case)"),
        f"Methods: {', '.join(methods)}; baseline \"Before\": {baseline(records)}",
        f"Seed {env.get('seed', '?')}" + (f" (the methods' generators: --method-seed {env['method_seed']})"
                                           if "method_seed" in env else "")
        + f"; {env.get('threads', '?')} thread(s) on {env.get('platform', '?')}; commit `{env.get('commit', '?')}`; "
        f"started {env.get('started', '?')}; {number(env.get('seconds', float('nan')), 1)} s in all",
        f"Versions: {versions}",
    ]
    return "\n".join(f"- {line}" for line in lines)


def split_sentence(rows: str) -> str:
    """What the validation rows of the cases measure, by the protocol's ``--split``
    (:data:`bench.experiment.protocol.SPLITS`)."""
    if rows == "sessions":
        return ("; whole measurement sessions held out (`--split sessions`): no validation row shares a session "
                "with a training row, so the validation RMSE is the accuracy in a session the fit has not seen")
    return ("; rows drawn at random (the paper's split): validation rows may share a measurement session with "
            "training rows, so the validation RMSE also rewards interpolation inside known sessions")


def failures(records: pd.DataFrame) -> str:
    failed = records[failed_mask(records)]
    if failed.empty:
        return "None: every method succeeded on every case."
    names = labels(records)
    frame = pd.DataFrame({"Method": failed["method"].map(names), "case": failed["case"].astype(str),
                          "status": failed["status"], "message": failed["message"]})
    return (f"{len(failed)} run(s) failed; they are excluded from every mean, spread, test and figure and counted "
            f"in the \"cases (failed)\" column of Table 6.\n\n{markdown_table(frame)}")


# --- Table 6 beside the paper and the disagreements ----------------------------------------------


# --- Table 7 and Table 5 beside the paper --------------------------------------------------------


# --- consistency ---------------------------------------------------------------------------------


