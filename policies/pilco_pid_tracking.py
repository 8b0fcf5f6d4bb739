"""PILCO-PID for tracking (thesis Alg. 2 with Sec. 4.2.3-4.2.4 and 4.3.2): the race car
learns to follow its track's target from zero gains.

Each iteration fits PILCO-PID's GP-NARX (:func:`policies.pilco_pid.fit_dynamics`) on
the rollouts cut into windows in their own frames, draws ``K`` training pairs (random 3 s
sub-trajectories of the target, 0.2 m start offsets), optimizes the gains on their summed
expected cost in one batched propagation, and drives the target from the track's start
with the new gains for ``drive_seconds``: that rollout is the next data. The controller
kept is the one whose drive cost least; :func:`lap_test` drives it on a fresh car. The
gains are static, or affine in the measured speed (``TrackingConfig.scheduled``, thesis
eq. 57). :func:`tune_tracking_by_bayesian_optimization` is the model-free baseline with
the same interaction budget.

Shapes: ``K`` pairs, ``H`` steps; errors ``(lateral, heading, speed)``, commands
``(throttle, steering)`` (:mod:`policies.track_following`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from policies.bo_pid import BayesOptResult, Evaluation, bayesian_optimization
from policies.cost import saturating_cost
from policies.pid import GainSchedule, PIDController, PIDStructure, parameter_count
from policies.pilco_pid import HeldPlant, fit_dynamics, gain_scale, optimize_gains
from policies.plants.base import Rollout, run_episode, white_noise_rollouts
from policies.plants.race_track import RaceTrack, TargetTrajectory
from policies.plants.racecar import RaceCar
from policies.propagation import ClosedLoopSetup, predict
from policies.track_following import (
    TrainingPairs,
    frame_windows,
    racecar_structure,
    speed_schedule,
    target_errors,
    training_pairs,
)
from sysid.narx import GPNARX

F64 = torch.float64
ERRORS = (0, 2, 3)
"""The measured outputs the errors are made of (position, heading, speed): ``De = 3``."""


@dataclass(frozen=True)
class TrackingConfig:
    """The tracking problem and its learning budget.

    Args:
        structure: gain structure (gains start at zero).
        error_width: the saturating cost's widths of the lateral (m), heading (rad) and
            speed (m/s) errors, ``Q = diag(1 / width^2)``.
        command_width: of the throttle and steering (rad), ``R``.
        hold: plant periods per controller period (2: 25 Hz).
        history_y: ``L_y`` of the GP-NARX.
        history_u: ``L_u``.
        horizon_seconds: length of the training targets and of the model's data windows.
        pairs: ``K`` training pairs per iteration.
        drive_seconds: each iteration's rollout on the car.
        random_rollouts: white-noise rollouts before the first iteration.
        random_std: std of their commands.
        max_iterations: policy iterations.
        num_inducing: FITC inducing inputs.
        gp_steps: L-BFGS iterations of the GP's hyperparameters.
        policy_steps: L-BFGS iterations of the gains per iteration.
        seed: seeds the car, the random rollouts, the training pairs and the GP.
        scheduled: gains affine in the measured speed
            (:func:`policies.track_following.speed_schedule`, twice the parameters, all
            starting at zero), or static.
    """

    structure: PIDStructure = field(default_factory=racecar_structure)
    error_width: tuple[float, float, float] = (0.3, 0.3, 1.0)
    command_width: tuple[float, float] = (1.0, 0.5)
    hold: int = 2
    history_y: int = 2
    history_u: int = 2
    horizon_seconds: float = 3.0
    pairs: int = 8
    drive_seconds: float = 10.0
    random_rollouts: int = 4
    random_std: float = 0.3
    max_iterations: int = 30
    num_inducing: int = 100
    gp_steps: int = 100
    policy_steps: int = 20
    seed: int = 0
    scheduled: bool = False

    def schedule(self, track: RaceTrack) -> GainSchedule | None:
        """The gain schedule on ``track``, or ``None`` for the static PID."""
        return speed_schedule(track) if self.scheduled else None

    @property
    def weight(self) -> torch.Tensor:
        """``diag(Q, R)`` of eq. 55 on ``(e, u)``."""
        widths = torch.tensor([*self.error_width, *self.command_width], dtype=F64)
        return torch.diag(1 / widths**2)


@dataclass
class TrackingIteration:
    """One policy iteration."""

    theta: list[float]
    predicted_cost: float
    """Mean expected cost per step over the training pairs."""
    experienced_cost: float
    """Mean cost per step of the drive (:func:`drive_cost`)."""
    lateral_rms: float
    """Of the drive, m."""
    rollout: Rollout
    model: GPNARX
    note: str | None = None


@dataclass
class TrackingResult:
    """The whole learning run."""

    rollouts: list[Rollout]
    iterations: list[TrackingIteration] = field(default_factory=list)

    @property
    def interaction_seconds(self) -> float:
        return float(sum(r.seconds for r in self.rollouts))

    @property
    def best(self) -> TrackingIteration:
        """The iteration whose drive cost least."""
        return min(self.iterations, key=lambda it: it.experienced_cost)


@dataclass(frozen=True)
class LapTest:
    """A controller driving ``laps`` laps of the target from the track's start."""

    laps: float
    """Laps driven (arc length along the centre line over its length), up to the ones
    asked for."""
    completed: int
    """Whole laps, at most the ``laps`` asked for."""
    lateral_rms: float
    lateral_max: float
    seconds_off_track: float
    """Time with the car farther than the track's half width from the centre line."""
    lap_time: float | None
    """Mean seconds per lap driven, or ``None`` before a whole lap."""
    terminated: bool
    """The car left the track area (2 m off)."""


def follow(
    plant: HeldPlant, structure: PIDStructure, theta: np.ndarray, target: TargetTrajectory,
    schedule: GainSchedule | None = None,
) -> Rollout:  # fmt: skip
    """Drive ``target`` (sampled at the controller's period) with the PID of gains
    ``theta`` on the errors of :func:`policies.track_following.target_errors`, its gains
    scheduled by ``schedule`` (``theta`` then ``(2 P,)``) or static."""
    goal, error_map = target_errors(target)
    last = len(goal) - 1
    controller = PIDController(
        structure, theta, plant.dt, ERRORS,
        goal=lambda t: goal[min(round(t / plant.dt), last)],
        error_map=lambda t: error_map[min(round(t / plant.dt), last)], schedule=schedule,
    )  # fmt: skip
    return run_episode(plant, controller, seconds=target.t[-1] + plant.dt)


def drive_cost(rollout: Rollout, target: TargetTrajectory, config: TrackingConfig) -> float:
    """Mean saturating cost per step of the drive's errors and commands; the steps it did
    not drive (it left the track area) cost 1 each."""
    goal, error_map = target_errors(target)
    n = len(rollout.t)
    errors = goal[:n] - np.einsum("tij,tj->ti", error_map[:n], rollout.y)
    z = torch.as_tensor(np.concatenate([errors, rollout.u], 1))
    cost = saturating_cost(z, torch.zeros_like(z), config.weight)
    return float((cost.sum() + (len(target.t) - n)) / len(target.t))


def lap_test(
    theta: np.ndarray, config: TrackingConfig, seed: int, laps: int = 3, slack: float = 0.1
) -> tuple[LapTest, Rollout]:
    """``laps`` laps of the target from the track's start on a fresh car seeded by ``seed``,
    given ``slack`` (10 %) more than their time at the target speed; the metrics cover the
    drive up to the end of the last lap (or all of it, if it did not get there)."""
    car = RaceCar(seed)
    plant = HeldPlant(car, config.hold)
    track = car.track
    target = track.target(0.0, (1 + slack) * laps * track.lap_time(), plant.dt)
    rollout = follow(plant, config.structure, theta, target, config.schedule(track))
    s, lateral = track.project(rollout.y[:, 0], rollout.y[:, 1])
    progress = np.unwrap(s / track.length * 2 * math.pi) / (2 * math.pi)
    progress -= progress[0]
    done = np.flatnonzero(progress >= laps)
    end = int(done[0]) + 1 if len(done) else len(progress)
    # a car that left the track at the start may project behind it: no negative laps
    driven, lateral = max(float(progress[end - 1]), 0.0), lateral[:end]
    test = LapTest(
        laps=driven,
        completed=min(int(driven), laps),
        lateral_rms=float(np.sqrt(np.mean(lateral**2))),
        lateral_max=float(np.abs(lateral).max()),
        seconds_off_track=float((np.abs(lateral) > track.half_width).sum() * plant.dt),
        lap_time=end * plant.dt / driven if driven >= 1 else None,
        terminated=rollout.terminated,
    )
    return test, rollout


def tracking_setup(model: GPNARX, car: RaceCar, config: TrackingConfig) -> ClosedLoopSetup:
    """The propagation's problem: the fitted model, the car's limits, the cost, the gains'
    structure and schedule."""
    assert model.posterior is not None
    return ClosedLoopSetup(
        step=model.step(), noise=model.posterior.noise, history_y=config.history_y,
        history_u=config.history_u, structure=config.structure, error_index=ERRORS,
        dt=car.dt * config.hold, limit=torch.as_tensor(car.command_limit, dtype=F64),
        error_weight=config.weight[:3, :3], command_weight=config.weight[3:, 3:],
        schedule=config.schedule(car.track),
    )  # fmt: skip


def draw_pairs(
    car: RaceCar, config: TrackingConfig, count: int, rng: np.random.Generator
) -> TrainingPairs:
    """``count`` training pairs on the car's track (:func:`training_pairs`), at the
    controller's period, with the sensors' noise."""
    return training_pairs(
        car.track, count, rng, seconds=config.horizon_seconds, dt=car.dt * config.hold,
        sensor_var=car.noise**2 / config.hold, history_y=config.history_y,
        history_u=config.history_u,
    )  # fmt: skip


@dataclass(frozen=True)
class PredictedPaths:
    """One iteration's prediction of a batch of targets (thesis Fig. 19), each in its own
    frame: ``(K, H)`` arrays."""

    target_x: NDArray[np.float64]
    target_y: NDArray[np.float64]
    mean_x: NDArray[np.float64]
    mean_y: NDArray[np.float64]
    std_x: NDArray[np.float64]
    std_y: NDArray[np.float64]


def predicted_paths(
    iteration: TrackingIteration, car: RaceCar, config: TrackingConfig, count: int = 4,
    seed: int = 0,
) -> PredictedPaths:  # fmt: skip
    """The positions that ``iteration``'s model predicts under its gains for ``count``
    training pairs drawn with ``seed`` (one batch for every iteration compared); a lost
    pair's later steps are ``inf``."""
    pairs = draw_pairs(car, config, count, np.random.default_rng(seed))
    with torch.no_grad():
        out = predict(
            tracking_setup(iteration.model, car, config), torch.tensor(iteration.theta, dtype=F64),
            torch.as_tensor(pairs.y_window), torch.as_tensor(pairs.u_window),
            torch.as_tensor(pairs.goal), torch.as_tensor(pairs.window_var),
            error_map=torch.as_tensor(pairs.error_map),
        )  # fmt: skip
    # step t's prediction against the target's t-th point, over the target's H points
    target_x = np.stack([t.x for t in pairs.targets])
    target_y = np.stack([t.y for t in pairs.targets])
    steps = target_x.shape[1]
    mean, std = out.y_mean[:, :steps].numpy(), out.y_var[:, :steps].sqrt().numpy()
    return PredictedPaths(target_x, target_y, mean[..., 0], mean[..., 1], std[..., 0],
                          std[..., 1])  # fmt: skip


def run_tracking(
    car: RaceCar,
    config: TrackingConfig,
    callback: Callable[[int, TrackingIteration], None] | None = None,
) -> TrackingResult:
    """Alg. 2 for tracking from zero gains (module docstring)."""
    plant = HeldPlant(car, config.hold)
    rng = np.random.default_rng(config.seed)
    noise = white_noise_rollouts(plant, config.random_rollouts, config.random_std, config.seed)
    result = TrackingResult(rollouts=noise)
    schedule = config.schedule(car.track)
    theta = torch.zeros(parameter_count(config.structure, schedule), dtype=F64)
    drive = car.track.target(0.0, config.drive_seconds, plant.dt)
    for k in range(config.max_iterations):
        model = fit_dynamics(frame_windows(result.rollouts, config.horizon_seconds), config)
        setup = tracking_setup(model, car, config)
        pairs = draw_pairs(car, config, config.pairs, rng)
        start = tuple(torch.as_tensor(a) for a in (pairs.y_window, pairs.u_window,
                                                   pairs.window_var))  # fmt: skip
        theta, predicted, note = optimize_gains(
            setup, theta, start, torch.as_tensor(pairs.goal), config.policy_steps,  # type: ignore[arg-type]
            error_map=torch.as_tensor(pairs.error_map),
        )  # fmt: skip
        rollout = follow(plant, config.structure, theta.numpy(), drive, schedule)
        result.rollouts.append(rollout)
        _, lateral = car.track.project(rollout.y[:, 0], rollout.y[:, 1])
        iteration = TrackingIteration(
            theta=theta.tolist(),
            predicted_cost=predicted,
            experienced_cost=drive_cost(rollout, drive, config),
            lateral_rms=float(np.sqrt(np.mean(lateral**2))),
            rollout=rollout,
            model=model,
            note="; ".join(n for n in (model.fit_note, note) if n) or None,
        )
        result.iterations.append(iteration)
        if callback is not None:
            callback(k, iteration)
    return result


def tune_tracking_by_bayesian_optimization(
    car: RaceCar, config: TrackingConfig, seconds: float, bound: float = 2.0
) -> BayesOptResult:
    """The model-free baseline on the track: Bayesian optimization
    (:func:`policies.bo_pid.bayesian_optimization`) of the same gains, static or scheduled,
    each candidate driven like one of PILCO-PID's iterations (``drive_seconds`` of the
    target from the track's start) and judged by its :func:`drive_cost`, until the drives
    have spent ``seconds`` on the car (PILCO-PID's interaction time, its white-noise rollouts
    included). A drive never counts as a success: the lap test judges the best one."""
    plant = HeldPlant(car, config.hold)
    schedule = config.schedule(car.track)
    limit = torch.as_tensor(car.command_limit, dtype=F64)
    scale = gain_scale(config.structure, limit, config.weight[:3, :3], schedule is not None)
    drive = car.track.target(0.0, config.drive_seconds, plant.dt)

    def evaluate(theta: np.ndarray) -> Evaluation:
        rollout = follow(plant, config.structure, theta, drive, schedule)
        return Evaluation(theta.tolist(), drive_cost(rollout, drive, config), False, rollout)

    return bayesian_optimization(
        evaluate, scale, seed=config.seed, initial=config.random_rollouts,
        spent=lambda result: result.interaction_seconds >= seconds, bound=bound,
    )  # fmt: skip
