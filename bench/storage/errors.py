"""The error of a run or sweep folder that cannot be written or read as asked."""

from __future__ import annotations


class RunFolderError(ValueError):
    """A run folder that cannot be written or read as asked, with where and why."""
