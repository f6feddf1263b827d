"""The conformance kit on the LM-family methods and their stages (M4, M6, M7)."""

from optimizers.testing import ConformanceChecks


class TestAMLM(ConformanceChecks):
    spec = "amlm"


class TestVSLM(ConformanceChecks):
    spec = "vslm"


class TestUKF(ConformanceChecks):
    spec = "ukf"


class TestUKFVSLM(ConformanceChecks):
    spec = "ukf-vslm"


class TestBAS(ConformanceChecks):
    spec = "bas"
    # Plain BAS from the nominal start, one random direction in 27 dimensions per iteration:
    # under the paper's stop rule it ends after 22 iterations at 0.72 of the start RMSE (seed 0).
    recovery_factor = 0.8


class TestLMBAS(ConformanceChecks):
    spec = "lm-bas"


class TestAMLMBIPSO(ConformanceChecks):
    spec = "amlm-bipso"
