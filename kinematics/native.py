"""Native row paths: C compiled at install (else on first use), bit for bit the roundings of the torch kernels they
replace.

The hot paths of ``calbench table`` are torch call overhead, not arithmetic: the cable kernel at paper
sizes (``B = 200`` candidates × ``N = 96`` poses, a few hundred small element-wise kernels per call), the
closed-form Jacobian of the Levenberg–Marquardt family (some forty kernels on ``(N, 3, 3)`` frames) and the
extended Kalman filter's row update (one residual, its Jacobian and the 27 × 27 Joseph update per
measurement, some sixty torch calls). This module does each in one C call:

* :func:`cable_residuals` is :func:`kinematics.measurement.cable_kernel` on a DH table
  (:func:`kinematics.fk.flange_kernel`, then ``||P − P_E|| − L``);
* :func:`cable_rows` is :meth:`kinematics.measurement.CableModel.linearize` (residuals and closed-form
  Jacobian, the Levenberg–Marquardt family's and the filters' linearisation);
* :func:`ekf_cable_pass` is one pass of :func:`optimizers.methods.ekf.filter_pass` over the rows of a
  cable model: per row ``P ← P + Q``, :meth:`kinematics.measurement.CableModel.linearize` of the one pose
  (the frames of :func:`kinematics.fk.flange_jacobian`), :func:`optimizers.methods.ekf.kalman_update`
  and the projection onto the box.

**Bit for bit, not to rounding.** The EKF-ICMA-ES cascade hands the filter's estimate to CMA-ES, which
is chaotic in its start (a 1e-11 change of the start moves its final RMSE by 0.1 mm), so a row path that
only agrees to rounding would change the records. The C code therefore performs torch's own operations in
torch's own order, established operation by operation (``tests/test_native.py`` checks each against torch
on random inputs, and the whole pass against the torch loop):

* element-wise ``+ − × ÷ √`` are correctly rounded in both; ``addcmul_`` is a fused multiply-add in torch's
  vectorised CPU kernels (``a·b`` then ``fma(±c, d, ·)``), and so is each term of ``torch.linalg.cross``
  (``fma(a₁, b₂, −a₂b₁)``) and the squares of ``torch.linalg.vector_norm`` (``fma(x₂, x₂, fma(x₁, x₁, x₀²))``);
  everything else is compiled with ``-ffp-contract=off``, so the compiler fuses nothing of its own;
* the 3 × 3 products of the chain are torch's small-matrix ``bmm`` loop (``acc = 0; acc += a·b`` in ``k``
  order), the cumulative sum of the steps starts from 0;
* ``cos``, ``sin`` and ``sqrt`` of a double tensor are MKL's ``vmdCos``/``vmdSin``/``vmdSqrt`` in high-accuracy
  mode (not correctly rounded: ``sqrt`` is not the instruction; ``torch.linalg.vector_norm``'s is), the 27 × 27
  products MKL's ``dgemm_`` with the transposes and strides torch's ``addmm`` passes, and a 1 × 1
  ``torch.linalg.solve`` multiplies by the reciprocal (MKL's ``getrs``): the C code calls the very same
  MKL entry points, which torch's own library exports (:func:`torch_symbols`).

So the native path exists where torch runs on MKL (the x86-64 wheels); elsewhere, without a C compiler, or
with ``CALBENCH_NATIVE=off``, the callers keep the torch path (and say so in ``calbench throughput``).

:func:`compile_library` loads a library the install built for this machine
(:data:`kinematics.native_build.PREBUILT`), else builds the source with ``$CC`` (else ``cc``, else ``gcc``) into
the cache folder (:func:`cache_directory`); either is keyed by the source, the flags, the compiler and the CPU
(:func:`kinematics.native_build.library_file`), so a fresh process pays only the ``dlopen`` (milliseconds) once
the library exists; a cold build takes about half a second.
"""

from __future__ import annotations

import ctypes
import functools
import os
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from kinematics import native_build
from kinematics.compiled import SWITCHES
from kinematics.native_build import FLAGS, build, compiler, library_file, machine_key


def cache_directory() -> Path | None:
    """``$CALBENCH_CACHE``, else ``~/.cache/calbench``; ``None`` when the variable says ``off``, ``0`` or ``none``."""
    setting = os.environ.get("CALBENCH_CACHE", "")
    if setting.lower() in ("off", "0", "none"):
        return None
    return Path(setting) if setting else Path.home() / ".cache" / "calbench"


NATIVE_ENV = "CALBENCH_NATIVE"


def native_enabled() -> bool:
    """The native paths are used unless ``CALBENCH_NATIVE`` says off (``off``, ``0``, ``false``, ``no``, ``none``;
    read as ``CALBENCH_COMPILE`` is, :data:`kinematics.compiled.SWITCHES`); another word is refused."""
    value = os.environ.get(NATIVE_ENV, "").strip().lower()
    if value not in SWITCHES:
        raise ValueError(f"{NATIVE_ENV}={value!r}: expected on (1, true, yes) or off (0, false, no, none)")
    return SWITCHES[value] != "off"


_LIBRARIES: dict[str, tuple[ctypes.CDLL | None, str]] = {}


def compile_library(name: str, source: str, flags: tuple[str, ...]) -> tuple[ctypes.CDLL | None, str]:
    """The shared library of ``source`` built with ``flags`` (once per process, cached on disk), and ``""``;
    or ``None`` and why not."""
    if name in _LIBRARIES:
        return _LIBRARIES[name]
    cc = compiler()
    if cc is None:
        _LIBRARIES[name] = (None, "no C compiler (set CC)")
        return _LIBRARIES[name]
    file = library_file(name, source, flags, cc, machine_key())
    prebuilt = native_build.PREBUILT / file  # built by the install for this machine
    if prebuilt.is_file():
        try:
            _LIBRARIES[name] = (ctypes.CDLL(str(prebuilt)), "")
            return _LIBRARIES[name]
        except OSError:  # a damaged file: built anew below
            pass
    folders = [(cache_directory() or Path(tempfile.gettempdir())) / "native",
               Path(tempfile.gettempdir()) / "calbench-native"]  # the second if the first cannot be written
    reason = ""
    for folder in folders:
        target = folder / file
        try:
            if not target.is_file():
                reason = build(cc, flags, source, target)
                if reason:  # the compiler failed: another folder will not help
                    break
            _LIBRARIES[name] = (ctypes.CDLL(str(target)), "")
            return _LIBRARIES[name]
        except OSError as err:  # a read-only or full cache folder, or a library that will not load
            reason = f"cannot build or load {target}: {err.strerror or err}"
    _LIBRARIES[name] = (None, reason)
    return _LIBRARIES[name]


def build_all(*builders: Callable[[], object]) -> None:
    """Runs ``builders`` (the cached functions that compile and load each C library, such as :func:`main_library`)
    at once in threads, so that a cold cache costs one compile's time and no cell's seconds include one."""
    if not native_enabled():
        return
    with ThreadPoolExecutor(max_workers=len(builders) or 1) as pool:
        list(pool.map(lambda build: build(), builders))


TORCH_SYMBOLS = ("dgemm_", "vmdCos", "vmdSin", "vmdSqrt")
"""The MKL entry points torch's CPU kernels use for a double ``mm`` and ``cos``/``sin``/``sqrt`` (module docstring)."""


def torch_symbols(names: tuple[str, ...] = TORCH_SYMBOLS) -> tuple[tuple[int, ...] | None, str]:
    """The addresses of ``names`` (default :data:`TORCH_SYMBOLS`) in torch's own CPU library, and ``""``; or
    ``None`` and why not (a torch built without MKL)."""
    library_dir = Path(torch.__file__).parent / "lib"
    candidates = sorted(library_dir.glob("libtorch_cpu.*"))
    if not candidates:
        return None, f"no libtorch_cpu in {library_dir}"
    library = ctypes.CDLL(str(candidates[0]))
    try:
        return tuple(ctypes.cast(getattr(library, name), ctypes.c_void_p).value or 0 for name in names), ""
    except AttributeError as missing:
        return None, f"torch's CPU library does not export MKL's {missing} (a torch without MKL)"


BLAS_DECLARATIONS = r"""
typedef void (*dgemm_fn)(const char *, const char *, const int *, const int *, const int *, const double *,
                         const double *, const int *, const double *, const int *, const double *, double *,
                         const int *);
typedef void (*dgemv_fn)(const char *, const int *, const int *, const double *, const double *, const int *,
                         const double *, const int *, const double *, double *, const int *);
typedef void (*dgetrf_fn)(const int *, const int *, double *, const int *, int *, int *);
typedef void (*dgetrs_fn)(const char *, const int *, const int *, const double *, const int *, const int *,
                          double *, const int *, int *);
"""
"""The C types of the BLAS/LAPACK entry points (Fortran calling convention) that torch's library exports and the
C sources call through pointers (:func:`torch_symbols`)."""

LAPACK_SYMBOLS = ("dgemm_", "dgemv_", "dgetrf_", "dgetrs_")
"""The MKL entry points torch calls for a double ``mm``, ``mv`` and ``linalg.solve``: the table of
:func:`library_with_symbols` that the C of :mod:`optimizers.bounded` and :mod:`optimizers.methods.ukf` takes."""

LAPACK_TABLE = BLAS_DECLARATIONS + r"""
#include <string.h>

typedef struct { dgemm_fn gemm; dgemv_fn gemv; dgetrf_fn getrf; dgetrs_fn getrs; } mkl;  /* LAPACK_SYMBOLS */

static const double ONE = 1.0, ZERO = 0.0;
static const int INC = 1;

/* torch.linalg.solve(a, b) of a row-major (n, n) and b (n, count) whose columns are contiguous (b[j * n + i]; a
   vector when count is 1): dgetrf on the column-major copy of a, dgetrs 'N'; x like b. Returns LAPACK's info
   (non-zero: singular). lu: n * n doubles, pivots: n ints. */
static int solve(const mkl *f, int n, int count, const double *a, const double *b, double *x, double *lu,
                 int *pivots) {
    int info = 0;
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) lu[i + (long)j * n] = a[(long)i * n + j];
    f->getrf(&n, &n, lu, &n, pivots, &info);
    if (info != 0) return info;
    memcpy(x, b, (size_t)n * count * sizeof(double));
    f->getrs("N", &n, &count, lu, &n, pivots, x, &n, &info);
    return info;
}
"""
"""The C declarations of :data:`LAPACK_SYMBOLS` as the table ``mkl`` a source's functions take first, and
``solve``: ``torch.linalg.solve`` as torch calls MKL for it."""


def typed_library(name: str, source: str, signatures: dict[str, tuple[object, list]]) -> ctypes.CDLL | None:
    """The compiled ``source`` (:func:`compile_library` with :data:`FLAGS`) with its functions typed by
    ``signatures`` (name → ``(restype, argtypes)``); ``None`` without a compiler or with the native paths off."""
    library, _ = compile_library(name, source, FLAGS)
    if library is not None:
        for function, (restype, argtypes) in signatures.items():
            getattr(library, function).restype = restype
            getattr(library, function).argtypes = argtypes
    return library


def library_with_symbols(name: str, source: str, signatures: dict[str, tuple[object, list]],
                         symbols: tuple[str, ...] = LAPACK_SYMBOLS) -> tuple[ctypes.CDLL, ctypes.Array] | None:
    """:func:`typed_library`, and the table of torch's entry points ``symbols`` (addresses, in order) that its
    functions are handed; ``None`` without a compiler or MKL."""
    addresses, _ = torch_symbols(symbols)
    if addresses is None:
        return None
    library = typed_library(name, source, signatures)
    if library is None:
        return None
    return library, (ctypes.c_void_p * len(addresses))(*addresses)

SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef void (*vml_fn)(int, const double *, double *, long long);
/* VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE: the mode of torch's vml::vcos and vml::vsin */
static const long long VML_MODE = 0x2 | 0x140000 | 0x100;

/* The candidates' terms, as kinematics.fk.CandidateTerms: actual = x[:, :4n] + base, (B, 4n); cos and sin of
   its alpha and dtheta columns, (B, 2n) each (alpha first). x: (B, stride). */
static void candidate_terms(int n, long B, const double *x, long stride, const double *base, double *actual,
                            double *angles, double *cosv, double *sinv, vml_fn vcos, vml_fn vsin) {
    const int q = 4 * n, h = 2 * n;
    for (long b = 0; b < B; ++b)
        for (int j = 0; j < q; ++j) actual[b * q + j] = x[b * stride + j] + base[j];
    for (long b = 0; b < B; ++b)
        for (int j = 0; j < h; ++j) angles[b * h + j] = actual[b * q + h + j];
    vcos((int)(B * h), angles, cosv, VML_MODE);
    vsin((int)(B * h), angles, sinv, VML_MODE);
}

/* kinematics.measurement.cable_kernel on a DH table: out (B, N) = ||P - anchor|| - lengths.
   x: (B, stride), DH deviations first and the anchor at column 4n; base: (4n,); cq, sq: (n, N);
   work: >= 10nB + 3N doubles. Per candidate the point of every pose is pushed through one joint at a time
   (kinematics.fk.flange_kernel), the pose loop innermost. */
void cable_residuals(int n, long B, long N, const double *x, long stride, const double *base,
                     const double *cq, const double *sq, const double *lengths, double *out, double *work,
                     vml_fn vcos, vml_fn vsin, vml_fn vsqrt) {
    const int q = 4 * n, h = 2 * n, last = n - 1;
    double *actual = work, *angles = actual + q * B, *cosv = angles + h * B, *sinv = cosv + h * B;
    double *restrict px = sinv + h * B, *restrict py = px + N, *restrict pz = py + N;
    candidate_terms(n, B, x, stride, base, actual, angles, cosv, sinv, vcos, vsin);
    for (long b = 0; b < B; ++b) {
        const double *t = actual + b * q, *c = cosv + b * h, *s = sinv + b * h;
        {
            const double al = t[last], dl = t[n + last], cdl = c[n + last], sdl = s[n + last];
            const double *restrict cqi = cq + last * N, *restrict sqi = sq + last * N;
            for (long k = 0; k < N; ++k) {
                const double ct = fma(-sqi[k], sdl, cqi[k] * cdl), st = fma(cqi[k], sdl, sqi[k] * cdl);
                px[k] = al * ct;
                py[k] = al * st;
                pz[k] = dl;
            }
        }
        for (int i = last - 1; i >= 0; --i) {
            const double ai = t[i], di = t[n + i], cai = c[i], sai = s[i], cdi = c[n + i], sdi = s[n + i];
            const double *restrict cqi = cq + i * N, *restrict sqi = sq + i * N;
            for (long k = 0; k < N; ++k) {
                const double ct = fma(-sqi[k], sdi, cqi[k] * cdi), st = fma(cqi[k], sdi, sqi[k] * cdi);
                const double uy = fma(-pz[k], sai, py[k] * cai), uz = fma(pz[k], cai, py[k] * sai);
                const double wx = px[k] + ai;
                px[k] = fma(-st, uy, ct * wx);
                py[k] = fma(ct, uy, st * wx);
                pz[k] = uz + di;
            }
        }
        const double ax = x[b * stride + q], ay = x[b * stride + q + 1], az = x[b * stride + q + 2];
        double *restrict row = out + b * N;
        for (long k = 0; k < N; ++k) {
            const double dx = px[k] - ax, dy = py[k] - ay, dz = pz[k] - az;
            row[k] = fma(dz, dz, fma(dy, dy, dx * dx));
        }
        vsqrt((int)N, row, px, VML_MODE);  /* torch's sqrt_ of a double tensor is MKL's, not the instruction */
        for (long k = 0; k < N; ++k) row[k] = px[k] - lengths[k];
    }
}

static void cross(const double *a, const double *b, double *r) {  /* torch.linalg.cross */
    r[0] = fma(a[1], b[2], -(a[2] * b[1]));
    r[1] = fma(a[2], b[0], -(a[0] * b[2]));
    r[2] = fma(a[0], b[1], -(a[1] * b[0]));
}

/* CableModel.linearize of one pose (row `row` of cq, sq: (n, N)) at x: (p,), p = 4n + 3: the residual, and
   its Jacobian into jac (p,). scratch: >= 37n doubles. */
static double cable_row(int n, long N, long row, const double *x, const double *base, const double *cq,
                        const double *sq, double length, double *jac, double *scratch, vml_fn vcos, vml_fn vsin) {
    const int q = 4 * n, h = 2 * n;
    double *actual = scratch, *angles = actual + q, *cosv = angles + h, *sinv = cosv + h;
    double *frames = sinv + h;        /* R_1 .. R_n, row-major 3x3: (n, 9) */
    double *origins = frames + 9 * n; /* o_1 .. o_n: (n, 3) */
    double *steps = origins + 3 * n;  /* o_i - o_{i-1}: (n, 3) */
    double *dp = steps + 3 * n;       /* columns x_i, z_{i-1}, dP/dalpha_i, dP/dtheta_i: (4n, 3) */
    static const double eye[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    candidate_terms(n, 1, x, 0, base, actual, angles, cosv, sinv, vcos, vsin);
    double cum[3] = {0, 0, 0};
    for (int i = 0; i < n; ++i) {
        const double cqi = cq[i * N + row], sqi = sq[i * N + row];
        const double ca = cosv[i], sa = sinv[i], cd = cosv[n + i], sd = sinv[n + i];
        const double ct = fma(-sqi, sd, cqi * cd), st = fma(cqi, sd, sqi * cd);
        const double rz_rx[9] = {ct, (-st) * ca, st * sa, st, ct * ca, (-ct) * sa, 0.0, sa, ca};
        const double *previous = i == 0 ? eye : frames + 9 * (i - 1);
        double *frame = frames + 9 * i;
        if (i == 0) {
            memcpy(frame, rz_rx, sizeof rz_rx);
        } else {
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c) {
                    double acc = 0.0;
                    for (int k = 0; k < 3; ++k) acc += previous[3 * r + k] * rz_rx[3 * k + c];
                    frame[3 * r + c] = acc;
                }
        }
        const double link[3] = {actual[i] * ct, actual[i] * st, actual[n + i]};
        for (int r = 0; r < 3; ++r) {
            double acc = 0.0;
            for (int k = 0; k < 3; ++k) acc += previous[3 * r + k] * link[k];
            steps[3 * i + r] = acc;
            cum[r] += steps[3 * i + r];
            origins[3 * i + r] = cum[r];
        }
        for (int r = 0; r < 3; ++r) {
            dp[3 * i + r] = frame[3 * r];                /* x_i */
            dp[3 * (n + i) + r] = previous[3 * r + 2];   /* z_{i-1} */
        }
    }
    const double *flange = origins + 3 * (n - 1);
    for (int i = 0; i < n; ++i) {
        double lever[3], base_lever[3];
        for (int r = 0; r < 3; ++r) {
            lever[r] = flange[r] - origins[3 * i + r];
            base_lever[r] = flange[r] - (origins[3 * i + r] - steps[3 * i + r]);
        }
        cross(dp + 3 * i, lever, dp + 3 * (2 * n + i));
        cross(dp + 3 * (n + i), base_lever, dp + 3 * (3 * n + i));
    }
    const double offset[3] = {flange[0] - x[q], flange[1] - x[q + 1], flange[2] - x[q + 2]};
    const double distance = sqrt(fma(offset[2], offset[2], fma(offset[1], offset[1], offset[0] * offset[0])));
    const double u[3] = {offset[0] / distance, offset[1] / distance, offset[2] / distance};
    for (int c = 0; c < q; ++c) jac[c] = (dp[3 * c] * u[0] + dp[3 * c + 1] * u[1]) + dp[3 * c + 2] * u[2];
    for (int r = 0; r < 3; ++r) jac[q + r] = -u[r];
    return distance - length;
}

/* CableModel.linearize: the residuals and Jacobian of rows 0..N-1 at each of B parameter sets x (B, p):
   residuals (B, N), jac (B, N, p). */
void cable_rows(int n, long B, long N, const double *x, const double *base, const double *cq, const double *sq,
                const double *lengths, double *residuals, double *jac, double *scratch, vml_fn vcos, vml_fn vsin) {
    const int p = 4 * n + 3;
    for (long b = 0; b < B; ++b)
        for (long row = 0; row < N; ++row)
            residuals[b * N + row] = cable_row(n, N, row, x + b * p, base, cq, sq, lengths[row],
                                               jac + (b * N + row) * p, scratch, vcos, vsin);
}

/* optimizers.methods.ekf.kalman_update of one measurement (residual r, Jacobian jac: (p,)) and the clip:
   x (p,), P (p, p) in place; work: 3 aligned (p, p) blocks and 2 aligned (p,) vectors. */
static void kalman_row(int p, double *x, double *P, double residual, const double *jac, double noise_var,
                       const double *lower, const double *upper, double *reduce, double *reduced, double *joseph,
                       double *jp, double *gain, dgemm_fn gemm) {
    const char N = 'N', T = 'T';
    const int one = 1;
    const double alpha = 1.0, beta = 0.0;
    double s;
    gemm(&N, &N, &p, &one, &p, &alpha, P, &p, jac, &p, &beta, jp, &p);          /* jac @ P: (1, p) */
    gemm(&T, &N, &one, &one, &p, &alpha, jp, &p, jac, &p, &beta, &s, &one);     /* (jac @ P) @ jac.T */
    const double inverse = 1.0 / (s + noise_var * 1.0);                         /* solve of the 1x1 S */
    for (int i = 0; i < p; ++i) gain[i] = jp[i] * inverse;
    for (int i = 0; i < p; ++i)
        for (int k = 0; k < p; ++k) reduce[i * p + k] = (i == k ? 1.0 : 0.0) - gain[i] * jac[k];
    gemm(&N, &N, &p, &p, &p, &alpha, P, &p, reduce, &p, &beta, reduced, &p);    /* reduce @ P */
    gemm(&T, &N, &p, &p, &p, &alpha, reduce, &p, reduced, &p, &beta, joseph, &p); /* (reduce @ P) @ reduce.T */
    for (int i = 0; i < p; ++i)
        for (int k = 0; k < p; ++k) P[i * p + k] = joseph[i * p + k] + noise_var * (gain[i] * gain[k]);
    for (int i = 0; i < p; ++i) {
        const double v = x[i] - gain[i] * residual;
        x[i] = v != v ? v : (v < lower[i] ? lower[i] : (v > upper[i] ? upper[i] : v)); /* torch.clamp */
    }
}

static double *aligned(size_t count) { return aligned_alloc(64, ((count * sizeof(double) + 63) / 64) * 64); }

/* One pass of optimizers.methods.ekf.filter_pass over the N rows of a cable model: x (p,), P (p, p) updated in
   place; Q (p, p); lower, upper (p,). Returns 0, or -1 when memory ran out (x and P then untouched). */
int ekf_cable_pass(int n, long N, const double *base, const double *cq, const double *sq, const double *lengths,
                   double *x, double *P, const double *Q, double noise_var, const double *lower, const double *upper,
                   dgemm_fn gemm, vml_fn vcos, vml_fn vsin) {
    const int p = 4 * n + 3;
    double *reduce = aligned((size_t)p * p), *reduced = aligned((size_t)p * p), *joseph = aligned((size_t)p * p);
    double *jac = aligned(p), *jp = aligned(p), *gain = aligned(p), *state = aligned(p);
    double *cov = aligned((size_t)p * p), *scratch = aligned(48 * (size_t)n + 16);
    int status = 0;
    if (!reduce || !reduced || !joseph || !jac || !jp || !gain || !state || !cov || !scratch) {
        status = -1;
    } else {
        memcpy(state, x, p * sizeof(double));
        memcpy(cov, P, (size_t)p * p * sizeof(double));
        for (long row = 0; row < N; ++row) {
            for (int k = 0; k < p * p; ++k) cov[k] = cov[k] + Q[k];
            const double residual = cable_row(n, N, row, state, base, cq, sq, lengths[row], jac, scratch, vcos, vsin);
            kalman_row(p, state, cov, residual, jac, noise_var, lower, upper, reduce, reduced, joseph, jp, gain,
                       gemm);
        }
        memcpy(x, state, p * sizeof(double));
        memcpy(P, cov, (size_t)p * p * sizeof(double));
    }
    free(reduce); free(reduced); free(joseph); free(jac); free(jp); free(gain); free(state); free(cov);
    free(scratch);
    return status;
}
"""

_POINTER = ctypes.c_void_p


@functools.cache
def main_library() -> tuple[ctypes.CDLL | None, tuple[int, ...], str]:
    """The compiled :data:`SOURCE` with typed entry points, torch's MKL symbols, and ``""``; or ``None`` and why
    (once per process)."""
    symbols, reason = torch_symbols()
    if symbols is None:
        return None, (), reason
    library, reason = compile_library("native", BLAS_DECLARATIONS + SOURCE, FLAGS)
    if library is None:
        return None, (), reason
    long_, int_, double = ctypes.c_long, ctypes.c_int, ctypes.c_double
    library.cable_residuals.restype = None
    library.cable_residuals.argtypes = [int_, long_, long_, _POINTER, long_, *[_POINTER] * 9]
    library.cable_rows.restype = None
    library.cable_rows.argtypes = [int_, long_, long_, *[_POINTER] * 10]
    library.ekf_cable_pass.restype = int_
    library.ekf_cable_pass.argtypes = [int_, long_, *[_POINTER] * 7, double, *[_POINTER] * 5]
    return library, symbols, ""


def availability() -> str:
    """``""`` when the native paths run here, else why not (disabled, no compiler, a torch without MKL)."""
    if not native_enabled():
        return "disabled by CALBENCH_NATIVE"
    return main_library()[2]


def plain(*tensors: torch.Tensor) -> bool:
    """Whether the native paths may take these tensors: float64 on the CPU, with no autograd and no
    ``torch.func`` transform (``jacfwd``, ``vmap``) around them, and the paths enabled and available."""
    for t in tensors:
        if t.dtype != torch.float64 or t.device.type != "cpu" or t.requires_grad:
            return False
        if torch._C._functorch.is_functorch_wrapped_tensor(t):
            return False
    return availability() == ""


def _pointers(*tensors: torch.Tensor) -> list[int]:
    """The data of each tensor, which must be contiguous (the caller keeps the tensors alive)."""
    assert all(t.is_contiguous() for t in tensors)
    return [t.data_ptr() for t in tensors]


def cable_residuals(base: torch.Tensor, cos_q: torch.Tensor, sin_q: torch.Tensor, lengths: torch.Tensor,
                    x: torch.Tensor) -> torch.Tensor:
    """:func:`kinematics.measurement.cable_kernel` of a DH arm, bit for bit: ``x: (B, ≥4n+3)`` (the DH
    deviations, then the anchor) → ``(B, N)`` mm. ``base: (4n,)`` what the deviations add to
    (:func:`kinematics.fk.deviation_base`), ``cos_q, sin_q: (n, N)`` (:class:`kinematics.fk.PoseSet`),
    ``lengths: (N,)``. The caller checks :func:`plain`."""
    library, (_, vcos, vsin, vsqrt), _ = main_library()
    assert library is not None
    n, count = cos_q.shape
    base, cos_q, sin_q, lengths = (t.contiguous() for t in (base, cos_q, sin_q, lengths))  # no copy when they are
    x = x if x.stride(-1) == 1 else x.contiguous()
    out = x.new_empty(x.shape[0], count)
    work = x.new_empty(10 * n * x.shape[0] + 3 * count)
    library.cable_residuals(n, x.shape[0], count, x.data_ptr(), x.stride(0), *_pointers(base, cos_q, sin_q, lengths),
                            out.data_ptr(), work.data_ptr(), vcos, vsin, vsqrt)
    return out


def cable_rows(base: torch.Tensor, cos_q: torch.Tensor, sin_q: torch.Tensor, lengths: torch.Tensor,
               x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:meth:`kinematics.measurement.CableModel.linearize` of a DH arm, bit for bit, one pose at a time as
    :func:`ekf_cable_pass` computes them: ``x: (B, p)`` or ``(p,)`` → residuals ``(B, N)`` and Jacobian
    ``(B, N, p)`` (without the leading ``B`` for a ``(p,)`` x)."""
    library, (_, vcos, vsin, _), _ = main_library()
    assert library is not None
    n, count = cos_q.shape
    base, cos_q, sin_q, lengths = (t.contiguous() for t in (base, cos_q, sin_q, lengths))
    rows = x.reshape(-1, x.shape[-1]).contiguous()
    residuals, jac = rows.new_empty(rows.shape[0], count), rows.new_empty(rows.shape[0], count, rows.shape[1])
    scratch = rows.new_empty(48 * n + 16)
    library.cable_rows(n, rows.shape[0], count, rows.data_ptr(), *_pointers(base, cos_q, sin_q, lengths),
                       residuals.data_ptr(), jac.data_ptr(), scratch.data_ptr(), vcos, vsin)
    return (residuals[0], jac[0]) if x.ndim == 1 else (residuals, jac)


def ekf_cable_pass(base: torch.Tensor, cos_q: torch.Tensor, sin_q: torch.Tensor, lengths: torch.Tensor,
                   x: torch.Tensor, cov: torch.Tensor, process_cov: torch.Tensor, noise_var: float,
                   lower: torch.Tensor, upper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One extended-Kalman pass over the rows (module docstring), bit for bit the torch loop's:
    ``x: (p,)``, ``cov, process_cov: (p, p)``, bounds ``(p,)`` → the new ``(x, cov)`` (the inputs untouched)."""
    library, (gemm, vcos, vsin, _), _ = main_library()
    assert library is not None
    n, count = cos_q.shape
    base, cos_q, sin_q, lengths = (t.contiguous() for t in (base, cos_q, sin_q, lengths))
    state, covariance = x.detach().clone().contiguous(), cov.detach().clone().contiguous()
    process, low, high = (t.detach().contiguous() for t in (process_cov, lower, upper))
    status = library.ekf_cable_pass(n, count, *_pointers(base, cos_q, sin_q, lengths), state.data_ptr(),
                                    covariance.data_ptr(), process.data_ptr(), float(noise_var), low.data_ptr(),
                                    high.data_ptr(), gemm, vcos, vsin)
    if status != 0:
        raise MemoryError(f"the native EKF pass could not allocate its {x.shape[0]} x {x.shape[0]} work blocks")
    return state, covariance
