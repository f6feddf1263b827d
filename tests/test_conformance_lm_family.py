"""The conformance kit on the LM-family methods and their stages (M4, M6, M7)."""

from optimizers.problem import StopRule
from optimizers.testing import ConformanceChecks


class TestAMLM(ConformanceChecks):
    spec = "amlm"
    stack_stop = StopRule(tol=1e-6, max_iter=30)  # the stack problems stop after 9-19 iterations (1e-4: all 8-9)


class TestVSLM(ConformanceChecks):
    spec = "vslm"
    stack_stop = StopRule(tol=1e-6, max_iter=30)  # the stack problems stop after 6-11 iterations (1e-4: all 5)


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
