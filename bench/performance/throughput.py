"""Throughput of the kinematics kernels: cable residuals (each kernel path) and Jacobians.

``measure_throughput()`` builds a synthetic IRB 120 cable problem (RobotCali-like joint
ranges), times ``CableModel.residuals`` on ``batch`` parameter sets × ``poses`` poses
and, optionally, the ``B = 1`` Jacobian in closed form and with ``torch.func``, and
returns the figures as a dict (for the CLI and the reports), with the C reference of
:mod:`bench.performance.ceiling` timed beside it (the machine's ceiling for this formulation).

The kernel paths (:data:`KERNELS`): ``default`` is what ``calbench table`` runs, ``CALBENCH_COMPILE``'s choice
(``auto``: the kernel compiled ahead of time, :mod:`kinematics.ahead_of_time`); ``eager`` is eager torch alone;
``compiled`` is the compiled kernel whatever ``CALBENCH_COMPILE`` says. The first call of a compiled path loads the
kernel, or builds it where this machine has none yet (``first_call_seconds``).

Every timing is ``torch.utils.benchmark.Timer(...).blocked_autorange`` (:func:`time_call`): blocks of calls, each
block long enough for the timer's own overhead to vanish, for a budget of seconds and at least :data:`MIN_BLOCKS`
blocks. A figure is the median per-call time over the blocks, and its spread the interquartile range (IQR) of those
per-call times; ``*_relative_iqr`` is that IQR over the median (0.05: the middle half of the blocks lie within a
band 5 % of the median wide). A speed (poses per second) has the same relative spread as its time.
"""

from __future__ import annotations

import math
import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import torch
from torch.utils import benchmark

from bench.performance.ceiling import reference_kernel
from kinematics import chain
from kinematics.ahead_of_time import compile_mode
from kinematics.cable_kernels import CABLE_RESIDUALS
from kinematics.fk import PoseSet
from kinematics.jacobian import batched_jacobian
from kinematics.measurement import CableModel
from kinematics.robot import IRB120
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, random_truth, simulate_cable_lengths
from kinematics.urdf import read_urdf, write_urdf

MIN_BLOCKS = 5
"""The fewest timed blocks a figure rests on (:func:`time_call`), so that its IQR is a spread, not zero."""


def time_call(fn: Callable[[], object], min_run_time: float, threads: int = 1) -> benchmark.Measurement:
    """``fn()`` timed by ``torch.utils.benchmark.Timer(...).blocked_autorange(min_run_time=...)`` on ``threads``
    torch threads: a ``Measurement`` whose ``times`` are the seconds per call of each timed block (``median``,
    ``iqr`` over them). Where the budget gave fewer than :data:`MIN_BLOCKS` blocks (``blocked_autorange`` makes a
    block at least ten thousand times the timer's overhead, a few ms, or one call), blocks of the same size are
    added (``Timer.timeit``) and merged (``Measurement.merge``), so every figure has a spread."""
    timer = benchmark.Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads)
    measurement = timer.blocked_autorange(min_run_time=min_run_time)
    missing = MIN_BLOCKS - len(measurement.times)
    if missing > 0:
        more = [timer.timeit(measurement.number_per_run) for _ in range(missing)]
        measurement = benchmark.Measurement.merge([measurement, *more])[0]
    return measurement


def timing_figures(measurement: benchmark.Measurement, name: str) -> dict:
    """``{name}_seconds`` (the median per call), ``{name}_seconds_best`` (the fastest block: the speed on an idle
    machine), ``{name}_seconds_iqr``, ``{name}_relative_iqr`` (IQR over median) and ``{name}_blocks`` of
    :func:`time_call`'s ``measurement``."""
    median = measurement.median
    return {f"{name}_seconds": median, f"{name}_seconds_best": min(measurement.times),
            f"{name}_seconds_iqr": measurement.iqr, f"{name}_relative_iqr": measurement.iqr / median,
            f"{name}_blocks": len(measurement.times)}


KERNELS = ("default", "eager", "compiled")


def kernel_label(kernel: str) -> str:
    """What ``kernel`` (:data:`KERNELS`) runs on this machine, for the reports."""
    if kernel == "default":
        return f"default: torch, CALBENCH_COMPILE={compile_mode()}"
    return {"eager": "eager torch", "compiled": "compiled ahead of time (AOTInductor)"}[kernel]


def measure_throughput(
    batch: int = 200,
    poses: int = 96,
    repeats: int = 15,
    kernel: str = "default",
    threads: int | None = None,
    jacobian: bool = True,
    seed: int = 0,
    min_seconds: float = 0.02,
    ceiling: bool = True,
    parameterisation: str = "dh",
) -> dict:
    """Measures the cable-residual throughput and, with ``jacobian``, the Jacobian timings.

    ``parameterisation``: the IRB 120 as calibrated (:data:`PARAMETERISATIONS`): ``dh`` the fused DH kernel,
    ``mdh``, ``hayati`` and ``urdf`` (its URDF's joint origins) the chain kernels of :mod:`kinematics.chain`,
    which are eager only (``kernel`` and the C ceiling apply to ``dh``).

    ``kernel``: the path of :data:`KERNELS` (module docstring), whatever ``CALBENCH_COMPILE`` says.
    ``threads``: torch intra-op threads for the measurement (restored afterwards; ``None`` keeps the current setting).
    Each timing is :func:`time_call` with a budget of ``repeats × min_seconds`` seconds (the autodiff Jacobian's:
    ``max(3, repeats // 3) × min_seconds``), its figures those of :func:`timing_figures`.

    Returns a dict: ``batch, poses, threads, kernel`` (its :func:`kernel_label`), ``compiled,
    first_call_seconds`` (the first call, untimed before: with the compilation when compiled), ``residual_seconds,
    residual_seconds_best, residual_seconds_iqr, residual_relative_iqr, residual_blocks, poses_per_second,
    poses_per_second_best`` and, with ``jacobian``, ``jacobian_analytic_seconds, jacobian_autodiff_seconds`` (with
    their ``*_relative_iqr``), ``jacobian_speedup`` (``B = 1``, the same poses), ``max_abs_jacobian_difference`` and
    ``torch``. With ``ceiling``, the C reference of :mod:`bench.performance.ceiling` timed on the same data in the
    same way (:func:`ceiling_figures`), or NaN and ``ceiling_note`` saying why not.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        kernel = kernel if parameterisation == "dh" else "eager"
        model, x = _timed_problem(parameterisation, kernel, batch, poses, seed)
        out = {"parameterisation": parameterisation, "parameters": model.layout.size, "batch": batch, "poses": poses,
               "threads": torch.get_num_threads(), "kernel": kernel_label(kernel),
               **_residual_timings(model, x, repeats, min_seconds), "torch": torch.__version__}
        out["compiled"] = parameterisation == "dh" and CABLE_RESIDUALS.runner_for(
            (x, model.poses.cos_theta, model.lengths), IRB120.n_joints, model.compile_mode) is not None
        if ceiling and parameterisation == "dh":
            out.update(ceiling_figures(model, x, out, repeats * min_seconds))
        if jacobian:
            out.update(_jacobian_timings(model, x[:1], repeats, min_seconds))
        return out
    finally:
        torch.set_num_threads(previous_threads)


def _residual_timings(model: CableModel, x: torch.Tensor, repeats: int, min_seconds: float) -> dict:
    """The first call (a compilation included) and :func:`timing_figures` of ``model.residuals(x)``, ``x: (B, N)``,
    timed for ``repeats × min_seconds`` seconds on the current torch threads, with the poses per second they give."""
    start = time.perf_counter()
    model.residuals(x)
    first_call = time.perf_counter() - start
    figures = timing_figures(time_call(lambda: model.residuals(x), repeats * min_seconds, torch.get_num_threads()),
                             "residual")
    evaluations = x.shape[0] * len(model.lengths)
    return {"first_call_seconds": first_call, **figures,
            "poses_per_second": evaluations / figures["residual_seconds"],
            "poses_per_second_best": evaluations / figures["residual_seconds_best"]}


def _timed_problem(parameterisation: str, kernel: str, batch: int, poses: int, seed: int):
    """The cable model of :func:`measure_throughput` (a random IRB 120 instance in ``parameterisation`` with ``poses``
    simulated readings, on the ``kernel`` path) and ``batch`` parameter sets around its truth: ``(batch, p)``."""
    gen = torch.Generator().manual_seed(seed)
    robot = parameterised_irb120(parameterisation)
    truth = random_truth(robot, gen)
    q = random_joint_angles(poses, ROBOTCALI_JOINT_RANGES_DEG, gen)
    lengths = simulate_cable_lengths(robot, q, truth, 0.02, gen)
    mode = {"default": None, "eager": "off", "compiled": "auto"}[kernel]
    model = CableModel(PoseSet.from_angles(robot, q), lengths, compile_mode=mode)
    spread = torch.randn(batch, truth.x.numel(), generator=gen, dtype=torch.float64) * 0.01
    return model, truth.x + spread


def _jacobian_timings(model: CableModel, x1: torch.Tensor, repeats: int, min_seconds: float) -> dict:
    """The analytic and the autodiff Jacobian of ``model`` at ``x1: (1, p)``, timed as :func:`measure_throughput`
    times the residuals, and their largest difference."""
    threads = torch.get_num_threads()
    analytic = time_call(lambda: model.jacobian(x1), repeats * min_seconds, threads)
    autodiff = time_call(lambda: batched_jacobian(model.residuals, x1), max(3, repeats // 3) * min_seconds, threads)
    difference = (model.jacobian(x1) - batched_jacobian(model.residuals, x1)).abs().max()
    return {"jacobian_analytic_seconds": analytic.median,
            "jacobian_analytic_relative_iqr": analytic.iqr / analytic.median,
            "jacobian_autodiff_seconds": autodiff.median,
            "jacobian_autodiff_relative_iqr": autodiff.iqr / autodiff.median,
            "jacobian_speedup": autodiff.median / analytic.median,
            "max_abs_jacobian_difference": float(difference)}


PARAMETERISATIONS = (*chain.PARAMETERISATIONS, "urdf")


def parameterised_irb120(parameterisation: str):
    """The IRB 120 in ``parameterisation`` (``urdf``: the joint-origin chain of its URDF, :func:`write_urdf`)."""
    if parameterisation == "urdf":


        with tempfile.TemporaryDirectory() as folder:
            return chain.urdf_chain(read_urdf(write_urdf(IRB120, Path(folder) / "irb120.urdf")))
    return chain.parameterise(IRB120, parameterisation)  # refuses an unknown one


CEILING_NOTE = "C, one thread, -O3 -march=native -ffast-math"


def ceiling_figures(model: CableModel, x: torch.Tensor, kernel: dict, min_run_time: float) -> dict:
    """The C reference (:func:`bench.performance.ceiling.reference_kernel`) timed on ``model`` and ``x`` as the
    kernel was (:func:`time_call`, ``min_run_time`` seconds), and the kernel's fraction of it; ``kernel``: the
    kernel's figures (``residual_seconds``, ``residual_relative_iqr``).

    ``fraction_of_ceiling`` is the reference's median time per call over the kernel's (the kernel's speed over the
    reference's) on the same ``B × N`` data in the same run. It is a ratio of two speeds, not an efficiency bounded by
    1: the reference is one thread and does no more than the arithmetic, while the kernel runs on ``threads`` torch
    threads (compiled or not). So below 1 the kernel loses to plain C; a fraction of a few per cent or less at ``B = 1``
    measures torch's fixed cost per call (tens of microseconds of dispatch against a few microseconds of arithmetic),
    not its arithmetic; above 1 (large batches on two threads) the kernel's threads outrun the one-thread reference.
    ``fraction_of_ceiling_relative_iqr`` is its spread, the two timings' relative IQRs combined in quadrature
    (first-order propagation for a ratio of independent timings).

    Returns ``ceiling_seconds, ceiling_seconds_best, ceiling_seconds_iqr, ceiling_relative_iqr, ceiling_blocks,
    ceiling_poses_per_second, fraction_of_ceiling, fraction_of_ceiling_relative_iqr, ceiling_max_difference_mm`` (the
    largest residual difference, mm) and ``ceiling_note``; NaN for each figure, and ``ceiling_note`` saying why, where
    the reference cannot be built."""
    reference, note = reference_kernel(model.poses, model.lengths)
    if reference is None:
        return {**{key: math.nan for key in ("ceiling_seconds", "ceiling_seconds_best", "ceiling_seconds_iqr",
                                              "ceiling_relative_iqr", "ceiling_poses_per_second",
                                              "fraction_of_ceiling", "fraction_of_ceiling_relative_iqr",
                                              "ceiling_max_difference_mm")},
                "ceiling_blocks": 0, "ceiling_note": note}
    figures = timing_figures(time_call(lambda: reference(x), min_run_time), "ceiling")
    difference = float((reference(x) - model.residuals(x)).abs().max())
    return {**figures, "ceiling_poses_per_second": x.shape[0] * len(model.poses) / figures["ceiling_seconds"],
            "fraction_of_ceiling": figures["ceiling_seconds"] / kernel["residual_seconds"],
            "fraction_of_ceiling_relative_iqr": math.hypot(figures["ceiling_relative_iqr"],
                                                           kernel["residual_relative_iqr"]),
            "ceiling_max_difference_mm": difference, "ceiling_note": CEILING_NOTE}


MEMORY_SHARE = 0.5
"""The share of the machine's available memory one throughput measurement may take (:func:`check_memory`)."""


def measurement_bytes(batch: int, poses: int, parameters: int = 27) -> int:
    """An upper estimate of the memory one :func:`measure_throughput` call of ``batch × poses`` holds: the
    candidates ``(B, p)``, the kernel's and the C reference's residuals ``(B, N)``, float64, twice (the kernel's
    temporaries are bounded by its chunks, :data:`kinematics.fk.CHUNK_ELEMENTS`)."""
    return 2 * 8 * batch * (parameters + 2 * poses)


def available_bytes() -> int | None:
    """The memory the system has available now (``/proc/meminfo``'s MemAvailable, else free physical pages);
    ``None`` where neither can be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(batches: list[int], poses: list[int]) -> None:
    """Refuses, before anything is allocated, a grid whose largest measurement would take more than
    :data:`MEMORY_SHARE` of the available memory, naming the flags and the sizes."""
    available = available_bytes()
    if available is None:
        return
    for batch in batches:
        for n_poses in poses:
            need = measurement_bytes(batch, n_poses)
            if need > MEMORY_SHARE * available:
                raise ValueError(f"--batch {batch} with --poses {n_poses} needs about {need / 2**30:.1f} GiB, more "
                                 f"than {MEMORY_SHARE:.0%} of the {available / 2**30:.1f} GiB available; choose a "
                                 f"smaller batch or fewer poses")


def scaling_table(batches: list[int], poses: list[int], threads: list[int], kernel: str = "default",
                  repeats: int = 7) -> list[dict]:
    """:func:`measure_throughput` over a grid, one row per ``batch × poses × threads``:
    the residual time (ms, median) and its relative IQR, poses per second, the C reference's (one thread) and its
    relative IQR, the kernel's fraction of it (:func:`ceiling_figures`) and that fraction's relative IQR, and the
    process's peak resident memory so far (MiB; it only grows, so read it along the grid in increasing size)."""

    rows = []
    for n_threads in threads:
        for n_poses in poses:
            for n_batch in batches:
                m = measure_throughput(n_batch, n_poses, repeats=repeats, kernel=kernel, threads=n_threads,
                                       jacobian=False)
                rows.append({
                    "batch": n_batch, "poses": n_poses, "threads": m["threads"], "kernel": m["kernel"],
                    "residual_ms": 1e3 * m["residual_seconds"], "residual_relative_iqr": m["residual_relative_iqr"],
                    "poses_per_second": m["poses_per_second"],
                    "ceiling_poses_per_second": m["ceiling_poses_per_second"],
                    "ceiling_relative_iqr": m["ceiling_relative_iqr"],
                    "fraction_of_ceiling": m["fraction_of_ceiling"],
                    "fraction_of_ceiling_relative_iqr": m["fraction_of_ceiling_relative_iqr"],
                    "first_call_seconds": m["first_call_seconds"],
                    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                })
    return rows


def parameterisation_table(rows: list[dict]):
    """One line per :func:`measure_throughput` result of a parameterisation: a ``pandas.DataFrame`` for the report,
    each time with its relative IQR (:func:`with_spread`)."""

    return pd.DataFrame({
        "parameterisation": [r["parameterisation"] for r in rows],
        "parameters": [r["parameters"] for r in rows],
        "residuals (ms)": [with_spread(1e3 * r["residual_seconds"], r["residual_relative_iqr"]) for r in rows],
        "M poses/s": [f"{r['poses_per_second'] / 1e6:.2f}" for r in rows],
        "Jacobian closed form (ms)": [with_spread(1e3 * r["jacobian_analytic_seconds"],
                                                 r["jacobian_analytic_relative_iqr"]) for r in rows],
        "torch.func (ms)": [with_spread(1e3 * r["jacobian_autodiff_seconds"], r["jacobian_autodiff_relative_iqr"])
                            for r in rows],
        "closed form vs torch.func, max |diff|": [f"{r['max_abs_jacobian_difference']:.1e}" for r in rows],
    })


def with_spread(value: float, relative_iqr: float, digits: int = 3) -> str:
    """``value`` with its relative IQR, for a table: ``"0.935 (IQR 2.1 %)"`` (the IQR is 2.1 % of the value)."""
    return f"{value:.{digits}f} (IQR {100 * relative_iqr:.1f} %)"
