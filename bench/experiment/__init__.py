"""The experiment: the protocol and its cases, the harness that runs every method on every case into typed
records (:mod:`~bench.experiment.harness`), the measurement models of a case (:mod:`~bench.experiment.case_models`),
which parameters are estimated (:mod:`~bench.experiment.parameters`), the reference optimum
(:mod:`~bench.experiment.reference_optimum`), the identifiability records (:mod:`~bench.experiment.identify`),
the worker pools (:mod:`~bench.experiment.processes`) and the synthetic tuning set (:mod:`~bench.experiment.tuning`).

May import :mod:`bench.data`, :mod:`bench.storage`, :mod:`bench.records`, optimizers and kinematics; never the
reports, the sweeps, the tasks or the commands."""
