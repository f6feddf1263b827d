"""Reports built from records: Tables 5–7 and the Friedman table (:mod:`~bench.reporting.tables`), the figures
(:mod:`~bench.reporting.figures`), the statistics (:mod:`~bench.reporting.stats`), the stop-rule robustness of the
rankings (:mod:`~bench.reporting.stop_rule_robustness`), the published numbers of the paper
(:mod:`~bench.reporting.published`), ``report.md`` (:mod:`~bench.reporting.report`) and the run summary
(:mod:`~bench.reporting.summary`). Every table and figure is a pure function of a run folder's raw records.

May import :mod:`bench.experiment` for its constants and the figure workers, never its harness (an import
contract checks it: reports read records, they do not compute them), and what lies below."""
