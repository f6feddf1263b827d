"""Data sets and scenarios: reading and checking data files (:mod:`~bench.data.datasets`), the synthetic
simulator's data sets and the built-in scenarios (:mod:`~bench.data.scenarios`).

May import :mod:`bench.storage` (checksums), :mod:`bench.records`, optimizers and kinematics; never the
experiment, the reports or the commands."""
