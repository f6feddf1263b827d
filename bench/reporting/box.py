"""How the box decides the results: the report's "The box" section.

* :func:`bound_counts`: how many parameters end on the box (the DH deviations and the port within a thousandth of
  the box's width of a bound, :func:`bench.experiment.identify.on_a_bound`), per case, for each method's solution
  and the reference optimum. Where most of them do, the optimum is the box's, not the arm's: a ranking of such
  solutions measures how each method meets the box.
* :func:`box_section`: the box study's optima (optimum.csv's variants, :mod:`bench.experiment.reference_optimum`:
  the box ×10, no box, the identifiable subset) beside the case's own, and, where the box binds, the methods again
  in the box ×10 (the ``wide-box/`` companion run of ``calbench table``): a method whose average rank there lies
  outside the bootstrap interval of its rank in the default box (:func:`bench.reporting.verdicts.rank_intervals`)
  is flagged.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from bench.experiment.identify import bound_half_width, on_a_bound
from bench.records import OWN_BOX, read_raw
from bench.reporting.protocols import successful_records
from bench.reporting.stop_rule_robustness import average_ranks
from bench.reporting.tables import ANCHOR, BEFORE, labels, markdown_table, method_order, number, successful
from kinematics import ParameterLayout

WIDE_BOX_FOLDER = "wide-box"
"""The subfolder of a table's run folder that holds the methods' run in the widened box."""
WIDE_BOX_SCALE = 10.0
"""The companion's box: the default one scaled by this (the box study's ``box-x10``)."""
VARIANT_WORDS = {"box-x10": "box ×10 (±50 mm, ±80°, port ±50 mm)", "unbounded": "no box",
                 "base-subset": "identifiable subset alone, default box"}
"""The box study's variants (:data:`bench.experiment.reference_optimum.BOX_VARIANTS`) in the report's words."""


def boxed_parameters(run) -> tuple[list[str], np.ndarray]:
    """The parameters of ``run`` (a :class:`bench.reporting.tables.Run`) that have the default box (the DH or chain
    deviations, a tracker's frame and tool and the port; an extension has a box of its own) and the half-widths of
    their bounds in display units (:func:`bench.experiment.identify.bound_half_width`: each group's own), from the
    kinds of ``identify.csv``; ``([], [])`` without it."""
    ident = run.identify
    if not len(ident):
        return [], np.zeros(0)
    optimum = ident[ident["point"] == "optimum"]
    kinds = optimum.groupby("parameter")["kind"].first()
    nominal = run.env.get("nominal_dh")
    base = set(ParameterLayout(len(nominal["a"])).names if nominal else run.env["nominal_parameters"]) | set(ANCHOR)
    names = [n for n in dict.fromkeys(optimum["parameter"]) if n in base and n in run.params.columns]
    return names, np.array([bound_half_width(n, kinds[n]) for n in names], dtype=float)


def bound_counts(run, values: pd.DataFrame) -> pd.Series:
    """Per case (``values``: one row per case, a ``case`` column and the parameters in display units), how many of
    :func:`boxed_parameters` lie on a bound of the box around the case's start (the ``before`` row of params.csv)."""
    names, half = boxed_parameters(run)
    starts = run.params[run.params["method"] == BEFORE].set_index("case")
    counts = {}
    for row in values.itertuples(index=False):
        case = int(row.case)
        if not names or case not in starts.index:
            continue
        start = starts.loc[case, names].to_numpy(float)
        value = np.array([getattr(row, n) for n in names], dtype=float)
        counts[case] = int(on_a_bound(value, start - half, start + half).sum())
    return pd.Series(counts, dtype=float)


BINDING_FALL = 0.01
"""The box *binds* where widening it ×10 lowers the median (over the cases) training objective by more than this
share: a fall that neither the solvers' tolerances (1e-8 and below) nor a parameter the data leave open (which
drifts to a bound without changing the objective) can make."""


def box_binds(folder: Path) -> bool:
    """Whether the box binds (:data:`BINDING_FALL`) on the run in ``folder``, by its optimum.csv (the case's own
    optimum and the box study's ``box-x10`` rows); ``False`` without a box study."""
    path = folder / "optimum.csv"
    if not path.is_file():
        return False
    optimum = read_raw(path, ("case", "loss"), {"variant": str})
    if "variant" not in optimum.columns:
        return False
    return objective_fall(optimum[optimum["variant"] == OWN_BOX], optimum) > BINDING_FALL


def objective_fall(own: pd.DataFrame, study: pd.DataFrame) -> float:
    """The median over the cases of the fall of the training objective from the case's own optimum (``own``: rows
    of optimum.csv) to the box study's ``box-x10`` one (``study``: rows with a ``variant``); ``nan`` without them."""
    wide = study[study["variant"] == "box-x10"].set_index("case")["loss"].astype(float)
    ratio = wide / own.set_index("case")["loss"].astype(float)
    return float(1 - ratio.dropna().median()) if len(ratio.dropna()) else math.nan


def _largest_deviation(run, values: pd.DataFrame) -> tuple[float, float]:
    """The largest length (mm) and angle (°) deviation from the case's start over the rows of ``values``."""
    names, _ = boxed_parameters(run)
    starts = run.params[run.params["method"] == BEFORE].set_index("case")
    kinds = run.identify[run.identify["point"] == "optimum"].groupby("parameter")["kind"].first()
    lengths = [n for n in names if kinds.get(n) != "angle"]
    angles = [n for n in names if kinds.get(n) == "angle"]
    change = (values.set_index("case")[names] - starts.loc[values["case"], names].to_numpy()).abs()
    return float(change[lengths].to_numpy().max()), float(change[angles].to_numpy().max()) if angles else 0.0


def study_table(run) -> pd.DataFrame:
    """One row per optimum of the box study and the case's own (means over the cases)."""
    own = run.optimum.assign(variant="own")
    names, _ = boxed_parameters(run)
    rows = []
    for variant, frame in pd.concat([own, run.box_optima], ignore_index=True).groupby("variant", sort=False):
        ratio = (frame.set_index("case")["loss"].astype(float) / own.set_index("case")["loss"].astype(float)).dropna()
        length, angle = _largest_deviation(run, frame)
        beyond = bound_counts(run, frame) if variant != "base-subset" else pd.Series(dtype=float)
        rows.append({"optimum": "the run's own box" if variant == "own" else VARIANT_WORDS.get(variant, variant),
                     "parameters": str(int(frame["free"].max())) if "free" in frame and frame["free"].max() > 0
                     else str(len(names)),
                     "training RMSE (mm)": number(frame["train_rmse"].astype(float).mean(), 3),
                     "validation RMSE (mm)": number(frame["rmse"].astype(float).mean(), 3),
                     "objective / own box's (median)": number(float(ratio.median()), 3),
                     f"at or beyond the default box (mean of {len(names)})": number(beyond.mean(), 1)
                     if len(beyond) else "–",
                     "largest deviation (mm, °)": f"{length:.1f}, {angle:.1f}"})
    return pd.DataFrame(rows)


def box_section(run) -> str:
    """The report's "The box" section of ``run`` (a :class:`bench.reporting.tables.Run`)."""
    if not len(run.box_optima):
        return ("This folder has no box study (optimum.csv's variants: written by `calbench table` in the default box "
                "with every parameter estimated, unless `--no-box-study`).")
    own = run.optimum.set_index("case")
    wide = run.box_optima[run.box_optima["variant"] == "box-x10"].set_index("case")
    lines = [f"The reference optimum of each case again in wider problems (optimum.csv's `variant` rows, "
             f"`bench.experiment.reference_optimum.box_study`: trf from the case's own optimum), means over the "
             f"{len(own)} cases:", markdown_table(study_table(run))]
    fall = objective_fall(run.optimum, run.box_optima)
    if not fall > BINDING_FALL:
        lines.append(f"Widening the box ×{WIDE_BOX_SCALE:g} lowers the median training objective by less than "
                     f"{100 * BINDING_FALL:g} %: the box does not bind (a parameter the data leave open may sit on a "
                     f"bound without changing the fit), and these results are the arm's, not the box's.")
        return "\n\n".join(lines)
    lines.append(f"**The box binds** (the median objective falls by more than {100 * BINDING_FALL:g} %). Widened "
                 f"×{WIDE_BOX_SCALE:g}, the training objective falls by "
                 f"{100 * fall:.1f} % (median over the cases) and the validation RMSE goes from "
                 f"{own['rmse'].mean():.3f} to {wide['rmse'].mean():.3f} mm (mean): the default box, not the data, "
                 f"decides where the fit ends, and every method's result in this report is measured against that "
                 f"box. {_validation_words(own, wide)}{_unbounded_words(run)} The identifiable subset's row is the "
                 f"fit of only the parameters the data determine at the start.")
    lines += _wide_box_words(run)
    return "\n\n".join(lines)


def _validation_words(own: pd.DataFrame, wide: pd.DataFrame) -> str:
    """Whether the wider fit predicts the validation rows better (the box costs accuracy) or worse (it regularises)."""
    if wide["rmse"].mean() < own["rmse"].mean():
        return "The wider fit also predicts the validation rows better: the box costs accuracy here."
    return ("The wider fit predicts the validation rows worse: the box also acts as a regulariser, holding directions "
            "the training rows would overfit.")


def _unbounded_words(run) -> str:
    """The largest deviation of the optimum without bounds, in words (``""`` without that variant)."""
    free = run.box_optima[run.box_optima["variant"] == "unbounded"]
    if not len(free):
        return ""
    length, angle = _largest_deviation(run, free)
    return (f" Without bounds the largest deviation from the start is {length:.0f} mm and {angle:.0f}° (an arm's "
            f"are a few mm and tenths of a degree): where it is far beyond that, the data leave those directions "
            f"open and the lower objective is an artefact.")


def _wide_box_words(run) -> list[str]:
    """The methods in the default box against the same methods in the box ×10 (the companion), ranks flagged."""
    # deferred: the verdicts' bootstrap (scipy.stats) only for a run whose box binds
    from bench.reporting.verdicts import rank_intervals

    companion = run.path / WIDE_BOX_FOLDER / "records.csv"
    if not companion.is_file():
        return [f"This folder has no `{WIDE_BOX_FOLDER}/` companion (`calbench table` writes one where the box binds, "
                f"unless `--no-box-study`): no ranking in the wider box."]
    default, wide = successful(run.records), successful_records(companion)
    methods = [m for m in method_order(default) if m in set(wide["method"])]
    calibrated = [m for m in methods if m != BEFORE]
    a, b = default.groupby("method")["rmse"].mean(), wide.groupby("method")["rmse"].mean()
    intervals = rank_intervals(run.repeats[run.repeats["method"].isin(calibrated)])
    wide_rank = average_ranks(wide, calibrated)
    flagged = [m for m in calibrated if m in intervals.index
               and not intervals.loc[m, "low"] <= wide_rank.get(m, np.nan) <= intervals.loc[m, "high"]]
    names = labels(default)
    frame = pd.DataFrame({
        "Method": [names[m] for m in methods],
        "default box: RMSE (mm)": [number(a[m], 3) for m in methods],
        f"box ×{WIDE_BOX_SCALE:g}: RMSE (mm)": [number(b[m], 3) for m in methods],
        "default box: rank (95 % interval)": [
            f"{intervals.loc[m, 'rank']:.2f} ({intervals.loc[m, 'low']:.2f}–{intervals.loc[m, 'high']:.2f})"
            if m in intervals.index else "" for m in methods],
        f"box ×{WIDE_BOX_SCALE:g}: rank": [number(wide_rank.get(m, np.nan), 2) if m != BEFORE else "" for m in methods],
        "rank changes": ["**yes**" if m in flagged else "" for m in methods],
    })
    verb, its = ("changes", "its") if len(flagged) == 1 else ("change", "their")
    words = (f"**{len(flagged)} of {len(calibrated)} methods {verb} rank with the box** "
             f"({', '.join(names[m] for m in flagged)}): {its} average rank in the box ×{WIDE_BOX_SCALE:g} lies "
             f"outside the 95 % bootstrap interval of {its} rank in the default box, so {its} place in this report's "
             f"rankings is the box's." if flagged else
             f"No method's average rank in the box ×{WIDE_BOX_SCALE:g} leaves the 95 % bootstrap interval of its rank "
             f"in the default box: the ranking does not hang on the box.")
    return [f"The same methods in the box ×{WIDE_BOX_SCALE:g} (`{WIDE_BOX_FOLDER}/`, a run folder of its own: "
            f"`--box-scale {WIDE_BOX_SCALE:g}`, the primary stop rule, one seed per case) beside the default box:",
            markdown_table(frame), words]
