"""Where results are kept: run folders with their checkpoints, manifests, locks and atomic writes
(:mod:`~bench.storage.run_folder`) and the environment a run records (:mod:`~bench.storage.environment`).

May import :mod:`bench.records` only (and the standard library, pandas): the bottom layer of bench."""
