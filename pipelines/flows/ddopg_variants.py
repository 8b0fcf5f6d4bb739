"""The policy-gradient benchmark's algorithm names, DD-OPG variants, ablations and seeds.

Algorithm names: ``ddopg``, ``reinforce``, ``ppo``; a DD-OPG variant is written
``ddopg[key=value,...]`` with :class:`~policies.ddopg.DdopgConfig` fields
(``ddopg[n_max=5,optimizer_steps=1]``). Free of Prefect, so the CLI checks its arguments
before Prefect is imported (Prefect reads its settings, the API URL among them, at import).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from policies.ddopg import DdopgConfig, default_config

ALGORITHMS = ("ddopg", "reinforce", "ppo")
THESIS_SEEDS = (404, 931, 159, 380, 858, 708, 16, 448, 136, 989)
ABLATIONS: dict[str, list[str]] = {
    # Fig. 32: memory N_max, with one gradient step and with full optimization; REINFORCE
    "nmax": [
        f"ddopg[n_max={n}{',optimizer_steps=1' if one else ''}]"
        for n in (5, 20, 50)
        for one in (True, False)
    ]
    + ["reinforce"],
    "sigma": [f"ddopg[sigma={s}]" for s in (0.25, 0.5, 1.0, 2.0)],  # Fig. 33
    "temperature": [f"ddopg[temperature={t}]" for t in (0.01, 0.1, 0.5, 2.0)],  # Fig. 34
}


def ddopg_config(algorithm: str, env: str = "cartpole") -> DdopgConfig:
    """The configuration an algorithm name stands for on ``env`` (``ddopg``: the
    environment's default, ``ddopg[k=v,...]``: with those changes).

    Raises:
        ValueError: for an unknown field or a malformed value.
    """
    config = default_config(env)
    if algorithm == "ddopg":
        return config
    if not (algorithm.startswith("ddopg[") and algorithm.endswith("]")):
        raise ValueError(f"unknown algorithm '{algorithm}' (known: {', '.join(ALGORITHMS)})")
    changes: dict[str, Any] = {}
    for item in algorithm[6:-1].split(","):
        key, _, value = item.partition("=")
        if key not in DdopgConfig.__dataclass_fields__ or key == "hidden":
            raise ValueError(f"'{algorithm}': DD-OPG has no setting '{key}'")
        kind = type(getattr(config, key))
        try:
            changes[key] = kind(value)
        except ValueError as error:
            raise ValueError(f"'{algorithm}': {key}={value!r} is not a {kind.__name__}") from error
    return dataclasses.replace(config, **changes)


def split_algorithms(text: str) -> list[str]:
    """Split a comma-separated list at the commas outside ``[...]``."""
    names, depth, current = [], 0, ""
    for char in text:
        depth += {"[": 1, "]": -1}.get(char, 0)
        if char == "," and depth == 0:
            names.append(current.strip())
            current = ""
        else:
            current += char
    names.append(current.strip())
    return [n for n in names if n]


def check_algorithms(algorithms: list[str]) -> None:
    """Raise ``ValueError`` for a name that is neither an algorithm nor a DD-OPG variant."""
    for a in algorithms:
        if a not in ALGORITHMS:
            ddopg_config(a)
