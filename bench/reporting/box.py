"""How many parameters end on the box: the DH deviations and the port within a thousandth of the box's width of
a bound (:func:`bench.experiment.identify.on_a_bound`), per case, for each method's solution and the reference
optimum. Where most of them do, the optimum is the box's, not the arm's: a ranking of such solutions measures how
each method meets the box."""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.experiment.identify import BOUND_HALF_WIDTH, on_a_bound
from bench.reporting.tables import ANCHOR, BEFORE
from kinematics import ParameterLayout


def boxed_parameters(run) -> tuple[list[str], np.ndarray]:
    """The parameters of ``run`` (a :class:`bench.reporting.tables.Run`) that have the default box (the DH or chain
    deviations and the port; an extension has a box of its own) and their half-widths in display units, from the
    kinds of ``identify.csv``; ``([], [])`` without it."""
    ident = run.identify
    if not len(ident):
        return [], np.zeros(0)
    optimum = ident[ident["point"] == "optimum"]
    kinds = optimum.groupby("parameter")["kind"].first()
    nominal = run.env.get("nominal_dh")
    base = set(ParameterLayout(len(nominal["a"])).names if nominal else run.env["nominal_parameters"]) | set(ANCHOR)
    names = [n for n in dict.fromkeys(optimum["parameter"]) if n in base and n in run.params.columns]
    return names, np.array([BOUND_HALF_WIDTH[kinds[n]] for n in names], dtype=float)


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
