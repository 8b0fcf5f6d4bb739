"""Linear ARX baseline on the same regressor window, fitted by least squares.

.. math::
    y_t = A\\,[y_{t-1}, \\dots, y_{t-L_y}, u_{t-1}, \\dots, u_{t-L_u}, 1]^\\top + e_t,
    \\quad e_t \\sim \\mathcal{N}(0, \\mathrm{diag}(\\sigma^2))

Free simulation propagates mean and covariance exactly (the model is linear-Gaussian).
"""

from __future__ import annotations

import torch
from torch import Tensor

from sysid.gp.sparse import Callback
from sysid.narx import stack_regressors
from sysid.simulate import Predictive, Recording, free_simulation


class ARX:
    """Least-squares ARX model.

    Args:
        history_u: ``L_u``.
        history_y: ``L_y``.
        ridge: Tikhonov regularization of the normal equations (relative to N).
    """

    fit_note: str | None = None  # least squares has nothing to recover from

    def __init__(self, history_u: int, history_y: int, *, ridge: float = 1e-8) -> None:
        self.history_u, self.history_y, self.ridge = history_u, history_y, ridge
        self.weights: Tensor | None = None  # (D + 1, Dy)
        self.noise: Tensor | None = None  # (Dy,)

    @property
    def lag(self) -> int:
        return max(self.history_u, self.history_y)

    def fit(self, recordings: list[Recording], *, callback: Callback | None = None) -> list[float]:
        """Least squares on normalized recordings (inputs ``(T, Du)``, outputs ``(T, Dy)``).

        Returns:
            The training mean squared one-step error (a one-element loss trace).
        """
        x, y = stack_regressors(recordings, self.history_u, self.history_y)
        design = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], dim=1)
        gram = design.T @ design + self.ridge * x.shape[0] * torch.eye(
            design.shape[1], dtype=x.dtype
        )
        solution = torch.linalg.solve(gram, design.T @ y)
        # row-major strides, as a reloaded model has: the matmul then sums in the same order
        self.weights = solution.new_empty(solution.shape).copy_(solution)
        residual = y - design @ self.weights
        self.noise = residual.pow(2).mean(0).clamp_min(1e-12)
        loss = float(self.noise.mean())
        if callback is not None:
            callback(0, {"loss": loss})
        return [loss]

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: the weights ``(D + 1, Dy)`` and noise variances ``(Dy,)``."""
        if self.weights is None or self.noise is None:
            raise RuntimeError("ARX.state_tensors before fit")
        return {"weights": self.weights, "noise": self.noise}

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors` (the dimensions follow from the shapes)."""
        self.weights, self.noise = tensors["weights"], tensors["noise"]

    def simulate(self, u: Tensor, y_init: Tensor) -> Predictive:
        """Free simulation over ``u`` ``(T, Du)`` from ``y_init`` ``(L, Dy)``; exact Gaussian."""
        if self.weights is None or self.noise is None:
            raise RuntimeError("ARX.simulate before fit")
        a, b = self.weights[:-1], self.weights[-1]

        def step(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            # exactly symmetric: free_simulation mirrors the window covariance's blocks, and
            # a round-off asymmetry in A^T Sigma A (Dy > 1) grows ~1.6x a step on jackal
            out = a.T @ cov @ a
            return mean @ a + b, 0.5 * (out + out.mT), a.expand(mean.shape[0], -1, -1)

        return free_simulation(
            step,
            u,
            y_init,
            self.history_u,
            self.history_y,
            feedback_noise=self.noise,
            output_noise=torch.zeros_like(self.noise),
        )
