"""How a method's run ended: the status strings of :class:`optimizers.Result` and of the records.

Torch-free, so that the tables and figures (:mod:`bench.records`) read them without importing torch: a figure
worker of ``calbench table`` is forked from a fork server that imports only what drawing needs
(:data:`bench.experiment.processes.PRELOAD`). :mod:`optimizers.problem` and :mod:`optimizers.run` re-export them."""

CONVERGED = "converged"  # the objective fell by less than tol
MAX_ITER = "max_iter"  # the iteration budget ran out
STALLED = "stalled"  # the method found no further descent (e.g. LM damping exhausted)
FAILED = "failed"  # the method raised or produced a non-finite result
STATUSES = (CONVERGED, MAX_ITER, STALLED, FAILED)

OUT_OF_BOUNDS = "out_of_bounds"  # the method returned parameters outside the box
TIMEOUT = "timeout"  # the cell ran past its time limit
OUTCOME_STATUSES = STATUSES + (OUT_OF_BOUNDS, TIMEOUT)
USABLE_STATUSES = tuple(s for s in STATUSES if s != FAILED)  # an outcome whose x may be reported
