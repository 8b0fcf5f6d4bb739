"""The dynamics models the benchmark knows, built by name with one default configuration."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any, Protocol

from torch import Tensor

from sysid.arx import ARX
from sysid.evaluate import Simulator
from sysid.gp.sparse import Callback
from sysid.mean_baseline import TrainingMean
from sysid.msgp import MSGP
from sysid.narx import GPNARX
from sysid.prssm import PRSSM
from sysid.simulate import Recording


class SysidModel(Simulator, Protocol):
    """A model trained on normalized recordings, simulated freely, saved as named tensors."""

    def fit(
        self, recordings: list[Recording], *, callback: Callback | None = None
    ) -> list[float]: ...

    def state_tensors(self) -> dict[str, Tensor]: ...

    @property
    def fit_note(self) -> str | None:
        """What the last fit had to recover from (a GP training restart), if anything."""
        ...

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None: ...


MODEL_CLASSES: dict[str, type[TrainingMean | ARX | GPNARX | MSGP | PRSSM]] = {
    "mean": TrainingMean,
    "arx": ARX,
    "gp-narx": GPNARX,
    "msgp": MSGP,
    "prssm": PRSSM,
}
MODEL_NAMES = tuple(MODEL_CLASSES)
BASELINES = ("mean",)
"""Models that learn no dynamics: a floor for the others, not a model family to register."""
MODEL_FAMILIES = tuple(n for n in MODEL_NAMES if n not in BASELINES)

# The benchmark's choices where they differ from the class defaults. PR-SSM: Tables 5 and 6;
# Dx and T_sub (the problem-specific two) follow from the data.
BENCHMARK_DEFAULTS: dict[str, dict[str, Any]] = {
    "mean": {},
    "arx": {},
    "gp-narx": {"num_inducing": 100, "num_steps": 300},
    "msgp": {"num_inducing": 100},
    "prssm": {"latent_dim": None, "subtrajectory_length": None},
}


def _check_name(name: str) -> None:
    if name not in MODEL_CLASSES:
        raise ValueError(f"unknown model '{name}' (known: {', '.join(MODEL_NAMES)})")


def _keyword_arguments(
    name: str, history_u: int, history_y: int, seed: int, options: Mapping[str, Any] | None
) -> dict[str, Any]:
    _check_name(name)
    parameters = inspect.signature(MODEL_CLASSES[name]).parameters
    if unknown := sorted(set(options or {}) - set(parameters)):
        raise ValueError(f"model '{name}' has no options {unknown} (options: {list(parameters)})")
    arguments = {**BENCHMARK_DEFAULTS[name], **(options or {})}
    if "seed" in parameters:
        arguments["seed"] = seed
    if name == "prssm":  # the recognition window is the protocol's history
        arguments["window"] = max(history_u, history_y)
    else:
        arguments["history_u"], arguments["history_y"] = history_u, history_y
    return arguments


def model_configuration(
    name: str,
    history_u: int,
    history_y: int,
    *,
    seed: int,
    options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Every constructor argument of the model :func:`make_model` builds, defaults included."""
    arguments = _keyword_arguments(name, history_u, history_y, seed, options)
    parameters = inspect.signature(MODEL_CLASSES[name]).parameters
    return {
        key: arguments.get(key, parameter.default)
        for key, parameter in parameters.items()
        if key in arguments or parameter.default is not inspect.Parameter.empty
    }


def make_model(
    name: str,
    history_u: int,
    history_y: int,
    *,
    seed: int,
    options: Mapping[str, Any] | None = None,
) -> SysidModel:
    """A fresh model with the benchmark configuration, changed by ``options``.

    Args:
        name: one of :data:`MODEL_NAMES`.
        history_u: ``L_u`` of the dataset protocol.
        history_y: ``L_y`` of the dataset protocol.
        seed: seeds the model (ignored by ARX).
        options: constructor arguments that replace the benchmark's, e.g. ``num_steps``.

    Raises:
        ValueError: for an unknown model name or option.
    """
    arguments = _keyword_arguments(name, history_u, history_y, seed, options)
    model: SysidModel = MODEL_CLASSES[name](**arguments)
    return model
