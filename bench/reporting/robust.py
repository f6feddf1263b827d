"""Both losses side by side: the table's least-squares fit and its robust companion (``--loss``, issue 28).

On a scenario with gross errors (``outlier_share > 0``: ``synthetic-outliers``) ``calbench table`` runs the same
methods again with the scenario's robust loss (:attr:`bench.data.scenarios.Scenario.robust_loss`: ``soft_l1`` at
3σ of its noise) into ``robust/``, a run folder of its own (the primary stop rule, one seed per case).
:func:`robust_section` sets per method the two fits side by side: the validation RMSE (of plain residuals, the
validation rows' gross errors included, so a robust fit need not lower it) and, where a truth is known, the median
over the cases of the gauge-free position error (``pos_err_aligned_mm``, :mod:`kinematics.truth`), the accuracy a
gross error in the training rows spoils."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from bench.reporting.protocols import successful_records
from bench.reporting.tables import BEFORE, labels, markdown_table, method_order, number, successful

ROBUST_FOLDER = "robust"
"""The subfolder of a table's run folder that holds its robust companion run."""


def loss_sentence(env: dict) -> str:
    """The fit's loss of a run's ``env.json`` in words (``""`` for least squares, which records no loss)."""
    if "loss" not in env:
        return ""
    return (f"`{env['loss']}` with the scale {env.get('loss_scale', 1.0):g} mm (`--loss`): every method minimises the "
            f"mean robust cost s²ρ((r/s)²) (the records' objective and optimum.csv); the RMSEs and truth metrics are "
            f"of plain residuals")


def robust_section(run) -> str | None:
    """The report's "Robust fit" section of ``run`` (a :class:`bench.reporting.tables.Run`), or ``None`` where the
    run is a least-squares fit without a robust companion."""
    own = loss_sentence(run.env)
    if own:
        return f"This run fits with a robust loss itself: {own}."
    folder = run.path / ROBUST_FOLDER
    if not (folder / "records.csv").is_file():
        return None
    plain, robust = successful(run.records), successful_records(folder / "records.csv")
    try:
        env = json.loads((folder / "env.json").read_text())
    except (OSError, ValueError):
        env = {}
    methods = [m for m in method_order(plain) if m in set(robust["method"]) and m != BEFORE]
    names = labels(plain)
    columns = {"Method": [names[m] for m in methods],
               "least squares: RMSE (mm)": _per_method(plain, "rmse", methods, "mean"),
               "robust: RMSE (mm)": _per_method(robust, "rmse", methods, "mean")}
    truth = "pos_err_aligned_mm" in plain.columns and plain["pos_err_aligned_mm"].notna().any()
    if truth:
        columns["least squares: position error, aligned, median (mm)"] = _per_method(plain, "pos_err_aligned_mm",
                                                                                     methods, "median")
        columns["robust: position error, aligned, median (mm)"] = _per_method(robust, "pos_err_aligned_mm", methods,
                                                                              "median")
    what = loss_sentence(env)
    lines = [f"The same methods fitted with a robust loss (`{ROBUST_FOLDER}/`, a run folder of its own: the primary "
             f"stop rule, one seed per case) beside the least-squares fit above"
             + (f"; the loss: {what}." if what else ".") + " The validation rows keep their gross errors, so the RMSE "
             "is not where a robust fit shows" + ("; the gauge-free position error against the truth is." if truth
                                                  else "."),
             markdown_table(pd.DataFrame(columns))]
    return "\n\n".join(lines)


def _per_method(records: pd.DataFrame, column: str, methods: list[str], how: str) -> list[str]:
    """The ``how`` (``mean`` or ``median``) of ``column`` over the cases of each of ``methods``, as text."""
    values = records.groupby("method")[column].agg(how)
    return [number(float(values.get(m, np.nan)), 3) for m in methods]
