"""The policy-gradient benchmark's algorithm names, their variants, ablations and seeds.

Algorithm names: ``ddopg``, ``ddopg-pretrained`` (on ``cartpole-lag``), ``reinforce``,
``ppo``, ``trpo``. A DD-OPG variant is written
``ddopg[key=value,...]`` with :class:`~policies.ddopg.DdopgConfig` fields
(``ddopg[n_max=5,optimizer_steps=1]``). An SB3 variant is ``ppo[tuned]`` or ``trpo[tuned]``
(the published settings for the environment, :data:`policies.sb3_baseline.TUNED`) or
``ppo[key=value,...]`` with constructor arguments and ``n_envs``, ``normalize``
(``ppo[n_steps=512,learning_rate=0.001]``). Free of Prefect, so the CLI checks its arguments
before Prefect is imported (Prefect reads its settings, the API URL among them, at import).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from policies.ddopg import DdopgConfig, default_config
from policies.sb3_baseline import TUNED, Sb3Config

ALGORITHMS = ("ddopg", "ddopg-pretrained", "reinforce", "ppo", "trpo")
PRETRAINED = "ddopg-pretrained"
"""DD-OPG that practises on a learned simulator first (:func:`policies.ddopg.pretrained`):
per seed a PR-SSM of ``episodes`` white-noise episodes of the environment's plant
(:func:`policies.plants.learned.identify`), ``pretrain_steps`` simulated steps, then the
real environment; with ``rounds`` > 1 the real learner runs ``round_episodes`` iterations,
the model is refitted with them and the practice repeats. Its curves count the model's data
as real steps. Written ``ddopg-pretrained`` (:data:`PRETRAINING`) or
``ddopg-pretrained[episodes=5,pretrain_steps=2000]``; :data:`MODEL_SETTINGS` change the
PR-SSM's training."""
PRETRAINING = {"episodes": 10, "pretrain_steps": 5_000, "rounds": 1, "round_episodes": 5}
MODEL_SETTINGS = {"subtrajectory_length": "subtrajectory_length", "model_steps": "num_steps"}
"""A setting of the name -> the PR-SSM option it sets; without them the model benchmark's
(``T_sub`` 100 capped at the median recording, 150 Adam steps)."""


def pretraining_settings(algorithm: str) -> dict[str, int]:
    """The :data:`PRETRAINING` and :data:`MODEL_SETTINGS` of a :data:`PRETRAINED` name.

    Raises:
        ValueError: for another name, an unknown setting or a value below 1.
    """
    base, _, rest = algorithm.partition("[")
    if base != PRETRAINED or (rest and not rest.endswith("]")):
        raise ValueError(f"'{algorithm}' is not a {PRETRAINED} variant")
    settings = dict(PRETRAINING)
    known = [*PRETRAINING, *MODEL_SETTINGS]
    for item in filter(None, rest[:-1].split(",")):
        key, _, value = item.partition("=")
        if key not in known or not value.isdigit() or int(value) < 1:
            raise ValueError(
                f"'{algorithm}': {item!r} is not one of {', '.join(known)} set to a "
                "positive integer"
            )
        settings[key] = int(value)
    return settings


def model_options(settings: dict[str, int]) -> dict[str, int]:
    """The PR-SSM options of :func:`pretraining_settings`' result."""
    return {option: settings[key] for key, option in MODEL_SETTINGS.items() if key in settings}


SB3 = ("ppo", "trpo")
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


def ddopg_settings(algorithm: str, env: str) -> dict[str, Any]:
    """What a DD-OPG name runs with on ``env``, for the benchmark's record: its
    configuration, and a :data:`PRETRAINED` name's pretraining settings too."""
    if base_algorithm(algorithm) == PRETRAINED:
        return dataclasses.asdict(ddopg_config("ddopg", env)) | pretraining_settings(algorithm)
    return dataclasses.asdict(ddopg_config(algorithm, env))


def base_algorithm(algorithm: str) -> str:
    """``ppo[tuned]`` -> ``ppo``."""
    return algorithm.partition("[")[0]


def _value(text: str) -> Any:
    """A setting's value: a bool, an int, a float, or the text."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def sb3_config(algorithm: str, env: str) -> Sb3Config:
    """The SB3 configuration an algorithm name stands for on ``env``: ``ppo`` and ``trpo``
    SB3's defaults, ``<algo>[tuned]`` the published one, ``<algo>[k=v,...]`` the defaults with
    those changes.

    Raises:
        ValueError: for an unknown setting, or ``[tuned]`` where none is published.
    """
    base, _, rest = algorithm.partition("[")
    if base not in SB3 or (rest and not rest.endswith("]")):
        raise ValueError(f"unknown algorithm '{algorithm}' (known: {', '.join(ALGORITHMS)})")
    if not rest:
        return Sb3Config(base)
    if rest == "tuned]":
        if (base, env) not in TUNED:
            raise ValueError(
                f"'{algorithm}': no published {base.upper()} settings for {env} "
                "(docs/policies.md: the sweep that would choose them)"
            )
        return TUNED[base, env]
    settings = {
        key: _value(value)
        for key, _, value in (item.partition("=") for item in rest[:-1].split(","))
    }
    n_envs, normalize = settings.pop("n_envs", 1), settings.pop("normalize", False)
    try:
        return Sb3Config(base, settings, n_envs, normalize, source=f"SB3 defaults with {rest[:-1]}")
    except ValueError as error:
        raise ValueError(f"'{algorithm}': {error}") from None


def check_algorithms(algorithms: list[str], envs: list[str]) -> None:
    """Raise ``ValueError`` for a name that is neither an algorithm nor a variant of one on
    every environment of ``envs``."""
    for a in algorithms:
        if base_algorithm(a) == PRETRAINED:
            pretraining_settings(a)
            if envs != ["cartpole-lag"]:
                raise ValueError(f"'{a}' needs a plant behind the environment: --envs cartpole-lag")
        elif base_algorithm(a) in SB3:
            for env in envs:
                sb3_config(a, env)
        elif a not in ALGORITHMS:
            ddopg_config(a)
