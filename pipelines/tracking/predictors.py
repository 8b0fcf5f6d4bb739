"""What a registered policy-side model computes behind MLflow's pyfunc interface: each
function takes the folder of a saved model and returns ``predict(frame) -> frame``
(:class:`pipelines.tracking.registry.DeftModel` picks one by the artifact's name; the column
layouts are in :mod:`pipelines.tracking.policy_registry` and :mod:`pipelines.flows.train_ddopg`).
Nothing here imports the registry or a flow."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from policies.ddopg_persistence import load_ddopg
from policies.mlp_policy import actions
from policies.persistence import load_dynamics, load_policy


def prefixed(plant_outputs: list[str], prefix: str) -> list[str]:
    return [f"{prefix}.{name}" for name in plant_outputs]


def policy_predictor(folder: str) -> Callable[[pd.DataFrame], pd.DataFrame]:
    policy = load_policy(folder)
    outputs = policy_outputs(folder)

    def predict(frame: pd.DataFrame) -> pd.DataFrame:
        y_cols = prefixed(outputs["outputs"], "y")
        if missing := [c for c in y_cols if c not in frame]:
            raise ValueError(f"policy input lacks columns {missing}")
        controlled = [outputs["outputs"][k] for k in policy.error_index]
        goal_cols = prefixed(controlled, "goal")
        goal = frame[goal_cols].to_numpy() if all(c in frame for c in goal_cols) else None
        y = frame[y_cols].to_numpy(np.float64)
        goals = goal if goal is not None else np.zeros((len(y), len(controlled)))
        u = policy.commands(y, goals)
        return pd.DataFrame(u, columns=prefixed(outputs["inputs"], "u"), index=frame.index)

    return predict


def policy_outputs(folder: str | Path) -> dict[str, list[str]]:
    import json

    channels: dict[str, list[str]] = json.loads((Path(folder) / "channels.json").read_text())
    return channels


def dynamics_predictor(folder: str) -> Callable[[pd.DataFrame], pd.DataFrame]:
    saved = load_dynamics(folder)
    layout = saved.layout

    def predict(frame: pd.DataFrame) -> pd.DataFrame:
        u_cols, y_cols = prefixed(layout["inputs"], "u"), prefixed(layout["outputs"], "y")
        if missing := [c for c in u_cols + y_cols if c not in frame]:
            raise ValueError(f"dynamics input lacks columns {missing}")
        u = torch.as_tensor(frame[u_cols].to_numpy(np.float64))
        y = torch.as_tensor(frame[y_cols].to_numpy(np.float64))
        hy, hu = layout["history_y"], layout["history_u"]
        lag = max(hy, hu)
        # regressors predict y_t from rows < t: append a dummy row to predict after the last
        with torch.no_grad():
            one_step = saved.model.predict_one_step(torch.cat([u, u[-1:]]), torch.cat([y, y[-1:]]))
        dy = y.shape[1]
        mean, std = one_step.mean, one_step.var.sqrt()
        pad = np.full((lag - 1, dy), np.nan)
        columns = {
            f"mean.{c}": np.concatenate([pad[:, k], mean[:, k].numpy()])
            for k, c in enumerate(y_cols)
        }
        columns |= {
            f"std.{c}": np.concatenate([pad[:, k], std[:, k].numpy()]) for k, c in enumerate(y_cols)
        }
        return pd.DataFrame(columns, index=frame.index)

    return predict


def ddopg_predictor(folder: str) -> Callable[[pd.DataFrame], pd.DataFrame]:
    saved = load_ddopg(folder)
    columns = [f"obs.{k}" for k in range(saved.shape.obs_dim)]

    def predict(frame: pd.DataFrame) -> pd.DataFrame:
        if missing := [c for c in columns if c not in frame]:
            raise ValueError(f"policy input lacks columns {missing}")
        states = torch.tensor(frame[columns].to_numpy(np.float64))  # a copy: pandas may share
        with torch.no_grad():
            out = actions(saved.shape, saved.params, states).numpy()
        names = [f"action.{k}" for k in range(saved.shape.act_dim)]
        return pd.DataFrame(out, columns=names, index=frame.index)

    return predict
