"""The benchmark around kinematics and optimizers, in layers (each may import only those below it; the
import contracts in pyproject.toml, checked by tests/test_layout.py):

* :mod:`bench.cli` — the ``calbench`` command;
* :mod:`bench.sweeps`, :mod:`bench.tasks`, :mod:`bench.performance` — sweeps and suites, calibration and
  diagnosis, speed (independent of each other);
* :mod:`bench.reporting` — tables, figures, statistics and reports built from records;
* :mod:`bench.experiment` — the protocol, the harness and what a case needs;
* :mod:`bench.data` — data sets and scenarios;
* :mod:`bench.storage` — run folders and the environment;
* :mod:`bench.records` — the typed records every layer shares (the schema of run folders and sweep stores).
"""

import logging

from kinematics._distribution import check_distribution

logging.getLogger(__name__).addHandler(logging.NullHandler())  # the library logs; bench.cli.main shows it
check_distribution("bench")  # kinematics._distribution: a PyPI project of this name would clash
