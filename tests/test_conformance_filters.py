"""The conformance kit on the filter-based methods: M1 `ekf`, the `icmaes` stage and M5 `ekf-icmaes`."""

from optimizers.testing import ConformanceChecks


class TestEKF(ConformanceChecks):
    spec = "ekf"


class TestICMAES(ConformanceChecks):
    spec = "icmaes"


class TestEKFICMAES(ConformanceChecks):
    spec = "ekf-icmaes"
