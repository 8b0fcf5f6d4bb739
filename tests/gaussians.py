"""Random Gaussians for the closed-form expectation tests."""

from __future__ import annotations

import numpy as np
import torch


def random_gaussian(seed: int, dim: int, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """A mean of order ``scale`` and a positive definite covariance of order ``scale^2``."""
    rng = np.random.default_rng(seed)
    root = rng.standard_normal((dim, dim)) * scale
    return (
        torch.as_tensor(rng.standard_normal(dim) * scale),
        torch.as_tensor(root @ root.T + 1e-4 * np.eye(dim)),
    )
