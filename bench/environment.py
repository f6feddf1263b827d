"""What a run records about where it ran: versions, threads, commit, command."""

from __future__ import annotations

import ctypes
import platform
import shlex
import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch

PACKAGES = ("calbench", "torch", "numpy", "scipy", "pandas", "seaborn", "matplotlib", "pytorch-kinematics", "openpyxl",
            "pyarrow", "ray")


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
RETAINED_BYTES = 64 << 20
"""Freed memory glibc keeps for reuse, and the size from which an allocation gets its own mapping
(:func:`retain_freed_memory`)."""


def retain_freed_memory() -> bool:
    """Lets glibc's malloc keep up to :data:`RETAINED_BYTES` of freed memory and serve allocations below that from
    its heap instead of fresh mappings. A method's temporaries of a few MB (a swarm's ``(S, N)`` pose arrays) are
    freed and allocated again every iteration; with glibc's defaults each one is a new mapping whose pages fault
    in and are zeroed again, which was a second of system time per ``calbench table``. Changes the seconds,
    never a number. Returns whether it took effect (``False`` without glibc)."""
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(M_MMAP_THRESHOLD, RETAINED_BYTES) and libc.mallopt(M_TRIM_THRESHOLD, RETAINED_BYTES))
    except (OSError, AttributeError):
        return False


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
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment(argv: list[str]) -> dict:
    """``argv``: the command's arguments after ``calbench``. ``native``: whether the C paths of
    :mod:`kinematics.native` ran (``"on"``) or why not; they give the torch path's numbers bit for bit, so this
    explains the seconds, not the results."""
    from kinematics.native import availability

    return {
        "command": shlex.join(["calbench", *argv]),
        "versions": package_versions(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "threads": torch.get_num_threads(),
        "native": availability() or "on",
        "commit": git_commit(),
    }
