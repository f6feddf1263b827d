"""Throughput of the kinematics kernels: cable residuals (each kernel path) and Jacobians.

``measure_throughput()`` builds a synthetic IRB 120 cable problem (RobotCali-like joint
ranges), times ``CableModel.residuals`` on ``batch`` parameter sets × ``poses`` poses
and, optionally, the ``B = 1`` Jacobian in closed form and with ``torch.func``, and
returns the figures as a dict (for the CLI and the reports), with the C reference of
:mod:`bench.performance.ceiling` timed beside it (the machine's ceiling for this formulation).

The kernel paths (:data:`KERNELS`): ``default`` is what ``calbench table`` runs, torch with
``CALBENCH_COMPILE``'s choice (``auto``: compiled for batches of at least
:data:`kinematics.torch_compile.AUTO_MIN_POSE_EVALUATIONS` pose evaluations, eager below); ``eager`` is eager torch
alone; ``compiled`` is ``torch.compile`` (mode ``"on"``).
"""

from __future__ import annotations

import math
import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import torch

from bench.performance.ceiling import reference_kernel
from kinematics import chain
from kinematics.fk import PoseSet
from kinematics.jacobian import batched_jacobian
from kinematics.measurement import CABLE_RESIDUALS, CableModel
from kinematics.robot import IRB120
from kinematics.simulate import ROBOTCALI_JOINT_RANGES_DEG, random_joint_angles, random_truth, simulate_cable_lengths
from kinematics.torch_compile import compile_mode
from kinematics.urdf import read_urdf, write_urdf


def _timings(fn: Callable[[], object], repeats: int, min_seconds: float) -> tuple[list[float], int]:
    """Seconds per call of ``fn`` over ``repeats`` timed rounds, each round calling it
    as many times as fit in about ``min_seconds`` (timer resolution); and calls per round."""
    start = time.perf_counter()
    fn()
    once = max(time.perf_counter() - start, 1e-7)
    calls = max(1, int(min_seconds / once))
    per_call = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        per_call.append((time.perf_counter() - start) / calls)
    return per_call, calls


KERNELS = ("default", "eager", "compiled")


def kernel_label(kernel: str) -> str:
    """What ``kernel`` (:data:`KERNELS`) runs on this machine, for the reports."""
    if kernel == "default":
        return f"default: torch, CALBENCH_COMPILE={compile_mode()}"
    return {"eager": "eager torch", "compiled": "torch.compile"}[kernel]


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
    Figures are medians over ``repeats`` timed rounds (``*_best``: the fastest round,
    an estimate of the speed on an idle machine).

    Returns a dict: ``batch, poses, threads, kernel`` (its :func:`kernel_label`), ``compiled,
    first_call_seconds`` (includes the compilation when compiled), ``residual_seconds, residual_seconds_best,
    poses_per_second, poses_per_second_best`` and, with ``jacobian``,
    ``jacobian_analytic_seconds, jacobian_autodiff_seconds, jacobian_speedup``
    (``B = 1``, the same poses), ``max_abs_jacobian_difference`` and ``torch``. With ``ceiling``,
    the C reference of :mod:`bench.performance.ceiling` timed on the same data in the same way:
    ``ceiling_poses_per_second``, ``fraction_of_ceiling`` (the kernel's median speed over the
    reference's) and ``ceiling_max_difference_mm``, or NaN and ``ceiling_note`` saying why not.
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        kernel = kernel if parameterisation == "dh" else "eager"
        model, x = _timed_problem(parameterisation, kernel, batch, poses, seed)
        mode = {"default": None, "eager": "off", "compiled": "on"}[kernel]
        out = {"parameterisation": parameterisation, "parameters": model.layout.size, "batch": batch, "poses": poses,
               "threads": torch.get_num_threads(), "kernel": kernel_label(kernel),
               "compiled": parameterisation == "dh" and CABLE_RESIDUALS.wants_compiled(batch, poses, mode),
               **_residual_timings(model, x, repeats, min_seconds), "torch": torch.__version__}
        median = out["residual_seconds"]
        if ceiling and parameterisation == "dh":
            out.update(_ceiling(model, x, median, repeats, min_seconds))
        if jacobian:
            out.update(_jacobian_timings(model, x[:1], repeats, min_seconds))
        return out
    finally:
        torch.set_num_threads(previous_threads)


def _residual_timings(model: CableModel, x: torch.Tensor, repeats: int, min_seconds: float) -> dict:
    """The first call (a compilation included) and the median and best of ``repeats`` timed rounds of
    ``model.residuals(x)``, ``x: (B, N)``, with the poses per second they give."""
    start = time.perf_counter()
    model.residuals(x)
    first_call = time.perf_counter() - start
    seconds, _ = _timings(lambda: model.residuals(x), repeats, min_seconds)
    median, best = statistics.median(seconds), min(seconds)
    evaluations = x.shape[0] * len(model.lengths)
    return {"first_call_seconds": first_call, "residual_seconds": median, "residual_seconds_best": best,
            "poses_per_second": evaluations / median, "poses_per_second_best": evaluations / best}


def _timed_problem(parameterisation: str, kernel: str, batch: int, poses: int, seed: int):
    """The cable model of :func:`measure_throughput` (a random IRB 120 instance in ``parameterisation`` with ``poses``
    simulated readings, on the ``kernel`` path) and ``batch`` parameter sets around its truth: ``(batch, p)``."""
    gen = torch.Generator().manual_seed(seed)
    robot = parameterised_irb120(parameterisation)
    truth = random_truth(robot, gen)
    q = random_joint_angles(poses, ROBOTCALI_JOINT_RANGES_DEG, gen)
    lengths = simulate_cable_lengths(robot, q, truth, 0.02, gen)
    mode = {"default": None, "eager": "off", "compiled": "on"}[kernel]
    model = CableModel(PoseSet.from_angles(robot, q), lengths, compile_mode=mode)
    spread = torch.randn(batch, truth.x.numel(), generator=gen, dtype=torch.float64) * 0.01
    return model, truth.x + spread


def _jacobian_timings(model: CableModel, x1: torch.Tensor, repeats: int, min_seconds: float) -> dict:
    """The analytic and the autodiff Jacobian of ``model`` at ``x1: (1, p)``, timed as :func:`measure_throughput`
    times the residuals, and their largest difference."""
    analytic, _ = _timings(lambda: model.jacobian(x1), repeats, min_seconds)
    autodiff, _ = _timings(lambda: batched_jacobian(model.residuals, x1), max(3, repeats // 3), min_seconds)
    difference = (model.jacobian(x1) - batched_jacobian(model.residuals, x1)).abs().max()
    return {"jacobian_analytic_seconds": statistics.median(analytic),
            "jacobian_autodiff_seconds": statistics.median(autodiff),
            "jacobian_speedup": statistics.median(autodiff) / statistics.median(analytic),
            "max_abs_jacobian_difference": float(difference)}


PARAMETERISATIONS = (*chain.PARAMETERISATIONS, "urdf")


def parameterised_irb120(parameterisation: str):
    """The IRB 120 in ``parameterisation`` (``urdf``: the joint-origin chain of its URDF, :func:`write_urdf`)."""
    if parameterisation == "urdf":


        with tempfile.TemporaryDirectory() as folder:
            return chain.urdf_chain(read_urdf(write_urdf(IRB120, Path(folder) / "irb120.urdf")))
    return chain.parameterise(IRB120, parameterisation)  # refuses an unknown one


def _ceiling(model: CableModel, x: torch.Tensor, kernel_seconds: float, repeats: int, min_seconds: float) -> dict:
    """The C reference's speed on ``model`` and ``x`` and the kernel's fraction of it."""

    reference, note = reference_kernel(model.poses, model.lengths)
    if reference is None:
        return {"ceiling_poses_per_second": math.nan, "fraction_of_ceiling": math.nan,
                "ceiling_max_difference_mm": math.nan, "ceiling_note": note}
    seconds, _ = _timings(lambda: reference(x), repeats, min_seconds)
    median = statistics.median(seconds)
    difference = float((reference(x) - model.residuals(x)).abs().max())
    return {"ceiling_poses_per_second": x.shape[0] * len(model.poses) / median,
            "fraction_of_ceiling": median / kernel_seconds, "ceiling_max_difference_mm": difference,
            "ceiling_note": "C, one thread, -O3 -march=native -ffast-math"}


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
    the residual time (ms, median), poses per second, the C reference's (one thread) and the
    kernel's fraction of it, and the process's peak resident memory so far (MiB; it only grows,
    so read it along the grid in increasing size)."""

    rows = []
    for n_threads in threads:
        for n_poses in poses:
            for n_batch in batches:
                m = measure_throughput(n_batch, n_poses, repeats=repeats, kernel=kernel, threads=n_threads,
                                       jacobian=False)
                rows.append({
                    "batch": n_batch, "poses": n_poses, "threads": m["threads"], "kernel": m["kernel"],
                    "residual_ms": 1e3 * m["residual_seconds"], "poses_per_second": m["poses_per_second"],
                    "ceiling_poses_per_second": m["ceiling_poses_per_second"],
                    "fraction_of_ceiling": m["fraction_of_ceiling"],
                    "first_call_seconds": m["first_call_seconds"],
                    "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                })
    return rows


def parameterisation_table(rows: list[dict]):
    """One line per :func:`measure_throughput` result of a parameterisation: a ``pandas.DataFrame`` for the report."""

    return pd.DataFrame({
        "parameterisation": [r["parameterisation"] for r in rows],
        "parameters": [r["parameters"] for r in rows],
        "residuals (ms)": [f"{1e3 * r['residual_seconds']:.3f}" for r in rows],
        "M poses/s": [f"{r['poses_per_second'] / 1e6:.2f}" for r in rows],
        "Jacobian closed form (ms)": [f"{1e3 * r['jacobian_analytic_seconds']:.3f}" for r in rows],
        "torch.func (ms)": [f"{1e3 * r['jacobian_autodiff_seconds']:.3f}" for r in rows],
        "closed form vs torch.func, max |diff|": [f"{r['max_abs_jacobian_difference']:.1e}" for r in rows],
    })
