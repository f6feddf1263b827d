"""Building calbench's C libraries without torch: at run time for :mod:`kinematics.native`, and at install time
for ``setup.py``, so that a fresh install has this machine's libraries before its first run.

Each library is a C source held as a string constant by the module it serves (:data:`LIBRARIES`), built with
``$CC`` (else ``cc``, else ``gcc``) and loaded with ``ctypes``; its file name holds a key of the source, the flags,
the compiler and the CPU (:func:`library_file`), so a library is loaded only where it was built for that source on
that machine. :func:`prebuild` reads the sources from the modules' text (:func:`sources`: their string constants,
``+`` and f-strings of them, evaluated from the syntax tree, for the modules import torch) and builds them into
:data:`PREBUILT`, which :func:`kinematics.native.compile_library` looks in first. An install without a compiler, or
for another CPU than the one that runs it, has none there: the first run builds them into the cache folder
(about 1.5 s of compiler CPU for all of them). This module imports nothing but the standard library.
"""

from __future__ import annotations

import ast
import compileall
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno")
"""Optimised and vectorised for this machine, but with no fused multiply-add the source does not write
(``-ffp-contract=off``): the roundings are the source's, i.e. torch's (:mod:`kinematics.native`)."""

PREBUILT = Path(__file__).parent / "_prebuilt"
"""Where the install puts the libraries it built (:func:`prebuild`); read-only at run time."""

CEILING_FLAGS = ("-O3", "-march=native", "-ffast-math")
"""The flags of ``calbench throughput``'s C reference (:mod:`bench.ceiling`), which may round as it likes."""

LIBRARIES = (
    ("native", "kinematics/native.py", "BLAS_DECLARATIONS + SOURCE", FLAGS),
    ("bounded", "optimizers/bounded.py", "STEP_SOURCE", FLAGS),
    ("bspline", "optimizers/methods/bspline.py", "BASIS_SOURCE", FLAGS),
    ("pso", "optimizers/methods/pso.py", "VELOCITY_SOURCE", FLAGS),
    ("ukf", "optimizers/methods/ukf.py", "POSTERIOR_SOURCE", FLAGS),
    ("ceiling", "bench/ceiling.py", "SOURCE", CEILING_FLAGS),
)
"""Every library calbench builds: its name, the module (path from the project root) whose string constants make
its source, the expression of them that is the source, and its flags (tests/test_native.py checks each against the
source the module compiles)."""


def compiler() -> str | None:
    """The C compiler: ``$CC``, else ``cc``, else ``gcc`` (``None`` when there is none)."""
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


@functools.cache
def machine_key() -> str:
    """What ``-march=native`` compiles for: the CPU's model and feature flags (``/proc/cpuinfo`` on Linux), so a
    cache folder shared by several machines never hands one a library built for another's instructions."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    picked = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return " ".join([platform.machine(), platform.processor(), *picked])


def library_file(name: str, source: str, flags: tuple[str, ...], cc: str, machine: str) -> str:
    """The file name of library ``name`` built from ``source`` with ``flags`` by ``cc`` for the CPU ``machine``."""
    key = hashlib.sha256((source + " ".join(flags) + cc + machine).encode()).hexdigest()[:16]
    return f"{name}-{key}.so"


def build(cc: str, flags: tuple[str, ...], source: str, target: Path) -> str:
    """Compiles ``source`` into ``target``; ``""``, or the compiler's complaint. Built in a temporary folder
    beside ``target`` and moved into place (atomic on one file system: a concurrent build leaves one complete
    file)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as work:
        path = Path(work) / "source.c"
        path.write_text(source)
        built = Path(work) / target.name
        done = subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", str(built), str(path), "-lm"],
                              capture_output=True, text=True)
        if done.returncode != 0:
            return f"the C compiler failed: {done.stderr.strip()[:200]}"
        os.replace(built, target)
    return ""


def sources(root: Path) -> dict[str, str]:
    """The source of each of :data:`LIBRARIES`, read from the modules under ``root`` (the project folder) without
    importing them: a module's string and integer constants and ``+``, f-strings and ``native.NAME`` of them."""
    found = {}
    for name, module, expression, _ in LIBRARIES:
        found[name] = str(_evaluate(ast.parse(expression, mode="eval").body, root / module, root))
    return found


def _constants(path: Path) -> dict[str, ast.expr]:
    """The module-level ``NAME = value`` assignments of the module at ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    return {target.id: node.value for node in tree.body if isinstance(node, ast.Assign)
            for target in node.targets if isinstance(target, ast.Name)}


def _evaluate(node: ast.expr, path: Path, root: Path) -> str | int:
    """The value of ``node`` in the module at ``path``; ``native.NAME`` is ``kinematics/native.py``'s NAME."""
    if isinstance(node, ast.Constant) and isinstance(node.value, (str, int)):
        return node.value
    if isinstance(node, ast.Name):
        return _evaluate(_constants(path)[node.id], path, root)
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "native":
        native = root / "kinematics" / "native.py"
        return _evaluate(_constants(native)[node.attr], native, root)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        left, right = _evaluate(node.left, path, root), _evaluate(node.right, path, root)
        if isinstance(left, str) and isinstance(right, str):
            return left + right
    if isinstance(node, ast.JoinedStr):
        parts = []
        for part in node.values:
            if isinstance(part, ast.FormattedValue) and part.conversion == -1 and part.format_spec is None:
                parts.append(str(_evaluate(part.value, path, root)))
            elif isinstance(part, ast.Constant) and isinstance(part.value, str):
                parts.append(part.value)
            else:
                raise ValueError(f"{path}: an f-string part calbench's build does not read: {ast.dump(part)}")
        return "".join(parts)
    raise ValueError(f"{path}: a constant calbench's build does not read: {ast.dump(node)[:120]}")


def prebuild(root: Path, target: Path) -> list[str]:
    """Builds every library of :data:`LIBRARIES` for this machine into ``target`` (the install's :data:`PREBUILT`),
    in parallel; returns what it did, a line each. Never raises: a library it cannot build is built at the first
    run instead."""
    cc = compiler()
    if cc is None:
        return ["calbench: no C compiler (set CC): the C libraries are built at the first run if one is there then"]
    try:
        texts = sources(root)
    except (OSError, SyntaxError, ValueError, KeyError, RecursionError) as err:
        return [f"calbench: the C sources could not be read ({err}): they are built at the first run"]

    def one(entry: tuple[str, str, str, tuple[str, ...]]) -> str:
        name, _, _, flags = entry
        file = target / library_file(name, texts[name], flags, cc, machine_key())
        if file.is_file():
            return f"calbench: {file.name} is built already"
        try:
            problem = build(cc, flags, texts[name], file)
        except OSError as err:
            problem = str(err)
        return f"calbench: built {file.name}" if not problem else f"calbench: {name} not built ({problem})"

    with ThreadPoolExecutor(max_workers=len(LIBRARIES)) as pool:
        return list(pool.map(one, LIBRARIES))


def compile_bytecode(root: Path, packages: list[str]) -> list[str]:
    """The bytecode of every module of ``packages`` (top-level package names) under ``root``, written beside the
    sources as Python would write it at the first import (``__pycache__``, checked by the source's time stamp), as
    pip does for the modules a wheel installs. For an editable install, whose modules are the source tree's: without
    it each run compiles them again where the bytecode is not written (``PYTHONDONTWRITEBYTECODE``), 0.3 s of CPU
    over the processes of a ``calbench table`` (results/README.md). Returns what it did, a line per package."""
    notes = []
    for package in packages:
        done = compileall.compile_dir(root / package, quiet=2)
        notes.append(f"calbench: bytecode of {package} " + ("written" if done else "not written (a module fails)"))
    return notes
