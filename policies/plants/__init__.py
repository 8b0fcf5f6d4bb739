"""MuJoCo plants behind one interface, built by name."""

from __future__ import annotations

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


def make_plant(name: str, seed: int = 0) -> Plant:
    """A fresh plant.

    Raises:
        ValueError: for an unknown plant name.
    """
    if name not in PLANTS:
        raise ValueError(f"unknown plant '{name}' (known: {', '.join(PLANTS)})")
    plant: Plant = PLANTS[name](seed)
    return plant


__all__ = ["PLANTS", "Controller", "Plant", "Rollout", "Signal", "make_plant", "run_episode"]
