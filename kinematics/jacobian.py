"""Batched Jacobians of residual functions with forward-mode autodiff (``torch.func``).

The generic path (any residual function) and the cross-check of the closed-form
Jacobians of :mod:`kinematics.measurement`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch.func import jacfwd, vmap


def batched_jacobian(residuals: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``∂r/∂x`` of a batched residual function.

    ``residuals: (B, p) -> (B, m)``, ``x: (B, p)`` → ``(B, m, p)``. Forward mode: ``p``
    tangents (27 for the cable model) through an element-wise kernel, vectorised
    over the batch with ``vmap``.

    The DH kernels use in-place ``addcmul_`` on their temporaries (a quarter faster
    eagerly); ``vmap`` has no batching rule for it and loops instead, which costs this
    path about 10 % (measured on the B = 1 cable Jacobian) and would warn at every
    call site, so that one warning is silenced here.
    """
    single = lambda xi: residuals(xi.unsqueeze(0)).squeeze(0)  # (p,) -> (m,)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="There is a performance drop because we have not yet implemented "
                                                  "the batching rule for aten::addcmul_")
        return vmap(jacfwd(single))(x)
