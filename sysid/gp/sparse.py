"""Sparse GP regression with pseudo-inputs (FITC), trained by type-II maximum likelihood."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from pyro.nn import PyroParam
from torch import Tensor
from torch.distributions import constraints

from sysid.gp.kernels import SquaredExponential, se_covariance
from sysid.gp.linalg import jitter_cholesky
from sysid.gp.local_params import LocalParamModule

Callback = Callable[[int, dict[str, float]], None]


class _NonFiniteEvaluation(Exception):
    """A training evaluation left the floating-point range (the search restarts)."""


@dataclass(frozen=True)
class GPPosterior:
    r"""A GP predictor in the form moment matching needs.

    .. math::
        \mu_e(x) = k_e(x, Z)\,\beta_e, \qquad
        \sigma_e^2(x) = k_e(x, x) - k_e(x, Z)\, A_e\, k_e(Z, x)

    For FITC, :math:`\beta = (K_{zz} + K_{zf}\Lambda^{-1}K_{fz})^{-1} K_{zf}\Lambda^{-1} y` and
    :math:`A = K_{zz}^{-1} - (K_{zz} + K_{zf}\Lambda^{-1}K_{fz})^{-1}`; for a GP on pseudo data
    :math:`(Z, \bar y)` with noise :math:`\sigma^2`, :math:`A = (K_{zz}+\sigma^2 I)^{-1}`,
    :math:`\beta = A\bar y`.
    """

    inducing: Tensor
    """Inducing inputs ``Z``, shape ``(P, D)``."""
    beta: Tensor
    """Weights, shape ``(E, P)``."""
    precision: Tensor
    """``A``, shape ``(E, P, P)``."""
    lengthscale: Tensor
    """Shape ``(E, D)``."""
    variance: Tensor
    """Signal variances, shape ``(E,)``."""
    noise: Tensor
    """Observation noise variances, shape ``(E,)`` (not part of the latent ``f``)."""

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Latent mean and variance at deterministic inputs ``x`` of shape ``(B, D)``.

        Returns:
            Mean and variance, each of shape ``(B, E)``.
        """
        k = se_covariance(x, self.inducing, self.lengthscale, self.variance)  # (E, B, P)
        mean = (k @ self.beta[..., None]).squeeze(-1).T
        reduce = ((k @ self.precision) * k).sum(-1).T
        return mean, (self.variance[None, :] - reduce).clamp_min(1e-12)

    def detached(self) -> GPPosterior:
        """The same predictor cut from the autograd graph of its training."""
        return GPPosterior(**{k: getattr(self, k).detach() for k in self.__dataclass_fields__})

    def rescaled(self, input_scale: Tensor, output_scale: Tensor) -> GPPosterior:
        """The same GP for inputs ``x * input_scale`` ``(D,)`` and outputs
        ``f * output_scale`` ``(E,)``: exact for the SE kernel (a GP trained on standardized
        data, used in physical units)."""
        c = output_scale
        return GPPosterior(
            inducing=self.inducing * input_scale,
            beta=self.beta / c[:, None],
            precision=self.precision / (c**2)[:, None, None],
            lengthscale=self.lengthscale * input_scale,
            variance=self.variance * c**2,
            noise=self.noise * c**2,
        )


class SparseGP(LocalParamModule):
    """FITC sparse GP with one SE-ARD GP per output, sharing the inducing inputs.

    References:
        Snelson & Ghahramani (2006); Doerr (2021), Sec. 2.4 and appendix B.1.1.

    Args:
        inducing: initial inducing inputs, shape ``(P, D)``.
        output_dim: ``E``.
        noise: initial noise variance.
        lengthscale: initial lengthscale.
        variance: initial signal variance.
        base_jitter: jitter always added to ``Kzz``, relative to the signal variance.
    """

    inducing: Tensor
    """Inducing inputs ``Z``, shape ``(P, D)`` (a ``PyroParam``)."""
    noise: Tensor
    """Noise variances, shape ``(E,)`` (a positive ``PyroParam``)."""

    def __init__(
        self,
        inducing: Tensor,
        output_dim: int,
        *,
        noise: float = 0.1,
        lengthscale: float = 1.0,
        variance: float = 1.0,
        base_jitter: float = 1e-6,
    ) -> None:
        super().__init__()
        if inducing.ndim != 2:
            raise ValueError(f"inducing inputs have shape {tuple(inducing.shape)}, expected (P, D)")
        self.kernel = SquaredExponential(
            inducing.shape[1], output_dim, lengthscale=lengthscale, variance=variance
        )
        self.inducing = PyroParam(inducing.to(torch.float64).clone())  # type: ignore[assignment]
        self.noise = PyroParam(  # type: ignore[assignment]
            torch.full((output_dim,), noise, dtype=torch.float64), constraints.positive
        )
        self.base_jitter = base_jitter
        self.last_jitter = 0.0
        """Total relative jitter on ``Kzz`` in the last factorization (base plus escalation)."""
        self.fit_note: str | None = None
        """Evaluations of the last :meth:`fit` that left the floating-point range, and the restarts
        (``None``: none did)."""

    def _factors(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Shared pieces of likelihood and posterior: Lz, V, Lambda, La, c (per output)."""
        if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
            raise ValueError(f"x {tuple(x.shape)} and y {tuple(y.shape)} must be (N, D) and (N, E)")
        z = self.inducing
        kzz = self.kernel(z, z)  # (E, P, P)
        # jitter: a base 1e-6 relative keeps cond(Kzz) near 1e6 even for clustered inducing
        # inputs; without it beta and A grow to 1e11 and moment matching cancels catastrophically
        eye = torch.eye(z.shape[0], dtype=z.dtype)
        kzz = kzz + self.base_jitter * self.kernel.variance[:, None, None] * eye
        chol = jitter_cholesky(kzz, jitter=1e-6)
        self.last_jitter = self.base_jitter + chol.jitter
        lz = chol.factor
        kzf = self.kernel(z, x)  # (E, P, N)
        v = torch.linalg.solve_triangular(lz, kzf, upper=False)  # (E, P, N)
        lam = (self.kernel.diag(x) - (v * v).sum(-2)).clamp_min(0.0) + self.noise[:, None]  # (E, N)
        vs = v / lam.sqrt()[:, None, :]
        la = jitter_cholesky(eye + vs @ vs.transpose(-1, -2)).factor
        rhs = (v @ (y.T / lam)[..., None]).squeeze(-1)  # (E, P)
        c = torch.linalg.solve_triangular(la, rhs[..., None], upper=False).squeeze(-1)
        return lz, v, lam, la, c

    def log_marginal_likelihood(self, x: Tensor, y: Tensor) -> Tensor:
        """FITC log marginal likelihood, summed over outputs.

        Args:
            x: inputs, shape ``(N, D)``.
            y: targets, shape ``(N, E)``.
        """
        _, _, lam, la, c = self._factors(x, y)
        fit = (y.T**2 / lam).sum(-1) - (c * c).sum(-1)
        logdet = 2 * la.diagonal(dim1=-2, dim2=-1).log().sum(-1) + lam.log().sum(-1)
        return -0.5 * (fit + logdet + x.shape[0] * math.log(2 * math.pi)).sum()

    def posterior(self, x: Tensor, y: Tensor) -> GPPosterior:
        """The predictor given training inputs ``(N, D)`` and targets ``(N, E)``; differentiable."""
        lz, _, _, la, c = self._factors(x, y)
        eye = torch.eye(lz.shape[-1], dtype=lz.dtype)
        lz_inv = torch.linalg.solve_triangular(lz, eye.expand_as(lz), upper=False)
        la_inv = torch.linalg.solve_triangular(la, eye.expand_as(la), upper=False)
        w = la_inv @ lz_inv  # A^{-1/2}-style factor: Sigma = (Lz La)^{-T}(Lz La)^{-1}
        beta = (w.transpose(-1, -2) @ c[..., None]).squeeze(-1)
        precision = lz_inv.transpose(-1, -2) @ lz_inv - w.transpose(-1, -2) @ w
        return GPPosterior(
            inducing=self.inducing,
            beta=beta,
            precision=precision,
            lengthscale=self.kernel.lengthscale,
            variance=self.kernel.variance,
            noise=self.noise,
        )

    def fit(
        self,
        x: Tensor,
        y: Tensor,
        *,
        num_steps: int = 300,
        snr_max: float | None = None,
        lengthscale_max: float | None = None,
        callback: Callback | None = None,
    ) -> list[float]:
        """Maximize the log marginal likelihood over all parameters with L-BFGS.

        Args:
            x: inputs, shape ``(N, D)``.
            y: targets, shape ``(N, E)``.
            num_steps: L-BFGS iterations (strong Wolfe line search) and an evaluation budget of
                1.25 per iteration, which torch's line search can overrun by one evaluation per
                optimizer (one, plus one per restart).
            snr_max: if given, PILCO's penalty ``(log(snr) / log(snr_max))^30`` per output on the
                signal-to-noise ratio ``sigma_f / sigma_n`` keeps the noise from collapsing.
            lengthscale_max: if given, the same penalty on ``l / std(x)`` keeps lengthscales of
                irrelevant inputs from growing without bound (``l^2`` overflows near 1e154).
            callback: called as ``callback(evaluation, {"loss": ..., "jitter": ...})``.

        An evaluation whose kernel matrices or loss are not finite (the line search of a step
        the power-30 curbs made huge) restores the parameters of the best finite evaluation
        and restarts L-BFGS there with a fresh memory and the evaluations left, twice at most;
        a ``RuntimeWarning`` is issued and :attr:`fit_note` says so.

        Returns:
            The loss (negative log marginal likelihood per datum) at each finite evaluation.

        Raises:
            FloatingPointError: when the first evaluation is not finite.
        """
        budget = num_steps * 5 // 4  # L-BFGS' own evaluation cap for max_iter=num_steps
        losses: list[float] = []
        best: list[Tensor] = []  # the parameters of the lowest finite loss
        self.fit_note = None

        def closure() -> Tensor:
            self.zero_grad()
            try:
                loss = -self.log_marginal_likelihood(x, y) / x.shape[0]
            except ValueError as error:  # Kzz with NaN/Inf entries, or not PD at the largest jitter
                if not losses:
                    raise
                raise _NonFiniteEvaluation(str(error)) from error
            if snr_max is not None:
                log_snr = 0.5 * (self.kernel.variance / self.noise).log()
                loss = loss + ((log_snr / math.log(snr_max)) ** 30).sum()
            if lengthscale_max is not None:
                log_ratio = (self.kernel.lengthscale / x.std(0).clamp_min(1e-12)).log()
                loss = loss + ((log_ratio / math.log(lengthscale_max)) ** 30).sum()
            if not torch.isfinite(loss):
                if not losses:
                    raise FloatingPointError("GP training: the first evaluation is not finite")
                raise _NonFiniteEvaluation("the loss is not finite")
            loss.backward()  # type: ignore[no-untyped-call]
            losses.append(float(loss.detach()))
            if losses[-1] <= min(losses):
                best[:] = [p.detach().clone() for p in self.parameters()]
            if callback is not None:
                callback(len(losses) - 1, {"loss": losses[-1], "jitter": self.last_jitter})
            return loss

        failures: list[str] = []
        while len(failures) < 3 and len(losses) < budget:
            optimizer = torch.optim.LBFGS(
                self.parameters(),
                lr=1.0,
                max_iter=num_steps,
                max_eval=budget - len(losses),
                history_size=50,
                tolerance_grad=1e-9,
                tolerance_change=1e-12,
                line_search_fn="strong_wolfe",
            )
            try:
                optimizer.step(closure)  # type: ignore[no-untyped-call]
                break
            except _NonFiniteEvaluation as failure:
                failures.append(f"evaluation {len(losses)}: {failure}")
                with torch.no_grad():
                    for parameter, value in zip(self.parameters(), best, strict=True):
                        parameter.copy_(value)
        if failures:
            self.fit_note = (
                f"GP training left the floating-point range ({'; '.join(failures)}); "
                f"restarted from the best finite parameters; best loss {min(losses):.6g} "
                f"after {len(losses)} evaluations"
            )
            warnings.warn(self.fit_note, RuntimeWarning, stacklevel=2)
        return losses
