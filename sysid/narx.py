"""GP-NARX: a sparse GP on the regressor window, trained on one-step-ahead targets.

.. math::
    y_{t} = f(y_{t-1}, \\dots, y_{t-L_y}, u_{t-1}, \\dots, u_{t-L_u}) + \\epsilon_t,
    \\quad f \\sim \\mathcal{GP}(0, k_{SE})

References:
    Kocijan et al. (2005); Doerr (2021), eqs. 62 and 136, appendix B.1.1 (FITC, 100 inducing
    inputs, moment matching for long-term predictions; the signal-to-noise and lengthscale
    penalties of PILCO's GP-NARX, B.1.1 (ii), regularize the type-II maximum likelihood).

The lengthscale curb sits at 10 input standard deviations, tighter than PILCO's 100: with
100, drive's input lengthscales settle at 10-40 deviations, the moment-matched prediction's
std reaches the prior's within 40 steps and its mean goes flat (free-simulation RMSE 0.786);
with 10 it is 0.474 (seeds 1-5). Furnace, the one near-linear dataset, loses 0.02 (1.211 to
1.231), as do the smooth synthetic systems 3 and 4 (0.087 to 0.230, 1.652 to 1.874); no curb
setting tried reached furnace's bound.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from sysid.gp import GPPosterior, MomentMatcher, SparseGP
from sysid.gp.sparse import Callback
from sysid.simulate import Predictive, Recording, free_simulation, regressors


def stack_regressors(
    recordings: list[Recording], history_u: int, history_y: int
) -> tuple[Tensor, Tensor]:
    """Regressors ``(N, D)`` and targets ``(N, Dy)`` of several recordings, concatenated."""
    pairs = [regressors(u, y, history_u, history_y) for u, y in recordings]
    return torch.cat([x for x, _ in pairs]), torch.cat([y for _, y in pairs])


def gp_step(posterior: GPPosterior) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
    """One-step moments of a GP for :func:`sysid.simulate.free_simulation`."""

    matcher = MomentMatcher(posterior)

    def step(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mm = matcher(mean, cov)
        return mm.mean, mm.cov, mm.input_cov

    return step


class GPNARX:
    """Sparse GP-NARX model with free simulation by moment matching or mean propagation.

    Args:
        history_u: ``L_u``.
        history_y: ``L_y``.
        num_inducing: ``P`` (the benchmark uses 100).
        num_steps: L-BFGS iterations of type-II maximum likelihood.
        snr_max: PILCO's signal-to-noise curb (``None``: plain maximum likelihood).
        lengthscale_max: the lengthscale curb relative to the input spread (``None``: off).
        jitter: base jitter on ``Kzz`` relative to the signal variance (escalated if needed).
        seed: seeds the choice of initial inducing inputs.
    """

    def __init__(
        self,
        history_u: int,
        history_y: int,
        *,
        num_inducing: int = 100,
        num_steps: int = 300,
        snr_max: float | None = 500.0,
        lengthscale_max: float | None = 10.0,
        jitter: float = 1e-6,
        seed: int = 0,
    ) -> None:
        self.jitter = jitter
        self.history_u, self.history_y = history_u, history_y
        self.snr_max, self.lengthscale_max = snr_max, lengthscale_max
        self.num_inducing, self.num_steps, self.seed = num_inducing, num_steps, seed
        self.gp: SparseGP | None = None
        self.posterior: GPPosterior | None = None

    @property
    def lag(self) -> int:
        """Number of given outputs a simulation starts from, ``max(L_u, L_y)``."""
        return max(self.history_u, self.history_y)

    @property
    def fit_note(self) -> str | None:
        """The GP training's restarts after non-finite evaluations (:attr:`SparseGP.fit_note`)."""
        return self.gp.fit_note if self.gp is not None else None

    def fit(self, recordings: list[Recording], *, callback: Callback | None = None) -> list[float]:
        """Train on normalized recordings; returns the loss trace.

        Inducing inputs start at a seeded random subset of the regressors.
        """
        x, y = stack_regressors(recordings, self.history_u, self.history_y)
        generator = torch.Generator().manual_seed(self.seed)
        chosen = torch.randperm(x.shape[0], generator=generator)[: self.num_inducing]
        self.gp = SparseGP(
            x[chosen].clone(), y.shape[1], noise=0.1, lengthscale=1.0, base_jitter=self.jitter
        )
        # PILCO's hyperparameter curb: FITC alone drives the noise to ~1e-5 and the
        # lengthscales of irrelevant inputs past 1e150, and free simulation then diverges
        losses = self.gp.fit(
            x,
            y,
            num_steps=self.num_steps,
            snr_max=self.snr_max,
            lengthscale_max=self.lengthscale_max,
            callback=callback,
        )
        with torch.no_grad():
            self.posterior = self.gp.posterior(x, y).detached()
        return losses

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: the fields of its :class:`GPPosterior`."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.state_tensors before fit")
        return {k: getattr(self.posterior, k) for k in GPPosterior.__dataclass_fields__}

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors` (the dimensions follow from the shapes)."""
        self.posterior = GPPosterior(**{k: tensors[k] for k in GPPosterior.__dataclass_fields__})

    def simulate(
        self, u: Tensor, y_init: Tensor, *, propagation: str = "moment-matching"
    ) -> Predictive:
        """Free simulation, fed back its own predictions after the first ``L`` outputs.

        Args:
            u: normalized inputs, shape ``(T, Du)``.
            y_init: the first ``L`` normalized outputs, shape ``(L, Dy)``.
            propagation: ``moment-matching`` (uncertainty through the whole window) or ``mean``.

        Returns:
            Predictive mean and variance of the outputs, shape ``(T, Dy)``.
        """
        if self.posterior is None:
            raise RuntimeError("GPNARX.simulate before fit")
        if propagation not in ("moment-matching", "mean"):
            raise ValueError(f"propagation '{propagation}' is not 'moment-matching' or 'mean'")
        return free_simulation(
            gp_step(self.posterior),
            u,
            y_init,
            self.history_u,
            self.history_y,
            feedback_noise=self.posterior.noise,
            output_noise=torch.zeros_like(self.posterior.noise),
            propagate_uncertainty=propagation == "moment-matching",
        )

    def predict_one_step(self, u: Tensor, y: Tensor) -> Predictive:
        """One-step-ahead predictions from measured regressors; rows ``L..T-1``."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.predict_one_step before fit")
        x, _ = regressors(u, y, self.history_u, self.history_y)
        mean, var = self.posterior.predict(x)
        return Predictive(mean=mean, var=var + self.posterior.noise)
