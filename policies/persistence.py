"""PILCO-PID's dynamics models and tuned controllers on disk: JSON specs and safetensors,
never a pickle (what the MLflow hand-over logs and registers)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from policies.pid import PIDController, PIDStructure
from policies.pilco_pid import DYNAMICS_STRUCTURE
from sysid.gp import GPPosterior
from sysid.narx import GPNARX
from sysid.persistence import write_folder

DYNAMICS_FORMAT = "deft-pilco-dynamics/1"
POLICY_FORMAT = "deft-pid-policy/1"


def _read_spec(path: Path, expected: str) -> dict[str, Any]:
    try:
        spec: dict[str, Any] = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable spec: {error}") from error
    if spec.get("format") != expected:
        raise ValueError(f"{path}: not a {expected} spec")
    return spec


OUTPUT_MAP_TENSORS = ("linear", "bias", "gram_inverse")
"""Saved beside the posterior's fields: the linear part and, with ``linear_variance``, its
Gram inverse (an older file has none)."""


@dataclass(frozen=True)
class SavedDynamics:
    """A dynamics model with the layout it was trained for."""

    model: GPNARX
    """PILCO-PID's GP-NARX (:func:`policies.pilco_pid.dynamics_model`), fitted."""
    layout: dict[str, Any]
    """``plant``, ``history_y``, ``history_u``, ``hold``, ``dt``, ``rollouts_dataset``."""


def save_dynamics(saved: SavedDynamics, directory: str | Path) -> Path:
    """``spec.json`` (layout, jitter) and ``weights.safetensors`` (posterior, W, b, and the
    linear part's Gram inverse where the model has one)."""

    def write(tmp: Path) -> None:
        # packed copies: safetensors refuses strided views (a row of a column-major solution)
        tensors = {
            (k if k in OUTPUT_MAP_TENSORS else f"posterior.{k}"): v.detach().clone().contiguous()
            for k, v in saved.model.state_tensors().items()
        }
        save_file(tensors, str(tmp / "weights.safetensors"))
        # the target and the linear part decide the output map (a model converted from
        # the benchmark's units has output targets; PILCO-PID's own, change targets)
        structure = {"target": saved.model.target, "linear": saved.model.linear}
        spec = {"format": DYNAMICS_FORMAT, "layout": saved.layout, "structure": structure,
                "jitter": saved.model.last_jitter}  # fmt: skip
        (tmp / "spec.json").write_text(json.dumps(spec, indent=2))

    return write_folder(Path(directory), write)


def load_dynamics(directory: str | Path) -> SavedDynamics:
    """Raises ``ValueError`` naming the file when it is missing or corrupt."""
    directory = Path(directory)
    spec = _read_spec(directory / "spec.json", DYNAMICS_FORMAT)
    weights = directory / "weights.safetensors"
    try:
        tensors = load_file(str(weights))
        layout = spec["layout"]
        structure = DYNAMICS_STRUCTURE | spec.get("structure", {})  # none: PILCO-PID's own
        model = GPNARX(layout["history_u"], layout["history_y"], **structure)
        state = {k: tensors[f"posterior.{k}"] for k in GPPosterior.__dataclass_fields__}
        # a file without the linear part fails in load_state_tensors (KeyError: corrupt)
        output_map = {k: tensors[k] for k in OUTPUT_MAP_TENSORS if k in tensors}
        model.load_state_tensors(state | output_map, 0, 0)
        model.last_jitter = spec["jitter"]
    except (OSError, SafetensorError, KeyError) as error:
        raise ValueError(f"{weights}: unreadable weights: {error}") from error
    return SavedDynamics(model, spec["layout"])


@dataclass(frozen=True)
class SavedPolicy:
    """A tuned PID: structure, gains and where it runs."""

    structure: PIDStructure
    theta: NDArray[np.float64]
    dt: float
    error_index: tuple[int, ...]
    limit: NDArray[np.float64]
    """Command limits (the plant clips to them)."""

    def controller(self) -> PIDController:
        return PIDController(self.structure, self.theta, self.dt, self.error_index)

    def commands(self, y: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clipped commands ``(T, Du)`` of a fresh controller fed measurements ``(T, Dy)``
        and goals ``(T, De)``, one row per controller period."""
        controller = PIDController(
            self.structure,
            self.theta,
            self.dt,
            self.error_index,
            goal=lambda t: goal[round(t / self.dt)],
        )
        return np.array(
            [
                np.clip(controller(k * self.dt, row), -self.limit, self.limit)
                for k, row in enumerate(y)
            ]
        )


def save_policy(policy: SavedPolicy, directory: str | Path) -> Path:
    """``policy.json``: the gain structure, the gains, period, controlled outputs, limits."""

    def write(tmp: Path) -> None:
        spec = {
            "format": POLICY_FORMAT,
            "structure": {
                "num_inputs": policy.structure.num_inputs,
                "num_errors": policy.structure.num_errors,
                "entries": [list(e) for e in policy.structure.entries],
            },
            "theta": [float(v) for v in policy.theta],
            "dt": policy.dt,
            "error_index": list(policy.error_index),
            "limit": [float(v) for v in policy.limit],
        }
        (tmp / "policy.json").write_text(json.dumps(spec, indent=2))

    return write_folder(Path(directory), write)


def load_policy(directory: str | Path) -> SavedPolicy:
    path = Path(directory) / "policy.json"
    spec = _read_spec(path, POLICY_FORMAT)
    try:
        s = spec["structure"]
        structure = PIDStructure(
            s["num_inputs"],
            s["num_errors"],
            tuple((str(n), int(r), int(c)) for n, r, c in s["entries"]),
        )
        theta = np.array(spec["theta"], dtype=np.float64)
        structure.gain_matrix(torch.as_tensor(theta))  # the gains fit the structure
        return SavedPolicy(
            structure, theta, float(spec["dt"]), tuple(spec["error_index"]), np.array(spec["limit"])
        )
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from error
