"""The guard against a name clash: PyPI holds distributions named ``bench``, ``optimizers`` and ``kinematics``, the
names of calbench's three top-level packages. One of them installed beside calbench would shadow its package or be
shadowed by it, depending on the order of ``sys.path``, with errors far from the cause."""

from __future__ import annotations

from importlib import metadata

OWNER = "calbench"
TOP_LEVEL = ("bench", "optimizers", "kinematics")


def check_distribution(package: str) -> None:
    """Raises ``ImportError`` naming the clash when a distribution called ``package`` (another project than calbench)
    is installed. Looks that one name up (a dist-info lookup, not a scan of every installed distribution), so it
    costs microseconds at import."""
    try:
        other = metadata.distribution(package)
    except metadata.PackageNotFoundError:
        return
    if other.metadata["Name"].lower() != OWNER:
        raise ImportError(f"the installed distribution {other.metadata['Name']!r} {other.version} also provides a "
                          f"top-level package {package!r}, calbench's; uninstall it (pip uninstall {package}) or use "
                          f"a virtual environment without it")
