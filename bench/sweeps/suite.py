"""The suite: ``calbench table --scenario all`` (or a comma list), one report across scenarios.

A suite folder ``OUT`` holds one complete run folder per scenario (``OUT/<scenario>/``, written
by ``calbench table`` with that scenario, each with its own Tables 5–7 and ``report.md``),
``suite.json`` (the scenarios, and those left out with the reason) and ``report.md`` with
``figures/``, built by :func:`build_suite_report` from the run folders' raw records alone:

* per scenario, each method's mean validation RMSE ± sd over its cases (the primary stop rule);
* the ranking across scenarios: average rank by validation RMSE over every scenario × case where
  all methods reported, per scenario and overall, the Friedman test over those problems and the
  critical-difference diagram (:func:`bench.sweeps.report.cross_ranking`);
* Dolan–Moré performance profiles over the same problems (:mod:`bench.sweeps.report`).

``calbench report OUT`` rebuilds it; each scenario's folder rebuilds with ``calbench report OUT/<scenario>``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from bench.records import reported_mask
from bench.reporting.tables import labels, load_run, markdown_table, mean_sd, method_order
from bench.storage.run_folder import write_atomically
from bench.sweeps.report import critical_difference_lines, cross_ranking, profile_section, ranking_lines

SUITE_JSON = "suite.json"
REPORT = "report.md"


def is_suite_folder(path: str | Path) -> bool:
    return (Path(path) / SUITE_JSON).is_file()


def write_suite_manifest(folder: Path, scenarios: list[str], skipped: dict[str, str]) -> None:
    doc = {"format": 1, "scenarios": scenarios, "skipped": skipped}
    write_atomically(folder / SUITE_JSON, (json.dumps(doc, indent=2) + "\n").encode())


def suite_records(folder: Path) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
    """The primary-rule records and the reference optima of every scenario's run, with the problem
    columns of :data:`bench.sweeps.spec.PROBLEM_COLUMNS` (scenario, model, case size, train fraction, stop
    rule, seed, case); and ``suite.json``."""
    manifest = json.loads((folder / SUITE_JSON).read_text())
    records, optima = [], []
    for name in manifest["scenarios"]:
        run = load_run(folder / name)
        split = run.env["split"]
        keys = {"scenario": name, "model": run.env.get("model", "cable"), "case_size": split["case_size"],
                "train_fraction": split["train"] / split["case_size"], "stop_rule": run.env["stop"]["rule"],
                "seed": run.env["seed"]}
        records.append(run.records.assign(**keys))
        optima.append(run.optimum.assign(**keys))
    return pd.concat(records, ignore_index=True), pd.concat(optima, ignore_index=True), manifest


def scenario_means(records: pd.DataFrame) -> pd.DataFrame:
    """Methods × scenarios: mean validation RMSE ± sd over the reported cases (mm), failures counted."""

    names = labels(records)
    rows = []
    for method in method_order(records):
        row: dict[str, object] = {"method": names[method]}
        for scenario, frame in records.groupby("scenario", sort=False):
            mine = frame[(frame["method"] == method)]
            ok = mine[reported_mask(mine)]["rmse"].astype(float)
            failed = len(mine) - len(ok)
            row[scenario] = mean_sd(ok.mean(), ok.std(ddof=1), 3) + (f" ({failed} failed)" if failed else "")
        rows.append(row)
    return pd.DataFrame(rows)


def build_suite_report(folder: str | Path) -> Path:
    """Writes ``report.md`` and ``figures/`` of the suite folder from its scenarios' run folders."""

    folder = Path(folder)
    records, optima, manifest = suite_records(folder)
    lines = [f"# Suite of {len(manifest['scenarios'])} scenarios", "",
             "Every method of the runs below on every case of each scenario, under each run's primary stop rule; "
             "each scenario's own Tables 5–7 are in its folder. Computed from the run folders' raw records "
             "(`calbench report` on this folder rebuilds this page).", ""]
    lines += ["| scenario | folder | cases | case size | model |", "|:---|:---|---:|---:|:---|"]
    for name in manifest["scenarios"]:
        part = records[records["scenario"] == name]
        lines.append(f"| {name} | [{name}/]({name}/report.md) | {part['case'].nunique()} | "
                     f"{part['case_size'].iloc[0]} | {part['model'].iloc[0]} |")
    for name, reason in manifest.get("skipped", {}).items():
        lines.append(f"| {name} | left out: {reason} | | | |")
    lines += ["", "## Validation RMSE per scenario", "", "Mean ± sd over the cases (mm).", "",
              markdown_table(scenario_means(records))]
    ranking, test = cross_ranking(records)
    lines += ["", "## Ranking across scenarios", ""] + ranking_lines(records, ranking, test, "scenario × case problems")
    lines += critical_difference_lines(folder, records, ranking, test, "scenarios × cases")
    lines += [""] + profile_section(folder, records, optima)
    write_atomically(folder / REPORT, ("\n".join(lines) + "\n").encode())
    return folder / REPORT


__all__ = ["build_suite_report", "is_suite_folder", "scenario_means", "suite_records", "write_suite_manifest"]
