"""The conformance kit: checks every method, ours or a plug-in's, must pass.

Use it from a plug-in's own tests (as botorch's test mixins)::

    from optimizers.testing import ConformanceChecks

    class TestMyMethod(ConformanceChecks):
        spec = "my-method"          # a registered name or a spec such as "lm>bipso"

Checks skip by declared capability, never by name: seeded determinism for every
method, different seeds giving different runs only for ``"stochastic"`` ones,
exact recovery only for ``"exact"`` ones (the rest must still cut the error by the
``recovery_factor`` of the class), and one run serving every stop rule only for
``"anytime"`` ones (and two-stage ones whose first stage is).
"""

from __future__ import annotations

import dataclasses
import statistics

import pytest
import torch

from kinematics.fk import PoseSet
from kinematics.measurement import CableModel, StackedCableModel
from kinematics.robot import IRB120
from kinematics.simulate import random_joint_angles, random_truth, simulate_cable_lengths
from kinematics.truth import truth_reference
from optimizers import make
from optimizers.problem import STATUSES, ParameterMask, Problem, Result, StopRule
from optimizers.progress import ANYTIME
from optimizers.result_checks import check_result
from optimizers.run import (
    Outcome,
    one_first_stage_for_rules,
    one_run_for_rules,
    run_one,
    run_rules,
    run_stack,
    runs_stacked,
    shares_runs,
)
from optimizers.stack import ProblemStack

# Wider than RobotCali's ranges, so the noise-free problem is well conditioned.
WIDE_RANGES_DEG = ((-150, 150), (-60, 80), (-120, 60), (-150, 150), (-110, 110), (-180, 180))


def synthetic_models(n_train: int = 96, n_val: int = 48, seed: int = 7, noise: float = 0.0):
    """The training and validation models of a cable problem with a known deviation: ``(train, validation,
    truth)``."""
    gen = torch.Generator().manual_seed(seed)
    truth = random_truth(IRB120, gen)
    q = random_joint_angles(n_train + n_val, WIDE_RANGES_DEG, gen)
    lengths = simulate_cable_lengths(IRB120, q, truth, noise, gen)
    poses = PoseSet.from_angles(IRB120, q)
    train = CableModel(poses.subset(slice(0, n_train)), lengths[:n_train])
    val = CableModel(poses.subset(slice(n_train, None)), lengths[n_train:])
    return train, val, truth


def synthetic_problem(n_train: int = 96, n_val: int = 48, seed: int = 7, noise: float = 0.0):
    """A noise-free cable problem with a known deviation. Returns ``(problem, validation_model, truth)``."""
    train, val, truth = synthetic_models(n_train, n_val, seed, noise)
    return problem_from_model(train, train.fit_anchor()), val, truth


def synthetic_stack(seeds: tuple[int, ...], noise: float = 0.05) -> tuple[list[Problem], StackedCableModel]:
    """Problems of :func:`synthetic_problem`'s kind, one per seed (each its own arm, poses and noise), and their
    stacked model: a stack of cases as the bench builds it (:func:`bench.experiment.cells.stacked_model`)."""
    models = [synthetic_models(seed=seed, noise=noise)[0] for seed in seeds]
    stacked = StackedCableModel.of(models)
    assert stacked is not None
    return [problem_from_model(model, model.fit_anchor()) for model in models], stacked


STACK_RTOL = 1e-9
"""How far a deterministic method's result on a stack of problems may be from its result on each alone: relative
to the parameters' scale, what rounding in another order of the same operations can add up to."""


def stack_differences(stacked: Result, alone: Result) -> list[str]:
    """What differs between a problem's result in a stack and alone, for a deterministic method: the fields whose
    integers or strings differ, and ``x``, ``trace`` or ``loss_trace`` where they differ by more than
    :data:`STACK_RTOL` relative (empty when nothing does)."""
    fields = [name for name in ("iterations", "residual_evals", "jacobian_evals", "status", "stages", "costs")
              if getattr(stacked, name) != getattr(alone, name)]
    if fields:
        return fields
    return [name for name in ("x", "trace", "loss_trace")
            if not torch.allclose(getattr(stacked, name), getattr(alone, name), rtol=STACK_RTOL,
                                  atol=STACK_RTOL * float(getattr(alone, name).abs().max()))]


def problem_from_model(model: CableModel, anchor: torch.Tensor) -> Problem:
    """The bench's problem: zero DH deviation and the given anchor as start, default bounds."""
    return Problem.from_model(model, model.layout.x0(anchor))


def first_stage_alone(cascade, problem: Problem, stop: StopRule):
    """The first stage of a two-stage method run on its own share of ``stop``'s budget, seed 0:
    the point a :class:`~optimizers.cascade.Cascade` hands to its second stage."""
    rule, _ = cascade.stage_rules(stop)
    return cascade.first.minimize(problem.fresh(), problem.x0, rule,
                                  torch.Generator().manual_seed(0))


def outcome_differences(shared: Outcome, alone: Outcome) -> list[str]:
    """What differs between two outcomes of a rule, bar the wall times: status, message, counters, and the
    result's parameters, traces, counts and stages (names of the fields that differ, empty when none does)."""
    fields = [name for name in ("status", "message", "counts") if getattr(shared, name) != getattr(alone, name)]
    if (shared.result is None) != (alone.result is None):
        return [*fields, "result"]
    if shared.result is not None and alone.result is not None:
        a, b = shared.result, alone.result
        fields += [name for name in ("x", "trace", "loss_trace") if not torch.equal(getattr(a, name), getattr(b, name))]
        fields += [name for name in ("iterations", "residual_evals", "jacobian_evals", "status", "message", "stages",
                                     "costs") if getattr(a, name) != getattr(b, name)]
        fields += ["times"] if len(a.times) != len(b.times) else []
    return fields


def rmse(model: CableModel, x: torch.Tensor) -> float:
    return float(model.residuals(x[None]).square().mean().sqrt())


class ConformanceChecks:
    """Mixin of pytest checks; set ``spec`` (and optionally ``recovery_factor``) in the subclass.

    Args (class attributes):
        spec: the method spec under test (``"lm"``, ``"pso:swarm_size=50"``, a plug-in's name).
        recovery_factor: the share of the start RMSE a method that is not exact must reach on the synthetic problem.

    The checks run once per subclass, skip by the method's declared capabilities (never by name) and cover the
    result's contract, the stop rules, the counters, anytime runs and stacks. A plug-in's test module::

        from optimizers.testing import ConformanceChecks

        class TestMyMethod(ConformanceChecks):
            spec = "my-method"

    >>> from optimizers.testing import ConformanceChecks
    >>> class TestLM(ConformanceChecks):
    ...     spec = "lm"
    >>> "test_bounds_respected" in dir(TestLM), "test_a_stack_keeps_the_distribution_over_seeds" in dir(TestLM)
    (True, True)
    """

    spec: str = ""
    recovery_factor: float = 0.5  # non-exact methods must reach this fraction of the start RMSE
    stop = StopRule()
    stack_stop = StopRule(tol=1e-4, max_iter=30)  # the stack checks' rule: their problems stop at different iterations
    other_rules = (StopRule.relative(max_iter=60), StopRule.fixed_budget(budget=100_000))
    """The rules beside ``stop`` (or ``stack_stop``) of the checks that one run serves them all: the bench's relative
    and budget rules, the relative one capped at 60 iterations rather than 400 (what is checked is that each rule
    stops the shared run where it would stop alone, which a shorter cap checks as well, in a sixth of a filter's
    time)."""

    # class-scoped fixtures are class methods: they run once per class, not per instance (pytest 10 refuses
    # instance methods for them)
    @pytest.fixture(scope="class")
    @classmethod
    def case(cls):
        return synthetic_problem()

    @pytest.fixture(scope="class")
    @classmethod
    def optimizer(cls):
        return make(cls.spec)

    @pytest.fixture(scope="class")
    @classmethod
    def outcome(cls, optimizer, case):
        """The method run as the harness runs every cell (:func:`optimizers.run.run_one`, seed 0)."""
        return run_one(optimizer, case[0], cls.stop, seed=0)

    @pytest.fixture(scope="class")
    @classmethod
    def result(cls, outcome):
        assert outcome.usable, f"{outcome.status}: {outcome.message}"
        return outcome.result

    def test_result_passes_the_harness_checks(self, outcome, case):
        """Shapes, finite values, a known status, counts within the budget, ``x`` inside the bounds."""
        assert check_result(outcome.result, case[0], self.stop) == (outcome.result.status, outcome.result.message)

    def test_leaves_its_inputs_alone(self, optimizer, case):
        """``x0`` and the bounds are the caller's: a method must not edit them in place."""
        problem = case[0].fresh()
        before = [t.clone() for t in (problem.x0, problem.lower, problem.upper)]
        optimizer.minimize(problem, problem.x0, StopRule(max_iter=3), torch.Generator().manual_seed(0))
        assert all(torch.equal(a, b) for a, b in zip(before, (problem.x0, problem.lower, problem.upper)))

    def test_shapes_and_dtype(self, result, case):
        problem, _, _ = case
        assert result.x.shape == (problem.p,) and result.x.dtype == torch.float64
        assert result.trace.shape == (result.iterations + 1, problem.p)
        assert result.loss_trace.shape == (result.iterations + 1,)
        assert torch.equal(result.trace[0], problem.clip(problem.x0))
        assert torch.equal(result.trace[-1], result.x)
        assert result.status in STATUSES and result.status != "failed", result.message
        assert result.message
        assert result.residual_evals > 0

    def test_trace_is_best_so_far(self, result):
        assert bool((result.loss_trace[1:] <= result.loss_trace[:-1]).all())

    def test_budget_respected(self, result):
        assert 1 <= result.iterations <= self.stop.max_iter
        assert sum(result.stages) == result.iterations

    def test_short_budget_respected(self, optimizer, case):
        problem, _, _ = case
        stop = StopRule(tol=0.0, max_iter=4)
        res = optimizer.minimize(problem.fresh(), problem.x0, stop, torch.Generator().manual_seed(0))
        assert res.iterations <= 4

    def test_bounds_respected(self, result, case):
        problem, _, _ = case
        assert bool(((result.trace >= problem.lower) & (result.trace <= problem.upper)).all())

    def test_bounds_respected_when_tight(self, optimizer, case):
        problem, _, _ = case
        half = problem.by_kind(0.05, 0.005)
        tight = dataclasses.replace(problem.fresh(), lower=problem.x0 - half, upper=problem.x0 + half)
        res = optimizer.minimize(tight, tight.x0, StopRule(max_iter=6), torch.Generator().manual_seed(0))
        assert bool(((res.trace >= tight.lower) & (res.trace <= tight.upper)).all())

    def test_seeded_determinism(self, optimizer, case, result):
        problem, _, _ = case
        again = optimizer.minimize(problem.fresh(), problem.x0, self.stop, torch.Generator().manual_seed(0))
        assert torch.equal(again.x, result.x)
        assert again.iterations == result.iterations

    def test_seed_changes_stochastic_runs(self, optimizer, case):
        """The seed drives the search: two seeds evaluate different points. (The returned ``x``
        may rightly agree, e.g. an elitist stage that finds nothing below its start.)"""
        if "stochastic" not in optimizer.capabilities:
            pytest.skip("method does not declare the 'stochastic' capability")
        problem, _, _ = case

        def evaluated_points(seed: int) -> torch.Tensor:
            seen = []

            def recording_residuals(x):
                seen.append(x.detach().clone())
                return problem.residual_fn(x)

            recording = dataclasses.replace(problem.fresh(), residual_fn=recording_residuals)
            optimizer.minimize(recording, problem.x0, self.stop, torch.Generator().manual_seed(seed))
            return torch.cat(seen)

        first, second = evaluated_points(0), evaluated_points(1)
        assert first.shape != second.shape or not torch.equal(first, second)

    def test_two_stages_hand_over_the_first_stage_result(self, optimizer, case, result):
        if not hasattr(optimizer, "budgets"):
            pytest.skip("not a two-stage method")
        first = first_stage_alone(optimizer, case[0], self.stop)
        assert result.stages[0] == first.iterations
        assert torch.equal(result.trace[first.iterations], first.x)
        assert float(result.loss_trace[-1]) <= float(first.loss_trace[-1])

    def test_evaluation_counts(self, optimizer, case):
        problem = case[0].fresh()
        res = optimizer.minimize(problem, problem.x0, StopRule(max_iter=3), torch.Generator().manual_seed(0))
        assert res.residual_evals + res.jacobian_evals > 0
        assert res.residual_evals <= problem.counts.residuals

    def test_reduces_error(self, result, case):
        problem, val, _ = case
        before, after = rmse(val, problem.x0), rmse(val, result.x)
        assert after < self.recovery_factor * before, f"validation RMSE {before:.4f} -> {after:.4f} mm"

    def test_recovers_known_deviation(self, optimizer, case):
        if "exact" not in optimizer.capabilities:
            pytest.skip("method does not declare the 'exact' capability")
        problem, val, truth = case
        # the paper's tol (1e-3 mm²) stops near 0.01 mm; recovery asks for a tight one
        precise = StopRule(tol=1e-14, max_iter=self.stop.max_iter)
        result = optimizer.minimize(problem.fresh(), problem.x0, precise, torch.Generator().manual_seed(0))
        assert rmse(val, result.x) < 1e-3, "noise-free validation RMSE must vanish (mm)"
        # recovered, gauge-free (kinematics.truth): the flange positions over the workspace after the
        # rigid motion a distance sensor cannot see, and the parameters in the identifiable subspace
        reference = truth_reference(IRB120, truth, torch.deg2rad(torch.tensor(WIDE_RANGES_DEG, dtype=torch.float64).T))
        metrics = reference.metrics(result.x)
        assert metrics["pos_err_aligned_mm"] < 1e-2, metrics
        assert metrics["param_err_ident_length_mm"] < 1e-2 and metrics["param_err_ident_angle_deg"] < 1e-3, metrics

    def test_one_run_serves_every_stop_rule(self, optimizer, case):
        """An ``anytime`` method's search does not depend on the stop rule: one run for the bench's three rules
        (:func:`optimizers.run.run_rules`) gives each rule what a run under it alone gives, bar the wall times;
        so does one run of the anytime first stage of a two-stage method (which must then draw nothing from the
        generator unless it is ``"stochastic"``). The rules stop it at different iterations here (else the
        check would prove nothing)."""
        if not shares_runs(optimizer):
            pytest.skip("neither anytime nor two-stage with an anytime first stage")
        problem = case[0]
        stops = (self.stop, *self.other_rules)
        if ANYTIME in optimizer.capabilities:
            shared = one_run_for_rules(optimizer, problem, stops, seed=0)
            assert shared is not None, ("an anytime method makes one Progress, for the rule it is given, and "
                                        "returns its result() as it is")
        else:
            shared = one_first_stage_for_rules(optimizer, problem, stops, seed=0)
            assert shared is not None or "stochastic" in optimizer.first.capabilities, (
                "the first stage drew from the generator without declaring 'stochastic'")
        alone = [run_one(optimizer, problem, stop, seed=0) for stop in stops]
        for stop, one, other in zip(stops, run_rules(optimizer, problem, stops, seed=0), alone):
            assert outcome_differences(one, other) == [], f"under the {stop.rule} rule"
        assert len({outcome.result.iterations for outcome in alone if outcome.result is not None}) > 1

    def test_runs_on_a_masked_problem(self, optimizer, case):
        """A method sees a reduced problem (``--fix``, ``--params base``) through the same interface:
        the parameters that cable data cannot see fixed, it still returns a point of the reduced size
        inside the bounds, and the error falls."""
        problem, val, _ = case
        fixed = ("dalpha6", "dtheta6")
        mask = ParameterMask(tuple(n not in fixed for n in problem.names), problem.x0)
        reduced = problem.fresh().masked(mask)
        res = optimizer.minimize(reduced, reduced.x0, StopRule(max_iter=8), torch.Generator().manual_seed(0))
        assert res.x.shape == (problem.p - len(fixed),) and tuple(reduced.names) == tuple(
            n for n in problem.names if n not in fixed)
        assert bool(((res.x >= reduced.lower) & (res.x <= reduced.upper)).all())
        assert rmse(val, mask.embed(res.x)) < rmse(val, problem.x0)

    def test_tensors_follow_their_inputs(self, optimizer, case):
        """Every tensor a method makes follows its inputs (``x.new_zeros``, ``device=x.device``; a generator's
        draws on the generator's device, which is the problem's), so that one path runs on CPU and GPU. Checked
        without a GPU: under a default device of ``meta`` a tensor made without a device is a meta tensor, and the
        first operation that meets the CPU inputs with it fails. A ``batched`` method is checked on a stack as well.
        (tests/test_device.py runs the table's methods on CUDA where a GPU is present.)"""
        problem = case[0].fresh()
        with torch.device("meta"):
            result = optimizer.minimize(problem, problem.x0, StopRule(max_iter=3), torch.Generator().manual_seed(0))
        assert result.x.device == problem.x0.device
        if runs_stacked(optimizer) and hasattr(optimizer, "minimize_stack"):
            problems, model = synthetic_stack((11, 12))
            stack = ProblemStack.of([member.fresh() for member in problems], model)
            with torch.device("meta"):
                stacked = optimizer.minimize_stack(stack, stack.x0, StopRule(max_iter=3),
                                                   [torch.Generator().manual_seed(0) for _ in problems])
            assert all(one.x.device == problem.x0.device for one in stacked)

    def test_the_stack_is_the_loop(self, optimizer):
        """A ``batched`` method on a stack of problems gives each what it gives that problem alone: to
        :data:`STACK_RTOL` for a deterministic method, whatever the stack's size (1 or 4) and whether the model
        stacks (one kernel call) or the stack loops over the members; each problem stops under its own rule,
        at different iterations here (else the freezing of a finished problem would go untested)."""
        if not runs_stacked(optimizer):
            pytest.skip("method does not declare the 'batched' capability")
        if "stochastic" in optimizer.capabilities:
            pytest.skip("a stochastic method's stack is not compared with its loop here")
        problems, model = synthetic_stack((11, 12, 13, 14))
        alone = [optimizer.minimize(problem.fresh(), problem.x0, self.stack_stop, torch.Generator().manual_seed(0))
                 for problem in problems]
        assert len({result.iterations for result in alone}) > 1, "the problems must stop at different iterations"
        for stack_model in (model, None):
            members = [problem.fresh() for problem in problems]
            stack = ProblemStack.of(members, stack_model)
            stacked = optimizer.minimize_stack(stack, stack.x0, self.stack_stop,
                                               [torch.Generator().manual_seed(0) for _ in members])
            for k, (one, other) in enumerate(zip(stacked, alone)):
                assert stack_differences(one, other) == [], f"problem {k}, {'stacked' if stack_model else 'looped'}"
        first, first_model = synthetic_stack((11,))
        single = ProblemStack.of([first[0].fresh()], first_model)
        one_alone = optimizer.minimize_stack(single, single.x0, self.stack_stop, [torch.Generator().manual_seed(0)])
        assert stack_differences(one_alone[0], alone[0]) == []

    def test_the_bench_runs_a_stack_as_its_cells(self, optimizer):
        """:func:`optimizers.run.run_stack` (how the bench runs a ``batched`` method on the cases of a table) gives
        each problem the outcome of :func:`optimizers.run.run_rules` on it alone under every rule, to
        :data:`STACK_RTOL`, bar the wall times."""
        if not runs_stacked(optimizer) or "stochastic" in optimizer.capabilities:
            pytest.skip("not a deterministic method that declares the 'batched' capability")
        problems, model = synthetic_stack((21, 22, 23))
        stops = (self.stack_stop, *self.other_rules)
        stacked = run_stack(optimizer, problems, stops, [0, 1, 2], model=model)
        for k, problem in enumerate(problems):
            for stop, one, other in zip(stops, stacked[k], run_rules(optimizer, problem, stops, seed=k)):
                assert (one.status, one.counts) == (other.status, other.counts), f"problem {k}, {stop.rule}"
                assert one.result is not None and other.result is not None
                assert stack_differences(one.result, other.result) == [], f"problem {k}, {stop.rule}"

    def test_a_stack_keeps_the_distribution_over_seeds(self, optimizer):
        """A stochastic method that runs stacked (or whose first stage does) draws each problem's numbers from that
        problem's own generator, so its stacked cell is the cell alone but for the rounding of the batched
        arithmetic, which a chaotic method may amplify into another run, but not into another distribution. Over 4
        problems and 3 seeds each: every cell is usable; each stacked cell's first three iterations are its cell
        alone to 1e-6 relative (the same draws: a stream shared or shifted would differ at once); and the median
        of the 12 paired ratios of the final training objectives, stacked over alone, is within 10 % of 1."""
        if not runs_stacked(optimizer) or "stochastic" not in optimizer.capabilities:
            pytest.skip("not a stochastic method that runs stacked")
        problems, model = synthetic_stack((31, 32, 33, 34))
        ratios = []
        for seeds in ([5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16]):
            stacked = [own[0] for own in run_stack(optimizer, problems, (self.stop,), seeds, model=model)]
            alone = [run_one(optimizer, problem, self.stop, seed) for problem, seed in zip(problems, seeds)]
            assert all(outcome.usable and outcome.result is not None for outcome in stacked + alone)
            for k, (one, other) in enumerate(zip(stacked, alone)):
                assert one.result is not None and other.result is not None
                mine, theirs = one.result.loss_trace, other.result.loss_trace
                head = min(4, len(mine), len(theirs))
                assert torch.allclose(mine[:head], theirs[:head], rtol=1e-6, atol=0.0), (k, seeds[k])
                ratios.append(float(mine[-1] / theirs[-1]))
        assert abs(statistics.median(ratios) - 1) < 0.1, ratios
