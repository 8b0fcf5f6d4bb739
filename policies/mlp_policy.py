"""The deterministic MLP policy of DD-OPG, mu_theta(s) (thesis Sec. 10.3), as a function of a
flat parameter vector so that many policies evaluate the same states in one batched call.

Layout of the flat vector, per layer: the weight matrix ``(out, in)`` row-major, then the
bias ``(out,)``. Hidden layers use tanh; the last layer's tanh output is scaled into the
action box, so every action the policy emits is admissible.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class MlpShape:
    """Sizes of the MLP and the action box it maps into."""

    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.obs_dim < 1 or self.act_dim < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"MLP sizes must be positive, got {self}")
        if len(self.action_low) != self.act_dim or len(self.action_high) != self.act_dim:
            raise ValueError(f"action bounds need {self.act_dim} entries, got {self}")
        if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError(f"action bounds must satisfy low < high, got {self}")

    @property
    def layers(self) -> list[tuple[int, int]]:
        """``(in, out)`` per layer."""
        sizes = [self.obs_dim, *self.hidden, self.act_dim]
        return list(itertools.pairwise(sizes))

    @property
    def num_params(self) -> int:
        return sum(n_in * n_out + n_out for n_in, n_out in self.layers)

    def half_range(self) -> Tensor:
        """Half the width of the action box, shape ``(Du,)``."""
        return (torch.tensor(self.action_high) - torch.tensor(self.action_low)) / 2


def initial_parameters(shape: MlpShape, generator: torch.Generator) -> Tensor:
    """Glorot-uniform weights and zero biases (PyTorch's default for tanh nets), float64.

    Returns:
        Flat parameters, shape ``(P,)``.
    """
    parts = []
    for n_in, n_out in shape.layers:
        bound = (6.0 / (n_in + n_out)) ** 0.5
        weight = (
            torch.rand(n_out * n_in, generator=generator, dtype=torch.float64) * 2 - 1
        ) * bound
        parts += [weight, torch.zeros(n_out, dtype=torch.float64)]
    return torch.cat(parts)


def actions(shape: MlpShape, params: Tensor, states: Tensor) -> Tensor:
    """mu_theta(s) for one or several parameter vectors.

    Args:
        params: flat parameters, shape ``(P,)`` or ``(J, P)`` for ``J`` policies.
        states: observations, shape ``(..., Ds)``; with ``J`` policies the leading dimension
            of ``states`` must be ``J`` or broadcast against it.

    Returns:
        Actions in the action box, shape ``(..., Du)``.

    Raises:
        ValueError: when the parameter or state sizes do not fit the shape.
    """
    if params.shape[-1] != shape.num_params:
        raise ValueError(f"expected {shape.num_params} parameters, got shape {tuple(params.shape)}")
    if states.shape[-1] != shape.obs_dim:
        raise ValueError(f"expected states (..., {shape.obs_dim}), got {tuple(states.shape)}")
    batched = params.dim() == 2
    h = states
    offset = 0
    for k, (n_in, n_out) in enumerate(shape.layers):
        weight = params[..., offset : offset + n_in * n_out].reshape(
            *params.shape[:-1], n_out, n_in
        )
        offset += n_in * n_out
        bias = params[..., offset : offset + n_out]
        offset += n_out
        if batched:  # (J, ..., in) x (J, out, in): flatten the middle for one batched matmul
            middle = h.shape[1:-1]
            flat = h.reshape(h.shape[0], -1, n_in)
            h = (flat @ weight.transpose(1, 2) + bias[:, None, :]).reshape(
                flat.shape[0], *middle, n_out
            )
        else:
            h = h @ weight.T + bias
        if k < len(shape.layers) - 1:
            h = torch.tanh(h)
    low = torch.tensor(shape.action_low, dtype=h.dtype)
    return low + (torch.tanh(h) + 1) * shape.half_range().to(h.dtype)
