from optimizers.problem import StopRule
from optimizers.testing import ConformanceChecks


class TestLM(ConformanceChecks):
    spec = "lm"
    # under the kit's 1e-4 mm² the four stack problems all stop after 5 iterations; 1e-6 stops them after 6-12
    stack_stop = StopRule(tol=1e-6, max_iter=30)
