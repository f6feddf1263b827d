"""Kernels compiled lazily with ``torch.compile``, eager torch as the reference and the fallback.

A kernel is a plain function of tensors written for eager torch (e.g.
:func:`kinematics.measurement.cable_kernel`); :class:`LazyCompiled` runs it eagerly
or, for batches worth it, through ``torch.compile`` (inductor fuses the whole DH chain
into one vectorised loop over the poses, with no ``(B, N)`` temporaries).

The environment variable ``CALBENCH_COMPILE`` chooses:

* ``auto`` (the default): compiled for batches of at least
  :data:`AUTO_MIN_POSE_EVALUATIONS` pose evaluations (``B × N``), eager below.
  Compiling costs seconds once per process (about 5 s with inductor's on-disk cache
  warm, 17 s cold, on the 2-core reference machine; again for a robot with another
  number of joints) and saves about 26 ns per pose evaluation (eager ~30 M/s,
  compiled ~135 M/s at B = 200, N = 96). A batch this large saves about 7 ms per
  call, so one paper-sized experiment of such calls (10 cases × 60 iterations) saves
  about what a warm compilation costs; the paper's own experiment (swarms of 100 on
  96 poses) stays eager and never pays it. The choice depends on the shape only, so
  a seeded run is reproducible bit for bit.
* ``1`` (or ``on``): compiled for every batch with ``B, N ≥ 2``.
* ``0`` (or ``off``): eager always.

Batches with ``B = 1`` or ``N = 1`` always run eagerly (they are overhead-bound, and
they would need compilations of their own). Compilation is lazy (first call that
wants it) with dynamic shapes, so one compilation serves every ``B, N ≥ 2``. If it
fails (no C++ compiler, an unsupported platform), a warning says so and the kernel
stays eager for the rest of the process.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable

import torch

COMPILE_ENV = "CALBENCH_COMPILE"
AUTO_MIN_POSE_EVALUATIONS = 1 << 18
"""In ``auto`` mode, the smallest ``B × N`` batch that runs compiled (262 144, e.g.
B ≥ 252 parameter sets on RobotCali's 1042 poses)."""

COMPILE_MODES = ("auto", "on", "off")
SWITCHES = {"": "auto", "auto": "auto", "1": "on", "on": "on", "true": "on", "yes": "on",
            "0": "off", "off": "off", "false": "off", "no": "off", "none": "off"}
"""How an on/off environment variable is read (``CALBENCH_COMPILE``)."""


def compile_mode() -> str:
    """``"auto"``, ``"on"`` or ``"off"`` from ``CALBENCH_COMPILE`` (read at every call)."""
    value = os.environ.get(COMPILE_ENV, "auto").strip().lower()
    if value not in SWITCHES:
        raise ValueError(f"{COMPILE_ENV}={value!r}: expected auto, 1/on or 0/off")
    return SWITCHES[value]


def _standalone(value):
    """A tensor argument that is a view, as a tensor of its own: dynamo guards on the size
    of the tensor a view views, which would recompile the kernel for every new base
    (a slice of a batch, a subset of the poses)."""
    if isinstance(value, torch.Tensor) and value._base is not None:
        return value.clone()
    return value


class LazyCompiled:
    """``fn`` and its ``torch.compile`` version (one per process, compiled on first use).

    ``fn`` takes tensors (and NamedTuples of tensors) only. The caller asks
    :meth:`wants_compiled` for a batch (``mode``: ``"auto"``, ``"on"`` or ``"off"``
    overrides :func:`compile_mode`) and calls :meth:`compiled` or ``fn`` itself.
    """

    def __init__(self, fn: Callable) -> None:
        self.fn = fn
        self._compiled: Callable | None = None
        self._failed = False

    def wants_compiled(self, batch: int, poses: int, mode: str | None = None) -> bool:
        """Whether a ``batch × poses`` call should run compiled (see the module docstring)."""
        mode = mode or compile_mode()
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile mode must be 'auto', 'on' or 'off', got {mode!r}")
        if mode == "off" or self._failed or batch < 2 or poses < 2:
            return False
        return mode == "on" or batch * poses >= AUTO_MIN_POSE_EVALUATIONS

    def compiled(self, *args):
        """``fn(*args)`` through ``torch.compile`` (compiled on the first call); eager, with a
        warning, if compiling or the compiled call fails, and eager from then on."""
        if self._failed:
            return self.fn(*args)
        try:
            if self._compiled is None:
                self._compiled = torch.compile(self.fn, dynamic=True, fullgraph=True)
            return self._compiled(*map(_standalone, args))
        except Exception as err:  # compilation or a compiled call failed: eager from now on
            self._failed = True
            warnings.warn(
                f"torch.compile of {self.fn.__name__} failed ({type(err).__name__}: {err}); "
                f"using eager torch (set {COMPILE_ENV}=0 to skip compiling)",
                RuntimeWarning,
                stacklevel=2,
            )
            return self.fn(*args)
