"""The sections of ``results/README.md`` on the model (:mod:`bench.reporting.readme_numbers` fills the template
with them): ``calbench diagnose`` of RobotCali-new and of RobotCali.xlsx (``diagnose.json``: the residual tests, the
candidate models' scores and the two choices, each by the protocol ``chosen_by`` names), and the paper's protocol
with the sessions modelled (``reference/robotcali-new-group``, ``-toolgroup``)."""

from __future__ import annotations

import re

import pandas as pd

from bench.reporting.readme_sources import FILTERS, LABELS, REFERENCE, TABLES, Committed, Span, listing, means
from bench.reporting.tables import BEFORE, Run

DIAGNOSIS = "reference/diagnose-robotcali-{}/diagnose.json"  # of RobotCali-new ("new") and RobotCali.xlsx ("130")


def _key(model: str) -> str:
    """A candidate's key in a section: ``cable``, ``tool``, ``tool_group`` for ``cable+tool+group``…"""
    return model.removeprefix("cable+").replace("+", "_")


def _diagnosis(doc: dict) -> tuple[dict, dict]:
    """diagnose.json's candidates by :func:`_key`, each with its score's change against the plain model's (%):
    ``change`` on random folds, ``change_grouped`` on session folds, ``change_sessions`` on the leave-sessions-out
    cases; and its tests by ``(against, first word of the test)``."""
    plain = next(m for m in doc["candidates"] if m["model"] == "cable")
    change = lambda m, score: 100 * (m[score] / plain[score] - 1)
    models = {_key(m["model"]): {**m, "change": change(m, "cv_rmse"), "change_grouped": change(m, "cv_rmse_grouped"),
                                 "change_sessions": change(m, "session_protocol_rmse")} for m in doc["candidates"]}
    return models, {(t["against"], t["test"].split(" ")[0]): t for t in doc["tests"]}


def _choices(doc: dict, models: dict) -> dict:
    """diagnose.json's two choices (``calibration``, ``experiment``), each with the score ``chosen_by`` names, ± its
    standard error, the plain model's score and the best candidate's by it; ``random_best``, the best candidate on the
    paper's random cases (and the plain model's score there, ``plain``); ``inside``, the candidates that only help
    inside known sessions, in words; ``case_size``, the rows of a leave-sessions-out case."""
    out: dict = {}
    for name, choice in (("calibration", "chosen"), ("experiment", "chosen_for_protocol")):
        score = doc["chosen_by"][choice]["score"]
        chosen, best = models[_key(doc[choice])], min(models.values(), key=lambda m: m[score])
        out[name] = {"model": doc[choice], "score": chosen[score], "se": chosen[f"{score}_se"],
                     "plain": models["cable"][score], "best": best["model"], "best_score": best[score],
                     "best_se": best[f"{score}_se"]}
    inside = [f"`{m}`" for m in doc["helps_only_inside_sessions"]]
    random = min(models.values(), key=lambda m: m["protocol_rmse"])
    return {**out, "inside": " and ".join([", ".join(inside[:-1]), inside[-1]] if len(inside) > 1 else inside),
            "random_best": {**random, "plain": models["cable"]["protocol_rmse"]},
            "case_size": doc["session_protocol"]["case_size"]}


def _percent_in(text: str) -> float:
    return float(re.search(r"(\d+(?:\.\d+)?) %", text).group(1))  # type: ignore[union-attr]


def model_adequacy(c: Committed) -> dict:
    """``diagnose`` of RobotCali-new: the residual tests and the candidate models."""
    doc = c(DIAGNOSIS.format("new"))
    models, tests = _diagnosis(doc)
    order = lambda key: pd.Series({name: m[key] for name, m in models.items()})
    # deferred: scipy.stats (0.5 s) for two rank correlations; the module's other sections do not need it
    from scipy.stats import kendalltau

    joints = [t for t in doc["tests"] if t["against"].startswith("q") and t["finds_structure"]]
    ljung, runs_z = tests["sample order", "Ljung–Box"], tests["sample order", "runs"]
    session_h, session_f = tests["session", "Kruskal–Wallis"], tests["session", "one-way"]
    with_group = [name for name in models if "group" in name]
    return {**models, "rows": doc["rows"], "sessions": doc["sessions"]["count"], "folds": doc["folds"],
            "q10": ljung["statistic"], "lag1": float(re.search(r"[-+]\d\.\d+", ljung["detail"]).group(0)),  # type: ignore[union-attr]
            "runs_z": runs_z["statistic"], "runs_p": runs_z["p_value"], "anova_f": session_f["statistic"],
            "kruskal_h": session_h["statistic"], "kruskal_p": session_h["p_value"],
            "explained": _percent_in(session_h["detail"]),
            "joints": " and ".join(f"{t['against']} (Spearman ρ {t['statistic']:+.2f})".replace("-", "−") for t in
                                sorted(joints, key=lambda t: -abs(t["statistic"]))),
            "grouped_groups": Span(order("cv_rmse_grouped")[with_group]),
            "cv_groups": Span(order("cv_rmse")[with_group]),
            "tau_aic": float(kendalltau(order("cv_rmse"), order("aic")).statistic),
            "tau_bic": float(kendalltau(order("cv_rmse"), order("bic")).statistic),
            "protocol_cases": doc["protocol_cases"], **_choices(doc, models)}


def modelled_sessions(c: Committed) -> dict:
    """The paper's protocol with the sessions modelled (``--model cable+tool+group``, ``cable+group``)."""
    def words(run: Run) -> str:
        mean = means(run).drop([BEFORE, "bipso"]).sort_values(kind="stable")
        return listing(mean, 3, lambda m: LABELS[m].split(" ")[0])

    group, toolgroup = c.run(TABLES["group"]), c.run(TABLES["toolgroup"])
    cases = group.cases.fillna({"session": ""})
    unseen = total = 0
    for _, rows in cases.groupby("case"):
        validation = rows[rows["role"] == "validation"]
        unseen += int((~validation["session"].isin(set(rows.loc[rows["role"] == "train", "session"]))).sum())
        total += len(validation)
    split = group.env["split"]
    firsts = [means(run).drop([BEFORE, "bipso"]).idxmin() for run in (toolgroup, group)]
    leaders = "the filters lead" if set(firsts) <= set(FILTERS) else \
        f"{' and '.join(sorted({LABELS[m] for m in firsts}))} lead{'s' if len(set(firsts)) == 1 else ''}"
    return {"leaders": leaders + (", and M9 is not first" if REFERENCE not in firsts else ", M9 among them"),
            "toolgroup": Span(means(toolgroup).drop([BEFORE, "bipso"])), "toolgroup_words": words(toolgroup),
            "toolgroup_bipso": means(toolgroup)["bipso"], "group": Span(means(group).drop([BEFORE, "bipso"])),
            "group_words": words(group), "group_bipso": means(group)["bipso"],
            "ekf_seconds": Span([means(run, "seconds")["ekf"] for run in (group, toolgroup)]),
            "per_session": split["train"] / group.env["data"]["sessions"]["count"], "unseen": unseen,
            "validation_rows": total}


def small_data(c: Committed) -> dict:
    """``diagnose`` of RobotCali.xlsx (130 rows)."""
    doc = c(DIAGNOSIS.format("130"))
    models, tests = _diagnosis(doc)
    best = min(models, key=lambda name: models[name]["cv_rmse"])
    return {"ljung_p": tests["sample order", "Ljung–Box"]["p_value"],
            "kruskal_p": tests["session", "Kruskal–Wallis"]["p_value"],
            "explained": _percent_in(tests["session", "Kruskal–Wallis"]["detail"]),
            "plain_cv": models["cable"]["cv_rmse"], "best": models[best]["model"], "best_cv": models[best]["cv_rmse"],
            "best_change": models[best]["change"], "protocol_cases": doc["protocol_cases"], **_choices(doc, models)}
