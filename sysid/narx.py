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

For a controlled plant the same model is PILCO-PID's (thesis Sec. 4.3.1, "GP setup"): the
target is the change ``y_t - y_{t-1}``, a least-squares linear part carries the near-linear
bulk, the GP its residual, trained standardized on recordings in physical units
(``target="change", linear=True, standardize=True``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from sysid.gp import GPPosterior, MomentMatcher, SparseGP
from sysid.gp.fused_simulation import fused_free_simulation, supports
from sysid.gp.sparse import Callback
from sysid.simulate import Predictive, Recording, Step, free_simulation, regressors


def stack_regressors(
    recordings: list[Recording], history_u: int, history_y: int
) -> tuple[Tensor, Tensor]:
    """Regressors ``(N, D)`` and targets ``(N, Dy)`` of several recordings, concatenated."""
    pairs = [regressors(u, y, history_u, history_y) for u, y in recordings]
    return torch.cat([x for x, _ in pairs]), torch.cat([y for _, y in pairs])


def gp_step(
    posterior: GPPosterior,
    linear: Tensor | None = None,
    bias: Tensor | None = None,
    coefficients: tuple[Tensor, Tensor] | None = None,
) -> Step:
    """One-step moments (module :data:`sysid.simulate.Step`) of ``y = L r + b + f(r)``: a GP
    ``f`` and an optional linear part ``L`` ``(Dy, D)``, ``b`` ``(Dy,)``, exact at a Gaussian
    regressor ``r``: ``Cov(w, y) = Cov(w, r) (L^T + V)`` with ``V`` the moment-matching gain.

    ``coefficients``: the least-squares part's uncertainty, ``(G^-1, s2)`` with ``G`` the
    Gram matrix ``(D + 1, D + 1)`` of its design ``[r, 1]`` and ``s2`` ``(Dy,)`` the noise
    variances; each output's fitted ``[W_d, b_d]`` is then ``N(., s2_d G^-1)``, independent of
    ``r`` and of ``f``, which adds ``s2_d ([m, 1]^T G^-1 [m, 1] + tr(G^-1_rr S))`` to the
    variance of output ``d`` at ``r ~ N(m, S)`` and nothing to the mean or cross-covariance.
    """

    matcher = MomentMatcher(posterior)

    def step(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mm = matcher(mean, cov)
        if linear is None:
            return mm.mean, mm.cov, mm.input_gain
        lin_cov = linear @ cov  # (B, Dy, D)
        mixed = lin_cov @ mm.input_gain  # Cov(L r, f)
        out_cov = lin_cov @ linear.T + mixed + mixed.mT + mm.cov
        out_mean = mean @ linear.T + mm.mean + (0.0 if bias is None else bias)
        if coefficients is not None:
            out_cov = out_cov + torch.diag_embed(coefficient_variance(coefficients, mean, cov))
        return out_mean, out_cov, linear.T + mm.input_gain

    return step


def coefficient_variance(
    coefficients: tuple[Tensor, Tensor], mean: Tensor, cov: Tensor | None = None
) -> Tensor:
    """The variance the linear part's coefficient uncertainty adds per output (:func:`gp_step`)
    at regressors of mean ``(B, D)`` and covariance ``(B, D, D)`` (``None``: known), ``(B, Dy)``."""
    gram_inverse, noise = coefficients
    design = torch.cat([mean, torch.ones_like(mean[..., :1])], -1)  # (B, D + 1)
    quadratic = torch.einsum("bi,ij,bj->b", design, gram_inverse, design)
    if cov is not None:
        dim = mean.shape[-1]
        quadratic = quadratic + torch.einsum("ij,bji->b", gram_inverse[:dim, :dim], cov)
    return quadratic[:, None] * noise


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
        target: ``output`` (the GP models ``y_t``) or ``change`` (``y_t - y_{t-1}``, PILCO's
            setup for a controlled plant).
        linear: a least-squares part ``W r + b`` first, the GP on its residual (an SE GP with
            zero mean explains a near-linear plant poorly: on cartpole-lag, without it, the
            command's lengthscales went to 30 standard deviations and its effect to noise).
        standardize: train the GP on standardized regressors and targets and rescale its
            posterior exactly (for recordings in physical units, as PILCO-PID's rollouts).
        linear_variance: with ``linear``, predictions carry the least-squares part's
            coefficient uncertainty too (Bayesian linear regression with a flat prior and the
            GP's noise, :func:`gp_step`); without it, gains that take a loop where no data
            went are predicted with the residual GP's variance alone.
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
        target: str = "output",
        linear: bool = False,
        standardize: bool = False,
        linear_variance: bool = False,
        seed: int = 0,
    ) -> None:
        if target not in ("output", "change"):
            raise ValueError(f"target '{target}' is not 'output' or 'change'")
        if linear_variance and not linear:
            raise ValueError("linear_variance needs the linear part (linear=True)")
        self.jitter = jitter
        self.target, self.linear, self.standardize = target, linear, standardize
        self.linear_part: Tensor | None = None
        """``W`` ``(Dy, D)`` of the linear part, if any."""
        self.bias: Tensor | None = None
        """``b`` ``(Dy,)``."""
        self.linear_variance = linear_variance
        self.gram_inverse: Tensor | None = None
        """With ``linear_variance``: ``G^-1`` ``(D + 1, D + 1)`` of the linear part's design."""
        self.last_jitter = 0.0
        """Relative jitter the GP's factorization needed in training (reported, never silent)."""
        self.history_u, self.history_y = history_u, history_y
        self.snr_max, self.lengthscale_max = snr_max, lengthscale_max
        self.num_inducing, self.num_steps, self.seed = num_inducing, num_steps, seed
        self.gp: SparseGP | None = None
        self.posterior: GPPosterior | None = None
        self.origin: str | None = None
        """How another model's training chose this one (:meth:`sysid.msgp.MSGP.as_narx`)."""
        self.scales: tuple[Tensor, Tensor] | None = None
        """With ``standardize``: the regressors' ``(D,)`` and the GP targets' ``(Dy,)`` scales
        its posterior was rescaled by (``posterior.rescaled(1 / x, 1 / t)`` is the GP as
        trained, which :class:`sysid.msgp.MSGP` refines)."""

    @property
    def lag(self) -> int:
        """Number of given outputs a simulation starts from, ``max(L_u, L_y)``."""
        return max(self.history_u, self.history_y)

    @property
    def fit_note(self) -> str | None:
        """The GP training's restarts after non-finite evaluations (:attr:`SparseGP.fit_note`)
        and how the model was chosen, where another model produced it (:attr:`origin`)."""
        parts = (self.gp.fit_note if self.gp is not None else None, self.origin)
        return "; ".join(p for p in parts if p) or None

    def fit(self, recordings: list[Recording], *, callback: Callback | None = None) -> list[float]:
        """Train on normalized recordings; returns the loss trace.

        Inducing inputs start at a seeded random subset of the regressors.
        """
        x, y = stack_regressors(recordings, self.history_u, self.history_y)
        dy = y.shape[1]
        target = y - x[:, :dy] if self.target == "change" else y
        if self.linear:
            design = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1)
            ridge = 1e-8 * x.shape[0] * torch.eye(design.shape[1], dtype=x.dtype)
            gram = design.T @ design + ridge
            coef = torch.linalg.solve(gram, design.T @ target)  # (D + 1, Dy)
            self.linear_part, self.bias = coef[:-1].T.contiguous(), coef[-1]
            if self.linear_variance:
                inverse = torch.linalg.inv(gram)
                self.gram_inverse = (inverse + inverse.T) / 2
            target = target - design @ coef
        x_scale = x.std(0).clamp_min(1e-9) if self.standardize else None
        t_scale = target.std(0).clamp_min(1e-9) if self.standardize else None
        if x_scale is not None and t_scale is not None:
            x, target = x / x_scale, target / t_scale
        generator = torch.Generator().manual_seed(self.seed)
        chosen = torch.randperm(x.shape[0], generator=generator)[: self.num_inducing]
        self.gp = SparseGP(
            x[chosen].clone(), dy, noise=0.1, lengthscale=1.0, base_jitter=self.jitter
        )
        # PILCO's hyperparameter curb: FITC alone drives the noise to ~1e-5 and the
        # lengthscales of irrelevant inputs past 1e150, and free simulation then diverges
        losses = self.gp.fit(
            x,
            target,
            num_steps=self.num_steps,
            snr_max=self.snr_max,
            lengthscale_max=self.lengthscale_max,
            callback=callback,
        )
        with torch.no_grad():
            self.posterior = self.gp.posterior(x, target).detached()
        if x_scale is not None and t_scale is not None:
            self.posterior = self.posterior.rescaled(x_scale, t_scale)
            self.scales = (x_scale, t_scale)
        self.last_jitter = self.gp.last_jitter
        return losses

    def output_map(self) -> tuple[Tensor | None, Tensor | None]:
        """The linear part of ``y_t = L r + b + f(r)`` in the regressor ``r`` ``(D,)``: ``W``
        plus, for ``change`` targets, the selection of ``y_{t-1}``; ``(None, None)`` if none."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.output_map before fit")
        dim = self.posterior.inducing.shape[1]
        dy = self.posterior.noise.shape[0]
        linear = self.linear_part
        if self.target == "change":
            keep = torch.eye(dy, dim, dtype=self.posterior.noise.dtype)
            linear = keep if linear is None else keep + linear
        return linear, self.bias

    def step(self) -> Step:
        """The one-step moments of the whole model (:func:`gp_step` with :meth:`output_map`)."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.step before fit")
        return gp_step(self.posterior, *self.output_map(), self.coefficients())

    def coefficients(self) -> tuple[Tensor, Tensor] | None:
        """``(G^-1, noise)`` of :func:`gp_step` with ``linear_variance``, else ``None``."""
        if self.gram_inverse is None or self.posterior is None:
            return None
        return self.gram_inverse, self.posterior.noise

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: the fields of its :class:`GPPosterior`."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.state_tensors before fit")
        tensors = {k: getattr(self.posterior, k) for k in GPPosterior.__dataclass_fields__}
        if self.linear_part is not None and self.bias is not None:
            tensors |= {"linear": self.linear_part, "bias": self.bias}
        if self.gram_inverse is not None:
            tensors["gram_inverse"] = self.gram_inverse
        return tensors

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors` (the dimensions follow from the shapes; a saved
        ``gram_inverse`` turns ``linear_variance`` on)."""
        self.posterior = GPPosterior(**{k: tensors[k] for k in GPPosterior.__dataclass_fields__})
        if self.linear:
            self.linear_part, self.bias = tensors["linear"], tensors["bias"]
            self.gram_inverse = tensors.get("gram_inverse")
            self.linear_variance = self.gram_inverse is not None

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
        no_noise = torch.zeros_like(self.posterior.noise)
        linear, bias = self.output_map()
        fused = propagation == "moment-matching" and linear is None and bias is None
        if fused and supports(self.posterior, self.history_y):
            return fused_free_simulation(
                self.posterior, u, y_init, self.history_u, self.history_y,
                feedback_noise=self.posterior.noise, output_noise=no_noise, init_var=no_noise,
            )  # fmt: skip
        return free_simulation(
            self.step(),
            u,
            y_init,
            self.history_u,
            self.history_y,
            feedback_noise=self.posterior.noise,
            output_noise=no_noise,
            propagate_uncertainty=propagation == "moment-matching",
        )

    def predict_one_step(self, u: Tensor, y: Tensor) -> Predictive:
        """One-step-ahead predictions from measured regressors; rows ``L..T-1``."""
        if self.posterior is None:
            raise RuntimeError("GPNARX.predict_one_step before fit")
        x, _ = regressors(u, y, self.history_u, self.history_y)
        mean, var = self.posterior.predict(x)
        linear, bias = self.output_map()
        if linear is not None:
            mean = mean + x @ linear.T + (0.0 if bias is None else bias)
        coefficients = self.coefficients()
        if coefficients is not None:
            var = var + coefficient_variance(coefficients, x)
        return Predictive(mean=mean, var=var + self.posterior.noise)
