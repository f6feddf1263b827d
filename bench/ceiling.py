"""The machine's ceiling for the cable kernel: a hand-written C kernel of the same formulation.

``calbench throughput`` times :func:`kinematics.measurement.cable_kernel` against this reference
on the same data in the same run, and prints the kernel's fraction of it (the speed issue measures
its goal that way). The C kernel does what the torch kernel does, in one loop: the candidate's
terms (``a, d, cos α, sin α, cos δθ, sin δθ``) and the poses' joint trigonometry are computed once
(hoisted, as :class:`kinematics.fk.CandidateTerms` and :class:`kinematics.fk.PoseSet` do), each
joint's angle by the angle-sum identity, and the flange point pushed right to left through the
chain (:func:`kinematics.fk.flange_kernel`), then ``||P − P_E|| − L``. One thread; per candidate
the poses are the innermost, vectorised loop (as the torch kernel's element-wise passes are).

It is compiled on first use with the system's C compiler (``$CC``, else ``cc``; ``-O3
-march=native -ffast-math``) into the cache folder (:func:`bench.optimum.cache_directory`, or a
temporary one), keyed by the source and the flags. Without a compiler the ceiling is not measured
and :func:`reference_kernel` says why.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import torch

from kinematics.fk import CandidateTerms, PoseSet

FLAGS = ("-O3", "-march=native", "-ffast-math", "-shared", "-fPIC")
SOURCE = r"""
#include <math.h>
#include <stdlib.h>
/* a, d, ca, sa, cd, sd: (n, B) joint-major; cq, sq: (n, N); anchor: (B, 3); lengths: (N,); out: (B, N).
   Per candidate, the point of every pose is pushed through one joint at a time: the pose loop is
   innermost, contiguous and free of dependencies, so the compiler vectorises it. */
void cable_residuals(int n, int B, int N, const double *restrict a, const double *restrict d,
                     const double *restrict ca, const double *restrict sa, const double *restrict cd,
                     const double *restrict sd, const double *restrict cq, const double *restrict sq,
                     const double *restrict anchor, const double *restrict lengths, double *restrict out) {
    const int last = n - 1;
    double *px = malloc(3 * (size_t)N * sizeof(double));
    double *restrict py = px + N, *restrict pz = px + 2 * N;
    for (int b = 0; b < B; ++b) {
        const double al = a[last * B + b], dl = d[last * B + b], cl = cd[last * B + b], sl = sd[last * B + b];
        const double *restrict cql = cq + last * N, *restrict sql = sq + last * N;
        for (int k = 0; k < N; ++k) {
            const double ct = cql[k] * cl - sql[k] * sl, st = sql[k] * cl + cql[k] * sl;
            px[k] = al * ct;
            py[k] = al * st;
            pz[k] = dl;
        }
        for (int i = last - 1; i >= 0; --i) {
            const double ai = a[i * B + b], di = d[i * B + b], cai = ca[i * B + b], sai = sa[i * B + b];
            const double ci = cd[i * B + b], si = sd[i * B + b];
            const double *restrict cqi = cq + i * N, *restrict sqi = sq + i * N;
            for (int k = 0; k < N; ++k) {
                const double ct = cqi[k] * ci - sqi[k] * si, st = sqi[k] * ci + cqi[k] * si;
                const double uy = py[k] * cai - pz[k] * sai, uz = py[k] * sai + pz[k] * cai;
                const double wx = px[k] + ai;
                px[k] = ct * wx - st * uy;
                py[k] = st * wx + ct * uy;
                pz[k] = uz + di;
            }
        }
        const double ax = anchor[3 * b], ay = anchor[3 * b + 1], az = anchor[3 * b + 2];
        double *restrict row = out + (size_t)b * N;
        for (int k = 0; k < N; ++k) {
            const double dx = px[k] - ax, dy = py[k] - ay, dz = pz[k] - az;
            row[k] = sqrt(dx * dx + dy * dy + dz * dz) - lengths[k];
        }
    }
    free(px);
}
"""
_LIBRARY: ctypes.CDLL | None = None
_REASON = ""


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def _library() -> ctypes.CDLL | None:
    """The compiled reference, built once per source and flags (``None`` without a compiler)."""
    global _LIBRARY, _REASON
    if _LIBRARY is not None or _REASON:
        return _LIBRARY
    compiler = _compiler()
    if compiler is None:
        _REASON = "no C compiler (set CC)"
        return None
    from bench.optimum import cache_directory

    key = hashlib.sha256((SOURCE + " ".join(FLAGS) + compiler).encode()).hexdigest()[:16]
    target = (cache_directory() or Path(tempfile.gettempdir())) / "ceiling" / f"cable-{key}.so"
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: build where temporary files go
        target = Path(tempfile.gettempdir()) / "calbench-ceiling" / f"cable-{key}.so"
        target.parent.mkdir(parents=True, exist_ok=True)
    if not target.is_file():
        with tempfile.TemporaryDirectory() as work:
            source = Path(work) / "cable.c"
            source.write_text(SOURCE)
            built = Path(work) / "cable.so"
            done = subprocess.run([compiler, *FLAGS, "-o", str(built), str(source), "-lm"], capture_output=True,
                                  text=True)
            if done.returncode != 0:
                _REASON = f"the C compiler failed: {done.stderr.strip()[:200]}"
                return None
            os.replace(built, target)  # atomic: a concurrent build leaves one complete file
    library = ctypes.CDLL(str(target))
    library.cable_residuals.restype = None
    library.cable_residuals.argtypes = [ctypes.c_int] * 3 + [ctypes.c_void_p] * 11
    _LIBRARY = library
    return library


def reference_kernel(poses: PoseSet, lengths: torch.Tensor):
    """A function ``x: (B, p) -> (B, N)`` residuals by the C kernel for these poses and cable
    lengths, and ``""``; or ``None`` and the reason it is unavailable."""
    library = _library()
    if library is None:
        return None, _REASON
    robot = poses.robot
    cq = np.ascontiguousarray(poses.cos_theta.numpy())  # (n, N)
    sq = np.ascontiguousarray(poses.sin_theta.numpy())
    measured = np.ascontiguousarray(lengths.numpy())
    pointer = lambda array: array.ctypes.data_as(ctypes.c_void_p)  # noqa: E731

    def run(x: torch.Tensor) -> torch.Tensor:
        terms = CandidateTerms.of(robot, x)  # (n, B, 1) each: the candidates' own trigonometry, hoisted
        columns = [np.ascontiguousarray(t[..., 0].numpy()) for t in terms]  # (n, B)
        anchor = np.ascontiguousarray(x[:, 4 * robot.n_joints : 4 * robot.n_joints + 3].numpy())  # (B, 3)
        out = np.empty((x.shape[0], len(poses)))
        library.cable_residuals(robot.n_joints, x.shape[0], len(poses), *(pointer(c) for c in columns), pointer(cq),
                                pointer(sq), pointer(anchor), pointer(measured), pointer(out))
        return torch.from_numpy(out)

    return run, ""
