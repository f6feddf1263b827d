"""Kernels compiled ahead of time with AOTInductor, eager torch as the reference and the fallback.

A kernel is a plain function of tensors written for eager torch (:func:`kinematics.cable_kernels.cable_kernel`).
:class:`AheadOfTime` exports it once per machine with ``torch.export`` (every dimension dynamic, from 1 up, but the
leading one of its first tensor, the joints, which the DH kernels unroll), compiles the program with AOTInductor
(``torch._inductor.aoti_compile_and_package``: the whole chain fused into one vectorised loop over the poses) and
keeps its shared library in :func:`kernel_directory`. Building takes a few tens of seconds, once per machine, torch
version, kernel source and number of joints; every process after that loads the library in a millisecond
(:func:`load_runner`).

The environment variable ``CALBENCH_COMPILE`` chooses:

* ``auto`` (the default): every call on CPU tensors of float64 runs the compiled kernel, whatever its sizes (a call
  of one candidate on one pose included); any other call runs eagerly: another device or dtype, tensors that autograd
  tracks, ``torch.func`` transforms (their wrapped tensors have no storage for the library to read).
* ``0`` (or ``off``): eager always.

The choice depends on the mode, device, dtype and autodiff alone, never on the sizes or on whether the kernel was
just built or loaded, so one command on one machine gives the same records from a cold cache and a warm one. The
compiled kernel may round otherwise than eager torch (the same operations, vectorised otherwise): the two agree to
about 1e-15 relative, which the tests check (``tests/test_ahead_of_time.py``).

If building or loading fails (no C++ compiler, an unsupported platform, a full disk), a warning says so, the kernel
stays eager in this process, and a ``.failed`` file beside the library's place says why, so that later processes do
not try again (delete it to retry).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import inspect
import logging
import os
import platform
import tempfile
import warnings
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

LOG = logging.getLogger(__name__)
"""Says when a kernel is being built (the ``calbench`` command shows it, :func:`bench.cli.main.show_logs`)."""

COMPILE_ENV = "CALBENCH_COMPILE"
KERNEL_CACHE_ENV = "CALBENCH_KERNEL_CACHE"
COMPILE_MODES = ("auto", "off")
SWITCHES = {"": "auto", "auto": "auto", "1": "auto", "on": "auto", "true": "auto", "yes": "auto",
            "0": "off", "off": "off", "false": "off", "no": "off", "none": "off"}
"""How ``CALBENCH_COMPILE`` is read (an "on" is ``auto``: compiled wherever a compiled kernel applies)."""

Runner = Callable[[list[torch.Tensor]], list[torch.Tensor]]
"""A loaded kernel: its tensors in order in (made contiguous), its output tensors out, in order."""


def compile_mode() -> str:
    """``"auto"`` or ``"off"`` from ``CALBENCH_COMPILE`` (read at every call)."""
    value = os.environ.get(COMPILE_ENV, "auto").strip().lower()
    if value not in SWITCHES:
        raise ValueError(f"{COMPILE_ENV}={value!r}: expected auto (or 1/on) or 0/off")
    return SWITCHES[value]


def kernel_directory() -> Path:
    """``$CALBENCH_KERNEL_CACHE``, else ``~/.cache/calbench/kernels``: where the compiled kernels are kept. Apart
    from ``CALBENCH_CACHE`` (the results' caches, which a timing probe switches off): a compiled kernel is a
    compilation cache, the same for every run on the machine, as inductor's own."""
    setting = os.environ.get(KERNEL_CACHE_ENV, "")
    return Path(setting) if setting else Path.home() / ".cache" / "calbench" / "kernels"


def machine_key() -> str:
    """What native code is compiled for (the CPU's model and feature flags where ``/proc/cpuinfo`` tells), so a
    cache folder shared by several machines never hands one a library built for another's instructions."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    picked = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return " ".join([platform.machine(), platform.processor(), *picked])


def _plain(tensor: torch.Tensor) -> bool:
    """Whether ``tensor`` is an ordinary CPU float64 tensor with storage (not one a ``torch.func`` transform wraps)."""
    if tensor.device.type != "cpu" or tensor.dtype != torch.float64:
        return False
    try:
        tensor.data_ptr()
    except RuntimeError:  # a functorch wrapper (vmap, jacfwd): no storage
        return False
    return True


class AheadOfTime:
    """``fn`` and its libraries compiled by AOTInductor, one per number of joints (the leading size of its first
    tensor).

    ``fn`` takes tensors only and returns a tensor or a tuple of them. ``example(joints)`` gives the tensors to
    export it with (every dynamic size at least 2) and their ``dynamic_shapes`` for ``torch.export.export``;
    ``sources``: the functions ``fn`` runs, whose source text is part of the library's key
    (``tests/test_ahead_of_time.py`` checks that every function of calbench that one call runs is among them). A
    caller asks :meth:`runner_for` its tensors and runs the kernel it gets, or its eager path (which may bound its
    temporaries in blocks) on ``None``.
    """

    def __init__(self, fn: Callable[..., torch.Tensor | tuple[torch.Tensor, ...]],
                 example: Callable[[int], tuple[tuple[torch.Tensor, ...], tuple]],
                 sources: tuple[Callable, ...]) -> None:
        self.fn, self.example, self.sources = fn, example, sources
        self._runners: dict[int, Runner | None] = {}

    def wants(self, tensors: tuple[torch.Tensor, ...], mode: str | None = None) -> bool:
        """Whether a call on ``tensors`` runs the compiled kernel (the module docstring)."""
        mode = mode or compile_mode()
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile mode must be one of {', '.join(COMPILE_MODES)}, got {mode!r}")
        if mode == "off" or (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)):
            return False
        return all(map(_plain, tensors))

    def runner_for(self, tensors: tuple[torch.Tensor, ...], joints: int, mode: str | None = None) -> Runner | None:
        """The compiled kernel for a call on ``tensors`` of a robot of ``joints`` joints (the tensors the call's own are
        made from will do: autodiff and transforms carry over), or ``None`` for the eager path; ``mode``
        overrides :func:`compile_mode`."""
        return self.runner(joints) if self.wants(tensors, mode) else None

    def key(self, joints: int) -> str:
        """The library's name: the kernel, the joints and a hash of what its native code depends on (torch's
        version, the sources, the machine)."""
        text = "\n".join([torch.__version__, machine_key(), *map(inspect.getsource, self.sources)])
        return f"{self.fn.__name__}-{joints}-{hashlib.sha256(text.encode()).hexdigest()[:16]}"

    def runner(self, joints: int) -> Runner | None:
        """The loaded kernel for ``joints`` (built first if the folder has none), ``None`` if that failed."""
        if joints not in self._runners:
            self._runners[joints] = self._load_or_build(joints)
        return self._runners[joints]

    def _load_or_build(self, joints: int) -> Runner | None:
        folder, key = kernel_directory(), self.key(joints)
        path, failed = folder / f"{key}.so", folder / f"{key}.failed"
        try:
            if failed.is_file():
                raise RuntimeError(f"an earlier build failed ({failed.read_text().strip()}); delete {failed} to retry")
            if not path.is_file():
                folder.mkdir(parents=True, exist_ok=True)
                with _locked(folder / f"{key}.lock"):
                    if not path.is_file() and not failed.is_file():
                        LOG.info("compiling the kernel %s for %d joints with AOTInductor, once for this machine "
                                 "(about half a minute), into %s", self.fn.__name__, joints, folder)
                        self._build_or_record(joints, path, failed)
            return load_runner(path)
        except Exception as err:  # no compiler, unsupported platform, unwritable folder: eager from now on
            warnings.warn(f"no compiled {self.fn.__name__} for {joints} joints in the kernel folder {folder} "
                          f"({KERNEL_CACHE_ENV}): {type(err).__name__}: {err}; using eager torch (set {COMPILE_ENV}=0 "
                          f"to skip compiling)", RuntimeWarning, stacklevel=4)
            return None

    def _build_or_record(self, joints: int, path: Path, failed: Path) -> None:
        try:
            build_library(self.fn, *self.example(joints), path)
        except Exception as err:
            failed.write_text(f"{type(err).__name__}: {str(err)[:500]}\n")
            raise


class _Kernel(torch.nn.Module):
    """``fn`` as the module ``torch.export`` exports."""

    def __init__(self, fn: Callable[..., torch.Tensor | tuple[torch.Tensor, ...]]) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        return self.fn(*tensors)


def build_library(fn: Callable[..., torch.Tensor | tuple[torch.Tensor, ...]], example: tuple[torch.Tensor, ...],
                  dynamic_shapes: tuple, path: Path) -> None:
    """Exports ``fn`` at ``example`` with ``dynamic_shapes``, compiles it with AOTInductor and writes its shared
    library to ``path``: built in a temporary folder beside it and moved into place (a concurrent reader sees a
    whole library or none). The package AOTInductor writes is a zip of that library and its sources; only the
    library is kept, since a kernel whose every tensor is an input has no weights beside it, and loading it from its
    own file spares every process the package's extraction into a temporary folder of its own (which a pool worker
    that exits without its destructors leaves behind). Built for one thread, whatever this process runs on
    (inductor bakes the thread count in; calbench's workers run one thread each), and compiled on this process's
    thread alone (no compile-worker pool inside a worker of calbench's own pool)."""
    # deferred: inductor takes seconds to import, and only a process that builds a package needs it
    import torch._inductor

    program = torch.export.export(_Kernel(fn), example, dynamic_shapes=(dynamic_shapes,))  # forward's *tensors
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(dir=path.parent) as work:
        package = Path(work) / "kernel.pt2"
        torch.set_num_threads(1)
        try:
            with warnings.catch_warnings(), torch._inductor.config.patch(compile_threads=1):
                warnings.simplefilter("ignore", FutureWarning)  # torch's own deprecations inside the packaging
                torch._inductor.aoti_compile_and_package(program, package_path=str(package))
        finally:
            torch.set_num_threads(threads)
        with zipfile.ZipFile(package) as archive:
            libraries = [name for name in archive.namelist() if name.endswith(".so")]
            if len(libraries) != 1:
                raise RuntimeError(f"expected one shared library in the package, found {libraries}")
            library = Path(work) / path.name
            library.write_bytes(archive.read(libraries[0]))
        os.replace(library, path)


def load_runner(path: Path) -> Runner:
    """The library at ``path`` (:func:`build_library`), run by torch's C++ runner of AOTInductor models
    (``torch._C._aoti.AOTIModelContainerRunnerCpu``, which ``torch._inductor.package.load_package`` wraps): a
    private API, used because the public loader imports inductor and dynamo first, which on the 2-core reference
    machine takes 1.3–1.6 s against this runner's milliseconds (a warm start must stay within 2 s), and takes
    a package, which it extracts into a new temporary folder in every process."""
    runner_class = getattr(getattr(torch._C, "_aoti", None), "AOTIModelContainerRunnerCpu", None)
    if runner_class is None:
        raise RuntimeError(f"torch {torch.__version__} has no AOTInductor runner for CPU")
    runner = runner_class(str(path), 1)  # one model instance: calls come from one thread
    return lambda tensors: runner.run([t.contiguous() for t in tensors])


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on the file ``path`` (one process builds a package; the others wait for it)."""
    with path.open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
