"""Sweeps: the sweep file and its content-addressed cells (:mod:`~bench.sweeps.spec`), the runner
(:mod:`~bench.sweeps.runner`) and its executors (local processes, Ray: :mod:`~bench.sweeps.executors`), the Parquet
store (:mod:`~bench.sweeps.store`), the sweep report (:mod:`~bench.sweeps.report`) and the report of a suite of
scenarios, cross-ranked as a sweep's problems are (:mod:`~bench.sweeps.suite`).

May import :mod:`bench.reporting`, :mod:`bench.experiment` and everything below them; not the tasks, the
performance commands or the CLI."""
