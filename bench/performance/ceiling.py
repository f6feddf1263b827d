"""The machine's ceiling for the cable kernel: a hand-written C kernel of the same formulation.

``calbench throughput`` times :func:`kinematics.cable_kernels.cable_kernel` against this reference
on the same data in the same run, and prints the kernel's fraction of it (the speed issue measures
its goal that way). The C kernel does what the torch kernel does, in one loop: the candidate's
terms (``a, d, cos α, sin α, cos δθ, sin δθ``, from the parameter row) and the poses' joint trigonometry
are computed once (hoisted, as :class:`kinematics.fk.CandidateTerms` and :class:`kinematics.fk.PoseSet` do),
each joint's angle by the angle-sum identity, and the flange point pushed right to left through the chain
(:func:`kinematics.fk.flange_kernel`), then ``||P − P_E|| − L``. One thread; per candidate the poses are the
innermost, vectorised loop (as the torch kernel's element-wise passes are).

This is a measuring stick, never a path that a result runs through: it is the only C in calbench. It is
compiled on first use with the system's C compiler (``$CC``, else ``cc``, else ``gcc``; ``-O3 -march=native
-ffast-math``, so it may reassociate and contract freely, which is what a ceiling is), cached under
:func:`bench.storage.environment.cache_directory` by a key of the source, the flags, the compiler and the CPU. Without
a compiler the ceiling is not measured and :func:`reference_kernel` says why.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from bench.storage.environment import cache_directory
from kinematics.ahead_of_time import machine_key
from kinematics.fk import PoseSet, deviation_base

FLAGS = ("-O3", "-march=native", "-ffast-math")  # may round as it likes: the formulation's speed is measured
SOURCE = r"""
#include <math.h>
#include <stdlib.h>
/* x: (B, stride) DH deviations (a, d, alpha, dtheta; n each) then the anchor; base: (4n,) what they add to;
   cq, sq: (n, N); lengths: (N,); out: (B, N). Per candidate its terms (a, d, cos/sin alpha, cos/sin dtheta)
   are computed once, then the point of every pose is pushed through one joint at a time: the pose loop is
   innermost, contiguous and free of dependencies, so the compiler vectorises it. */
void cable_residuals(int n, int B, int N, const double *restrict x, int stride, const double *restrict base,
                     const double *restrict cq, const double *restrict sq, const double *restrict lengths,
                     double *restrict out) {
    const int last = n - 1;
    double *px = malloc((3 * (size_t)N + 6 * (size_t)n) * sizeof(double));
    double *restrict py = px + N, *restrict pz = px + 2 * N;
    double *restrict a = px + 3 * N, *restrict d = a + n, *restrict ca = d + n, *restrict sa = ca + n;
    double *restrict cd = sa + n, *restrict sd = cd + n;
    for (int b = 0; b < B; ++b) {
        const double *restrict xb = x + (size_t)b * stride;
        for (int i = 0; i < n; ++i) {
            a[i] = xb[i] + base[i];
            d[i] = xb[n + i] + base[n + i];
            const double alpha = xb[2 * n + i] + base[2 * n + i], dtheta = xb[3 * n + i] + base[3 * n + i];
            ca[i] = cos(alpha); sa[i] = sin(alpha); cd[i] = cos(dtheta); sd[i] = sin(dtheta);
        }
        const double al = a[last], dl = d[last], cl = cd[last], sl = sd[last];
        const double *restrict cql = cq + last * N, *restrict sql = sq + last * N;
        for (int k = 0; k < N; ++k) {
            const double ct = cql[k] * cl - sql[k] * sl, st = sql[k] * cl + cql[k] * sl;
            px[k] = al * ct;
            py[k] = al * st;
            pz[k] = dl;
        }
        for (int i = last - 1; i >= 0; --i) {
            const double ai = a[i], di = d[i], cai = ca[i], sai = sa[i], ci = cd[i], si = sd[i];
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
        const double ax = xb[4 * n], ay = xb[4 * n + 1], az = xb[4 * n + 2];
        double *restrict row = out + (size_t)b * N;
        for (int k = 0; k < N; ++k) {
            const double dx = px[k] - ax, dy = py[k] - ay, dz = pz[k] - az;
            row[k] = sqrt(dx * dx + dy * dy + dz * dz) - lengths[k];
        }
    }
    free(px);
}
"""
def compiler() -> str | None:
    """The C compiler: ``$CC``, else ``cc``, else ``gcc`` (``None`` when there is none)."""
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def _build(cc: str, target: Path) -> str:
    """Compiles :data:`SOURCE` into ``target``: ``""``, or the compiler's complaint. Built in a temporary folder
    beside ``target`` and moved into place, so a concurrent build leaves one complete file."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        path = Path(work) / "ceiling.c"
        path.write_text(SOURCE)
        built = Path(work) / target.name
        done = subprocess.run([cc, *FLAGS, "-shared", "-fPIC", "-o", str(built), str(path), "-lm"],
                              capture_output=True, text=True)
        if done.returncode != 0:
            return f"the C compiler failed: {done.stderr.strip()[:200]}"
        os.replace(built, target)
    return ""


@functools.cache
def _library() -> tuple[ctypes.CDLL | None, str]:
    """The compiled reference, built once per source, flags, compiler and CPU (``None`` and why not)."""
    cc = compiler()
    if cc is None:
        return None, "no C compiler (set CC)"
    key = hashlib.sha256((SOURCE + " ".join(FLAGS) + cc + machine_key()).encode()).hexdigest()[:16]
    target = (cache_directory() or Path(tempfile.gettempdir())) / "ceiling" / f"ceiling-{key}.so"
    try:
        reason = "" if target.is_file() else _build(cc, target)
        if reason:
            return None, reason
        library = ctypes.CDLL(str(target))
    except OSError as err:  # a read-only or full cache folder, or a library that will not load
        return None, f"cannot build or load {target}: {err.strerror or err}"
    library.cable_residuals.restype = None
    pointer, count = ctypes.c_void_p, ctypes.c_int
    library.cable_residuals.argtypes = [count, count, count, pointer, count, *[pointer] * 5]
    return library, ""


def reference_kernel(poses: PoseSet, lengths: torch.Tensor):
    """A function ``x: (B, p) -> (B, N)`` residuals by the C kernel for these poses and cable
    lengths, and ``""``; or ``None`` and the reason it is unavailable."""
    library, reason = _library()
    if library is None:
        return None, reason
    robot = poses.robot
    base = deviation_base(robot, torch.float64, torch.device("cpu"))
    cq, sq, measured = poses.cos_theta.contiguous(), poses.sin_theta.contiguous(), lengths.contiguous()

    def run(x: torch.Tensor) -> torch.Tensor:
        x = x.contiguous()
        out = x.new_empty(x.shape[0], len(poses))
        library.cable_residuals(robot.n_joints, x.shape[0], len(poses), x.data_ptr(), x.stride(0), base.data_ptr(),
                                cq.data_ptr(), sq.data_ptr(), measured.data_ptr(), out.data_ptr())
        return out

    return run, ""
