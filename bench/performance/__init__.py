"""How fast calbench runs: the kernel throughput (:mod:`~bench.performance.throughput`) against its measuring
stick, the C ceiling (:mod:`~bench.performance.ceiling`, the one C the package holds, which no result runs
through), and the peer libraries on the same problems (:mod:`~bench.performance.peers`).

May import :mod:`bench.reporting`, :mod:`bench.experiment` and what lies below; not the sweeps, the tasks or the
CLI."""
