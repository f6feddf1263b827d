"""Batched Jacobians of residual functions with forward-mode autodiff (``torch.func``).

The generic path (any residual function) and the cross-check of the closed-form
Jacobians of :mod:`kinematics.measurement`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch.func import jacfwd, vmap


def batched_jacobian(residuals: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """``∂r/∂x`` of a batched residual function.

    ``residuals: (B, p) -> (B, m)``, ``x: (B, p)`` → ``(B, m, p)``. Forward mode: ``p``
    tangents (27 for the cable model) through an element-wise kernel, vectorised
    over the batch with ``vmap``.
    """
    single = lambda xi: residuals(xi.unsqueeze(0)).squeeze(0)  # (p,) -> (m,)
    return vmap(jacfwd(single))(x)
