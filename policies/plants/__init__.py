"""MuJoCo plants behind one interface, built by name."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import cast

from policies.plants.base import Controller, Plant, Rollout, Signal, run_episode
from policies.plants.cartpole_lag import CartpoleLag
from policies.plants.cartpole_latent import CartpoleLatent
from policies.plants.double_integrator import DoubleIntegrator
from policies.plants.gym_pendulum import GymInvertedPendulum
from policies.plants.racecar import RaceCar

PLANTS: dict[
    str, type[CartpoleLag] | type[GymInvertedPendulum] | type[DoubleIntegrator] | type[RaceCar]
] = {
    "cartpole-lag": CartpoleLag,
    "cartpole-latent": CartpoleLatent,
    "inverted-pendulum": GymInvertedPendulum,
    "double-integrator": DoubleIntegrator,
    "racecar": RaceCar,
}


def plant_variant(name: str) -> tuple[str, dict[str, float]]:
    """The plant and its constructor's numeric keywords of a name such as
    ``cartpole-latent[delay_seconds=0.06,damping=0.3]`` (none for a plain name), so that a
    measurement can compare a plant's variants by name.

    Raises:
        ValueError: for an unknown plant, a malformed variant, a keyword the plant does not
            take or a value that is not a number.
    """
    base, bracket, rest = name.partition("[")
    if base not in PLANTS:
        raise ValueError(f"unknown plant '{base}' (known: {', '.join(PLANTS)})")
    if not bracket:
        return base, {}
    if not rest.endswith("]"):
        raise ValueError(f"plant '{name}': a variant is written {base}[key=value,...]")
    numeric = sorted(
        p.name for p in inspect.signature(PLANTS[base]).parameters.values()
        if p.kind is p.KEYWORD_ONLY and p.annotation in (float, "float")
    )  # fmt: skip
    settings: dict[str, float] = {}
    for item in filter(None, rest[:-1].split(",")):
        key, _, value = (part.strip() for part in item.partition("="))
        if key not in numeric:
            takes = ", ".join(numeric) or "no parameters"
            raise ValueError(f"plant '{name}': {base} has no parameter '{key}' (it takes {takes})")
        try:
            settings[key] = float(value)
        except ValueError:
            raise ValueError(f"plant '{name}': {key}={value!r} is not a number") from None
    return base, settings


def make_plant(name: str, seed: int = 0) -> Plant:
    """A fresh plant, by name or variant (:func:`plant_variant`).

    Raises:
        ValueError: for an unknown plant, a malformed variant, or parameters the plant
            refuses.
    """
    base, settings = plant_variant(name)
    build = cast(Callable[..., Plant], PLANTS[base])
    return build(seed, **settings)


__all__ = [
    "PLANTS",
    "Controller",
    "Plant",
    "Rollout",
    "Signal",
    "make_plant",
    "plant_variant",
    "run_episode",
]
