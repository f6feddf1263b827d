"""An improved CMA-ES: Hansen's (μ/μ_w, λ)-CMA-ES in scaled coordinates, with the best-ever
solution and the bound repairs injected into the update."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from optimizers.problem import Problem, Result, StopRule
from optimizers.progress import Progress
from optimizers.registry import register
from optimizers.scale import COVARIANCE, FIXED, Frame, check_start_scale
from optimizers.stack import BATCHED, ProblemStack, own_normal_draws, pad


@dataclass(frozen=True)
class CMAConstants:
    """Hansen's default strategy parameters for dimension ``n``.

    From "The CMA Evolution Strategy: A Tutorial" (2016), Table 1, without the negative
    weights of active CMA, as in his reference code ``purecmaes.m``:
    ``λ = 4 + ⌊3 ln n⌋``, ``μ = ⌊λ/2⌋``, ``w_i ∝ ln((λ+1)/2) − ln i`` (i ≤ μ, sum 1),
    ``μ_eff = 1/Σw²``, ``c_c = (4 + μ_eff/n)/(n + 4 + 2μ_eff/n)``,
    ``c_σ = (μ_eff + 2)/(n + μ_eff + 5)``, ``c_1 = 2/((n + 1.3)² + μ_eff)``,
    ``c_μ = min(1 − c_1, 2(μ_eff − 2 + 1/μ_eff)/((n + 2)² + μ_eff))``,
    ``d_σ = 1 + 2 max(0, √((μ_eff − 1)/(n + 1)) − 1) + c_σ`` and
    ``χ_n = E||N(0, I)|| ≈ √n (1 − 1/(4n) + 1/(21n²))``. (The ``cma`` package uses the
    same weights, ``μ_eff``, ``c_c`` and ``c_1``; its ``c_σ`` and ``c_μ`` are later
    variants.) ``weights: (μ,)``.
    """

    n: int
    population: int
    parents: int
    weights: torch.Tensor
    mu_eff: float
    c_c: float
    c_sigma: float
    c_1: float
    c_mu: float
    d_sigma: float
    chi_n: float

    @classmethod
    def default(cls, n: int, population: int | None = None, device: torch.device | str = "cpu") -> CMAConstants:
        """The constants for dimension ``n``, ``weights`` on ``device`` (the search's)."""
        lam = population if population is not None else 4 + math.floor(3 * math.log(n))
        mu = lam // 2
        raw = math.log((lam + 1) / 2) - torch.log(torch.arange(1, mu + 1, dtype=torch.float64, device="cpu"))  # (μ,)
        weights = raw / raw.sum()
        mu_eff = float(1.0 / weights.square().sum())
        weights = weights.to(device)
        c_sigma = (mu_eff + 2) / (n + mu_eff + 5)
        c_1 = 2 / ((n + 1.3) ** 2 + mu_eff)
        return cls(
            n=n,
            population=lam,
            parents=mu,
            weights=weights,
            mu_eff=mu_eff,
            c_c=(4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n),
            c_sigma=c_sigma,
            c_1=c_1,
            c_mu=min(1 - c_1, 2 * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff)),
            d_sigma=1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma,
            chi_n=math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2)),
        )

    @property
    def injection_limit(self) -> float:
        """``c_y = √n + 2n/(n + 2)``: the longest Mahalanobis step an injected solution
        may bring into the update (Hansen 2011, "Injecting external solutions into CMA-ES")."""
        return math.sqrt(self.n) + 2 * self.n / (self.n + 2)


@dataclass(frozen=True)
class CMAState:
    """The search distribution ``N(mean, σ² C)`` and its evolution paths, in scaled coordinates.

    ``mean, path_sigma, path_c: (n,)``; ``cov: (n, n)`` with eigen-decomposition
    ``cov = basis · diag(scales²) · basisᵀ`` (``basis: (n, n)``, ``scales: (n,)``);
    ``generation``: updates done so far.
    """

    mean: torch.Tensor
    sigma: float
    cov: torch.Tensor
    basis: torch.Tensor
    scales: torch.Tensor
    path_sigma: torch.Tensor
    path_c: torch.Tensor
    generation: int = 0

    @classmethod
    def start(cls, mean: torch.Tensor, sigma: float) -> CMAState:
        n = mean.shape[0]
        eye = torch.eye(n, dtype=mean.dtype, device=mean.device)
        return cls(mean, sigma, eye, eye, mean.new_ones(n), mean.new_zeros(n), mean.new_zeros(n))

    def steps(self, z: torch.Tensor) -> torch.Tensor:
        """``y = B D z ~ N(0, C)`` from ``z: (k, n)`` standard normal → ``(k, n)``."""
        return (z * self.scales) @ self.basis.T

    def whiten(self, y: torch.Tensor) -> torch.Tensor:
        """``C^(−1/2) y`` for ``y: (..., n)``."""
        return ((y @ self.basis) / self.scales) @ self.basis.T


def limit_length(state: CMAState, y: torch.Tensor, limit: float) -> torch.Tensor:
    """Shortens the steps ``y: (k, n)`` whose Mahalanobis length ``||C^(−1/2) y||`` exceeds ``limit``."""
    length = state.whiten(y).norm(dim=1, keepdim=True)  # (k, 1)
    return y * torch.clamp(limit / length.clamp_min(torch.finfo(y.dtype).tiny), max=1.0)


def cma_update(state: CMAState, constants: CMAConstants, selected: torch.Tensor) -> CMAState:
    """One generation's update from the ``μ`` best steps, best first, ``selected: (μ, n)``.

    As the tutorial's algorithm summary (its Appendix A) gives it, with ``c_m = 1`` and
    positive weights: the mean, the step-size path and cumulative step-size adaptation,
    the indicator ``h_σ`` that holds back the rank-one path while ``||p_σ||`` is large,
    the rank-one path and the rank-one + rank-μ covariance update. ``C`` is
    re-symmetrised and decomposed once per generation (``purecmaes.m`` does the same).
    """
    c = constants
    w = c.weights  # (μ,)
    step = w @ selected  # (n,)  ⟨y⟩_w
    mean = state.mean + state.sigma * step
    sigma_gain = math.sqrt(c.c_sigma * (2 - c.c_sigma) * c.mu_eff)
    path_sigma = (1 - c.c_sigma) * state.path_sigma + sigma_gain * state.whiten(step)
    generation = state.generation + 1
    path_norm = float(path_sigma.norm())
    stalled_threshold = (1.4 + 2 / (c.n + 1)) * c.chi_n * math.sqrt(1 - (1 - c.c_sigma) ** (2 * generation))
    h_sigma = 1.0 if path_norm < stalled_threshold else 0.0
    path_c = (1 - c.c_c) * state.path_c + h_sigma * math.sqrt(c.c_c * (2 - c.c_c) * c.mu_eff) * step
    delta_h = (1 - h_sigma) * c.c_c * (2 - c.c_c)
    rank_mu = selected.T @ (w[:, None] * selected)  # (n, n)
    cov = (
        (1 + c.c_1 * delta_h - c.c_1 - c.c_mu) * state.cov
        + c.c_1 * torch.outer(path_c, path_c)
        + c.c_mu * rank_mu
    )
    cov = (cov + cov.T) / 2
    eigenvalues, basis = torch.linalg.eigh(cov)
    sigma = state.sigma * math.exp((c.c_sigma / c.d_sigma) * (path_norm / c.chi_n - 1))
    return CMAState(mean, sigma, cov, basis, eigenvalues.sqrt(), path_sigma, path_c, generation)


@register("icmaes", capabilities={"stochastic", "anytime", BATCHED})
@dataclass(frozen=True)
class ImprovedCMAES:
    """Improved CMA-ES: Hansen's default CMA-ES, scaled coordinates, elitist by injection, bounded by repair.

    The core is the (μ/μ_w, λ)-CMA-ES of Hansen's tutorial (2016) with its default
    settings (:class:`CMAConstants` for the search dimension ``k``: λ = 13, μ = 6 for the
    27 cable-model parameters). The paper's M5 text (its ref. 21) is not available;
    "improved" here is two well-established additions that fit a bounded,
    ill-conditioned least-squares problem in mixed units:

    * **Scaled coordinates.** The search runs in coordinates ``u: (k,)`` with
      ``x = x0 + basis @ u`` (:class:`~optimizers.scale.Frame`), ``m0 = 0``, ``σ0 = 1``,
      ``C0 = I``, so that mm and radians are comparable from the first generation; the
      covariance could otherwise learn their ratio only in hundreds of generations
      (``1/(c_1 + c_μ) ≈ 130`` at n = 27), more than the 30–60 it gets. ``start_scale``:

      - ``"fixed"`` (stand-alone, the default): ``k = p``, one coordinate per parameter,
        ``sigma_length`` mm for lengths and the anchor, ``sigma_angle_deg`` for angles.
        0.03 mm and 0.003° (the same size at the flange through a 570 mm arm, the ratio kept
        throughout), tuned on the synthetic tuning set (``docs/methods/icmaes.md``). Small steps lose little:
        cumulative step-size
        adaptation grows σ by up to ``exp(c_σ/d_σ · (||p_σ||/χ_n − 1))`` per generation
        while the search is far from the optimum.
      - ``"covariance"`` (the second stage of M5): the frame of the least-squares covariance
        at the start, ``basis = covariance_factor · Σ^{1/2}`` with ``Σ = σ̂²(JᵀJ)⁺``
        (:meth:`~optimizers.scale.Frame.covariance`: ``k = rank J`` coordinates, the
        unobservable directions and the parameters the box holds left alone, long
        directions capped at the box and checked against the objective). A CMA-ES started
        from another method's estimate then samples the region where that estimate's
        statistical error says the optimum is, with the correlations of the parameters in
        ``C0``. Fixed per-kind steps are blind to those correlations and, per parameter, far
        larger than that error (the former 0.1 mm against conditional deviations
        ``σ̂/||J_j||`` of 0.2–30 µm at an AMLM estimate of a synthetic case with 0.05 mm
        noise), so every sample was worse than the start. ``covariance_factor = 0.1``, tuned
        as ``ekf>icmaes:start_scale=covariance`` (``docs/methods/icmaes.md``). The
        linearisation costs one counted Jacobian and ``2k + 1`` residual evaluations before
        the first generation.
    * **Elitism by injection** (``elitist``): each generation draws ``λ − 1`` samples
      and injects the best solution found so far as the ``λ``-th, with its known loss,
      under Hansen's rule for injected solutions (2011): its step ``(u_best − m)/σ`` is
      shortened to Mahalanobis length ``c_y = √n + 2n/(n + 2)``. The mean is then never
      pulled far from the best point while ``σ`` adapts: better stand-alone on the tuning set, a tie as M5's
      second stage (``docs/methods/icmaes.md``), so one setting serves both.

    Interpretations:

    * One **iteration** = one generation: one :meth:`Problem.loss` call on the
      ``(λ − 1, p)`` new samples (``(λ, p)`` when not elitist; on a stack of problems, one call on the
      ``(K, λ − 1, p)`` samples of all, :meth:`minimize_stack`), then the update;
      :class:`Progress` records the best of the generation (it keeps the best so far)
      and the stop rule applies to that best-so-far loss, its fall measured over
      ``stop_patience = 10`` generations (or the rule's own patience if longer). The
      best of a CMA-ES rests for generations while σ and C adapt, so the paper's
      consecutive-iteration window ended runs at the first generation without a gain
      of ``tol`` (2 generations alone, 1–3 inside M5); pycma's own ``tolfun`` looks
      back ``10 + ⌈30n/λ⌉`` generations. (CMA-ES has no monotone population-wide
      objective such as PSO's mean personal best: the loss at the mean is not
      monotone and ended every run at generation 1 when tried.)
    * Bounds by projection and repair: a sample outside the box is projected onto it
      and evaluated there, and the update uses the step to the projected point's
      coordinates (``Frame.to_u``), injected under the same length rule. Every evaluated
      point respects the bounds.
    * Positive recombination weights only (no active CMA), as in ``purecmaes.m``.
    * No restarts: with a budget of 30–60 generations there is no room for one.
    * ``population`` overrides λ (``None``: Hansen's default); μ stays ``⌊λ/2⌋``.
    * Robust loss (``--loss``, :mod:`optimizers.robust`): the candidates are ranked by the mean robust cost; CMA-ES
      uses ranks only, so the loss changes which candidates are selected and nothing else.
    """

    sigma_length: float = 0.03
    sigma_angle_deg: float = 0.003
    population: int | None = None
    elitist: bool = True
    stop_patience: int = 10
    start_scale: str = FIXED
    covariance_factor: float = 0.1

    def __post_init__(self) -> None:
        check_start_scale("icmaes", self.start_scale, self.covariance_factor)

    def frame(self, problem: Problem, x: torch.Tensor) -> Frame:
        """The search coordinates at the start ``x: (p,)``: per-kind σ0 or the local covariance."""
        if self.start_scale == COVARIANCE:
            return Frame.covariance(problem, x, self.covariance_factor)
        return Frame.diagonal(x, problem.by_kind(self.sigma_length, self.sigma_angle_deg))

    def minimize(self, problem: Problem, x0: torch.Tensor, stop: StopRule, generator: torch.Generator) -> Result:
        """The search on one problem: :meth:`minimize_stack` on a stack of one."""
        return self.minimize_stack(ProblemStack.of([problem]), x0[None], stop, [generator])[0]

    def minimize_stack(self, stack: ProblemStack, x0: torch.Tensor, stop: StopRule,
                       generators: list[torch.Generator]) -> list[Result]:
        """One search per problem of ``stack``, ``x0: (K, p)``: the samples of all problems are evaluated together
        (one ``loss`` call on ``(K, d, p)`` per generation, one per sample count ``d`` where the frames' ranks give
        the problems different populations), each problem drawing from its own generator
        (:func:`optimizers.stack.own_normal_draws`) and stopped by its own :class:`Progress`, frozen from then on.
        Each problem's frame, distribution and update are its own and computed as alone, one problem after the
        other: after a rank-μ update ``C`` has a many-fold eigenvalue, and the eigenvectors LAPACK returns for it
        (the ``B`` of the samples ``B D z``) turn under a change of the last bit of ``C``, which batched arithmetic
        would make; the run is then the run alone but for the rounding of the stacked evaluation."""
        x = stack.clip(x0)  # (K, p)
        progress = [Progress(problem, stop, x[k], patience=self.stop_patience) for k, problem in
                    enumerate(stack.problems)]  # counts the start
        frames = [self.frame(problem, x[k]) for k, problem in enumerate(stack.problems)]
        constants = [CMAConstants.default(frame.k, self.population, device=x.device) for frame in frames]
        states = [CMAState.start(x.new_zeros(frame.k), sigma=1.0) for frame in frames]
        shapes = [(c.population - 1 if self.elitist else c.population, frame.k) for c, frame in zip(constants, frames)]
        active = [True] * stack.size
        while any(active):
            z = own_normal_draws(generators, shapes, active, x)  # (K, d, k)
            drawn = {k: sample(frames[k], states[k], z[k, :d, :n]) for k, (d, n) in enumerate(shapes) if active[k]}
            wanted = torch.stack([pad(drawn[k][1], (z.shape[1], stack.p)) if k in drawn else
                                  x.new_zeros(z.shape[1], stack.p) for k in range(stack.size)])  # (K, d, p)
            candidates = stack.clip(wanted)  # (K, d, p)
            losses = sample_losses(stack, candidates, [d for d, _ in shapes], active)  # (K, d)
            for k, (y, own_wanted) in drawn.items():
                own_candidates, own_losses = candidates[k, : y.shape[0]], losses[k, : y.shape[0]]  # (d, p), (d,)
                states[k] = self.update(frames[k], constants[k], states[k], progress[k], y, own_wanted,
                                        own_candidates, own_losses)
                best = int(torch.argmin(own_losses))
                if progress[k].record(own_candidates[best], float(own_losses[best])):
                    active[k] = False
        return [own.result() for own in progress]

    def update(self, frame: Frame, constants: CMAConstants, state: CMAState, progress: Progress, y: torch.Tensor,
               wanted: torch.Tensor, candidates: torch.Tensor, losses: torch.Tensor) -> CMAState:
        """One problem's generation after its evaluation: ``y: (d, k)`` the steps drawn, ``wanted, candidates:
        (d, p)`` the samples before and after the projection onto the bounds, ``losses: (d,)`` theirs. The steps of
        the repaired samples and, when elitist, the best point so far are injected under the length rule, then the
        ``μ`` best update the distribution."""
        repaired = (candidates != wanted).any(dim=1)  # (d,)
        repaired_steps = (frame.to_u(candidates) - state.mean) / state.sigma  # (d, k)
        y = torch.where(repaired[:, None], limit_length(state, repaired_steps, constants.injection_limit), y)
        if self.elitist:
            elite_step = (frame.to_u(progress.best_x) - state.mean) / state.sigma  # (k,)
            y = torch.cat([y, limit_length(state, elite_step[None], constants.injection_limit)])  # (λ, k)
            losses = torch.cat([losses, losses.new_tensor([progress.best_loss])])  # (λ,)
        order = torch.argsort(losses, stable=True)[: constants.parents]
        return cma_update(state, constants, y[order])


def sample(frame: Frame, state: CMAState, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One problem's samples from ``z: (d, k)`` standard normal: the steps ``y = B D z: (d, k)`` and the points
    ``x = frame.to_x(mean + σ y): (d, p)`` (before the projection onto the bounds)."""
    y = state.steps(z)  # (d, k)
    return y, frame.to_x(state.mean + state.sigma * y)


def sample_losses(stack: ProblemStack, candidates: torch.Tensor, counts: list[int], active: list[bool]) -> torch.Tensor:
    """The objectives of each problem's first ``counts[k]`` candidates, ``candidates: (K, d, p)`` → ``(K, d)`` (zero
    past a problem's count and for the stopped problems): one ``loss`` call for all the active problems whose count
    is the same, so that each evaluates, and counts, its own samples only."""
    losses = candidates.new_zeros(candidates.shape[:2])  # (K, d)
    for count in sorted({count for count, on in zip(counts, active) if on}):
        members = [on and own == count for own, on in zip(counts, active)]
        chosen = torch.tensor(members, device=candidates.device)  # (K,)
        losses[chosen, :count] = stack.loss(candidates[:, :count], members)[chosen]
    return losses
