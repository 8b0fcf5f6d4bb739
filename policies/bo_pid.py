"""The model-free baseline: Bayesian optimization of the same gains directly on plant rollouts
(BoTorch: a GP on the experienced cost, log expected improvement), with the budget counted
as in PILCO-PID: every rollout, its interaction seconds, and the same success criterion
(:func:`policies.pilco_pid.succeeded`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray

from policies.pid import PIDController
from policies.pilco_pid import (
    HeldPlant,
    PilcoPidConfig,
    gain_scale,
    rollout_cost,
    succeeded,
)
from policies.plants.base import Plant, Rollout, run_episode
from sysid.reproducible import generators_restored

F64 = torch.float64


@dataclass
class Evaluation:
    theta: list[float]
    cost: float
    """Mean cost per step over the horizon (eq. 55), as PILCO-PID's experienced cost."""
    success: bool
    rollout: Rollout


@dataclass
class BayesOptResult:
    evaluations: list[Evaluation] = field(default_factory=list)

    @property
    def interaction_seconds(self) -> float:
        return float(sum(e.rollout.seconds for e in self.evaluations))

    @property
    def rollouts_to_success(self) -> int | None:
        """Rollouts up to and including the first success (``None``: none succeeded)."""
        for k, e in enumerate(self.evaluations, start=1):
            if e.success:
                return k
        return None


# it seeds torch's global generator: the caller's state is put back
@generators_restored()
def bayesian_optimization(
    evaluate: Callable[[NDArray[np.float64]], Evaluation],
    scale: torch.Tensor,
    *,
    seed: int,
    initial: int,
    spent: Callable[[BayesOptResult], bool],
    bound: float = 2.0,
) -> BayesOptResult:
    """Minimize ``evaluate``'s experienced cost over gains ``theta = x * scale`` with ``x``
    in ``[-bound, bound]`` natural units (``scale`` ``(P,)``): ``initial`` scrambled Sobol
    points first, then one log-expected-improvement candidate at a time, until ``spent`` or
    the first success."""
    from botorch.acquisition.analytic import LogExpectedImprovement
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms import Normalize, Standardize
    from botorch.optim.optimize import optimize_acqf
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from torch.quasirandom import SobolEngine

    dim = int(scale.shape[0])
    bounds = torch.stack([-bound * torch.ones(dim, dtype=F64), bound * torch.ones(dim, dtype=F64)])
    result = BayesOptResult()
    torch.manual_seed(seed)
    sobol = SobolEngine(dim, scramble=True, seed=seed)  # type: ignore[no-untyped-call]
    candidates = [bounds[0] + (bounds[1] - bounds[0]) * row for row in sobol.draw(initial).to(F64)]
    xs: list[torch.Tensor] = []
    while not spent(result):
        if candidates:
            x = candidates.pop(0)
        else:
            train_x = torch.stack(xs)
            train_y = -torch.tensor([[e.cost] for e in result.evaluations], dtype=F64)
            model = SingleTaskGP(
                train_x, train_y, input_transform=Normalize(dim, bounds=bounds),
                outcome_transform=Standardize(1),
            )  # fmt: skip
            fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
            acquisition = LogExpectedImprovement(model, best_f=train_y.max())
            x, _ = optimize_acqf(acquisition, bounds, q=1, num_restarts=8, raw_samples=256)
            x = x[0].detach()
        xs.append(x)
        evaluation = evaluate((x * scale).numpy())
        result.evaluations.append(evaluation)
        if evaluation.success:
            break
    return result


def tune_by_bayesian_optimization(
    plant: Plant,
    config: PilcoPidConfig,
    *,
    budget: int,
    seconds: float = 0.0,
    max_rollouts: int = 100,
    bound: float = 2.0,
) -> BayesOptResult:
    """:func:`bayesian_optimization` of a balancing PID's gains on ``plant``, from
    ``config.random_rollouts`` Sobol points, stopping at the first success, or once it has
    run ``budget`` rollouts and ``seconds`` of plant time (both: a falling controller spends
    a second where a balancing one spends twenty), and after ``max_rollouts`` at most."""
    held = HeldPlant(plant, config.hold)
    limit = torch.as_tensor(held.command_limit, dtype=F64)
    scale = gain_scale(config.structure, limit, torch.diag(torch.tensor(config.error_weight)))
    steps = round(config.horizon_seconds / held.dt)
    goal = np.zeros(len(config.error_index))

    def evaluate(theta: NDArray[np.float64]) -> Evaluation:
        controller = PIDController(config.structure, theta, held.dt, config.error_index)
        rollout = run_episode(held, controller)  # the plant clips
        cost = rollout_cost(rollout, config, steps)
        return Evaluation(theta.tolist(), cost, succeeded(rollout, config, goal), rollout)

    def spent(result: BayesOptResult) -> bool:
        count = len(result.evaluations)
        used = count >= budget and result.interaction_seconds >= seconds
        return used or count >= max_rollouts

    return bayesian_optimization(
        evaluate, scale, seed=config.seed, initial=config.random_rollouts, spent=spent,
        bound=bound,
    )  # fmt: skip
