"""The training-mean baseline: every prediction is the mean of the training outputs, with
their variance as the predictive variance.

A model whose free simulation ends worse than this on the test split has learned nothing
about the dynamics that survives a long prediction; the benchmark tabulates it beside the
models (``mean``) so that this shows.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sysid.gp.sparse import Callback
from sysid.simulate import Predictive, Recording


class TrainingMean:
    """Constant prediction: the training outputs' mean and variance per output.

    Args:
        history_u: ``L_u`` (only the number of given outputs a simulation starts from).
        history_y: ``L_y``.
    """

    fit_note: str | None = None  # a mean has nothing to recover from

    def __init__(self, history_u: int, history_y: int) -> None:
        self.history_u, self.history_y = history_u, history_y
        self.mean: Tensor | None = None  # (Dy,)
        self.var: Tensor | None = None  # (Dy,)

    @property
    def lag(self) -> int:
        return max(self.history_u, self.history_y)

    def fit(self, recordings: list[Recording], *, callback: Callback | None = None) -> list[float]:
        """Mean and variance over every output sample of the normalized recordings.

        Returns:
            The mean variance (the training mean squared error of the constant prediction).
        """
        y = torch.cat([y for _, y in recordings])
        self.mean, self.var = y.mean(0), y.var(0, correction=0).clamp_min(1e-12)
        loss = float(self.var.mean())
        if callback is not None:
            callback(0, {"loss": loss})
        return [loss]

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained baseline is: the mean and variance ``(Dy,)``."""
        if self.mean is None or self.var is None:
            raise RuntimeError("TrainingMean.state_tensors before fit")
        return {"mean": self.mean, "var": self.var}

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors`."""
        self.mean, self.var = tensors["mean"], tensors["var"]

    def simulate(self, u: Tensor, y_init: Tensor) -> Predictive:
        """The given ``y_init`` ``(L, Dy)`` (variance 0), then the mean for the rest of ``u``'s
        ``T`` steps: ``(T, Dy)``."""
        if self.mean is None or self.var is None:
            raise RuntimeError("TrainingMean.simulate before fit")
        rest = u.shape[0] - y_init.shape[0]
        return Predictive(
            mean=torch.cat([y_init, self.mean.expand(rest, -1)]),
            var=torch.cat([torch.zeros_like(y_init), self.var.expand(rest, -1)]),
        )
