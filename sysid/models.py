"""The dynamics models the benchmark knows, built by name with one default configuration."""

from __future__ import annotations

from typing import Protocol

from sysid.arx import ARX
from sysid.evaluate import Simulator
from sysid.gp.sparse import Callback
from sysid.msgp import MSGP
from sysid.narx import GPNARX
from sysid.prssm import PRSSM
from sysid.simulate import Recording


class SysidModel(Simulator, Protocol):
    """A model trained on normalized recordings and simulated freely."""

    def fit(
        self, recordings: list[Recording], *, callback: Callback | None = None
    ) -> list[float]: ...


MODEL_NAMES = ("arx", "gp-narx", "msgp", "prssm")


def make_model(name: str, history_u: int, history_y: int, *, seed: int) -> SysidModel:
    """A fresh model with the default configuration.

    Raises:
        ValueError: for an unknown model name.
    """
    if name == "arx":
        return ARX(history_u, history_y)
    if name == "gp-narx":
        return GPNARX(history_u, history_y, num_inducing=100, num_steps=300, seed=seed)
    if name == "msgp":
        return MSGP(history_u, history_y, num_inducing=100, num_steps=50, lr=0.01, seed=seed)
    if name == "prssm":
        # Tables 5 and 6; Dx and T_sub (the problem-specific two) follow from the data
        window = max(history_u, history_y)
        return PRSSM(window, latent_dim=None, subtrajectory_length=None, seed=seed)
    raise ValueError(f"unknown model '{name}' (known: {', '.join(MODEL_NAMES)})")
