"""Every number of ``results/README.md``, computed from the committed files under ``results/``.

The page is generated from a template, ``results/README.in.md``: its prose, with a named field wherever a measured
number stands (or a list of methods in an order a measurement gave), ``{section.name:format}`` in Python's format
mini-language. Each function of :data:`SECTIONS` reads the committed files its part of the page quotes (run folders
through :func:`bench.reporting.tables.load_run` and the reporting modules' own functions, ``verdicts.csv``,
``diagnose.json``, the sweep's Parquet store, the benchmark files) and returns its values unformatted; :func:`render`
fills the template. ``python -m bench.reporting.readme_numbers`` prints the page, ``--write`` rewrites it, ``--check``
exits 1 with a unified diff where the committed page differs (``tests/test_readme_numbers.py`` runs the check).
What the sections share (the committed files, the methods' names, :class:`Span`) is in
:mod:`bench.reporting.readme_sources`; the sections on the model (``diagnose``, the sessions modelled) are in
:mod:`bench.reporting.readme_sections`.

A template rather than a page assembled in code, so that the prose stays prose a reviewer reads and edits as the
page, each number's format sits in the sentence that quotes it, and the code holds only how each number comes from
which file; unformatted values, so that one number can be quoted at two precisions and a test can read them. Added
to the mini-language: a :class:`Span` (the smallest and largest of some values) formats both ends alike, joined by an
en dash; ``!m`` writes a negative sign as a minus (−); ``e`` notation loses the exponent's ``+`` and leading zeros
(``2.1e5``). The suite's and the sweep's records are read with pandas, not through ``bench.sweeps``, which the import
contracts keep above ``bench.reporting``. Literal in the template are the numbers that are structure: the protocol,
parameter counts, bounds, settings and seeds given in code, a test's inputs, and a threshold a named test asserts.
"""

from __future__ import annotations

import argparse
import difflib
import math
import re
import string
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd

from bench.experiment.identify import on_a_bound
from bench.reporting import published, stats
from bench.reporting.box import WIDE_BOX_FOLDER, _largest_deviation, box_binds, boxed_parameters
from bench.reporting.protocols import SESSIONS_FOLDER, successful_records
from bench.reporting.readme_sections import model_adequacy, modelled_sessions, small_data
from bench.reporting.readme_sources import (
    FILTERS,
    GRADIENT,
    LABELS,
    LEAST_SQUARES,
    REFERENCE,
    SWARMS,
    TABLES,
    Committed,
    Span,
    listing,
    means,
    ordinal,
    short_commit,
)
from bench.reporting.stop_rule_robustness import average_ranks, best_known, rank_agreement, rankings, second_stages
from bench.reporting.stop_rule_robustness import verdicts as rule_verdicts
from bench.reporting.tables import BEFORE, Run, stop_rules, successful
from bench.reporting.verdicts import calibrated, case_medians, practical_margin, rank_intervals, seed_spread, top_group

RESULTS = Path(__file__).resolve().parents[2] / "results"  # of the checkout this module runs from (editable install)
TEMPLATE, PAGE = "README.in.md", "README.md"
SUITE, SWEEP = "reference/suite", "sweeps/size-noise"
PROBLEM_COLUMNS = ["scenario", "model", "case_size", "train_fraction", "stop_rule", "seed", "case"]  # as sweeps.spec


class _Minus(float):
    """A number whose formatted negative sign is a minus (the conversion ``!m``)."""

    def __format__(self, spec: str) -> str:
        return super().__format__(spec).replace("-", "−")


class _Formatter(string.Formatter):
    def convert_field(self, value: Any, conversion: str | None) -> Any:
        return _Minus(value) if conversion == "m" else super().convert_field(value, conversion)

    def format_field(self, value: Any, format_spec: str) -> str:
        text = super().format_field(value, format_spec)
        if isinstance(value, (int, float, np.number, Span)):  # 2.1e+05 → 2.1e5, 4e-150 stays
            text = re.sub(r"(\d)e\+?(-?)0*(\d)", r"\1e\2\3", text)
        return text


# --- the sections of the page ------------------------------------------------------------------------------------


def runs(c: Committed) -> dict:
    """The table of folders: each one's command, wall seconds (``env.json``) and commit; a table's companion runs
    (its subfolders that are run folders: ``sessions/``, ``wide-box/``)."""
    def provenance(env: dict, seconds: float | None = None) -> dict:
        return {"command": env["command"], "seconds": env["seconds"] if seconds is None else seconds,
                "commit": short_commit(env["commit"])}

    def companions(path: str) -> list[str]:
        return sorted(d.name for d in (c.root / path).iterdir()
                      if (d / "run.json").is_file() and not d.name.startswith("."))  # not a staging folder

    def timed(path: str) -> str:  # a companion's wall seconds are its own env.json's, not the table's
        return ", ".join(f"`{n}/` ({c(f'{path}/{n}/env.json')['seconds']:.0f} s)" for n in companions(path)) or "–"

    out = {key: {**provenance(c(f"{path}/env.json")), "companions": timed(path)} for key, path in TABLES.items()}
    scenarios = c(f"{SUITE}/suite.json")["scenarios"]
    suite = [c(f"{SUITE}/{name}/env.json") for name in scenarios]
    found = pd.Series([n for name in scenarios for n in companions(f"{SUITE}/{name}")], dtype=object).value_counts()
    out["suite"] = {**provenance(suite[0], sum(env["seconds"] for env in suite)), "runs": len(suite),
                    "companions": ", ".join(f"`{n}/` in {k} of them" for n, k in found.sort_index().items()) or "–"}
    sweep = c(f"{SWEEP}/env.json")
    calls = sweep["invocations"]
    out["sweep"] = {"command": sweep["command"], "seconds": sum(call["seconds"] for call in calls),
                    "commit": short_commit(sweep["commit"]), "workers": calls[-1]["workers"],
                    "backend": calls[-1]["backend"], "cells": sum(call["computed"] for call in calls)}
    kernels = c("benchmarks/kernels-and-methods.json")
    out["kernels"] = {"commit": short_commit(kernels["commit_info"]["id"], bool(kernels["commit_info"].get("dirty"))),
                      "date": kernels["datetime"][:10]}
    out["peers"] = provenance(c("benchmarks/peers-robotcali-new/env.json"))
    return out


def paper_protocol(c: Committed) -> dict:
    """RobotCali-new and RobotCali.xlsx under the paper's protocol, beside the paper's Tables 6 and 7."""
    new, r130 = c.run(TABLES["new"]), c.run(TABLES["r130"])
    mean = means(new)
    order = list(mean.drop(BEFORE).sort_values(kind="stable").index)
    paper = published.table6()["rmse"]
    table7 = c(f"{TABLES['new']}/table7.csv")
    return {"before": mean[BEFORE], "others": Span(mean.drop([BEFORE, "bipso"])), "bipso": mean["bipso"],
            "paper_before": paper["Before"], "paper_methods": Span(paper.drop("Before")),
            "r130_before": means(r130)[BEFORE], "r130_lm": means(r130)["lm"],
            "m9_place": ordinal(order.index(REFERENCE) + 1), "tests": len(table7),
            "significant": int((table7["p"] < 0.05).sum()), "holm": int((table7["p_holm"] < 0.05).sum())}


def held_out_sessions(c: Committed) -> dict:
    """Each table's random-row cases against its leave-sessions-out companion (``sessions/``)."""
    def both(key: str) -> tuple[pd.Series, pd.Series]:
        run = c.run(TABLES[key])
        held = successful_records(run.path / SESSIONS_FOLDER / "records.csv").groupby("method")["rmse"].mean()
        return means(run).drop(BEFORE), held.drop(BEFORE)

    plain, plain_held = both("new")
    group, group_held = both("group")
    loss = group_held - group
    plain_gain, group_gain = plain.min() - group.min(), plain_held.min() - group_held.min()  # the offsets' advantage
    return {"plain_random": Span(plain), "plain_held": Span(plain_held), "plain_best_held": plain_held.min(),
            "plain_loses": "does not lose" if (plain_held <= plain).all() else "loses",
            "group_random": group.min(), "group_held": group_held.min(), "group_loss": Span(loss),
            "advantage": "reversed" if group_gain < 0 else "reduced" if group_gain < plain_gain else "kept",
            "losers": "every method of the group model loses" if (loss > 0).all()
            else f"{int((loss > 0).sum())} of the {len(loss)} methods of the group model lose"}


def _pair_words(pairs: pd.DataFrame, methods: list[str]) -> dict:
    """The decided and the undecided pairs of ``verdicts.csv`` in words."""
    decided = pairs[pairs["verdict"].isin(["better", "worse"])]
    losers = pd.Series([r.other if r.verdict == "better" else r.method for r in decided.itertuples()], dtype=object)
    decided_words = "; ".join(f"{LABELS[m]} worse than every other method" if n == len(methods) - 1
                              else f"{LABELS[m]} worse in {n} pairs" for m, n in losers.value_counts().items())
    undecided = pairs[pairs["verdict"] == "undecided"]
    common = set.intersection(*({r.method, r.other} for r in undecided.itertuples())) if len(undecided) else set()
    if len(common) == 1:
        one = common.pop()
        signed = [r.mean_difference_mm * (1 if r.method == one else -1) for r in undecided.itertuples()]
        side = "worse" if min(signed) > 0 else "better" if max(signed) < 0 else "apart"
        undecided_words = f"{LABELS[one]} against the {len(undecided)} others: {Span(np.abs(signed)):.2f} mm {side}"
    else:
        undecided_words = ", ".join(f"{LABELS[r.method]} – {LABELS[r.other]}" for r in undecided.itertuples())
    return {"decided_words": decided_words, "undecided_words": undecided_words}


def rankings_resolve(c: Committed) -> dict:
    """RobotCali-new's verdicts at a practical margin (``verdicts.csv``) and the seeds' spread."""
    run = c.run(TABLES["new"])
    pairs = c(f"{TABLES['new']}/verdicts.csv")
    methods = calibrated(run.records)
    margin = practical_margin(run.env, run.optimum, run.records)
    counts = pairs["verdict"].value_counts()
    top = top_group(case_medians(run.repeats), pairs)
    left = [m for m in methods if m not in top]
    spread = seed_spread(run.repeats)
    seeded = spread[spread["repeats"] > 1].sort_values("sd_median", ascending=False)
    small = seeded[seeded["sd_median"] < 0.001]
    spread_words = ", ".join(f"{LABELS[m]} {sd:.3f} mm" for m, sd in seeded["sd_median"].drop(small.index).items())
    if len(small):
        spread_words += f", {' and '.join(LABELS[m] for m in small.index)} below 0.001 mm"
    return {"repeats": int(spread["repeats"].max()), "margin_um": 1000 * margin.mm,
            "share": 100 * margin.mm / margin.noise_floor_mm, "floor": margin.noise_floor_mm, "pairs": len(pairs),
            "equivalent": int(counts.get("equivalent", 0)), "undecided": int(counts.get("undecided", 0)),
            "decided": int(counts.get("better", 0) + counts.get("worse", 0)), **_pair_words(pairs, methods),
            "top_words": f"every method but {', '.join(LABELS[m] for m in left)}" if 0 < len(left) < 3
            else ", ".join(LABELS[m] for m in top), "spread_words": spread_words,
            "between": Span(spread["case_range"])}


def synthetic(c: Committed) -> dict:
    """The synthetic default: who reaches the simulated noise."""
    run = c.run(TABLES["synthetic"])
    rmse, free = means(run), means(run, "noise_free_rmse_mm")
    amlm = ["amlm", "amlm-bipso"]
    return {"noise": run.env["data"]["noise_mm"], "fit_rmse": Span(rmse[LEAST_SQUARES]),
            "fit_free": Span(free[LEAST_SQUARES]), "amlm_rmse": Span(rmse[amlm]), "amlm_free": Span(free[amlm]),
            "pso": rmse["pso"], "bipso": rmse["bipso"]}


def _rank_changes(run: Run, wide: Run) -> str:
    """The methods whose average rank in the box ×10 (``wide``) leaves the bootstrap interval of their rank in the
    default box, in words, as report.md's "The box" flags them (:mod:`bench.reporting.box`)."""
    methods = [m for m in calibrated(run.records) if m in set(successful(wide.records)["method"])]
    intervals = rank_intervals(run.repeats[run.repeats["method"].isin(methods)])
    ranks = average_ranks(successful(wide.records), methods)
    left = [m for m in methods if m in intervals.index
            and not intervals.loc[m, "low"] <= ranks.get(m, np.nan) <= intervals.loc[m, "high"]]
    if not left:
        return "no method's average rank there leaves the 95 % bootstrap interval of its rank in the default box"
    return " and ".join(f"{LABELS[m]}'s average rank there ({ranks[m]:.2f}) leaves its interval "
                        f"({intervals.loc[m, 'low']:.2f}–{intervals.loc[m, 'high']:.2f})" for m in left) + \
        " (report.md flags it)"


def box_study(c: Committed) -> dict:
    """The box study (optimum.csv's ``variant`` rows) and the methods again in the box ×10 (``wide-box/``)."""
    def fall(run: Run) -> float:  # the median fall of the training objective, the box ×10 against the own box
        wide = run.box_optima[run.box_optima["variant"] == "box-x10"].set_index("case")["loss"]
        return 100 * (1 - float((wide / run.optimum.set_index("case")["loss"]).median()))

    def binds(run: Run) -> str:
        return "binds" if box_binds(run.path) else "does not bind"

    new, r130, syn = (c.run(TABLES[key]) for key in ("new", "r130", "synthetic"))
    wide, r130_wide = (c.run(f"{TABLES[key]}/{WIDE_BOX_FOLDER}") for key in ("new", "r130"))
    free = new.box_optima[new.box_optima["variant"] == "unbounded"]
    length, angle = _largest_deviation(new, free)
    return {"fall": fall(new), "own_rmse": new.optimum["rmse"].mean(),
            "wide_rmse": new.box_optima.loc[new.box_optima["variant"] == "box-x10", "rmse"].mean(),
            "free_mm": length, "free_deg": angle, "ratio": Span(means(wide, "objective_ratio")[GRADIENT]),
            "methods_wide": Span(means(wide)[GRADIENT]), "methods_own": Span(means(new)[GRADIENT]),
            "ranks": _rank_changes(new, wide), "r130_fall": fall(r130), "r130_binds": binds(r130),
            "r130_ranks": _rank_changes(r130, r130_wide), "synthetic_fall": fall(syn), "synthetic_binds": binds(syn)}


def bounded_lm(c: Committed) -> dict:
    """The bound-constrained LM against the reference optimum and scipy's trf; the optimum itself."""
    new, r130 = c.run(TABLES["new"]), c.run(TABLES["r130"])
    ratio, train = means(new, "objective_ratio"), means(new, "train_rmse")
    optimum = new.optimum.set_index("case")["loss"]
    best = best_known(new.all_records, new.optimum)
    beaten = ((optimum - best) / optimum)[best < optimum * (1 - 1e-12)]  # as report.md counts them
    peers = c("benchmarks/peers-robotcali-new/peers.csv")
    trf = peers[peers["pair"] == "scipy-trf"]
    r130_ratio = means(r130, "objective_ratio")
    ekf = successful(new.records).query("method == 'ekf'")
    return {"lm_train": train["lm"], "amlm_train": train["amlm"], "optimum_train": new.optimum["train_rmse"].mean(),
            "trf_train": float(np.sqrt(trf["peer_train_loss"]).mean()), "lm_ratio": ratio["lm"],
            "amlm_ratio": ratio["amlm"], "lm_rmse": means(new)["lm"],
            "lm_worst": successful(new.records).groupby("method")["objective_ratio"].max()["lm"],
            "optimum_seconds": new.optimum["seconds"].sum(), "starts": int(new.optimum["starts"].iloc[0]),
            "cases": len(optimum), "beaten": len(beaten) or "none", "beaten_by": beaten.max() if len(beaten) else 0,
            "r130_lm": r130_ratio["lm"], "r130_objective": r130.optimum["loss"].mean(),
            "r130_filters": Span(r130_ratio[FILTERS]), "ekf_seconds": ekf["seconds"].mean(),
            "ekf_passes": ekf["iterations"].mean(), "ekf_rmse": ekf["rmse"].mean()}


def stop_rule_costs(c: Committed) -> dict:
    """RobotCali-new under its four stop rules: rank agreement, iterations bought, Wilcoxon verdicts."""
    run = c.run(TABLES["new"])
    methods = calibrated(run.records)
    rules = [rule["rule"] for rule in stop_rules(run.env)]
    table = rankings(run.all_records, rules, methods)
    by = table.set_index("method")
    iterations = successful(run.all_records).groupby(["stop_rule", "method"])["iterations"].mean()
    found = rule_verdicts(run.all_records, rules, REFERENCE, methods).set_index("other")[rules]
    defined = found.apply(lambda row: {v for v in row if v != "undefined"}, axis=1)
    changed = [m for m, seen in defined.items() if len(seen) > 1]
    significant = [m for m, row in found.iterrows() if {"better", "worse"} & set(row)]
    budgets = {rule["rule"]: rule.get("budget") for rule in run.env["rankings"]}
    lm_family = ["lm", "lm-bas", "amlm", "amlm-bipso"]
    taus = {"tau_relative": "relative", "tau_budget": "budget", "tau_evals": "budget-evals"}
    return {**{key: rank_agreement(table, "paper", rule) for key, rule in taus.items()},
            "budget": budgets["budget"], "budget_evals": budgets["budget-evals"],
            "swarm_evals": Span(iterations["budget-evals"][SWARMS]), "swarm": Span(iterations["budget"][SWARMS]),
            "ekf_evals": iterations["budget-evals"]["ekf"], "ekf": iterations["budget"]["ekf"],
            "lm": Span([iterations["budget"]["lm"], iterations["budget-evals"]["lm"]]),
            "pso_rmse_evals": by.loc["pso", "budget-evals_rmse"], "pso_rmse": by.loc["pso", "budget_rmse"],
            "pso_rank_evals": by.loc["pso", "budget-evals_rank"], "pso_rank": by.loc["pso", "budget_rank"],
            "lm_family": Span(by.loc[lm_family, ["budget_rmse", "budget-evals_rmse"]].to_numpy().ravel()),
            "changed": len(changed), "compared": len(found), "changed_words": ", ".join(LABELS[m] for m in changed),
            "undefined_words": ", ".join(LABELS[m] for m, row in found.iterrows() if "undefined" in set(row)),
            "significant_words": " and ".join(LABELS[m] for m in significant)}


def second_stage_words(c: Committed) -> dict:
    """How much the second stage of each two-stage method moved the answer (``stage2_gain``)."""
    def words(run: Run) -> str:  # a fall below 1e-4 in parts per million
        share = lambda gain: f"{gain * 1e6:.1f} ppm" if gain < 1e-4 else f"{100 * gain:.2g} %"
        return ", ".join(f"{LABELS[r.method]} {r.changed}/{r.cases} ({share(r.mean_gain)})"
                         for r in second_stages(run.records).itertuples())

    return {"synthetic": words(c.run(TABLES["synthetic"])), "new": words(c.run(TABLES["new"]))}


def suite(c: Committed) -> dict:
    """The ranking over every scenario × case of the suite, and its wall seconds."""
    names = c(f"{SUITE}/suite.json")["scenarios"]
    records = pd.concat([c.run(f"{SUITE}/{n}").records.assign(scenario=n) for n in names], ignore_index=True)
    ok = successful(records[records["method"] != BEFORE])
    table = ok.pivot_table(index=["scenario", "case"], columns="method", values="rmse").dropna()
    ranks = table.rank(axis=1)
    per_scenario = ranks.groupby(level="scenario").mean()
    test = stats.friedman(table)
    seconds = pd.Series({n: c(f"{SUITE}/{n}/env.json")["seconds"] for n in names})
    pose = c(f"{SUITE}/irb120-pose/records.csv")  # every repeat: where the CPU seconds of the slowest run go
    cpu = pose.groupby("method")["seconds"].sum().sort_values(ascending=False)
    heavy = cpu.index[: int((cpu.cumsum() / cpu.sum() < 0.8).sum()) + 1]  # the fewest methods with 80 % of it
    words = [LABELS[m] for m in heavy]
    return {"pose_heavy": " and ".join([", ".join(words[:-1]), words[-1]] if len(words) > 1 else words),
            "pose_share": 100 * cpu[heavy].sum() / cpu.sum(),
            "pose_repeats": Span(pose[pose["method"].isin(heavy)].groupby("method")["repeat"].max() + 1),
            "scenarios": len(names), "problems": len(table), "chi2": test.statistic, "p": test.p,
            "ranking": listing(ranks.mean().sort_values(kind="stable")),
            "m9_first": int((per_scenario.rank(axis=1, method="min")[REFERENCE] == 1).sum()) or "none",
            "m9_best": per_scenario[REFERENCE].min(), "m9_best_on": per_scenario[REFERENCE].idxmin(),
            "seconds": seconds.sum(), "pose_seconds": seconds["irb120-pose"],
            "other_seconds": Span(seconds.drop("irb120-pose"))}


def _identify(run: Run, point: str) -> pd.Series:
    """The median over the cases of rank, condition number, O1, O3 and σ̂ at ``point`` (``identify.csv``)."""
    rows = run.identify[run.identify["point"] == point]
    return rows.groupby("case")[["rank", "condition", "o1", "o3", "sigma_mm"]].first().median()


def _on_bounds(run: Run) -> list[str]:
    """The boxed parameters the reference optimum puts on a bound in at least half of the cases."""
    names, half = boxed_parameters(run)
    starts = run.params[run.params["method"] == BEFORE].set_index("case")
    optimum = run.optimum.set_index("case")
    hits = sum(on_a_bound(optimum.loc[case, names].to_numpy(float), starts.loc[case, names].to_numpy(float) - half,
                          starts.loc[case, names].to_numpy(float) + half).astype(int) for case in optimum.index)
    return [n for n, k in zip(names, hits) if k >= len(optimum) / 2]


def parallel_axes(c: Committed) -> dict:
    """ur5-hayati against ur5-dh: the same data in two parameterisations."""
    hayati, dh = (c.run(f"{SUITE}/{n}") for n in ("ur5-hayati", "ur5-dh"))
    median = lambda run: successful(run.records).groupby("method")["rmse"].median()
    noise, train = hayati.env["data"]["noise_mm"], hayati.env["split"]["train"]
    parameters = hayati.identify.groupby(["case", "point"]).size().iloc[0]
    dd2 = dh.identify[(dh.identify["point"] == "optimum") & (dh.identify["parameter"] == "dd2")]["std"].median()
    return {"noise": noise, "expected": noise * math.sqrt(1 + parameters / train),
            "hayati_rmse": Span(median(hayati)[LEAST_SQUARES]),
            "hayati_pos": Span(means(hayati, "pos_err_aligned_mm")[LEAST_SQUARES]),
            "hayati_sigma": _identify(hayati, "optimum")["sigma_mm"],
            "hayati_condition": _identify(hayati, "optimum")["condition"],
            "hayati_rank": int(_identify(hayati, "start")["rank"]), "dh_rank": int(_identify(dh, "start")["rank"]),
            "dh_bounds": ", ".join(_on_bounds(dh)), "dh_lm_rmse": median(dh)["lm"],
            "dh_lm_pos": means(dh, "pos_err_aligned_mm")["lm"], "dh_sigma": _identify(dh, "optimum")["sigma_mm"],
            "dh_condition": _identify(dh, "optimum")["condition"], "dh_std_dd2": dd2}


def probes(c: Committed) -> dict:
    """The laser tracker, the 6-DoF probe and the 7-joint arm of the suite."""
    tracker, pose, arm = (c.run(f"{SUITE}/{n}") for n in ("irb120-tracker", "irb120-pose", "arm7-urdf"))
    pos, angle = "pos_err_aligned_mm", "param_err_ident_angle_deg"
    counts = arm.identify.groupby(["case", "point"]).size()
    return {"tracker_noise": tracker.env["data"]["noise_mm"], "tracker_rmse": Span(means(tracker)[GRADIENT]),
            "tracker_filters_pos": Span(means(tracker, pos)[FILTERS]),
            "tracker_lm_pos": means(tracker, pos)["lm"], "tracker_pso": means(tracker)["pso"],
            "tracker_bipso": means(tracker)["bipso"], "tracker_lm_angle": means(tracker, angle)["lm"],
            "pose_lm_angle": means(pose, angle)["lm"], "pose_lm_pos": means(pose, pos)["lm"],
            "arm7_rmse": Span(means(arm)[LEAST_SQUARES]), "arm7_pos": Span(means(arm, pos)[LEAST_SQUARES]),
            "arm7_parameters": int(counts.iloc[0]), "arm7_rank": int(_identify(arm, "start")["rank"])}


def outliers(c: Committed) -> dict:
    """synthetic-outliers: the truth metrics where least squares meets outliers."""
    run = c.run(f"{SUITE}/synthetic-outliers")
    pos = means(run, "pos_err_aligned_mm")
    ranks = average_ranks(successful(run.records), calibrated(run.records))
    clean = means(c.run(f"{SUITE}/synthetic"), "pos_err_aligned_mm")  # the same arm and noise without outliers
    return {"clean_pos": Span(clean[GRADIENT]), "fit_pos": Span(pos[GRADIENT]), "before_pos": pos[BEFORE],
            "pso_pos": pos["pso"], "bipso_pos": pos["bipso"], "pso_rank": ranks["pso"], "bipso_rank": ranks["bipso"],
            "worse": int((pos[GRADIENT] > pos[BEFORE]).sum()),
            "rmse": Span(means(run).drop(BEFORE))}


def sweep(c: Committed) -> dict:
    """The size × noise sweep: its grid, its ranking and the medians the page quotes."""
    grid = c(f"{SWEEP}/sweep.json")["grid"]
    ok = successful(c(f"{SWEEP}/store/records.parquet"))
    table = ok[ok["method"] != BEFORE].pivot_table(index=PROBLEM_COLUMNS, columns="method", values="rmse").dropna()
    ranks, test = table.rank(axis=1), stats.friedman(table)
    noise = ranks.index.get_level_values("scenario").map(ok.drop_duplicates("scenario").set_index("scenario")[
        "noise_mm"])
    by_noise = ranks.groupby(noise).mean()
    places = ranks.groupby([noise, ranks.index.get_level_values("case_size")]).mean().rank(axis=1)[REFERENCE]
    sizes, noises, fraction = sorted(grid["case_sizes"]), sorted(by_noise.index), grid["train_fractions"][0]
    median = ok.groupby(["noise_mm", "case_size", "method"])[["rmse", "pos_err_aligned_mm", "iterations"]].median()
    at = lambda sigma, size, methods, column: Span(median.loc[(sigma, size, methods), column])
    lm = ok[(ok["method"] == "lm") & (ok["noise_mm"] == noises[0])]
    single = [m for m in LABELS if m not in SWARMS]
    files = (c.root / SWEEP / "store").glob("*.parquet")
    return {"sizes": ", ".join(str(s) for s in sizes), "train": Span([s * fraction for s in sizes]),
            "noises": ", ".join(f"{s:g}" for s in noises), "seeds": len(grid["seeds"]), "cells": len(ok),
            "group_cells": len(grid["seeds"]) * len(noises), "megabytes": sum(f.stat().st_size for f in files) / 1e6,
            "problems": len(table), "chi2": test.statistic, "p": test.p,
            "ranking": listing(ranks.mean().sort_values(kind="stable")),
            "best_per_noise": ", ".join(LABELS[by_noise.loc[s].idxmin()] for s in noises),
            "m9_best_place": ordinal(int(places.min())),
            "big_train": Span([s * fraction for s in sizes[-2:]]),
            "filters_low": at(noises[0], sizes[-2:], FILTERS, "rmse"),
            "filters_low_pos": at(noises[0], sizes[-2:], FILTERS, "pos_err_aligned_mm"),
            "lm_low": at(noises[0], sizes, ["lm"], "rmse"),
            "lm_iterations": Span(ok[ok["method"] == "lm"].groupby("noise_mm")["iterations"].median()),
            "lm_objective": float((lm["train_rmse"] ** 2).median()),
            "high": at(noises[-1], sizes[-1:], single, "rmse"), "few": sizes[0] * fraction,
            "many": sizes[-1] * fraction,
            "pos_low": [at(noises[0], [s], FILTERS, "pos_err_aligned_mm") for s in (sizes[0], sizes[-1])],
            "pos_high": [at(noises[-1], [s], FILTERS, "pos_err_aligned_mm") for s in (sizes[0], sizes[-1])],
            "swarm_rmse": at(noises, sizes, SWARMS, "rmse"),
            "swarm_pos": at(noises, sizes, SWARMS, "pos_err_aligned_mm")}


def identifiability(c: Committed) -> dict:
    """identify.csv of RobotCali-new and the synthetic default; the synthetic default's truth metrics."""
    new, syn = c.run(TABLES["new"]), c.run(TABLES["synthetic"])
    start, optimum = _identify(new, "start"), _identify(new, "optimum")
    rows = new.identify[new.identify["point"] == "start"]
    first = rows[rows["case"] == rows["case"].min()]
    dead = set.intersection(*(set(g.loc[g["role"] == "unidentifiable", "parameter"]) for _, g in rows.groupby("case")))
    truth = {column: means(syn, column) for column in ("noise_free_rmse_mm", "pos_err_rmse_mm", "pos_err_aligned_mm",
                                                       "param_err_ident_angle_deg", "dist_err_workspace_mm")}
    return {"start_rank": Span(rows.groupby("case")["rank"].first()), "train": new.env["split"]["train"],
            "unidentifiable": " and ".join(sorted(dead)),
            "combinations": ", ".join(first["combination"].dropna().loc[lambda s: s != ""].unique()),
            "start_condition": start["condition"], "o1": start["o1"], "o3": start["o3"],
            "optimum_rank": optimum["rank"], "optimum_condition": optimum["condition"],
            "sigma": optimum["sigma_mm"], "synthetic_rank": Span(syn.identify[syn.identify["point"] == "start"]
                                                                 .groupby("case")["rank"].first()),
            "synthetic_condition": _identify(syn, "optimum")["condition"],
            **{f"lm_{k}": v["lm"] for k, v in truth.items()}, "before_raw": truth["pos_err_rmse_mm"][BEFORE],
            "before_aligned": truth["pos_err_aligned_mm"][BEFORE]}


def base_parameters(c: Committed) -> dict:
    """``--params base`` on RobotCali-new beside all 27."""
    base, new = c.run(TABLES["base"]), c.run(TABLES["new"])
    rmse = means(base)
    fixed = base.params.loc[base.params["method"] == "lm", "fixed"].fillna("").str.split().map(len)
    return {"free": Span(len([p for p in base.params.columns if p in set(base.identify["parameter"])]) - fixed),
            "lm": rmse["lm"], "ekf": rmse["ekf"], "m9": rmse[REFERENCE], "lm_all": means(new)["lm"]}


def repeated_rows(c: Committed) -> dict:
    """RobotCali.xlsx's repeated rows, from the warning its run recorded in env.json."""
    data = c(f"{TABLES['r130']}/env.json")["data"]
    warning = next(w for w in data["warnings"] if "repeat an earlier row" in w)
    count, rows, share = map(int, re.search(r"(\d+) of (\d+) rows \((\d+)%\)", warning).groups())  # type: ignore[union-attr]
    sheet2, sheet1 = re.search(r"Sheet2 row (\d+) = Sheet1 row (\d+)", warning).groups()  # type: ignore[union-attr]
    return {"count": count, "rows": rows, "share": share, "distinct": rows - count, "sheet2_first": int(sheet2),
            "sheet1_first": int(sheet1)}


def benchmarks(c: Committed) -> dict:
    """The committed benchmark files: the kernel's throughput and the pytest-benchmark medians."""
    head = c("benchmarks/throughput.json")["headline"]
    doc = c("benchmarks/kernels-and-methods.json")
    medians = {b["name"]: b["stats"]["median"] for b in doc["benchmarks"]}
    methods = {re.search(r"\[(.+)\]", n).group(1): s for n, s in medians.items()  # type: ignore[union-attr]
               if n.startswith("test_method_on_one_case[")}
    return {"kernel": head["kernel"], "batch": head["batch"], "poses": head["poses"],
            "rate": head["poses_per_second"] / 1e6, "ceiling": head["ceiling_poses_per_second"] / 1e6,
            "fraction": 100 * head["fraction_of_ceiling"], "jacobian_ms": 1000 * head["jacobian_analytic_seconds"],
            "autodiff_ms": 1000 * head["jacobian_autodiff_seconds"],
            "methods": ", ".join(f"{LABELS[m]} {1000 * s:.1f} ms" for m, s in methods.items())}


SECTIONS: dict[str, Callable[[Committed], dict]] = {
    "runs": runs, "paper": paper_protocol, "sessions": held_out_sessions, "verdicts": rankings_resolve,
    "synthetic": synthetic, "box": box_study, "lm": bounded_lm, "rules": stop_rule_costs, "stages": second_stage_words,
    "suite": suite, "axes": parallel_axes, "probes": probes, "outliers": outliers, "sweep": sweep,
    "gap": model_adequacy, "modelled": modelled_sessions, "small": small_data, "ident": identifiability,
    "base": base_parameters, "repeated": repeated_rows, "bench": benchmarks,
}
"""The template's sections: the name before the dot of a field, and the function that computes its values."""


def _namespace(values: Any) -> Any:
    return SimpleNamespace(**{k: _namespace(v) for k, v in values.items()}) if isinstance(values, dict) else values


def values(root: Path = RESULTS) -> dict[str, Any]:
    """Every section's values, computed from the committed files under ``root``."""
    committed = Committed(root)
    return {name: _namespace(section(committed)) for name, section in SECTIONS.items()}


def render(root: Path = RESULTS) -> str:
    """The page: ``root``'s template filled with the values of its committed files."""
    return _Formatter().vformat((Path(root) / TEMPLATE).read_text(), (), values(root))


def difference(root: Path = RESULTS) -> str:
    """A unified diff from the committed page to the rendered one ("" when they are the same)."""
    page = Path(root) / PAGE
    committed = page.read_text() if page.is_file() else ""
    return "".join(difflib.unified_diff(committed.splitlines(keepends=True), render(root).splitlines(keepends=True),
                                        f"{page} (committed)", f"{page} (regenerated)"))


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.reporting.readme_numbers [--write | --check] [--root results]``."""
    first_line = (__doc__ or "\n").splitlines()[0]
    parser = argparse.ArgumentParser("python -m bench.reporting.readme_numbers", description=first_line)
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--write", action="store_true", help=f"rewrite {PAGE} from {TEMPLATE}")
    what.add_argument("--check", action="store_true", help=f"exit 1 with a diff when {PAGE} is not regenerated")
    parser.add_argument("--root", type=Path, default=RESULTS, help="the results folder (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.check:
        diff = difference(args.root)
        sys.stdout.write(diff or f"{args.root / PAGE} holds the regenerated numbers\n")
        return 1 if diff else 0
    text = render(args.root)
    if args.write:
        (args.root / PAGE).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
