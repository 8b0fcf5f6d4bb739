"""A DD-OPG learner on disk: ``spec.json`` (environment, configuration, MLP shape, progress,
learning curve), ``params.safetensors`` (the policy) and the trajectory buffer as Parquet
(``buffer/steps.parquet``, ``buffer/policies.parquet``); never a pickle. Enough to act with
the policy, and to resume learning with every stored off-policy trajectory."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from policies.ddopg import Ddopg, DdopgConfig
from policies.learning_curve import LearningCurve
from policies.mlp_policy import MlpShape
from policies.trajectory_buffer import TrajectoryBuffer
from sysid.persistence import write_folder

FORMAT = "deft-ddopg/1"


@dataclass(frozen=True)
class SavedDdopg:
    """What a DD-OPG run leaves behind."""

    env: str
    horizon: int
    seed: int
    config: DdopgConfig
    shape: MlpShape
    params: torch.Tensor
    """Flat policy parameters, shape ``(P,)``."""
    buffer: TrajectoryBuffer
    curve: LearningCurve
    total_steps: int

    @classmethod
    def of(cls, agent: Ddopg, env: str, horizon: int) -> SavedDdopg:
        return cls(
            env, horizon, agent.seed, agent.config, agent.shape, agent.params, agent.buffer,
            agent.curve, agent.total_steps,
        )  # fmt: skip


def save_ddopg(saved: SavedDdopg, directory: str | Path) -> Path:
    """Write the learner to ``directory`` atomically."""

    def write(tmp: Path) -> None:
        spec: dict[str, Any] = {
            "format": FORMAT,
            "env": saved.env,
            "horizon": saved.horizon,
            "seed": saved.seed,
            "config": asdict(saved.config),
            "shape": asdict(saved.shape),
            "total_steps": saved.total_steps,
            "curve": {"steps": saved.curve.steps, "returns": saved.curve.returns},
        }
        (tmp / "spec.json").write_text(json.dumps(spec, indent=2))
        save_file({"params": saved.params.contiguous()}, str(tmp / "params.safetensors"))
        steps, policies = saved.buffer.to_frames()
        (tmp / "buffer").mkdir()
        steps.to_parquet(tmp / "buffer" / "steps.parquet", index=False)
        policies.to_parquet(tmp / "buffer" / "policies.parquet", index=False)

    return write_folder(Path(directory), write)


def load_ddopg(directory: str | Path) -> SavedDdopg:
    """Raises ``ValueError`` naming the file that is missing or corrupt."""
    directory = Path(directory)
    path = directory / "spec.json"
    try:
        spec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable DD-OPG spec: {error}") from error
    if spec.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} spec")
    try:
        config = DdopgConfig(**(spec["config"] | {"hidden": tuple(spec["config"]["hidden"])}))
        s = spec["shape"]
        shape = MlpShape(
            s["obs_dim"], s["act_dim"], tuple(s["hidden"]), tuple(s["action_low"]),
            tuple(s["action_high"]),
        )  # fmt: skip
        curve = LearningCurve(list(spec["curve"]["steps"]), list(spec["curve"]["returns"]))
        env, horizon, seed, total = spec["env"], spec["horizon"], spec["seed"], spec["total_steps"]
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from error
    weights = directory / "params.safetensors"
    try:
        params = load_file(str(weights))["params"]
    except (OSError, SafetensorError, KeyError) as error:
        raise ValueError(f"{weights}: unreadable policy parameters: {error}") from error
    if params.shape != (shape.num_params,):
        raise ValueError(f"{weights}: {tuple(params.shape)} parameters, the spec needs "
                         f"({shape.num_params},)")  # fmt: skip
    buffer_dir = directory / "buffer"
    try:
        buffer = TrajectoryBuffer.from_frames(
            pd.read_parquet(buffer_dir / "steps.parquet"),
            pd.read_parquet(buffer_dir / "policies.parquet"),
        )
    except (OSError, pyarrow.ArrowException, ValueError) as error:
        raise ValueError(f"{buffer_dir}: unreadable trajectory buffer: {error}") from error
    return SavedDdopg(
        env, int(horizon), int(seed), config, shape, params, buffer, curve, int(total)
    )
