"""Both protocols side by side: the table's random-row cases and its leave-sessions-out companion.

A random-row case (the paper's protocol) validates on rows whose measurement sessions also gave training rows, so
they share the session's offset and its wrist angles: its RMSE measures accuracy inside known sessions. The
companion (``calbench table`` on data with sessions writes it into ``sessions/``: the same methods with each case's
validation rows from sessions that have no training rows, the primary stop rule, one seed per case) measures
accuracy in a session the fit has not seen, which is what a calibrated arm meets next. :func:`sessions_section`
puts the two side by side and says, for a model with per-session parameters (``group``), whether its advantage over
the plain model survives (the plain model's companion records, ``baseline-sessions-records.csv``, come with
``--baseline``)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from bench.records import first_repeat, read_raw
from bench.reporting.stop_rule_robustness import average_ranks
from bench.reporting.tables import BEFORE, labels, markdown_table, method_order, number, successful

SESSIONS_FOLDER = "sessions"
"""The subfolder of a random-row table's run folder that holds its leave-sessions-out companion run."""
BASELINE_SESSIONS_FILE = "baseline-sessions-records.csv"
"""The plain model's companion records, copied in by ``calbench table --baseline`` when the baseline has them."""


def session_count(env: dict) -> int:
    """The measurement sessions the data of a run's ``env.json`` have (0 when none were found)."""
    return int(((env.get("data") or {}).get("sessions") or {}).get("count") or 0)


def primary_records(path: Path, rule: str | None = None) -> pd.DataFrame:
    """The records of repeat 0 under ``rule`` (default: the first stop rule) of ``path``, a records.csv beside or
    inside a run folder: what the paper's tables of that run read."""
    records = first_repeat(read_raw(path, ("method", "case", "status"), {"method": str, "paper_id": str,
                                                                          "status": str, "stop_rule": str}))
    if len(records):
        records = records[records["stop_rule"] == (rule or records["stop_rule"].iloc[0])]
    return records.fillna({"paper_id": ""})


def successful_records(path: Path) -> pd.DataFrame:
    """The successful records of :func:`primary_records`."""
    return successful(primary_records(path))


def sessions_section(run) -> str:
    """The report's "Held-out sessions" section of ``run`` (a :class:`bench.reporting.tables.Run`)."""
    companion = run.path / SESSIONS_FOLDER / "records.csv"
    count = session_count(run.env)
    if run.env.get("split", {}).get("rows") == "sessions":
        return "This run holds whole sessions out itself (`--split sessions`)."
    if not companion.is_file():
        return ("The data have no measurement sessions: the random-row cases are the only protocol." if count < 2
                else f"The data have {count} measurement sessions, but this folder has no leave-sessions-out "
                     f"companion (`calbench table` writes one into `{SESSIONS_FOLDER}/` unless `--no-sessions`).")
    random_rows = successful(run.records)
    held_out = successful_records(companion)
    methods = [m for m in method_order(random_rows) if m in set(held_out["method"])]
    calibrated = [m for m in methods if m != BEFORE]
    a, b = random_rows.groupby("method")["rmse"].mean(), held_out.groupby("method")["rmse"].mean()
    rank_a, rank_b = average_ranks(random_rows, calibrated), average_ranks(held_out, calibrated)
    names = labels(random_rows)
    frame = pd.DataFrame({
        "Method": [names[m] for m in methods],
        "random rows: RMSE (mm)": [number(a[m], 3) for m in methods],
        "held-out sessions: RMSE (mm)": [number(b[m], 3) for m in methods],
        "change (mm)": [f"{b[m] - a[m]:+.3f}" for m in methods],
        "random rows: rank": [number(rank_a.get(m, float("nan")), 2) for m in methods],
        "held-out sessions: rank": [number(rank_b.get(m, float("nan")), 2) for m in methods],
    })
    change = pd.Series({m: b[m] - a[m] for m in calibrated})
    before = b.get(BEFORE, float("nan")) - a.get(BEFORE, float("nan"))
    lines = [f"The same methods on {held_out['case'].nunique()} cases whose validation rows come from sessions without "
             f"training rows (`{SESSIONS_FOLDER}/`, a run folder of its own: the primary stop rule, one seed per "
             f"case), beside the random-row cases above.",
             markdown_table(frame),
             _optimism_words(change, before)]
    lines += _group_words(run, held_out, calibrated)
    return "\n\n".join(lines)


def _optimism_words(change: pd.Series, before: float) -> str:
    """What the change of the calibrated methods' mean RMSE from random rows to held-out sessions says."""
    span = f"{change.min():+.3f} to {change.max():+.3f} mm (the uncalibrated model {before:+.3f} mm)"
    if change.mean() > 0:
        return (f"With whole sessions held out the calibrated methods' validation RMSE is higher by {span}: the "
                f"random-row cases, which validate inside sessions the fit has seen, are optimistic by about that "
                f"much for a session the arm has not been measured in.")
    return (f"With whole sessions held out the calibrated methods' validation RMSE changes by {span}: no optimism of "
            f"the random-row cases shows on these cases (the two protocols draw other rows, so a difference of this "
            f"size can be the spread between cases).")


def _group_words(run, held_out: pd.DataFrame, calibrated: list[str]) -> list[str]:
    """For a model with per-session parameters and the plain model's records beside it (``--baseline``): whether its
    advantage survives the sessions held out, in words."""
    model = run.env.get("model", "cable")
    baseline, baseline_sessions = run.path / "baseline-records.csv", run.path / BASELINE_SESSIONS_FILE
    if "group" not in model.split("+") or not baseline.is_file() or not baseline_sessions.is_file():
        return []
    plain, plain_held = successful_records(baseline), successful_records(baseline_sessions)
    best = lambda frame: float(frame[frame["method"].isin(calibrated)].groupby("method")["rmse"].mean().min())  # noqa: E731
    mine_random, mine_held = best(successful(run.records)), best(held_out)
    theirs_random, theirs_held = best(plain), best(plain_held)
    if mine_held > theirs_held:
        verdict = "is reversed (with sessions held out the plain model is the more accurate)"
    elif theirs_held - mine_held < 0.1 * max(theirs_random - mine_random, 1e-12):
        verdict = "is gone (with sessions held out the two models are within a tenth of it)"
    else:
        verdict = "survives the sessions held out"
    return [f"**Per-session parameters (`{model}`) against the plain model.** Best method's mean validation RMSE on "
            f"random rows {mine_random:.3f} mm against the plain model's {theirs_random:.3f} mm; with sessions held "
            f"out {mine_held:.3f} mm against {theirs_held:.3f} mm. The advantage of the per-session offsets {verdict}: "
            f"they fit the sessions they were measured in and know nothing of a new one."]
