"""The cable kernels: a cable encoder's residuals of a DH arm (paper eq. 1/8) and their linearisation, written for
eager torch and for :mod:`kinematics.ahead_of_time`, which compiles them (:data:`CABLE_RESIDUALS`,
:data:`CABLE_LINEARIZATION`); :class:`kinematics.measurement.CableModel` and
:class:`kinematics.measurement.StackedCableModel` run them."""

from __future__ import annotations

import torch

from kinematics.ahead_of_time import AheadOfTime
from kinematics.fk import CandidateTerms, add_angles, chain_frames, flange_kernel, matrix_product, terms_jacobian


def cable_kernel(
    terms: CandidateTerms, cos_q: torch.Tensor, sin_q: torch.Tensor, anchor: torch.Tensor, lengths: torch.Tensor
) -> torch.Tensor:
    """Paper eq. 1/8, ``||P − P_E|| − L``: ``(B, N)`` mm.

    ``terms`` of ``B`` parameter sets; ``cos_q, sin_q: (n, N)`` (:class:`PoseSet`);
    ``anchor: (B, 3)`` the encoder port of each set; ``lengths: (N,)`` measured. With leading dimensions
    (a stack of problems, :class:`StackedCableModel`): terms ``(n, K, B, 1)``, ``cos_q, sin_q: (n, K, 1, N)``,
    ``anchor: (K, B, 3)``, ``lengths: (K, 1, N)`` → ``(K, B, N)``.
    """
    px, py, pz = flange_kernel(terms, cos_q, sin_q)  # (B, N) each
    dx, dy, dz = px - anchor[..., 0:1], py - anchor[..., 1:2], pz - anchor[..., 2:3]
    squared = (dx * dx).addcmul_(dy, dy).addcmul_(dz, dz)  # (B, N)
    return squared.sqrt_() - lengths  # not sub_: sqrt keeps its output for a backward pass


def cable_linearization(flange: torch.Tensor, dp: torch.Tensor, anchor: torch.Tensor,
                        lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The cable residuals and their Jacobian from the flange positions ``flange: (..., B, N, 3)`` and their
    Jacobian ``dp: (..., B, N, 3, n_kinematic)``, the port ``anchor: (..., B, 3)`` and the lengths ``(..., N)``
    (broadcast): ``(..., B, N)`` and ``(..., B, N, n_kinematic + 3)``. With ``u = (P − P_E)/||P − P_E||``:
    ``∂r/∂x_DH = uᵀ ∂P/∂x_DH`` and ``∂r/∂P_E = −u``."""
    offset = flange - anchor[..., None, :]  # (..., B, N, 3)
    squares = offset * offset  # summed in a fixed order, element-wise (no reduction whose rounding a batch could move)
    distance = (squares[..., 0:1] + squares[..., 1:2] + squares[..., 2:3]).sqrt()  # (..., B, N, 1)
    direction = offset / distance  # (..., B, N, 3)
    # uᵀ ∂P/∂x summed over the 3 components element-wise (a batched matmul's rounding
    # may depend on memory alignment, i.e. differ from one process to the next)
    dh = (dp[..., 0, :] * direction[..., 0:1] + dp[..., 1, :] * direction[..., 1:2]
          + dp[..., 2, :] * direction[..., 2:3])  # (..., B, N, n_kinematic)
    return distance[..., 0] - lengths, torch.cat([dh, -direction], dim=-1)


def stacked_cable_kernel(a: torch.Tensor, d: torch.Tensor, cos_alpha: torch.Tensor, sin_alpha: torch.Tensor,
                         cos_dtheta: torch.Tensor, sin_dtheta: torch.Tensor, cos_q: torch.Tensor, sin_q: torch.Tensor,
                         anchor: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """:func:`cable_kernel` on a stack, of tensors alone (what is exported and compiled): the six
    :class:`CandidateTerms` ``(n, K, B, 1)`` each, ``cos_q, sin_q: (n, K, 1, N)``, ``anchor: (K, B, 3)``,
    ``lengths: (K, 1, N)`` → ``(K, B, N)``."""
    terms = CandidateTerms(a, d, cos_alpha, sin_alpha, cos_dtheta, sin_dtheta)
    return cable_kernel(terms, cos_q, sin_q, anchor, lengths)


def _stacked_example(joints: int) -> tuple[tuple[torch.Tensor, ...], tuple]:
    """Tensors of :func:`stacked_cable_kernel` for ``joints`` joints, and its dynamic sizes: problems, candidates
    and poses, each from 1 up (exported at 2, 3 and 5, distinct so that none is taken for another)."""
    problems, candidates, poses = (torch.export.Dim(name, min=1) for name in ("problems", "candidates", "poses"))
    terms = tuple(torch.ones(joints, 2, 3, 1, dtype=torch.float64) for _ in range(6))
    trigonometry = tuple(torch.ones(joints, 2, 1, 5, dtype=torch.float64) for _ in range(2))
    anchor, lengths = torch.ones(2, 3, 3, dtype=torch.float64), torch.ones(2, 1, 5, dtype=torch.float64)
    tensors = (*terms, *trigonometry, anchor, lengths)
    dynamic = ((({1: problems, 2: candidates},) * 6) + (({1: problems, 3: poses},) * 2)
               + ({0: problems, 1: candidates}, {0: problems, 2: poses}))
    return tensors, dynamic


CABLE_RESIDUALS = AheadOfTime(stacked_cable_kernel, _stacked_example,
                              sources=(stacked_cable_kernel, cable_kernel, flange_kernel, add_angles))
"""The cable residual kernel as :class:`CableModel` and :class:`StackedCableModel` run it (``CALBENCH_COMPILE``)."""


def stacked_cable_linearization(a: torch.Tensor, d: torch.Tensor, cos_alpha: torch.Tensor, sin_alpha: torch.Tensor,
                                cos_dtheta: torch.Tensor, sin_dtheta: torch.Tensor, cos_q: torch.Tensor,
                                sin_q: torch.Tensor, anchor: torch.Tensor,
                                lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:meth:`StackedCableModel.linearize` of tensors alone (what is exported and compiled), the tensors of
    :func:`stacked_cable_kernel`: residuals ``(K, B, N)`` and Jacobian ``(K, B, N, 4n + 3)``."""
    terms = CandidateTerms(a, d, cos_alpha, sin_alpha, cos_dtheta, sin_dtheta)
    flange, dp = terms_jacobian(terms, cos_q, sin_q)
    return cable_linearization(flange, dp, anchor, lengths)


CABLE_LINEARIZATION = AheadOfTime(stacked_cable_linearization, _stacked_example,
                                  sources=(stacked_cable_linearization, terms_jacobian, chain_frames, add_angles,
                                           matrix_product, cable_linearization))
"""The cable residuals and Jacobian as :class:`CableModel` and :class:`StackedCableModel` linearise
(``CALBENCH_COMPILE``)."""
