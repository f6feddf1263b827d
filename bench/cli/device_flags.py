"""``--device``: where the methods run (``run``, ``table``, ``calibrate``, ``sweep``).

The methods' problems (the training models, the start, the bounds) and their generators go to the device; the data
are read, the cases drawn and the records computed on the CPU (:func:`bench.experiment.cells.setup_case`). The
check of the value and of the device's presence is here, so that ``--help`` loads no torch and a missing GPU is a
one-line usage error rather than a CUDA traceback from the first kernel.
"""

from __future__ import annotations

import argparse
import re
import sys

CPU = "cpu"

DEVICE_HELP = ("where the methods run: cpu (default) or cuda (cuda:N for the N-th GPU). The data, the cases and the "
               "records stay on the CPU; the stochastic methods draw from a generator on the device, whose stream "
               "is not the CPU's (the same distribution, other draws); the cells run in this process (--jobs 1)")


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=CPU, help=DEVICE_HELP)


def checked_device(text: str) -> str:
    """``--device``'s value as torch names it (``cpu``, ``cuda``, ``cuda:1``), or a ``ValueError`` naming the flag:
    an unknown device, a CUDA device where torch sees none (a CPU build of torch, or no GPU), an index past the
    GPUs there are."""
    device = text.strip().lower()
    if device == CPU:
        return CPU
    if not re.fullmatch(r"cuda(:\d+)?", device):
        raise ValueError(f"--device takes cpu, cuda or cuda:N, got {text!r}")
    # deferred: the parser and --help load none of the bench (no torch); a command loads what it runs
    import torch

    if not torch.cuda.is_available():
        raise ValueError(f"--device {device}: torch {torch.__version__} sees no CUDA device (a CPU build of torch, or "
                         f"no GPU on this machine); leave --device out to run on the CPU")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: torch sees {torch.cuda.device_count()} CUDA device(s), cuda:0 to "
                         f"cuda:{torch.cuda.device_count() - 1}")
    return device


def jobs_on(device: str, jobs: int) -> int:
    """The worker processes for ``jobs`` on ``device``: as many on the CPU; one on a GPU (a worker forked from a
    process that has used CUDA cannot use it, and the GPU batches the cases of a stack already), with a note when
    more were asked for."""
    if device == CPU or jobs <= 1:
        return jobs
    print(f"note: --device {device} runs the cells in this process (--jobs 1, not {jobs})", file=sys.stderr)
    return 1
