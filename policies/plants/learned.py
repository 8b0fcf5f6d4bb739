"""A trained PR-SSM in a plant's place: the learned simulator a policy can practise on before
it meets the plant (thesis Sec. 11: model-based pretraining of DD-OPG).

The simulator keeps the plant's interface (period, channels, command limit, episode length,
safety limits) and replaces its dynamics by the model's sampled trajectories. Each episode
draws one transition function from ``q(z)`` (the model's uncertainty about the dynamics, held
for the episode, as in its own free simulation) and starts from the recognition model's
``q(x_1)`` given the plant's first measurement held for the model's ``L`` samples at zero
command (the plant starts at rest). Measurements come from the model's sensor model; an
episode ends where the noise-free predicted outputs leave the plant's safety limits.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from policies.plants.base import Plant, Rollout, Signal
from policies.recording import rollouts_dataset
from sysid.evaluate import training_recordings
from sysid.persistence import ModelSpec, TrainedModel
from sysid.prssm import PRSSM, SampledDynamics


class LimitedPlant(Plant, Protocol):
    """A plant that says where its safety limits are."""

    def outside_limits(self, y: NDArray[np.float64]) -> bool: ...


def check_model_fits(
    trained: TrainedModel, plant: Plant, data_dt: float, model_name: str = "the model"
) -> None:
    """Refuse a model that is not a PR-SSM of the plant's channels at its period.

    Raises:
        ValueError: naming the model and the plant.
    """
    spec = trained.spec
    if not isinstance(trained.model, PRSSM):
        raise ValueError(
            f"{model_name} is '{spec.model}', not a PR-SSM; the learned simulator needs one"
        )
    inputs = [f"u.{s.name}" for s in plant.inputs]
    outputs = [f"y.{s.name}" for s in plant.outputs]
    if spec.inputs != inputs or spec.outputs != outputs:
        raise ValueError(
            f"{model_name} maps {spec.inputs} to {spec.outputs}; plant '{plant.name}' has "
            f"inputs {inputs} and outputs {outputs}"
        )
    if not np.isclose(data_dt, plant.dt, rtol=1e-9):
        raise ValueError(
            f"{model_name} was trained on data sampled every {data_dt} s; plant "
            f"'{plant.name}' is sampled every {plant.dt} s"
        )


class LearnedPlant:
    """The learned simulator of ``plant`` (module docstring).

    Args:
        trained: a PR-SSM trained on the plant's rollouts (:func:`check_model_fits`).
        plant: the plant whose interface, reset distribution and limits it keeps.
        seed: seeds the function draws, the initial states and the noise.
    """

    def __init__(self, trained: TrainedModel, plant: LimitedPlant, seed: int = 0) -> None:
        if not isinstance(trained.model, PRSSM):
            raise ValueError(f"a learned simulator needs a PR-SSM, got '{trained.spec.model}'")
        self.model: PRSSM = trained.model
        self.plant = plant
        self.norm = trained.spec.normalization
        self.name = f"{plant.name} (learned)"
        self.dt = plant.dt
        self.episode_seconds = plant.episode_seconds
        self.inputs: tuple[Signal, ...] = plant.inputs
        self.outputs: tuple[Signal, ...] = plant.outputs
        self.command_limit = plant.command_limit
        self.generator = torch.Generator().manual_seed(seed)
        self.dynamics: SampledDynamics | None = None
        self.state: torch.Tensor | None = None
        """The latent state ``(Dx,)``, normalized units."""

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Draw this episode's dynamics and initial state; returns the first measurement."""
        y0 = self.plant.reset(initial_state)
        window = self.model.window
        y = np.repeat(((y0 - self.norm.y_mean) / self.norm.y_std)[None], window, axis=0)
        u = np.repeat(((0.0 - self.norm.u_mean) / self.norm.u_std)[None], window, axis=0)
        self.dynamics = self.model.draw_dynamics(self.generator)
        self.state = self.dynamics.initial_state(torch.from_numpy(u), torch.from_numpy(y))
        return y0

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        """One period of the model under the (clipped) command; the next measurement and
        whether the predicted outputs left the plant's limits."""
        if self.dynamics is None or self.state is None:
            raise RuntimeError("LearnedPlant.step before reset")
        limit = self.command_limit
        clipped = np.clip(np.asarray(command, dtype=np.float64), -limit, limit)
        u = torch.from_numpy((clipped - self.norm.u_mean) / self.norm.u_std)
        self.state = self.dynamics.step(self.state, u)
        measured = self.dynamics.observe(self.state).numpy() * self.norm.y_std + self.norm.y_mean
        outputs = self.state[: len(self.outputs)].numpy() * self.norm.y_std + self.norm.y_mean
        if not np.isfinite(outputs).all():
            return measured, True  # the model left the floating-point range: the episode ends
        return measured, self.plant.outside_limits(outputs)


def identify(
    plant: LimitedPlant,
    rollouts: Sequence[Rollout],
    seed: int,
    history: int = 4,
    options: dict[str, Any] | None = None,
) -> TrainedModel:
    """A PR-SSM of ``plant`` trained on its ``rollouts`` (white-noise episodes, a policy's),
    with the model benchmark's settings changed by ``options`` (``deft record-rollouts`` and
    ``deft bench sysid`` in one call, for a benchmark job)."""
    description = f"{len(rollouts)} rollouts, seed {seed}"
    dataset = rollouts_dataset(
        f"{plant.name}-rollouts-seed{seed}", plant, list(rollouts), (history, history), description
    )
    spec = ModelSpec.for_dataset(dataset, "prssm", seed, options)
    model = spec.build()
    model.fit(training_recordings(dataset))
    return TrainedModel(spec, model)
