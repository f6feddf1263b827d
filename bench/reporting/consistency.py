"""The run's own consistency checks, recomputed from its raw files: the residuals against the records' RMSE, the
traces against the final losses, the cases' train/validation split."""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.reporting.tables import (
    BEFORE,
    Run,
    number,
    successful,
)

CONSISTENCY_TOLERANCE_MM = 1e-6


def consistency(run: Run) -> list[str]:
    """Checks that the raw records agree with each other; one sentence per check."""
    return [residuals_check(run), trace_check(run), split_check(run)]


def _runs(index) -> str:
    return ", ".join(f"{method} case {case}" for method, case in index)


def residuals_check(run: Run) -> str:
    """rmse, mae, std (ddof 0) and max of records.csv recomputed from residuals.csv."""
    ok = successful(run.records).set_index(["method", "case"])[["rmse", "mae", "std", "max"]]
    grouped = run.residuals.groupby(["method", "case"])["residual"]
    recomputed = pd.DataFrame({
        "rmse": grouped.apply(lambda r: np.sqrt(np.mean(r**2))),
        "mae": grouped.apply(lambda r: np.mean(np.abs(r))),
        "std": grouped.apply(lambda r: np.std(r.to_numpy())),
        "max": grouped.apply(lambda r: np.max(np.abs(r))),
    }).reindex(ok.index)
    missing = recomputed["rmse"].isna()
    gap = (ok - recomputed)[~missing].abs().max(axis=1)
    mismatched = gap[gap > CONSISTENCY_TOLERANCE_MM].index
    text = (f"`residuals.csv` reproduces rmse, mae, std and max of `records.csv` for "
            f"{len(gap) - len(mismatched)} of {len(ok)} successful runs (largest difference "
            f"{gap.max() if len(gap) else float('nan'):.1e} mm)")
    if len(mismatched):
        text += f"; MISMATCH for {_runs(mismatched)}"
    if missing.any():
        text += f"; no residuals for {_runs(ok.index[missing])}"
    return text + "."


def trace_check(run: Run) -> str:
    """The last traced validation RMSE of every successful calibrated run equals its recorded RMSE."""
    ok = successful(run.records)
    ok = ok[ok["method"] != BEFORE].set_index(["method", "case"])["rmse"]
    last = run.traces.sort_values("iteration").groupby(["method", "case"])["val_rmse"].last()
    traced = pd.concat([ok, last], axis=1, join="inner")
    off = traced[(traced["rmse"] - traced["val_rmse"]).abs() > CONSISTENCY_TOLERANCE_MM]
    text = (f"The last traced validation RMSE equals the recorded RMSE for {len(traced) - len(off)} of "
            f"{len(traced)} traced successful runs")
    if len(off):
        text += "; MISMATCH for " + ", ".join(f"{m} case {c} ({number(r.val_rmse, 6)} traced, {number(r.rmse, 6)} "
                                               f"recorded)" for (m, c), r in off.iterrows())
    untraced = ok.index.difference(traced.index)
    if len(untraced):
        text += f"; no trace for {_runs(untraced)}"
    return text + "."


def split_check(run: Run) -> str:
    """Every case of cases.csv has the training and validation sizes of env.json."""
    split = run.env.get("split", {})
    roles = run.cases.groupby(["case", "role"]).size().unstack(fill_value=0)
    expected = {role: split[role] for role in ("train", "validation") if role in split}
    wrong = [case for case, row in roles.iterrows() if any(row.get(role, 0) != n for role, n in expected.items())]
    if wrong:
        return (f"`cases.csv`: MISMATCH, the split of env.json ({expected}) does not hold for case "
                f"{', '.join(map(str, wrong))}.")
    return (f"`cases.csv`: {len(roles)} cases, each with {expected.get('train', '?')} training and "
            f"{expected.get('validation', '?')} validation samples.")
