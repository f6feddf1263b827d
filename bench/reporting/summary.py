"""What ``calbench run`` prints and writes beside the raw records: Table 6 and the failures."""

from __future__ import annotations

from pathlib import Path

from bench.reporting.tables import failed_mask, load_run, table6, table6_markdown


def write_table6(run_dir: Path) -> None:
    """Writes ``table6.md`` and ``table6.csv`` (mean ± sd over cases per method)."""
    run = load_run(run_dir)
    frame = table6(run.records)
    frame.to_csv(run.path / "table6.csv", index=False)
    (run.path / "table6.md").write_text(table6_markdown(frame) + "\n")


def summary_text(run_dir: Path) -> str:
    """What ``calbench run`` prints: Table 6 and one line per record left out of it (with its status)."""
    run = load_run(run_dir)
    text = (run.path / "table6.md").read_text()
    failed = run.records[failed_mask(run.records)]
    return text + "".join(f"\n{r.status}: {r.method} case {r.case}: {r.message}" for r in failed.itertuples())
