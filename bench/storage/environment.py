"""What a run records about where it ran: versions, threads, commit, command."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch

PACKAGES = ("calbench", "torch", "numpy", "scipy", "pandas", "seaborn", "matplotlib", "pytorch-kinematics",
            "python-calamine", "pyarrow", "ray")


def cache_directory() -> Path | None:
    """``$CALBENCH_CACHE``, else ``~/.cache/calbench``; ``None`` when the variable says ``off``, ``0`` or ``none``
    (the reference optima, :mod:`bench.experiment.reference_optimum`, and the throughput command's C ceiling,
    :mod:`bench.performance.ceiling`)."""
    setting = os.environ.get("CALBENCH_CACHE", "")
    if setting.lower() in ("off", "0", "none"):
        return None
    return Path(setting) if setting else Path.home() / ".cache" / "calbench"


@contextmanager
def probing() -> Iterator[None]:
    """What a timing probe runs under (the estimates of ``calbench``'s long commands, ``sweep --dry-run``): one torch
    thread, as a worker runs, and no optimum cache (:func:`cache_directory`), so that a probe writes nothing."""
    cache, threads = os.environ.get("CALBENCH_CACHE"), torch.get_num_threads()
    os.environ["CALBENCH_CACHE"] = "off"
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        if cache is None:
            os.environ.pop("CALBENCH_CACHE", None)
        else:
            os.environ["CALBENCH_CACHE"] = cache


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_commit() -> str:
    """The commit of the checkout the code runs from (``+dirty`` with uncommitted changes), or "unknown"."""
    root = Path(__file__).resolve().parents[2]  # the checkout: bench/storage/ is two below it
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment(argv: list[str]) -> dict:
    """``argv``: the command's arguments after ``calbench``."""
    return {
        "command": shlex.join(["calbench", *argv]),
        "versions": package_versions(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "threads": torch.get_num_threads(),
        "commit": git_commit(),
    }
