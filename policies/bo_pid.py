"""The model-free baseline: Bayesian optimization of the same gains directly on plant rollouts
(BoTorch: a GP on the experienced cost, log expected improvement), with the budget counted
as in PILCO-PID: every rollout, its interaction seconds, and the same success criterion
(:func:`policies.pilco_pid.succeeded`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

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
def tune_by_bayesian_optimization(
    plant: Plant,
    config: PilcoPidConfig,
    *,
    budget: int,
    seconds: float = 0.0,
    max_rollouts: int = 100,
    bound: float = 2.0,
) -> BayesOptResult:
    """Minimize the experienced cost over gains in ``[-bound, bound]`` natural units
    (:func:`~policies.pilco_pid.gain_scale`), ``config.random_rollouts`` Sobol points first,
    stopping at the first success, or once it has run ``budget`` rollouts and ``seconds``
    of plant time (both: a falling controller spends a second where a balancing one spends
    twenty), and after ``max_rollouts`` at most."""
    from botorch.acquisition.analytic import LogExpectedImprovement
    from botorch.fit import fit_gpytorch_mll
    from botorch.models import SingleTaskGP
    from botorch.models.transforms import Normalize, Standardize
    from botorch.optim.optimize import optimize_acqf
    from gpytorch.mlls import ExactMarginalLogLikelihood
    from torch.quasirandom import SobolEngine

    held = HeldPlant(plant, config.hold)
    dim = config.structure.num_parameters
    limit = torch.as_tensor(held.command_limit, dtype=F64)
    scale = gain_scale(config.structure, limit, torch.diag(torch.tensor(config.error_weight)))
    bounds = torch.stack([-bound * torch.ones(dim, dtype=F64), bound * torch.ones(dim, dtype=F64)])
    steps = round(config.horizon_seconds / held.dt)
    result = BayesOptResult()
    torch.manual_seed(config.seed)
    sobol = SobolEngine(dim, scramble=True, seed=config.seed)  # type: ignore[no-untyped-call]
    initial = sobol.draw(config.random_rollouts).to(F64)
    candidates = [bounds[0] + (bounds[1] - bounds[0]) * row for row in initial]
    xs: list[torch.Tensor] = []

    def spent() -> bool:
        count = len(result.evaluations)
        used = count >= budget and result.interaction_seconds >= seconds
        return used or count >= max_rollouts

    while not spent():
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
        theta = (x * scale).numpy()
        controller = PIDController(config.structure, theta, held.dt, config.error_index)
        rollout = run_episode(held, controller)  # the plant clips
        goal = np.zeros(len(config.error_index))
        evaluation = Evaluation(
            theta.tolist(),
            rollout_cost(rollout, config, steps),
            succeeded(rollout, config, goal),
            rollout,
        )
        result.evaluations.append(evaluation)
        if evaluation.success:
            break
    return result
