"""How well PILCO-PID's one-step GP-NARX predicts a plant it was fitted on: its one-step
error against its free-simulation error on white-noise rollouts it has not seen; and how
many PIDs of the cart-pole problem's structure balance the plant at all (its PID reach).

A plant with hidden dynamics (a delay, an actuator's own states) shows a free-simulation
error far above what its one-step error suggests: training on one-step errors fits the
next sample from noisy measured lags, and the errors of the fed-back predictions compound
(the thesis' case for MSGP and PR-SSM, Sec. 7.1.4 and 7.2.2).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from policies.pid import PIDController
from policies.pilco_pid import HeldPlant, default_config, fit_dynamics, random_rollouts
from policies.plants import make_plant, plant_variant, run_episode

TEST_SEED_OFFSET = 1000
"""The held-out rollouts come from the plant and the white noise of ``seed + 1000``."""
CARTPOLES = ("cartpole-lag", "cartpole-latent")
REACH_BOX = ((-5.0, 0.0), (-0.5, 0.5), (-3.0, 0.5), (-80.0, -5.0), (-10.0, 0.0))
"""Where :func:`pid_reach` draws ``(Kp_x, Ki_x, Kd_x, Kp_theta, Kd_theta)`` from, uniformly:
a box around every gain PILCO-PID found on cartpole-lag (``bench/pilco-pid*.json``)."""


@dataclass(frozen=True)
class PredictionErrors:
    """Per output of the plant, in its units, over the held-out rollouts' samples after the
    model's first ``L`` (pooled)."""

    one_step_rmse: list[float]
    free_simulation_rmse: list[float]
    """From the first ``L`` measured outputs of each held-out rollout to its end, fed the
    recorded commands."""
    train_steps: list[int]
    """Controller steps of each training rollout."""
    test_steps: list[int]
    fit_seconds: float


def prediction_errors(plant_name: str, seed: int) -> PredictionErrors:
    """Fit PILCO-PID's GP-NARX on the plant's white-noise rollouts of ``seed`` (its first
    iteration's data) and score it on those of ``seed + TEST_SEED_OFFSET``.

    Raises:
        ValueError: for a plant without a PILCO-PID problem, or rollouts too short for the
            model's history.
    """
    config = default_config(plant_name, seed)
    train = random_rollouts(HeldPlant(make_plant(plant_name, seed), config.hold), config)
    test_seed = seed + TEST_SEED_OFFSET
    test_config = dataclasses.replace(config, seed=test_seed)
    test = random_rollouts(HeldPlant(make_plant(plant_name, test_seed), config.hold), test_config)
    started = time.perf_counter()
    model = fit_dynamics(train, config)
    fit_seconds = time.perf_counter() - started
    lag = model.lag
    one_step: list[NDArray[np.float64]] = []
    free: list[NDArray[np.float64]] = []
    with torch.no_grad():
        for rollout in test:
            if len(rollout.t) <= lag:
                continue
            u, y = torch.as_tensor(rollout.u), torch.as_tensor(rollout.y)
            one_step.append((model.predict_one_step(u, y).mean - y[lag:]).numpy())
            free.append((model.simulate(u, y[:lag]).mean[lag:] - y[lag:]).numpy())
    if not free:
        raise ValueError(f"no held-out rollout of '{plant_name}' is longer than {lag} steps")

    def rmse(errors: list[NDArray[np.float64]]) -> list[float]:
        return np.sqrt((np.concatenate(errors) ** 2).mean(0)).tolist()  # type: ignore[no-any-return]

    return PredictionErrors(
        rmse(one_step), rmse(free), [len(r.t) for r in train], [len(r.t) for r in test],
        fit_seconds,
    )  # fmt: skip


@dataclass(frozen=True)
class PidReach:
    """Random PIDs of the cart-pole problem on one plant seed."""

    samples: int
    balanced: int
    """How many held the pole within the limits for the whole episode."""
    longest_seconds: float
    median_seconds: float
    """Of the episodes' lengths (a balanced one lasts the episode)."""
    example: list[float] | None
    """The first balanced gains, ``(Kp_x, Ki_x, Kd_x, Kp_theta, Kd_theta)``."""


def pid_reach(plant_name: str, seed: int, samples: int = 400) -> PidReach:
    """Draw ``samples`` gains from :data:`REACH_BOX` (seeded by ``seed``) and run each once
    on the plant of ``seed``, at PILCO-PID's controller rate: a plant with few balancing
    PIDs leaves a policy search little to find, however good its model.

    Raises:
        ValueError: for a plant other than a cart-pole (:data:`CARTPOLES`) or its variant.
    """
    if plant_variant(plant_name)[0] not in CARTPOLES:
        raise ValueError(f"PID reach is measured on {' and '.join(CARTPOLES)}, not '{plant_name}'")
    config = default_config(plant_name, seed)
    held = HeldPlant(make_plant(plant_name, seed), config.hold)
    low, high = np.array(REACH_BOX).T
    rng = np.random.default_rng(seed)
    seconds, example = [], None
    for _ in range(samples):
        gains = low + (high - low) * rng.random(len(low))
        rollout = run_episode(
            held, PIDController(config.structure, gains, held.dt, config.error_index)
        )
        seconds.append(rollout.seconds)
        if example is None and rollout.seconds >= held.episode_seconds - held.dt / 2:
            example = gains.tolist()
    balanced = sum(s >= held.episode_seconds - held.dt / 2 for s in seconds)
    return PidReach(samples, int(balanced), max(seconds), float(np.median(seconds)), example)
