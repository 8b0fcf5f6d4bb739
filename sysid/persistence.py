"""Trained models on disk: a JSON spec and safetensors weights, never a pickle.

A model folder holds ``spec.json`` (model name, constructor options, seed, the dataset's
channels and training normalization) and ``weights.safetensors`` (the model's
``state_tensors``). Loading rebuilds the model with :func:`sysid.models.make_model` and
restores the tensors, so a fresh process predicts exactly as the trained one did.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from sysid.data import Dataset, Normalization
from sysid.evaluate import predict_in_units
from sysid.models import SysidModel, make_model
from sysid.predictive_density import Marginals

FORMAT = "deft-model/1"
SPEC_FILE = "spec.json"
WEIGHTS_FILE = "weights.safetensors"


@dataclass(frozen=True)
class ModelSpec:
    """How to rebuild a trained model and use it in the dataset's units."""

    model: str
    """A name of :data:`sysid.models.MODEL_NAMES`."""
    history_u: int
    history_y: int
    seed: int
    inputs: list[str]
    """Input columns, ``u.<name>`` (``Du``)."""
    outputs: list[str]
    """Output columns, ``y.<name>`` (``Dy``)."""
    u_mean: list[float]
    u_std: list[float]
    y_mean: list[float]
    y_std: list[float]
    options: dict[str, Any] = field(default_factory=dict)
    """Constructor arguments that replaced the benchmark configuration."""
    dataset: str = ""

    @classmethod
    def for_dataset(
        cls, dataset: Dataset, model: str, seed: int, options: dict[str, Any] | None = None
    ) -> ModelSpec:
        norm = dataset.normalization
        return cls(
            model=model,
            history_u=dataset.protocol.history_u,
            history_y=dataset.protocol.history_y,
            seed=seed,
            inputs=[c.column for c in dataset.inputs],
            outputs=[c.column for c in dataset.outputs],
            u_mean=norm.u_mean.tolist(),
            u_std=norm.u_std.tolist(),
            y_mean=norm.y_mean.tolist(),
            y_std=norm.y_std.tolist(),
            options=dict(options or {}),
            dataset=dataset.name,
        )

    @property
    def normalization(self) -> Normalization:
        return Normalization(
            u_mean=np.array(self.u_mean),
            u_std=np.array(self.u_std),
            y_mean=np.array(self.y_mean),
            y_std=np.array(self.y_std),
        )

    def build(self) -> SysidModel:
        """A fresh, untrained model of this spec."""
        return make_model(
            self.model, self.history_u, self.history_y, seed=self.seed, options=self.options
        )


@dataclass
class TrainedModel:
    """A trained model with what it needs to predict in original units."""

    spec: ModelSpec
    model: SysidModel

    @property
    def lag(self) -> int:
        """Measured outputs a prediction starts from."""
        return self.model.lag

    def predict(
        self, u: NDArray[np.float64], y_init: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Free simulation in original units.

        Args:
            u: inputs, shape ``(T, Du)``.
            y_init: the first ``L`` measured outputs, shape ``(L, Dy)``.

        Returns:
            Predictive mean and std, each ``(T, Dy)``.

        Raises:
            ValueError: for wrong shapes or too few samples.
        """
        marginals = self.predictive(u, y_init)
        return marginals.mean, marginals.std

    def predictive(self, u: NDArray[np.float64], y_init: NDArray[np.float64]) -> Marginals:
        """:meth:`predict`'s whole predictive distribution (Gaussian, or PR-SSM's sample
        mixture), original units."""
        du, dy = len(self.spec.inputs), len(self.spec.outputs)
        if u.ndim != 2 or u.shape[1] != du or u.shape[0] <= self.lag:
            raise ValueError(f"u has shape {u.shape}; expected (T > {self.lag}, {du})")
        if y_init.shape != (self.lag, dy):
            raise ValueError(f"y_init has shape {y_init.shape}; expected ({self.lag}, {dy})")
        return predict_in_units(self.model, self.spec.normalization, u, y_init)


def write_folder(final: str | Path, write: Callable[[Path], None]) -> Path:
    """Fill a fresh folder with ``write(tmp)`` beside ``final``, then swap it in by rename: a
    crash leaves the old folder or the new one, never a half-written one."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".tmp-{final.name}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        write(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def save_model(trained: TrainedModel, directory: str | Path) -> Path:
    """Write ``spec.json`` and ``weights.safetensors`` to ``directory`` atomically."""

    def write(tmp: Path) -> None:
        spec = {"format": FORMAT, **asdict(trained.spec)}
        (tmp / SPEC_FILE).write_text(json.dumps(spec, indent=2))
        # clones: safetensors refuses tensors that share storage (tied layers)
        state = trained.model.state_tensors()
        tensors = {k: v.detach().clone().contiguous() for k, v in state.items()}
        save_file(tensors, str(tmp / WEIGHTS_FILE))

    return write_folder(directory, write)


def load_model(directory: str | Path) -> TrainedModel:
    """Rebuild a model written by :func:`save_model`.

    Raises:
        ValueError: naming the file when the folder, spec or weights are missing or corrupt.
    """
    directory = Path(directory)
    spec_path, weights_path = directory / SPEC_FILE, directory / WEIGHTS_FILE
    try:
        raw = json.loads(spec_path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{spec_path}: unreadable model spec: {error}") from error
    if raw.pop("format", None) != FORMAT:
        raise ValueError(f"{spec_path}: not a {FORMAT} model spec")
    try:
        spec = ModelSpec(**raw)
    except TypeError as error:
        raise ValueError(f"{spec_path}: {error}") from error
    try:
        tensors = load_file(str(weights_path))
    except (OSError, SafetensorError) as error:
        raise ValueError(f"{weights_path}: unreadable weights: {error}") from error
    model = spec.build()
    try:
        model.load_state_tensors(tensors, len(spec.inputs), len(spec.outputs))
    except (KeyError, RuntimeError) as error:
        raise ValueError(
            f"{weights_path}: weights do not fit a '{spec.model}' model: {error}"
        ) from error
    return TrainedModel(spec, model)
