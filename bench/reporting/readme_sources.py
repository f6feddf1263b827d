"""What the sections of ``results/README.md`` (:mod:`bench.reporting.readme_numbers`) read and write with: the
committed files (:class:`Committed`), the per-method means the page quotes, the methods by the names the page gives
them, and :class:`Span`, the smallest and largest of some values formatted as one range."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from bench.reporting.tables import Run, load_run, successful

LABELS = {"ekf": "M1 EKF", "lm": "M2 LM", "pso": "M3 PSO", "ukf-vslm": "M4 UKF-VSLM", "ekf-icmaes": "M5 EKF-ICMA-ES",
          "lm-bas": "M6 LM-BAS", "amlm": "M7 AMLM", "bipso": "M8 BIPSO", "amlm-bipso": "M9 AMLM-BIPSO"}
"""The paper's methods by the name and id the page gives them (DESIGN.md, "The nine methods")."""
LEAST_SQUARES = ["ekf", "lm", "ukf-vslm", "ekf-icmaes", "lm-bas"]  # the page's "least-squares methods and filters"
GRADIENT = [*LEAST_SQUARES, "amlm", "amlm-bipso"]  # "the gradient methods and filters": every method but the swarms
FILTERS = ["ekf", "ukf-vslm", "ekf-icmaes"]
SWARMS = ["pso", "bipso"]
REFERENCE = "amlm-bipso"  # M9, against which the paper's Table 7 tests every other method
TABLES = {"new": "reference/robotcali-new", "r130": "reference/robotcali-130", "synthetic": "reference/synthetic",
          "base": "reference/robotcali-new-base", "group": "reference/robotcali-new-group",
          "toolgroup": "reference/robotcali-new-toolgroup"}
"""The table reference runs by the page's names for them."""


class Span:
    """The smallest and the largest of ``values``, formatted alike and joined by an en dash."""

    def __init__(self, values: Iterable[float]) -> None:
        numbers = [float(v) for v in values]
        self.lo, self.hi = min(numbers), max(numbers)

    def __format__(self, spec: str) -> str:
        lo, hi = format(self.lo, spec), format(self.hi, spec)
        return lo if lo == hi else f"{lo}–{hi}"


class Committed:
    """The committed files under ``root`` (a results/ folder), each read once: ``c(name)`` reads a JSON, CSV or
    Parquet file by its suffix, ``c.run(name)`` a run folder."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._read: dict[str, Any] = {}

    def __call__(self, name: str) -> Any:
        if name not in self._read:
            path = self.root / name
            read = {".json": lambda: json.loads(path.read_text()), ".csv": lambda: pd.read_csv(path),
                    ".parquet": lambda: pd.read_parquet(path)}.get(path.suffix, lambda: load_run(path))
            self._read[name] = read()
        return self._read[name]

    def run(self, name: str) -> Run:
        return self(name)


def means(run: Run, column: str = "rmse") -> pd.Series:
    """Per method, the mean of ``column`` over its successful cases (Table 6's means)."""
    return successful(run.records).groupby("method")[column].mean()


def listing(values: pd.Series, decimals: int = 2, label: Callable[[str], str] = LABELS.__getitem__) -> str:
    """``"M4 UKF-VSLM 3.13, M5 EKF-ICMA-ES 3.29, …"``: the methods of ``values`` in its order, each with its value."""
    return ", ".join(f"{label(str(m))} {v:.{decimals}f}" for m, v in values.items())


def ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def short_commit(commit: str, dirty: bool = False) -> str:
    return commit[:7] + ("+dirty" if dirty or commit.endswith("+dirty") else "")
