"""PILCO-PID (thesis Alg. 2): tune a multivariate PID from zero gains with a GP-NARX model.

Random rollouts with white-noise commands, then per iteration: fit the GP on every rollout
so far (output differences, standardized data, FITC type-II maximum likelihood), optimize
the gains by L-BFGS on the expected saturating cost of the moment-matched closed loop
(:mod:`policies.propagation`), run them on the plant, add the rollout; stop when an episode
runs its full length without hitting a safety limit (and, where configured, ends settled at
the goal).

The controller runs every ``hold`` plant periods (the model's period, 25 Hz on
``cartpole-lag``'s 100 Hz): the command is held, and the mean of the interval's measurements
closes the loop and is what the model learns from. That is the thesis' down-sampling with a
low-pass filter, done causally so the controller sees what the model predicts; it halves the
sensor noise, which in the NARX regressors biased the fitted closed-loop damping (on the
last sample alone, 1 of 5 benchmark seeds balanced; noise-free, 2 of 2). The plant clips
commands to its limits, and the prediction propagates that clip.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from policies.cost import saturating_cost
from policies.pid import PIDController, PIDStructure, pid_feedback
from policies.plants import plant_variant
from policies.plants.base import Plant, Rollout, Signal, run_episode, white_noise_rollouts
from policies.propagation import ClosedLoopPrediction, ClosedLoopSetup, predict
from sysid.closed_loop import LinearFeedback
from sysid.msgp import MSGP
from sysid.narx import GPNARX

F64 = torch.float64


@dataclass(frozen=True)
class PilcoPidConfig:
    """The problem and the learning budget.

    Args:
        structure: gain structure (``theta`` starts at zero).
        error_index: controlled outputs (``De``).
        error_weight: diagonal of ``Q`` (eq. 55), ``(De,)``.
        command_weight: diagonal of ``R``, ``(Du,)``.
        hold: plant periods per controller period.
        history_y: ``L_y`` of the GP-NARX model.
        history_u: ``L_u``.
        horizon_seconds: prediction horizon of the policy optimization.
        random_rollouts: white-noise rollouts before the first iteration.
        random_std: std of the white-noise commands.
        max_iterations: policy iterations after the random rollouts.
        num_inducing: FITC inducing inputs.
        gp_steps: L-BFGS iterations of the GP hyperparameters.
        policy_steps: L-BFGS iterations of the gains per iteration.
        model: ``gp-narx`` (PILCO's, trained on one-step errors) or ``msgp`` (that GP-NARX
            refined on the rollouts' closed-loop trajectories, :func:`fit_dynamics`).
        msgp_steps: the most Adam steps of MSGP's trajectory loss per iteration.
        msgp_window: controller steps per stretch MSGP's loss predicts (2 s at 25 Hz).
        seed: seeds the random commands and the GP's inducing inputs.
    """

    structure: PIDStructure
    error_index: tuple[int, ...]
    error_weight: tuple[float, ...]
    command_weight: tuple[float, ...]
    hold: int = 1
    history_y: int = 2
    history_u: int = 2
    horizon_seconds: float = 10.0
    random_rollouts: int = 4
    random_std: float = 1.0
    max_iterations: int = 8
    num_inducing: int = 100
    gp_steps: int = 100
    policy_steps: int = 30
    model: str = "gp-narx"
    msgp_steps: int = 100
    msgp_window: int = 50
    success: str = "balanced"
    """``balanced``: the episode ran its full length within the safety limits (the thesis'
    criterion); ``settled``: also ended at the goal (:func:`settled`)."""
    seed: int = 0


class HeldPlant:
    """A plant driven every ``hold`` periods: the command is held, the mean of the interval's
    ``hold`` measurements returned (the controller's and the model's sampling; a boxcar
    anti-aliasing filter, so the noise std drops by ``sqrt(hold)``)."""

    def __init__(self, plant: Plant, hold: int) -> None:
        self.plant, self.hold = plant, hold
        self.name = plant.name
        self.dt = plant.dt * hold
        self.episode_seconds = plant.episode_seconds
        self.inputs: tuple[Signal, ...] = plant.inputs
        self.outputs: tuple[Signal, ...] = plant.outputs
        self.command_limit = plant.command_limit

    def reset(self, initial_state: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        return self.plant.reset(initial_state)

    def step(self, command: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
        measured = []
        for _ in range(self.hold):
            y, stop = self.plant.step(command)
            measured.append(y)
            if stop:
                break
        return np.mean(measured, axis=0), stop


@dataclass
class Iteration:
    """One policy iteration."""

    theta: list[float]
    predicted_cost: float
    """Mean expected cost per step over the horizon."""
    experienced_cost: float
    """Mean cost per step of the rollout over the horizon (steps after a fall cost 1)."""
    rollout_seconds: float
    success: bool
    """See :func:`succeeded`."""
    prediction: ClosedLoopPrediction
    rollout: Rollout
    jitter: float
    """Relative jitter the GP's factorization needed (reported, never silent)."""
    model: GPNARX
    """The dynamics model the gains were optimized on."""
    note: str | None = None
    """The model training's restarts (:attr:`GPNARX.fit_note`) and why the policy search
    stopped early (a non-finite cost, say), if either happened."""


@dataclass
class PilcoPidResult:
    """The whole learning run."""

    rollouts: list[Rollout] = field(default_factory=list)
    iterations: list[Iteration] = field(default_factory=list)
    gains: list[NDArray[np.float64] | None] = field(default_factory=list)
    """Per rollout the gains that drove it, ``None`` for a random (or given) one."""

    @property
    def interaction_seconds(self) -> float:
        return float(sum(r.seconds for r in self.rollouts))

    @property
    def success(self) -> bool:
        return bool(self.iterations) and self.iterations[-1].success


class ModelBudget(Protocol):
    """What PILCO-PID's GP-NARX takes from a configuration (:class:`PilcoPidConfig`, or the
    tracking loop's :class:`policies.pilco_pid_tracking.TrackingConfig`)."""

    @property
    def history_u(self) -> int: ...
    @property
    def history_y(self) -> int: ...
    @property
    def num_inducing(self) -> int: ...
    @property
    def gp_steps(self) -> int: ...
    @property
    def seed(self) -> int: ...


def fit_dynamics(
    rollouts: list[Rollout],
    config: ModelBudget,
    feedbacks: list[LinearFeedback | None] | None = None,
    model: str = "gp-narx",
    msgp_steps: int = 100,
    msgp_window: int = 50,
) -> GPNARX:
    """GP-NARX on output differences from every rollout, in physical units: a least-squares
    linear part, the GP on its residual (standardized inside), PILCO's curbs.

    With ``model="msgp"`` (thesis Sec. 7.1.4) that GP-NARX starts an MSGP of the same
    structure, trained on the rollouts' trajectories, each in closed loop under the PID that
    drove it (``feedbacks``, :func:`rollout_feedback`; ``None``: its recorded commands), over
    stretches of ``msgp_window`` steps; its validation on the newest rollouts keeps the
    better of the two by the closed-loop free-simulation error (:class:`sysid.msgp.MSGP`).
    The result is the chosen model as a one-step GP-NARX in units; its :attr:`fit_note`
    says which was chosen.
    """
    lag = max(config.history_u, config.history_y)
    chosen = [k for k, r in enumerate(rollouts) if len(r.t) > lag]
    recordings = [(torch.as_tensor(rollouts[k].u), torch.as_tensor(rollouts[k].y)) for k in chosen]
    if not recordings:
        raise ValueError("no rollout is longer than the model's history")
    if model == "gp-narx":
        narx = dynamics_model(config)
        narx.fit(recordings)
        return narx
    if model != "msgp":
        raise ValueError(f"unknown dynamics model '{model}' (known: gp-narx, msgp)")
    msgp = MSGP(
        config.history_u, config.history_y, num_inducing=config.num_inducing,
        num_steps=msgp_steps, init_steps=config.gp_steps, seed=config.seed, window=msgp_window,
        narx_options=DYNAMICS_STRUCTURE | CURBS,
    )  # fmt: skip
    policies = None if feedbacks is None else [feedbacks[k] for k in chosen]
    try:
        msgp.fit(recordings, policies=policies)
    except FloatingPointError as error:  # the trajectory loss diverged: the GP-NARX of all
        narx = dynamics_model(config)
        narx.fit(recordings)
        narx.origin = f"MSGP training failed ({error}); gp-narx kept"
        return narx
    return msgp.as_narx()


def rollout_feedback(theta: NDArray[np.float64], config: PilcoPidConfig, dt: float,
                     output_dim: int, limit: NDArray[np.float64]) -> LinearFeedback:  # fmt: skip
    """The PID ``theta`` that drove a rollout, as the loop MSGP's training replays: eqs.
    35-41 with the zero goal, clipped at the plant's ``limit``, the same at every step."""
    return pid_feedback(
        config.structure, torch.as_tensor(theta, dtype=F64), config.error_index, output_dim, dt,
        torch.zeros(len(config.error_index), dtype=F64), torch.as_tensor(limit, dtype=F64),
    )  # fmt: skip


DYNAMICS_STRUCTURE = {"target": "change", "linear": True, "standardize": True}
"""PILCO-PID's GP-NARX options (thesis Sec. 4.3.1), also what a saved model is loaded with."""
CURBS = {"snr_max": 500.0, "lengthscale_max": 100.0}
"""PILCO's hyperparameter curbs on that GP-NARX (appendix B.1.1 (ii))."""


def dynamics_model(config: ModelBudget) -> GPNARX:
    """The untrained GP-NARX of :func:`fit_dynamics`."""
    return GPNARX(
        config.history_u, config.history_y, num_inducing=config.num_inducing,
        num_steps=config.gp_steps, seed=config.seed,
        **(DYNAMICS_STRUCTURE | CURBS),  # type: ignore[arg-type]
    )  # fmt: skip


def closed_loop_setup(model: GPNARX, plant: HeldPlant, config: PilcoPidConfig) -> ClosedLoopSetup:
    if model.posterior is None:
        raise RuntimeError("closed_loop_setup before the model is fitted")
    return ClosedLoopSetup(
        step=model.step(),
        noise=model.posterior.noise,
        history_y=config.history_y,
        history_u=config.history_u,
        structure=config.structure,
        error_index=config.error_index,
        dt=plant.dt,
        limit=torch.as_tensor(plant.command_limit, dtype=F64),
        error_weight=torch.diag(torch.tensor(config.error_weight, dtype=F64)),
        command_weight=torch.diag(torch.tensor(config.command_weight, dtype=F64)),
    )


def _start(rollouts: list[Rollout], config: PilcoPidConfig) -> tuple[Tensor, Tensor, Tensor]:
    """The start the plant resets to, as seen in the rollouts: mean and variance of the first
    measurement, held over the window; commands zero."""
    first = np.array([r.y[0] for r in rollouts])
    y0 = torch.as_tensor(first.mean(0), dtype=F64)
    var = torch.as_tensor(first.var(0) + 1e-12, dtype=F64)
    du = rollouts[0].u.shape[1]
    return y0.repeat(config.history_y, 1), torch.zeros(config.history_u - 1, du, dtype=F64), var


def gain_scale(
    structure: PIDStructure, limit: Tensor, error_weight: Tensor, scheduled: bool = False
) -> Tensor:
    """A natural unit per gain, so that optimizers see parameters of order one: the gain that
    turns an error of the cost's width ``1/sqrt(Q)`` (over 1 s for I, per 0.1 s for D) into
    the command limit ``(Du,)``; ``error_weight`` is ``Q`` ``(De, De)``. ``scheduled``
    gains (:class:`policies.pid.GainSchedule`) repeat it for their slopes: the schedule's
    sigma spans about ``[-1, 1]``, so the same units hold."""
    width = 1 / error_weight.diagonal().sqrt()
    de = width.shape[0]
    scales = []
    for _, row, col in structure.entries:
        kind, error = divmod(col, de)
        per = {0: 1.0, 1: 1.0, 2: 0.1}[kind]  # P, I (per second), D (times 0.1 s)
        scales.append(float(limit[row]) / float(width[error]) * per)
    return torch.tensor(scales * (2 if scheduled else 1), dtype=F64)


def optimize_gains(
    setup: ClosedLoopSetup,
    theta: Tensor,
    start: tuple[Tensor, Tensor, Tensor],
    goal: Tensor,
    steps: int,
    error_map: Tensor | None = None,
) -> tuple[Tensor, float, str | None]:
    """L-BFGS on the mean expected cost per step (in :func:`gain_scale` units), over every
    pair when ``start``, ``goal`` and ``error_map`` hold ``K`` (:func:`predict`); a step that
    produces NaN or a failed factorization ends the search at the best finite gains.

    Returns:
        The gains, their mean expected cost, and why the search stopped early (or ``None``).
    """
    y_window, u_window, var = start
    scale = gain_scale(setup.structure, setup.limit, setup.error_weight, setup.schedule is not None)
    params = (theta / scale).clone().requires_grad_(True)
    optimizer = torch.optim.LBFGS(
        [params], lr=1.0, max_iter=steps, history_size=20, line_search_fn="strong_wolfe"
    )
    best: tuple[Tensor, float] = (theta.clone(), math.inf)

    def closure() -> Tensor:
        nonlocal best
        optimizer.zero_grad()
        loss = predict(
            setup, params * scale, y_window, u_window, goal, var, error_map=error_map
        ).cost.mean()
        if not torch.isfinite(loss):
            raise FloatingPointError("expected cost is not finite")
        loss.backward()  # type: ignore[no-untyped-call]
        if float(loss.detach()) < best[1]:
            best = ((params * scale).detach().clone(), float(loss.detach()))
        return loss

    try:
        optimizer.step(closure)  # type: ignore[no-untyped-call]
    except (FloatingPointError, ValueError, RuntimeError) as error:  # LinAlgError included
        # keep the best finite gains seen, and say so; never a NaN controller
        return best[0], best[1], f"policy search stopped early: {error}"
    return best[0], best[1], None


def rollout_cost(rollout: Rollout, config: PilcoPidConfig, steps: int) -> float:
    """Mean cost per step of eq. 55 over ``steps`` controller steps (a fall costs 1 after)."""
    y = torch.as_tensor(rollout.y[1:, list(config.error_index)])
    u = torch.as_tensor(rollout.u[:-1])
    weight = torch.diag(torch.tensor(config.error_weight + config.command_weight, dtype=F64))
    costs = saturating_cost(
        torch.cat([-y, u], 1), torch.zeros(y.shape[1] + u.shape[1], dtype=F64), weight
    )
    values = costs[:steps].tolist()
    values += [1.0] * (steps - len(values))
    return float(np.mean(values))


def succeeded(rollout: Rollout, config: PilcoPidConfig, goal: NDArray[np.float64]) -> bool:
    """The configured success criterion (``config.success``)."""
    if config.success == "balanced":
        return not rollout.terminated
    return settled(rollout, config, goal)


def settled(rollout: Rollout, config: PilcoPidConfig, goal: NDArray[np.float64]) -> bool:
    """The episode ran its full length and its last tenth stayed within the cost's widths
    ``1/sqrt(Q)`` of the goal (RMS per controlled output): balanced, not merely bounded."""
    if rollout.terminated:
        return False
    tail = rollout.y[-max(1, len(rollout.t) // 10) :, list(config.error_index)] - goal
    width = 1 / np.sqrt(np.array(config.error_weight))
    return bool(np.all(np.sqrt((tail**2).mean(0)) < width))


def check_problem(plant: Plant, config: PilcoPidConfig) -> None:
    """Raises ``ValueError`` when the gain structure or the controlled outputs do not fit."""
    structure = config.structure
    if structure.num_inputs != len(plant.inputs):
        raise ValueError(
            f"gain structure {structure.names} drives {structure.num_inputs} command(s); "
            f"plant '{plant.name}' has {len(plant.inputs)}"
        )
    if len(config.error_index) != structure.num_errors or any(
        not 0 <= k < len(plant.outputs) for k in config.error_index
    ):
        raise ValueError(
            f"gain structure {structure.names} controls {structure.num_errors} error(s) on "
            f"outputs {config.error_index}; plant '{plant.name}' measures "
            f"{[s.name for s in plant.outputs]}"
        )


def random_rollouts(held: HeldPlant, config: PilcoPidConfig) -> list[Rollout]:
    """The white-noise rollouts that start the loop (seeded by ``config.seed``)."""
    return white_noise_rollouts(held, config.random_rollouts, config.random_std, config.seed)


def run_pilco_pid(
    plant: Plant,
    config: PilcoPidConfig,
    *,
    theta: NDArray[np.float64] | None = None,
    rollouts: list[Rollout] | None = None,
    model: GPNARX | None = None,
    callback: Callable[[int, Iteration], None] | None = None,
) -> PilcoPidResult:
    """Alg. 2 from zero gains (or ``theta``), starting with random rollouts unless earlier
    ``rollouts`` are given; with ``model`` the first iteration optimizes on it (a registered
    model trained on those rollouts) instead of fitting one.

    Raises:
        ValueError: when the gain structure does not fit the plant.
    """
    check_problem(plant, config)
    held = HeldPlant(plant, config.hold)
    result = PilcoPidResult(rollouts=list(rollouts or []) or random_rollouts(held, config))
    result.gains = [None] * len(result.rollouts)
    gains = torch.zeros(config.structure.num_parameters, dtype=F64)
    if theta is not None:
        gains = torch.as_tensor(theta, dtype=F64)
    steps = round(config.horizon_seconds / held.dt)
    goal = torch.zeros(steps, len(config.error_index), dtype=F64)
    given = model
    for k in range(config.max_iterations):
        if k == 0 and given is not None:
            model = given
        else:
            feedbacks = [
                None if g is None
                else rollout_feedback(g, config, held.dt, len(plant.outputs), held.command_limit)
                for g in result.gains
            ]  # fmt: skip
            model = fit_dynamics(result.rollouts, config, feedbacks, config.model,
                                 config.msgp_steps, config.msgp_window)  # fmt: skip
        setup = closed_loop_setup(model, held, config)
        start = _start(result.rollouts, config)
        gains, predicted, note = optimize_gains(setup, gains, start, goal, config.policy_steps)
        with torch.no_grad():
            prediction = predict(setup, gains, *start[:2], goal, start[2])
        controller = PIDController(config.structure, gains.numpy(), held.dt, config.error_index)
        rollout = run_episode(held, controller)  # the plant clips
        result.rollouts.append(rollout)
        result.gains.append(gains.numpy().copy())
        iteration = Iteration(
            theta=gains.tolist(),
            predicted_cost=predicted,
            experienced_cost=rollout_cost(rollout, config, steps),
            rollout_seconds=rollout.seconds,
            success=succeeded(rollout, config, goal[-1].numpy()),
            prediction=prediction,
            rollout=rollout,
            jitter=model.last_jitter,
            model=model,
            note="; ".join(n for n in (model.fit_note, note) if n) or None,
        )
        result.iterations.append(iteration)
        if callback is not None:
            callback(k, iteration)
        if iteration.success:
            break
    return result


def default_config(plant: str, seed: int = 0) -> PilcoPidConfig:
    """The thesis' problem on ``cartpole-lag`` and ``cartpole-latent`` (Sec. 4.3.1: PID on
    the cart position, PD on the pole angle, eq. 55's Q and R, 25 Hz model, 10 s horizon, 4
    random rollouts), and a PD on the ``double-integrator`` test plant; a plant's variants
    (:func:`policies.plants.plant_variant`) have its problem.

    Raises:
        ValueError: for an unknown plant or one without a default problem.
    """
    plant = plant_variant(plant)[0]  # a variant has its plant's problem
    if plant in ("cartpole-lag", "cartpole-latent", "inverted-pendulum"):
        from policies.pid import cartpole_structure

        hold = 1 if plant == "inverted-pendulum" else 4  # all then run at 25 Hz
        return PilcoPidConfig(
            cartpole_structure(), (0, 1), (1 / 0.2**2, 1 / 0.02**2), (1 / 0.4**2,),
            hold=hold, history_y=4, history_u=6, horizon_seconds=10.0, seed=seed,
        )  # fmt: skip
    if plant == "double-integrator":
        pd = PIDStructure(1, 1, (("Kp", 0, 0), ("Kd", 0, 2)))
        return PilcoPidConfig(
            pd, (0,), (1 / 0.5**2,), (1 / 2.0**2,), horizon_seconds=5.0, max_iterations=4,
            num_inducing=50, gp_steps=50, policy_steps=20, success="settled", seed=seed,
        )  # fmt: skip
    raise ValueError(f"no PILCO-PID problem defined for plant '{plant}'")
