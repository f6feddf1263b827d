"""What an engineer asks of a robot: calibrate it and write the calibrated kinematics
(:mod:`~bench.tasks.calibrate`), diagnose the model's adequacy (:mod:`~bench.tasks.diagnose`).

May import :mod:`bench.reporting`, :mod:`bench.experiment` and what lies below; not the sweeps, the performance
commands or the CLI."""
