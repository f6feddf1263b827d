"""The run beside the paper: Tables 5–7 next to the published numbers (:mod:`bench.reporting.published`), the
rankings, gains, times and tests put in sentences, and where the run and the paper disagree."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats as sps

from bench.reporting import published as paper
from bench.reporting.stats import signed_rank_p_from_sums
from bench.reporting.tables import (
    BEFORE,
    DASH,
    Run,
    Tables,
    labels,
    markdown_table,
    number,
    p_value,
    present_truth_columns,
    theta_cell,
)

SIGNIFICANCE = 0.05


def _paper_rows(t6: pd.DataFrame) -> pd.DataFrame:
    """Measured Table 6 rows of the baseline and the paper's methods, indexed by paper item ("Before", "M1"..)."""
    rows = t6[(t6["method"] == BEFORE) | (t6["paper_id"] != "")]
    return rows.assign(item=np.where(rows["method"] == BEFORE, "Before", rows["paper_id"])).set_index("item")


def _ranks(values: pd.Series) -> pd.Series:
    return values.rank(method="min")


def table6_beside_paper(t6: pd.DataFrame) -> pd.DataFrame:
    published = paper.table6()
    measured = _paper_rows(t6)
    both = [i for i in published.index if i != "Before" and i in measured.index
            and np.isfinite(measured.loc[i, "rmse_mean"])]
    measured_rank, paper_rank = _ranks(measured.loc[both, "rmse_mean"]), _ranks(published.loc[both, "rmse"])
    rows = []
    for item in published.index:
        here = measured.loc[item] if item in measured.index else pd.Series(dtype=float)
        mean = {c: here.get(f"{c}_mean", np.nan) for c in ("rmse", "mae", "max", "seconds")}
        rows.append({
            "Item": here.get("label", item),
            "RMSE measured": number(mean["rmse"], 3), "RMSE paper": number(published.loc[item, "rmse"], 3),
            "MAE measured": number(mean["mae"], 3), "MAE (\"Std\") paper": number(published.loc[item, "mae"], 3),
            "Max measured": number(mean["max"], 3), "Max paper": number(published.loc[item, "max"], 3),
            "Time measured": DASH if item == "Before" else number(mean["seconds"], 3),
            "Time paper": number(published.loc[item, "seconds"], 3),
            "rank measured": number(measured_rank.get(item, np.nan), 0),
            "rank paper": number(paper_rank.get(item, np.nan), 0),
        })
    others = t6[(t6["method"] != BEFORE) & (t6["paper_id"] == "")]
    for row in others.itertuples():
        rows.append({"Item": f"{row.label} (not in the paper)", "RMSE measured": number(row.rmse_mean, 3),
                     "MAE measured": number(row.mae_mean, 3), "Max measured": number(row.max_mean, 3),
                     "Time measured": number(row.seconds_mean, 3)})
    return pd.DataFrame(rows).fillna(DASH)


def percent(value: float) -> str:
    return DASH if not np.isfinite(value) else f"{number(100.0 * value, 2)} %"


def relative(gain: float) -> str:
    """``12.34 % lower`` / ``5.00 % higher`` for ``gain = 1 − new/old``."""
    return f"{percent(abs(gain))} {'lower' if gain >= 0 else 'higher'}"


def disagreements(run: Run, tables: Tables) -> list[str]:
    """Sentences with the measured and published numbers side by side."""
    records, t6 = run.records, tables.table6.set_index("method")
    names = labels(records)
    published = paper.table6()
    ref, ref_label = tables.reference, names[tables.reference]
    calibrated = t6.drop(index=BEFORE)["rmse_mean"].dropna()
    lines = []
    if present_truth_columns(records):
        lines.append("These records come from synthetic data with a known truth, the paper's from the RobotCali "
                     "measurements: absolute numbers are not comparable, orderings and ratios are.")
    best = calibrated.idxmin()
    paper_best = published.drop(index="Before")["rmse"].idxmin()
    verdict = "agrees with" if t6.loc[best, "paper_id"] == paper_best else "differs from"
    lines.append(f"Lowest mean validation RMSE: measured {names[best]} ({number(calibrated[best], 3)} mm) — "
                 f"{verdict} the paper's {paper_best} {paper.METHOD_NAMES[paper_best]} "
                 f"({number(published.loc[paper_best, 'rmse'], 3)} mm).")
    lines.append(ranking_sentence(t6, names))
    lines.append(improvement_sentence(t6, ref, ref_label))
    others = calibrated.drop(index=ref, errors="ignore")
    if ref in calibrated.index and not others.empty:
        rival = others.idxmin()
        paper_rival = published.drop(index=["Before", "M9"])["rmse"].idxmin()
        gain = 1.0 - calibrated[ref] / calibrated[rival]
        paper_gain = 1.0 - published.loc["M9", "rmse"] / published.loc[paper_rival, "rmse"]
        lines.append(f"{ref_label} against the best other method, {names[rival]}: RMSE {number(calibrated[ref], 3)} "
                     f"vs {number(calibrated[rival], 3)} mm, {relative(gain)}; paper: M9 against {paper_rival}, "
                     f"{number(published.loc['M9', 'rmse'], 3)} vs {number(published.loc[paper_rival, 'rmse'], 3)} mm, "
                     f"{relative(paper_gain)}.")
    lines += time_sentences(t6, ref, ref_label, names)
    lines.append(significance_sentence(tables))
    worse = calibrated[calibrated >= t6.loc[BEFORE, "rmse_mean"]]
    if not worse.empty:
        lines.append("Worse than no calibration (mean RMSE at or above Before's "
                     f"{number(t6.loc[BEFORE, 'rmse_mean'], 3)} mm): "
                     + ", ".join(f"{names[m]} ({number(v, 3)} mm)" for m, v in worse.items()) + ".")
    uneven = t6.drop(index=BEFORE).query("failed > 0")
    if not uneven.empty:
        lines.append("Means are over each method's successful cases only, so methods with failures ("
                     + ", ".join(f"{names[m]}: {r.failed} of {r.cases + r.failed}" for m, r in uneven.iterrows())
                     + ") are averaged over fewer, different cases; the Wilcoxon and Friedman tests pair by case.")
    return lines


def ranking_sentence(t6: pd.DataFrame, names: dict[str, str]) -> str:
    published = paper.table6()
    common = t6[(t6["paper_id"] != "") & t6["rmse_mean"].notna()].set_index("paper_id")
    common = common[common.index.isin(published.index)]
    if len(common) < 2:
        return "Fewer than two of the paper's methods ran successfully, so their order cannot be compared."
    measured_order = common["rmse_mean"].sort_values(kind="stable").index
    paper_order = published.loc[common.index, "rmse"].sort_values(kind="stable").index
    tau = sps.kendalltau(common["rmse_mean"], published.loc[common.index, "rmse"]).statistic
    return (f"Order by mean RMSE of the {len(common)} paper methods that ran: measured "
            f"{' < '.join(measured_order)}; paper {' < '.join(paper_order)} (Kendall τ = {number(tau, 2)}).")


def improvement_sentence(t6: pd.DataFrame, ref: str, ref_label: str) -> str:
    published = paper.table6()
    parts, paper_parts = [], []
    for column, title in (("rmse", "RMSE"), ("mae", "MAE"), ("max", "Max")):
        before, after = t6.loc[BEFORE, f"{column}_mean"], t6.loc[ref, f"{column}_mean"]
        parts.append(f"{title} {number(before, 3)} → {number(after, 3)} ({percent(1.0 - after / before)})")
        p_before, p_after = published.loc["Before", column], published.loc["M9", column]
        paper_parts.append(f"{title} {number(p_before, 3)} → {number(p_after, 3)} "
                           f"({percent(1.0 - p_after / p_before)})")
    return (f"Improvement of {ref_label} over Before: measured {', '.join(parts)}; "
            f"paper (M9): {', '.join(paper_parts)}.")


def time_sentences(t6: pd.DataFrame, ref: str, ref_label: str, names: dict[str, str]) -> list[str]:
    published = paper.table6()
    seconds = t6.drop(index=BEFORE)["seconds_mean"].dropna()
    if seconds.empty or ref not in seconds.index:
        return []
    fastest, slowest = seconds.idxmin(), seconds.idxmax()
    paper_seconds = published.drop(index="Before")["seconds"]
    lines = [f"Fastest method: measured {names[fastest]} ({number(seconds[fastest], 3)} s per case), slowest "
             f"{names[slowest]} ({number(seconds[slowest], 3)} s); paper: fastest {paper_seconds.idxmin()} "
             f"({number(paper_seconds.min(), 3)} s), slowest {paper_seconds.idxmax()} "
             f"({number(paper_seconds.max(), 3)} s). The paper's times are its \"total execution time\" "
             "and may not be per case; compare ratios."]
    ratios = []
    for method, value in seconds.drop(index=ref).items():
        pid = t6.loc[method, "paper_id"]
        published_ratio = (f"paper {number(paper_seconds['M9'] / paper_seconds[pid], 2)}×"
                           if pid in paper_seconds.index else "not in the paper")
        ratios.append(f"{names[method]} {number(seconds[ref] / value, 2)}× ({published_ratio})")
    if ratios:
        lines.append(f"Time of {ref_label} relative to each other method, measured (paper M9): {'; '.join(ratios)}.")
    return lines


def significance_sentence(tables: Tables) -> str:
    t7 = tables.table7
    tested = t7["p"].notna()
    raw, holm = int((t7["p"] < SIGNIFICANCE).sum()), int((t7["p_holm"] < SIGNIFICANCE).sum())
    published = paper.table7()
    paper_count = int((published["p"] < SIGNIFICANCE).sum())
    text = (f"Wilcoxon: {raw} of {int(tested.sum())} comparisons of the reference have p < {SIGNIFICANCE} "
            f"({holm} after Holm's adjustment); paper: {paper_count} of {len(published)} (no adjustment).")
    n = int(t7["n_nonzero"].max()) if len(t7) else 0
    if 0 < n and 2.0 / 2**n >= SIGNIFICANCE:
        text += (f" With at most {n} non-zero paired differences the smallest possible exact two-sided p is "
                 f"2/2^{n} = {p_value(2.0 / 2**n)}, so no comparison can reach {SIGNIFICANCE}; the paper had "
                 f"{paper.PAPER_CASES} cases.")
    return text


def _printed_decimals(value: float) -> int:
    text = repr(float(value))
    return len(text.split(".")[1]) if "." in text else 0


def table7_beside_paper(tables: Tables) -> str:
    published = paper.table7()
    measured = tables.table7.set_index("other_paper_id")
    reference_ids = tables.table7["reference_paper_id"]
    reference_is_m9 = bool(len(reference_ids)) and bool(reference_ids.eq(paper.PAPER_REFERENCE).all())
    rows, notes = [], []
    for other, row in published.iterrows():
        recomputed = signed_rank_p_from_sums(int(row.r_plus), int(row.r_minus))
        here = measured.loc[other] if reference_is_m9 and other in measured.index else None
        rows.append({
            "Comparison": f"M9 versus {other}",
            "R+ / R− measured": DASH if here is None else f"{number(here.r_plus, 1)} / {number(here.r_minus, 1)}",
            "p measured": DASH if here is None else p_value(here.p),
            "R+ / R− paper": f"{int(row.r_plus)} / {int(row.r_minus)}",
            "p paper (printed)": f"{row.p:g}",
            "exact p of the paper's R+ / R−": p_value(recomputed),
        })
        if round(recomputed, _printed_decimals(row.p)) != row.p:
            notes.append(f"the paper prints p = {row.p:g} for M9 versus {other} with R+ / R− = {int(row.r_plus)} / "
                         f"{int(row.r_minus)}, but the exact two-sided p of those rank sums is {p_value(recomputed)}")
    text = markdown_table(pd.DataFrame(rows))
    if not reference_is_m9:
        text = (f"The measured reference ({tables.reference}) is not the paper's M9, so only the paper's side is "
                f"filled in.\n\n" + text)
    if notes:
        text += "\n\nNoticed in the paper: " + "; ".join(notes) + "."
    return text


def table5_beside_paper(t5: pd.DataFrame, method_label: str) -> str:
    """Measured and published calibrated DH values per joint, and the paper's deviations outside its own bounds."""
    published = paper.table5()
    measured = t5[t5["kind"] != "anchor"].pivot(index="joint", columns="kind", values="value")
    columns = {"a": "a_mm", "d": "d_mm", "alpha": "alpha_deg", "theta": "theta_offset_deg"}
    titles = {"a": "a (mm)", "d": "d (mm)", "alpha": "α (°)", "theta": "θ (°)"}
    rows = []
    for joint in published.index:
        row = {"Joint i": str(joint)}
        for symbol, column in columns.items():
            here = measured[symbol].get(joint, np.nan)
            there = published.loc[joint, column]
            if symbol == "theta":
                row[f"{titles[symbol]} measured"] = theta_cell(joint, number(here, 3))
                row[f"{titles[symbol]} paper"] = theta_cell(joint, number(there, 3))
            else:
                row[f"{titles[symbol]} measured"] = number(here, 3)
                row[f"{titles[symbol]} paper"] = number(there, 3)
        rows.append(row)
    text = f"Measured: {method_label}, mean over its successful cases. Paper: AMLM-BIPSO, Table 5.\n\n"
    text += markdown_table(pd.DataFrame(rows))
    deviations = paper.table5_deviations()
    outside = []
    for column, bound, unit in (("a_mm", paper.BOUNDS["length_mm"], "mm"), ("d_mm", paper.BOUNDS["length_mm"], "mm"),
                                ("alpha_deg", paper.BOUNDS["angle_deg"], "°"),
                                ("theta_offset_deg", paper.BOUNDS["angle_deg"], "°")):
        for joint, value in deviations[column].items():
            if abs(value) > bound:
                symbol = column.split("_")[0]
                outside.append(f"δ{symbol}{joint} = {number(value, 3)} {unit} (Table 5 "
                               f"{number(published.loc[joint, column], 3)} against the nominal "
                               f"{number(paper.table2().loc[joint, column], 3)})")
    if outside:
        text += (f"\n\nNoticed in the paper: its Table 5 has deviation(s) outside its own stated bounds "
                 f"(±{paper.BOUNDS['length_mm']:g} mm, ±{paper.BOUNDS['angle_deg']:g}°): " + "; ".join(outside) + ".")
    return text
