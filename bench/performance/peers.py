"""Peers: our methods against the libraries a user would pick instead, on the same cases.

Each :class:`Pair` puts one of our methods (a registered spec) beside one library solver.
On every case of the protocol both solve the same training problem (:func:`setup_case`):
the same start ``x0``, the same bounds where the library has them, the same residuals and
Jacobian (the library calls ``problem.residuals`` / ``problem.jacobian`` through a numpy
wrapper, a population as ONE batch), the settings of our method's dataclass and a matched
budget (each pair's ``budget`` says how: the same iterations, generations or passes as ours
ran on that case, or for scipy the same cap). Ours runs first, with the harness's seeded
generator of the case; the peer's budget follows from ours' result.

Per pair and case (:func:`run_peers`, one row; ``peers.csv``): seconds (``time.perf_counter``
around ours' ``minimize`` and around the peer's solve: building the library object and
running it, the import done before), validation RMSE (``setup.validation.residuals(x[None])``),
final training loss (mean squared residual, mm²), the evaluation counts of both and whether
the peer's answer is inside the box. :func:`peers_table` (``peers.md``) gives per pair the
median seconds and the mean RMSE of both sides and the ratios peer/ours of those columns.

A library that cannot be imported skips its pair (one ``skipped`` row with the reason), as
does a method of ours that is not registered; a solve that raises gives a ``failed`` row.
The peers are the optional extra ``calbench[peers]`` (pyswarms, cma, filterpy); scipy is a
core dependency.
"""

from __future__ import annotations

import importlib
import math
import os
import tempfile
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pandas as pd
import torch

from bench.data.datasets import Dataset
from bench.experiment.cells import CaseSetup, setup_case
from bench.experiment.protocol import Protocol, case_seed, make_cases
from bench.reporting.tables import markdown_table
from optimizers import FAILED, Problem, Result, StopRule, available, make
from optimizers.methods.cmaes import CMAConstants
from optimizers.methods.pso import initial_swarm
from optimizers.run import Outcome, run_one
from optimizers.stack import ProblemStack

OK, SKIPPED = "ok", "skipped"


@dataclass(frozen=True)
class PeerRun:
    """What a peer's solve returns: ``x: (p,)`` and the iterations as the library counts them."""

    x: torch.Tensor
    iterations: int
    message: str = ""


@dataclass(frozen=True)
class Pair:
    """One comparison: our method ``ours`` (a spec) against ``solve`` from ``library``.

    ``solve(library, problem, optimizer, result, seed, stop) -> PeerRun`` gets the imported
    library module, a fresh copy of the case's problem, our configured optimizer (whose
    settings the peer copies), our result on the case (whose budget the peer gets), the
    case's seed and the protocol's stop rule.
    """

    name: str
    ours: str
    peer: str
    library: str
    budget: str
    bounds: str
    solve: Callable[[ModuleType, Problem, object, Result, int, StopRule], PeerRun]


def _numpy_functions(problem: Problem):
    """``problem.residuals`` / ``problem.jacobian`` of one point ``x: (p,)`` as numpy functions."""

    def as_batch(x: np.ndarray) -> torch.Tensor:
        return torch.tensor(x, dtype=torch.float64).reshape(1, -1)  # (1, p), a copy of the library's buffer

    def residuals(x: np.ndarray) -> np.ndarray:
        return problem.residuals(as_batch(x))[0].numpy()  # (m,)

    def jacobian(x: np.ndarray) -> np.ndarray:
        return problem.jacobian(as_batch(x))[0].numpy()  # (m, p)

    return residuals, jacobian


def _batch_loss(problem: Problem):
    """``problem.loss`` of a population ``X: (S, p)`` numpy (or a list of ``(p,)`` rows) → ``(S,)``."""

    def loss(population) -> np.ndarray:
        return problem.loss(torch.tensor(np.asarray(population), dtype=torch.float64)).numpy()  # (S,)

    return loss


def _solve_least_squares(method: str):
    """scipy's ``least_squares`` with ``method``; ``x_scale = 1`` (ours damps with ``μI``; scipy
    ≥ 1.16 defaults lm to ``x_scale='jac'``, which on these cases stops at its xtol test
    after two Jacobians, far above the optimum)."""

    def solve(scipy: ModuleType, problem: Problem, optimizer, ours: Result, seed: int, stop: StopRule) -> PeerRun:
        residuals, jacobian = _numpy_functions(problem)
        bounds = (problem.lower.numpy(), problem.upper.numpy()) if method == "trf" else (-np.inf, np.inf)
        fit = scipy.optimize.least_squares(residuals, problem.clip(problem.x0).numpy(), jac=jacobian,
                                           bounds=bounds, method=method, x_scale=1.0, max_nfev=stop.max_iter)
        return PeerRun(torch.from_numpy(fit.x), int(fit.njev), fit.message)

    return solve


@contextmanager
def _pyswarms_logging_left_alone():
    """pyswarms' ``Reporter`` (built at import and by every optimizer) replaces the root
    logger's handlers and opens ``./report.log`` unless ``LOG_CFG`` names a logging
    configuration; an empty incremental one leaves logging as the caller set it."""
    if "LOG_CFG" in os.environ:
        yield
        return
    with tempfile.TemporaryDirectory() as folder:
        config = Path(folder) / "logging.yaml"
        config.write_text("version: 1\nincremental: true\n")
        os.environ["LOG_CFG"] = str(config)
        try:
            yield
        finally:
            del os.environ["LOG_CFG"]


@contextmanager
def _numpy_seed(seed: int):
    """Seeds numpy's global generator (pyswarms and pycma draw from it) and restores its state after."""
    state = np.random.get_state()
    np.random.seed(seed % 2**32)
    try:
        yield
    finally:
        np.random.set_state(state)


def _solve_pyswarms(pyswarms: ModuleType, problem: Problem, optimizer, ours: Result, seed: int,
                    stop: StopRule) -> PeerRun:
    """Ours' settings and ours' initial swarm (drawn by ours' function from the same seeded
    generator, so it is the same swarm), initial velocity zero as ours, the same per-dimension
    velocity clamp; pyswarms draws ``r1, r2`` from numpy, seeded by the case."""

    start = problem.clip(problem.x0)
    radius = problem.by_kind(optimizer.init_radius_mm, optimizer.init_radius_deg)  # (p,)
    swarm = initial_swarm(problem, start, optimizer.swarm_size, radius, torch.Generator().manual_seed(seed))  # (S, p)
    max_speed = (optimizer.max_speed_share * problem.search_width).numpy()  # (p,)  ours: the search box
    iterations = ours.iterations + 1  # pyswarms' first iteration evaluates the initial swarm
    with _pyswarms_logging_left_alone(), _numpy_seed(seed):
        solver = pyswarms.single.GlobalBestPSO(
            n_particles=optimizer.swarm_size, dimensions=problem.p,
            options={"w": optimizer.inertia, "c1": optimizer.cognitive, "c2": optimizer.social},
            bounds=(problem.lower.numpy(), problem.upper.numpy()), bh_strategy="nearest",
            velocity_clamp=(-max_speed, max_speed), vh_strategy="unmodified", init_pos=swarm.numpy(),
        )
        solver.swarm.velocity = np.zeros_like(solver.swarm.position)  # (S, p)
        _, best = solver.optimize(_batch_loss(problem), iters=iterations, verbose=False)
    return PeerRun(torch.from_numpy(best), iterations)


def _solve_cma(cma: ModuleType, problem: Problem, optimizer, ours: Result, seed: int, stop: StopRule) -> PeerRun:
    """pycma's ask/tell with ours' start, step size and scaling: ``σ0 = 1`` times per-coordinate
    ``CMA_stds`` = ours' scale (the search in ``x / s``), ours' population λ, the box through
    pycma's default ``BoundTransform``, and ``maxiter`` = ours' generations (pycma's own
    termination tests may stop it earlier). Ours' best-ever injection has no pycma default."""

    scale = problem.by_kind(optimizer.sigma_length, optimizer.sigma_angle_deg).numpy()  # (p,)
    options = {
        "bounds": [problem.lower.numpy(), problem.upper.numpy()], "CMA_stds": scale,
        "popsize": CMAConstants.default(problem.p, optimizer.population).population,
        "maxiter": ours.iterations, "seed": seed + 1,  # pycma reads seed 0 as "from the clock"
        "verbose": -9, "verb_log": 0, "verb_disp": 0,  # no console output, no outcmaes/ files
    }
    loss = _batch_loss(problem)
    with _numpy_seed(seed):
        strategy = cma.CMAEvolutionStrategy(problem.clip(problem.x0).numpy(), 1.0, options)
        while not strategy.stop():
            population = strategy.ask()  # λ × (p,)
            strategy.tell(population, loss(population).tolist())
    stops = ", ".join(strategy.stop())
    return PeerRun(torch.from_numpy(np.asarray(strategy.result.xbest)), strategy.countiter, f"pycma stop: {stops}")


def _row_problems(problem: Problem) -> list[Problem]:
    """One single-row problem per training residual, as ours' filters use (:meth:`Problem.restricted`)."""
    m = problem.residuals(problem.x0[None]).shape[1]
    return [problem.restricted(torch.tensor([i])) for i in range(m)]


def _best_of_passes(problem: Problem, x: np.ndarray, passes: int, advance: Callable[[float], np.ndarray]) -> PeerRun:
    """Runs a filter ``passes`` times from ``x: (p,)``: ``advance(loss)`` makes one pass given the
    training loss at its start (ours' filters set their noise variance from it) and returns the
    new state ``(p,)``. Returns the state of lowest training loss, the start included, as ours'
    :class:`Progress` does."""
    loss = float(problem.loss(torch.from_numpy(x)[None])[0])
    best_loss, best = loss, x.copy()
    for _ in range(passes):
        x = advance(loss)
        loss = float(problem.loss(torch.from_numpy(x)[None])[0])
        if loss < best_loss:
            best_loss, best = loss, x.copy()
    return PeerRun(torch.from_numpy(best), passes)


def _solve_filterpy_ekf(filterpy: ModuleType, problem: Problem, optimizer, ours: Result, seed: int,
                        stop: StopRule) -> PeerRun:
    """filterpy's EKF with ours' scheme: ``P0`` and ``Q`` from ours' dataclass, ``F = I`` (the
    random walk), one training row per predict/update in ours' order, the measurement a
    residual of 0, ``R`` per pass = the training loss at its start, at least
    ``measurement_sigma²``; the state is clipped to the box after each update, as ours."""
    # deferred: filterpy is optional (the [peers] extra)
    from filterpy.kalman import ExtendedKalmanFilter

    rows = [_numpy_functions(row) for row in _row_problems(problem)]
    lower, upper = problem.lower.numpy()[:, None], problem.upper.numpy()[:, None]  # (p, 1)
    ekf = ExtendedKalmanFilter(dim_x=problem.p, dim_z=1)
    ekf.x = problem.clip(problem.x0).numpy()[:, None].copy()  # (p, 1)
    alone = ProblemStack.of([problem])  # the filter's covariances are per problem of a stack
    ekf.P = optimizer.initial_covariance(alone)[0].numpy()
    ekf.Q = optimizer.process_covariance(alone)[0].numpy()
    zero = np.zeros((1, 1))

    def one_pass(loss: float) -> np.ndarray:
        noise = np.array([[max(optimizer.measurement_sigma**2, loss)]])
        for residual, jacobian in rows:
            ekf.predict()
            ekf.update(zero, lambda x: jacobian(x[:, 0]), lambda x: residual(x[:, 0])[:, None],
                       R=noise)  # (1, p), (1, 1)
            ekf.x = np.clip(ekf.x, lower, upper)
        return ekf.x[:, 0]

    return _best_of_passes(problem, ekf.x[:, 0].copy(), ours.iterations, one_pass)


def _solve_filterpy_ukf(filterpy: ModuleType, problem: Problem, optimizer, ours: Result, seed: int,
                        stop: StopRule) -> PeerRun:
    """filterpy's UKF with ours' scheme: Merwe sigma points with ours' α, β, κ; ``P0``, ``Q`` as
    ours; the measurement all ``m`` training residuals at once (``z = 0``) with ``R = σ̂² I``,
    ``σ̂²`` the training loss at the current estimate (at least ``noise_floor²``); ``fx``
    clips each sigma point to the box (ours evaluates projected points too), and the state
    is clipped after each update (ours projects it in the metric of the covariance)."""
    # deferred: filterpy is optional (the [peers] extra)
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    residuals, _ = _numpy_functions(problem)
    lower, upper = problem.lower.numpy(), problem.upper.numpy()
    m = problem.residuals(problem.x0[None]).shape[1]
    points = MerweScaledSigmaPoints(problem.p, alpha=optimizer.alpha, beta=optimizer.beta, kappa=optimizer.kappa)
    ukf = UnscentedKalmanFilter(dim_x=problem.p, dim_z=m, dt=1.0, hx=residuals,
                                fx=lambda x, dt: np.clip(x, lower, upper), points=points)
    prior = problem.by_kind(optimizer.prior_length, optimizer.prior_angle_deg).square().numpy()  # (p,) σ_0²
    ukf.x = problem.clip(problem.x0).numpy().copy()
    ukf.P = np.diag(prior)
    ukf.Q = np.diag(optimizer.process_fraction**2 * prior)
    zero = np.zeros(m)

    def one_update(loss: float) -> np.ndarray:
        ukf.predict()
        ukf.update(zero, R=max(loss, optimizer.noise_floor**2) * np.eye(m))
        ukf.x = np.clip(ukf.x, lower, upper)
        return ukf.x

    return _best_of_passes(problem, ukf.x.copy(), ours.iterations, one_update)


PEERS: dict[str, Pair] = {pair.name: pair for pair in (
    Pair("scipy-lm", "lm", "scipy.optimize.least_squares(method='lm')", "scipy",
         "max_nfev = max_iter (60): ours' iteration cap, one evaluation per trial step; "
         "scipy's tolerances (1e-8), x_scale=1",
         "none: MINPACK's lm has no bounds, the answer may leave the box", _solve_least_squares("lm")),
    Pair("scipy-trf", "lm", "scipy.optimize.least_squares(method='trf')", "scipy",
         "max_nfev = max_iter (60), scipy's tolerances (1e-8), x_scale=1",
         "the problem's box (trf keeps iterates strictly inside)", _solve_least_squares("trf")),
    Pair("pyswarms", "pso", "pyswarms.single.GlobalBestPSO", "pyswarms",
         "iters = ours' iterations + 1 (pyswarms' first iteration evaluates the initial swarm): "
         "the same swarm evaluations; ours' swarm size, ω, c1, c2, initial swarm, velocity clamp",
         "the problem's box, bh_strategy='nearest' (ours projects too)", _solve_pyswarms),
    Pair("pycma", "icmaes", "cma.CMAEvolutionStrategy (ask/tell)", "cma",
         "maxiter = ours' generations, ours' λ, σ0 = 1 with CMA_stds = ours' per-kind scale",
         "the problem's box (pycma's BoundTransform; ours projects and repairs)", _solve_cma),
    Pair("filterpy-ekf", "ekf", "filterpy.kalman.ExtendedKalmanFilter", "filterpy",
         "ours' passes over the training rows, one cable length per update; ours' P0, Q, adaptive R; "
         "the best pass returned, as ours",
         "none in filterpy: the state is clipped to the box after each update, as ours", _solve_filterpy_ekf),
    Pair("filterpy-ukf", "ukf", "filterpy.kalman.UnscentedKalmanFilter + MerweScaledSigmaPoints", "filterpy",
         "ours' iterations (predict + one update with all training residuals); ours' α, β, κ, P0, Q, "
         "adaptive R; the best iterate returned, as ours",
         "none in filterpy: fx clips the sigma points, the state is clipped after each update",
         _solve_filterpy_ukf),
)}


def _import(library: str) -> ModuleType:
    with _pyswarms_logging_left_alone():
        return importlib.import_module(library)


def _train_loss(setup: CaseSetup, x: torch.Tensor) -> float:
    return float(setup.train.residuals(x[None])[0].square().mean())


def _rmse(setup: CaseSetup, x: torch.Tensor) -> float:
    return float(setup.validation.residuals(x[None])[0].square().mean().sqrt())


def _failure(err: Exception) -> str:
    return f"{type(err).__name__}: {err}"


def _run_ours(spec: str, setup: CaseSetup, seed: int, stop: StopRule) -> tuple[object, Outcome]:
    """``(optimizer, outcome)``, run as the harness runs it (:func:`optimizers.run.run_one`)."""
    optimizer = make(spec)
    return optimizer, run_one(optimizer, setup.problem, stop, seed)


OursRuns = dict[str, tuple[object, Outcome]]  # our method's run per spec on one case, shared by its pairs


def _compare(pair: Pair, library: ModuleType, setup: CaseSetup, seed: int, stop: StopRule,
             ours_runs: OursRuns) -> dict:
    """One row: ours (from ``ours_runs``, a cache by spec, or run now) then the peer on one case."""
    if pair.ours not in ours_runs:
        ours_runs[pair.ours] = _run_ours(pair.ours, setup, seed, stop)
    optimizer, outcome = ours_runs[pair.ours]
    row = {"pair": pair.name, "case": setup.case.index, "ours": pair.ours, "peer": pair.peer, "status": OK,
           "note": "", "before_rmse": _rmse(setup, setup.problem.x0), "ours_seconds": outcome.seconds}
    if not outcome.usable:
        return {**row, "status": FAILED, "note": f"ours {outcome.status}: {outcome.message}"}
    result = outcome.result
    assert result is not None  # usable
    row.update(ours_rmse=_rmse(setup, result.x), ours_train_loss=_train_loss(setup, result.x),
               ours_iterations=result.iterations, ours_residual_evals=result.residual_evals,
               ours_jacobian_evals=result.jacobian_evals)
    problem = setup.problem.fresh()
    start = time.perf_counter()
    try:
        peer = pair.solve(library, problem, optimizer, result, seed, stop)
    except Exception as err:
        return {**row, "status": FAILED, "note": f"peer raised {_failure(err)}",
                "peer_seconds": time.perf_counter() - start}
    seconds = time.perf_counter() - start
    x = peer.x.to(torch.float64)
    if not bool(torch.isfinite(x).all()):
        return {**row, "status": FAILED, "note": "peer returned non-finite parameters", "peer_seconds": seconds}
    return {**row, "note": peer.message, "peer_seconds": seconds, "peer_iterations": peer.iterations,
            "peer_residual_evals": problem.counts.residuals, "peer_jacobian_evals": problem.counts.jacobians,
            "peer_rmse": _rmse(setup, x), "peer_train_loss": _train_loss(setup, x),
            "peer_in_box": bool(((x >= problem.lower) & (x <= problem.upper)).all())}


def _skipped(pair: Pair, note: str) -> dict:
    return {"pair": pair.name, "case": pd.NA, "ours": pair.ours, "peer": pair.peer, "status": SKIPPED, "note": note}


def run_peers(dataset: Dataset, protocol: Protocol, pairs: list[str | Pair] | None = None,
              on_step: Callable[[str, int], None] | None = None) -> pd.DataFrame:
    """Every pair on every case of ``protocol``; one row per pair × case (a skipped pair: one row).

    ``pairs``: names of :data:`PEERS` or :class:`Pair` objects (default: all of :data:`PEERS`).
    ``on_step(pair, case)`` is called after each pair × case (progress bars). Pairs that share
    our method (scipy-lm, scipy-trf) share its run. Before the timed runs, each pair runs
    once untimed on the first case with one iteration, so one-off costs (lazy imports, first
    calls) are in neither side's seconds. The seconds depend on torch's thread count (set by
    the caller; with 2 threads on a busy 2-core machine the small linear algebra of ours'
    filters is several times slower): compare tables run alike.
    """
    chosen = [PEERS[p] if isinstance(p, str) else p for p in (PEERS.values() if pairs is None else pairs)]
    rows, runnable = [], []
    for pair in chosen:
        if pair.ours.partition(":")[0].strip() not in available():
            rows.append(_skipped(pair, f"our method {pair.ours!r} is not registered"))
            continue
        try:
            runnable.append((pair, _import(pair.library)))
        except ImportError as err:
            rows.append(_skipped(pair, f"{pair.library} is not installed ({err}); pip install 'calbench[peers]'"))
    cases = make_cases(len(dataset), protocol, dataset.groups)
    if runnable:
        warm_up = setup_case(dataset, cases[0], model=protocol.model, box_scale=protocol.box_scale,
                             robust=protocol.robust)
        warm_runs = OursRuns()
        for pair, library in runnable:
            _compare(pair, library, warm_up, case_seed(protocol, cases[0]), protocol.stop.with_max_iter(1), warm_runs)
    for case in cases:
        setup = setup_case(dataset, case, model=protocol.model, box_scale=protocol.box_scale, robust=protocol.robust)
        ours_runs = OursRuns()
        for pair, library in runnable:
            rows.append(_compare(pair, library, setup, case_seed(protocol, case), protocol.stop, ours_runs))
            if on_step is not None:
                on_step(pair.name, case.index)
    order = {pair.name: k for k, pair in enumerate(chosen)}
    frame = pd.DataFrame(sorted(rows, key=lambda row: order[row["pair"]]), columns=COLUMNS)  # stable: cases in order
    return frame.astype({"case": "Int64"})


COLUMNS = [
    "pair", "case", "ours", "peer", "status", "note", "before_rmse",
    "ours_seconds", "peer_seconds", "ours_rmse", "peer_rmse", "ours_train_loss", "peer_train_loss",
    "ours_iterations", "peer_iterations", "ours_residual_evals", "peer_residual_evals",
    "ours_jacobian_evals", "peer_jacobian_evals", "peer_in_box",
]


def peers_table(frame: pd.DataFrame) -> pd.DataFrame:
    """Per pair, over its ``ok`` cases: median seconds and mean RMSE of ours and the peer,
    the ratios peer/ours of those columns, mean training losses, cases, peer answers in the box."""
    table = []
    for name, rows in frame.groupby("pair", sort=False):
        ok = rows[rows["status"] == OK]
        pair = PEERS.get(name)
        entry = {"pair": name, "ours": rows["ours"].iloc[0], "peer": rows["peer"].iloc[0], "cases": len(ok),
                 "before_rmse": ok["before_rmse"].mean(),
                 "ours_seconds": ok["ours_seconds"].median(), "peer_seconds": ok["peer_seconds"].median(),
                 "ours_rmse": ok["ours_rmse"].mean(), "peer_rmse": ok["peer_rmse"].mean(),
                 "ours_train_loss": ok["ours_train_loss"].mean(), "peer_train_loss": ok["peer_train_loss"].mean(),
                 "peer_in_box": f"{int(ok['peer_in_box'].astype(bool).sum())}/{len(ok)}",
                 "budget": pair.budget if pair else "", "bounds": pair.bounds if pair else ""}
        entry["time_ratio"] = entry["peer_seconds"] / entry["ours_seconds"] if len(ok) else math.nan
        entry["rmse_ratio"] = entry["peer_rmse"] / entry["ours_rmse"] if len(ok) else math.nan
        not_ok = rows[rows["status"] != OK]
        entry["note"] = "; ".join(
            f"{status}{'' if pd.isna(case) else f' (case {case})'}: {note}"
            for status, case, note in not_ok[["status", "case", "note"]].itertuples(index=False))
        table.append(entry)
    order = ["pair", "ours", "peer", "cases", "ours_seconds", "peer_seconds", "time_ratio",
             "before_rmse", "ours_rmse", "peer_rmse", "rmse_ratio", "ours_train_loss", "peer_train_loss",
             "peer_in_box", "budget", "bounds", "note"]
    return pd.DataFrame(table, columns=order).set_index("pair")


def _cell(value) -> str:
    """Four significant digits for numbers, ``—`` when undefined."""
    if isinstance(value, str):
        return value.replace("|", "\\|")
    if pd.isna(value):
        return "—"
    return str(value) if isinstance(value, (int, np.integer)) else f"{value:.4g}"


def _markdown(table: pd.DataFrame) -> str:
    """GitHub Markdown of ``table`` (index first), numbers to four significant digits."""
    cells = table.reset_index().map(_cell)
    return markdown_table(cells) + "\n"


def write_peers(frame: pd.DataFrame, out_dir: Path | str) -> None:
    """Writes ``peers.csv`` (the rows of :func:`run_peers`) and ``peers.md`` (:func:`peers_table`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frame.to_csv(out_dir / "peers.csv", index=False)
    table = peers_table(frame)
    lines = [
        "# Peers: ours against library solvers on the same cases",
        "",
        "Median seconds and mean validation RMSE (mm) over the cases each pair ran; the ratios are "
        "peer/ours of those columns (time ratio > 1: the library is slower; RMSE ratio > 1: it is less "
        "accurate). Training loss: mean squared residual (mm²). `peer_in_box`: peer answers inside the bounds.",
        "",
        _markdown(table.drop(columns=["peer", "budget", "bounds", "note"])),
        "The peer, its budget and its bounds per pair:",
        "",
        *[f"- **{name}** ({row.peer}): budget: {row.budget}; bounds: {row.bounds}."
          + (f" Not compared: {row.note}." if row.note else "") for name, row in table.iterrows()],
        "",
    ]
    (out_dir / "peers.md").write_text("\n".join(lines))
