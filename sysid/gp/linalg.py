"""Cholesky factorization with jitter escalation."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


class NotPositiveDefinite(ValueError):
    """A matrix that no jitter up to the largest made positive definite."""


@dataclass(frozen=True)
class CholeskyResult:
    """A lower Cholesky factor and the jitter it took."""

    factor: Tensor
    """Lower-triangular factor, shape ``(..., N, N)``."""
    jitter: float
    """Jitter added to the diagonal, relative to its mean (0.0 when none was needed)."""


def jitter_cholesky(
    matrix: Tensor, *, jitter: float = 1e-9, max_jitter: float = 1e-1, growth: float = 10.0
) -> CholeskyResult:
    """Cholesky factor of a symmetric positive (semi)definite matrix, adding jitter as needed.

    Tries the matrix as it is, then adds ``jitter * mean(diag) * I``, growing the
    jitter by ``growth`` until the factorization succeeds.

    Args:
        matrix: symmetric matrices, shape ``(..., N, N)``.
        jitter: first relative jitter tried after a failure.
        max_jitter: largest relative jitter tried.
        growth: factor between successive jitters.

    Raises:
        ValueError: when the matrix has NaN/Inf entries.
        NotPositiveDefinite: when it is not PD even with ``max_jitter``.
    """
    if not torch.isfinite(matrix).all():
        raise ValueError(f"matrix of shape {tuple(matrix.shape)} has NaN/Inf entries")
    factor, info = torch.linalg.cholesky_ex(matrix)
    if not info.any():
        return CholeskyResult(factor, 0.0)
    scale = matrix.diagonal(dim1=-2, dim2=-1).mean(-1).abs().clamp_min(1e-300)[..., None, None]
    eye = torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device)
    current = jitter
    while current <= max_jitter:
        factor, info = torch.linalg.cholesky_ex(matrix + current * scale * eye)
        if not info.any():
            return CholeskyResult(factor, current)
        current *= growth
    raise NotPositiveDefinite(
        f"matrix of shape {tuple(matrix.shape)} is not positive definite even with "
        f"relative jitter {max_jitter:g}"
    )
