r"""PR-SSM: a probabilistic recurrent state-space model with GP transitions.

A Markovian latent state :math:`x_t \in \mathbb R^{D_x}` evolves by an independent sparse GP
per dimension on top of a random walk (identity mean function), and the first ``Dy``
dimensions are observed (eqs. 81-84):

.. math::
    x_{t+1} = x_t + f(x_t, u_t) + \epsilon_t,\quad f_d \mid z_d \sim
        \mathcal N\big(k_d K_d^{-1} z_d,\; k_{d,**} - k_d K_d^{-1} k_d^\top\big),\quad
        \epsilon_t \sim \mathcal N(0, \mathrm{diag}\,\sigma_x^2)

    y_t = C x_t + \gamma_t,\quad C = [I, 0],\quad \gamma_t \sim \mathcal N(0, \mathrm{diag}\,
        \sigma_y^2), \qquad z_d \sim \mathcal N(0, K_d),\ K_d = k_d(\zeta_d, \zeta_d)

Inference is doubly stochastic variational inference (Sec. 8.2): the variational
distribution keeps the true transition and replaces only the inducing outputs by
:math:`q(z_d) = \mathcal N(\mu_d, \Sigma_d)` (diagonal) and the initial state by the output of
a recognition model :math:`q(x_1 \mid y_{1:L}, u_{1:L})` (Sec. 8.3). As a Pyro program the
transition noise is an explicit standard-normal site ``eps`` in both model and guide, and
every latent state a deterministic function of ``(x_1, z, eps)``: the transition terms of
the ELBO cancel exactly (eq. 135) and are never computed, and with
:class:`pyro.infer.TraceMeanField_ELBO` the loss is

.. math::
    -\mathcal L = -\tfrac1N \sum_i \sum_t \log p(y_t \mid \tilde x_t^{(i)})
        + \sum_d \mathrm{KL}(q(z_d) \,\|\, p(z_d)) + \mathrm{KL}(q(x_1) \,\|\, p(x_1))

with ``N`` latent trajectories sampled recursively by reparametrization (eq. 92),
gradients through time, and the local terms of a minibatch of subtrajectories scaled to
the whole training set.

References:
    Doerr et al. (2018), "Probabilistic Recurrent State-Space Models", ICML;
    Doerr (2021), Sec. 8, appendix C (Tables 5 and 6: the defaults below).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.nn import PyroParam
from torch import Tensor, nn
from torch.distributions import constraints

from sysid.evaluate import pooled_rmse
from sysid.gp.kernels import Linear, SquaredExponential
from sysid.gp.linalg import jitter_cholesky
from sysid.gp.local_params import LocalParamModule
from sysid.gp.sparse import Callback
from sysid.reproducible import seeded
from sysid.se_rollout import se_rollout
from sysid.simulate import Predictive, Recording

TransitionKernel = SquaredExponential | Linear

DEFAULT_SUBTRAJECTORY_LENGTH = 100
"""``T_sub`` of Table 6."""


def default_latent_dim(output_dim: int) -> int:
    """``Dx = max(4, 2 Dy)``: Table 6's 4 for the single-output benchmarks and 14 for SARCOS'
    seven joints (a position and a velocity per measured output)."""
    return max(4, 2 * output_dim)


@dataclass(frozen=True)
class Dimensions:
    """The sizes of one PR-SSM."""

    latent: int
    """``Dx``."""
    input: int
    """``Du``."""
    output: int
    """``Dy``."""
    inducing: int
    """``P`` inducing inputs per latent dimension."""


class TransitionModel(LocalParamModule):
    """The generative model ``p``: GP transitions, observations and priors.

    Args:
        dims: ``Dx``, ``Du``, ``Dy`` and ``P``.
        kernel: ``"se"`` (SE-ARD, Table 5's initialization) or ``"linear"``.
        generator: seeds the inducing inputs.
        jitter: relative jitter always on ``K_d`` (escalated if the factorization fails).
        rollout_dtype: the SE rollout's arithmetic (``K_d``, its factor and the ELBO stay
            float64).
    """

    inducing: Tensor
    """``zeta_d`` per latent dimension, shape ``(Dx, P, Dx + Du)``."""
    process_noise: Tensor
    """``sigma_x^2``, shape ``(Dx,)``."""
    obs_noise: Tensor
    """``sigma_y^2``, shape ``(Dy,)``."""

    def __init__(
        self,
        dims: Dimensions,
        *,
        kernel: Literal["se", "linear"] = "se",
        generator: torch.Generator | None = None,
        jitter: float = 1e-6,
        rollout_dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        self.latent_dim, self.output_dim, self.jitter = dims.latent, dims.output, jitter
        self.rollout_dtype = rollout_dtype
        latent_dim, dim = dims.latent, dims.latent + dims.input
        shape = (latent_dim, dims.inducing, dim)
        zeta = 4 * torch.rand(shape, generator=generator, dtype=torch.float64) - 2  # U(-2, 2)
        self.inducing = PyroParam(zeta)  # type: ignore[assignment]
        self.kernel: TransitionKernel = (
            SquaredExponential(dim, latent_dim, lengthscale=math.sqrt(2.0), variance=0.5**2)
            if kernel == "se"
            else Linear(dim, latent_dim)
        )
        f64 = torch.float64
        self.process_noise = PyroParam(  # type: ignore[assignment]
            torch.full((latent_dim,), 0.002**2, dtype=f64), constraints.positive
        )
        self.obs_noise = PyroParam(  # type: ignore[assignment]
            torch.full((dims.output,), 1.0**2, dtype=f64), constraints.positive
        )

    def factor(self) -> Tensor:
        """Cholesky factor of ``K_d``, shape ``(Dx, P, P)``."""
        gram = self.kernel.paired(self.inducing, self.inducing)
        scale = gram.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None]
        eye = torch.eye(gram.shape[-1], dtype=gram.dtype)
        return jitter_cholesky(gram + self.jitter * scale * eye).factor

    def prior_z(self, chol: Tensor) -> dist.MultivariateNormal:
        """``p(z_d) = N(0, K_d)``, batch shape ``(Dx,)``, event ``(P,)``."""
        return dist.MultivariateNormal(
            torch.zeros(chol.shape[:-1], dtype=chol.dtype), scale_tril=chol
        )

    def rollout(self, x1: Tensor, z: Tensor, eps: Tensor, u: Tensor, chol: Tensor) -> Tensor:
        """Latent trajectories, deterministic given the initial state, ``z`` and the noise.

        With the SE kernel one autograd function (:mod:`sysid.se_rollout`: a training step
        in about half the time, docs/benchmarks.md, "Measured: speed"); otherwise
        :meth:`rollout_autograd`.
        Same arguments and result.
        """
        if not isinstance(self.kernel, SquaredExponential):
            return self.rollout_autograd(x1, z, eps, u, chol)
        samples, batch, dx = x1.shape
        alpha, precision = _inverse_products(z, chol)
        arguments = (
            x1.permute(2, 0, 1).reshape(dx, samples * batch),
            u.transpose(0, 1).repeat(1, samples, 1),  # (T, S B, Du), sample-major like x
            eps.permute(2, 3, 0, 1).reshape(eps.shape[2], dx, samples * batch),
            self.kernel.lengthscale,
            self.kernel.variance,
            self.inducing,
            alpha[:, 0].transpose(0, 1),
            precision,
            self.process_noise,
        )
        states = se_rollout(*(a.to(self.rollout_dtype) for a in arguments))  # (T, Dx, S B)
        return states.to(x1.dtype).view(-1, dx, samples, batch).permute(2, 3, 0, 1)

    def rollout_autograd(
        self, x1: Tensor, z: Tensor, eps: Tensor, u: Tensor, chol: Tensor
    ) -> Tensor:
        """:meth:`rollout` step by step under autograd, for any kernel.

        Args:
            x1: initial states, shape ``(S, B, Dx)``.
            z: inducing outputs, shape ``(S, 1, Dx, P)`` (one function draw per sample).
            eps: standard-normal transition noise, shape ``(S, B, T - 1, Dx)``.
            u: inputs, shape ``(B, T, Du)``.
            chol: :meth:`factor`.

        Returns:
            States, shape ``(S, B, T, Dx)``.
        """
        # Dimension-major layout: one (S B, D) x (D, P) product per latent dimension.
        samples, batch, dx = x1.shape
        alpha, precision = _inverse_products(z, chol)
        alpha = alpha.permute(2, 0, 1, 3)  # (Dx, S, 1, P)
        noise = eps.permute(3, 0, 1, 2).reshape(dx, samples * batch, -1)  # (Dx, S B, T-1)
        x = x1.permute(2, 0, 1).reshape(dx, samples * batch)
        cross = self.kernel.cross_to(self.inducing)
        process_noise = self.process_noise[:, None]
        inputs = u.transpose(0, 1).repeat(1, samples, 1)  # (T, S B, Du), sample-major like x
        states = [x]
        for t in range(noise.shape[-1]):
            k, prior_var = cross(torch.cat([x.T, inputs[t]], dim=-1))  # (Dx, S B, P), (Dx, S B)
            shift = (k.view(dx, samples, batch, -1) * alpha).sum(-1).view(dx, -1)
            var = (prior_var - ((k @ precision) * k).sum(-1)).clamp_min(0.0)
            x = x + shift + (var + process_noise).sqrt() * noise[..., t]
            states.append(x)
        stacked = torch.stack(states).view(-1, dx, samples, batch)  # (T, Dx, S, B)
        return stacked.permute(2, 3, 0, 1)

    def forward(
        self, u: Tensor, y: Tensor, num_samples: int, data_scale: float, kl_weight: float = 1.0
    ) -> Tensor:
        """The joint model of a minibatch of subtrajectories.

        Args:
            u: inputs, shape ``(B, T, Du)``.
            y: observed outputs, shape ``(B, T, Dy)``.
            num_samples: ``N`` latent trajectories per subtrajectory.
            data_scale: weight of the local (per-subtrajectory) terms, training samples over
                minibatch samples.
            kl_weight: weight of the latent sites' terms (their KLs) relative to the data.

        Returns:
            The sampled latent states, shape ``(N, B, T, Dx)``.
        """
        chol = self.factor()
        steps = y.shape[1]
        with pyro.plate("samples", num_samples, dim=-2):
            with poutine.scale(scale=kl_weight):
                z = pyro.sample("z", self.prior_z(chol).to_event(1))  # type: ignore[no-untyped-call]
            with pyro.plate("subtrajectories", y.shape[0], dim=-1), poutine.scale(scale=data_scale):
                with poutine.scale(scale=kl_weight):
                    x1 = pyro.sample("x1", _standard_normal(self.latent_dim))
                    eps = pyro.sample("eps", _transition_noise(steps - 1, self.latent_dim))
                x = self.rollout(x1, z, eps, u, chol)
                observed = dist.Normal(x[..., : self.output_dim], self.obs_noise.sqrt())
                likelihood = observed.to_event(2)  # type: ignore[no-untyped-call]
                pyro.sample("y", likelihood, obs=y)
        return x


def _inverse_products(z: Tensor, chol: Tensor) -> tuple[Tensor, Tensor]:
    """``K^-1 z`` of shape ``(S, 1, Dx, P)`` and ``K^-1`` of shape ``(Dx, P, P)`` from the
    factor ``chol`` of ``K``."""
    alpha = torch.cholesky_solve(z.unsqueeze(-1), chol).squeeze(-1)
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device)
    return alpha, torch.cholesky_solve(eye.expand_as(chol), chol)


def _standard_normal(*shape: int) -> dist.Independent:
    zeros = torch.zeros(shape, dtype=torch.float64)
    normal = dist.Normal(zeros, torch.ones_like(zeros))
    return normal.to_event(len(shape))  # type: ignore[no-untyped-call, no-any-return]


def _transition_noise(steps: int, latent_dim: int) -> dist.MaskedDistribution:
    """The ``eps`` site of model and guide: the same standard normal in both, so its KL is
    exactly 0; masked, so that neither its log-densities nor the KL are computed (the
    largest site: ``N B (T - 1) Dx`` values)."""
    return _standard_normal(steps, latent_dim).mask(False)  # type: ignore[no-untyped-call, no-any-return]


class Recognition(nn.Module):
    """``h(y_{1:L}, u_{1:L}) -> (mu_1, sigma_1)`` of eq. 94: a one-hidden-layer tanh network
    on the first ``L`` samples. The mean is an offset from ``[y_1, 0]``, since ``C = [I, 0]``
    makes the first ``Dy`` states the noise-free outputs.

    Args:
        window: ``L``.
        input_dim: ``Du``.
        output_dim: ``Dy``.
        latent_dim: ``Dx``.
        hidden: hidden units.
        init_std: initial ``sigma_1``.
        initialize: ``False`` leaves the weights uninitialized, to be loaded: no draw from
            torch's global generator, which a training in another thread may be using.
    """

    def __init__(
        self,
        window: int,
        input_dim: int,
        output_dim: int,
        latent_dim: int,
        *,
        hidden: int = 32,
        init_std: float = 0.1,
        initialize: bool = True,
    ) -> None:
        super().__init__()
        self.latent_dim, self.output_dim = latent_dim, output_dim

        def linear(inputs: int, outputs: int) -> nn.Linear:
            if initialize:  # nn.Linear's own initialization, from the global generator
                return nn.Linear(inputs, outputs, dtype=torch.float64)
            layer: nn.Linear = torch.nn.utils.skip_init(  # type: ignore[no-untyped-call]
                nn.Linear, inputs, outputs, dtype=torch.float64
            )
            return layer

        self.output_layer = linear(hidden, 2 * latent_dim)
        self.net = nn.Sequential(
            linear(window * (input_dim + output_dim), hidden), nn.Tanh(), self.output_layer
        )
        if not initialize:
            return
        with torch.no_grad():
            self.output_layer.weight.mul_(0.1)
            self.output_layer.bias.zero_()
            self.output_layer.bias[latent_dim:] = math.log(math.expm1(init_std))  # softplus^-1

    def forward(self, u: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and std of ``q(x_1)``, each ``(B, Dx)``, from ``u (B, L, Du)``, ``y (B, L, Dy)``."""
        out = self.net(torch.cat([y, u], dim=-1).flatten(-2))
        offset = torch.zeros(*y.shape[:-2], self.latent_dim, dtype=y.dtype)
        offset[..., : self.output_dim] = y[..., 0, :]
        std = nn.functional.softplus(out[..., self.latent_dim :]) + 1e-6
        return offset + out[..., : self.latent_dim], std


class VariationalPosterior(LocalParamModule):
    """The guide ``q``: Gaussian inducing outputs and the recognition model (eqs. 85-86, 93).

    Args:
        dims: ``Dx``, ``Du``, ``Dy`` and ``P``.
        window: ``L`` of the recognition model.
        generator: seeds the inducing output means.
        initialize: ``False`` leaves the recognition network's weights to be loaded.
    """

    z_loc: Tensor
    """``mu_d``, shape ``(Dx, P)``."""
    z_scale: Tensor
    """``sqrt(diag Sigma_d)``, shape ``(Dx, P)``."""

    def __init__(
        self,
        dims: Dimensions,
        window: int,
        *,
        generator: torch.Generator | None = None,
        initialize: bool = True,
    ) -> None:
        super().__init__()
        self.window, self.latent_dim = window, dims.latent
        shape = (dims.latent, dims.inducing)
        loc = 0.05 * torch.randn(shape, generator=generator, dtype=torch.float64)
        self.z_loc = PyroParam(loc)  # type: ignore[assignment]
        self.z_scale = PyroParam(  # type: ignore[assignment]
            torch.full(shape, 0.01, dtype=torch.float64), constraints.positive
        )
        self.recognition = Recognition(
            window, dims.input, dims.output, dims.latent, initialize=initialize
        )

    def q_z(self) -> dist.MultivariateNormal:
        """``q(z_d)``, batch shape ``(Dx,)``, event ``(P,)``."""
        return dist.MultivariateNormal(self.z_loc, scale_tril=torch.diag_embed(self.z_scale))

    def q_x1(self, u: Tensor, y: Tensor) -> dist.Independent:
        """``q(x_1 | y_{1:L}, u_{1:L})`` per subtrajectory ``u (B, T, Du)``, ``y (B, T, Dy)``."""
        loc, std = self.recognition(u[:, : self.window], y[:, : self.window])
        return dist.Normal(loc, std).to_event(1)  # type: ignore[no-untyped-call, no-any-return]

    def forward(
        self, u: Tensor, y: Tensor, num_samples: int, data_scale: float, kl_weight: float = 1.0
    ) -> None:
        """The guide of :meth:`TransitionModel.forward` (same arguments)."""
        with pyro.plate("samples", num_samples, dim=-2):
            with poutine.scale(scale=kl_weight):
                pyro.sample("z", self.q_z().to_event(1))  # type: ignore[no-untyped-call]
            local = poutine.scale(scale=data_scale * kl_weight)
            with pyro.plate("subtrajectories", y.shape[0], dim=-1), local:
                pyro.sample("x1", self.q_x1(u, y))
                pyro.sample("eps", _transition_noise(y.shape[1] - 1, self.latent_dim))


@dataclass(frozen=True)
class SampledPrediction:
    """Sample-based free simulation of observations."""

    samples: Tensor
    """Observation samples (with sensor noise), shape ``(S, B, T, Dy)``."""
    mean: Tensor
    """Predictive mean, shape ``(B, T, Dy)``."""
    std: Tensor
    """Predictive std (spread of the noise-free samples plus sensor noise), ``(B, T, Dy)``."""
    noise_free: Tensor
    """The samples before sensor noise, ``(S, B, T, Dy)``."""
    noise_var: Tensor
    """Sensor noise variance per output, ``(Dy,)``."""

    def quantile(self, q: float | Tensor) -> Tensor:
        """Empirical quantiles over the samples: ``(B, T, Dy)``, or ``(Q, B, T, Dy)`` for many."""
        return torch.quantile(self.samples, torch.as_tensor(q, dtype=self.samples.dtype), dim=0)


@dataclass(frozen=True)
class SampledDynamics:
    """One draw of the transition function from ``q(z)``, stepped one period at a time: a
    learned simulator's dynamics (:class:`policies.plants.learned.LearnedPlant`), normalized
    units. Each step draws the GP's conditional spread and the process noise afresh, as the
    model's own free simulation does (eq. 92)."""

    model: TransitionModel
    guide: VariationalPosterior
    chol: Tensor
    """:meth:`TransitionModel.factor`."""
    z: Tensor
    """The inducing outputs drawn, ``(1, 1, Dx, P)``."""
    generator: torch.Generator

    def initial_state(self, u: Tensor, y: Tensor) -> Tensor:
        """A draw from the recognition model's ``q(x_1)`` given the first ``L`` inputs
        ``(L, Du)`` and outputs ``(L, Dy)``; shape ``(Dx,)``."""
        with torch.no_grad():
            loc, std = self.guide.recognition(u[None], y[None])
            state: Tensor = (loc + std * _randn(self.generator, *loc.shape))[0]
            return state

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """The next latent state ``(Dx,)`` from state ``x (Dx,)`` under input ``u (Du,)``."""
        with torch.no_grad():
            eps = _randn(self.generator, 1, 1, 1, x.shape[0])
            inputs = u.expand(1, 2, u.shape[0])  # the rollout applies u_t before x_{t+1}
            return self.model.rollout(x[None, None], self.z, eps, inputs, self.chol)[0, 0, -1]

    def observe(self, x: Tensor) -> Tensor:
        """A measurement of state ``x``: ``C x`` plus sensor noise, ``(Dy,)``."""
        dy = self.model.output_dim
        noise = self.model.obs_noise.detach().sqrt() * _randn(self.generator, dy)
        return x[:dy] + noise


def stratified_picks(count: int, batch_size: int, generator: torch.Generator) -> Tensor:
    """``batch_size`` window indices, one uniform draw from each of ``batch_size`` equal strata
    of ``range(count)``: every window as likely as under uniform sampling, but a minibatch
    spreads over the whole data (a lower-variance gradient at the same cost).

    Measured with the defaults (test RMSE, seeds 1-5, drive / actuator): uniform picks and
    the last iterate 0.535 / 0.479; stratified 0.497 / 0.533; uniform with iterate averaging
    0.530 / 0.457; both (the default) 0.501 / 0.502.
    """
    edges = torch.linspace(0, count, batch_size + 1, dtype=torch.float64)
    draws = torch.rand(batch_size, generator=generator, dtype=torch.float64)
    picks = (edges[:-1] + draws * (edges[1:] - edges[:-1])).floor().long()
    return picks.clamp(max=count - 1)


class PRSSM:
    """PR-SSM with minibatched subtrajectories and a recognition model.

    Args:
        window: ``L``, the samples the recognition model sees (the dataset's history).
        latent_dim: ``Dx`` (``None``: :func:`default_latent_dim`).
        num_inducing: ``P``.
        num_samples: ``N`` latent trajectories in the ELBO.
        batch_size: ``N_batch`` subtrajectories per step.
        subtrajectory_length: ``T_sub`` (``None``: 100, capped at the median recording).
        num_steps: Adam steps.
        lr: initial Adam learning rate.
        lr_final: learning rate of the last step (exponential decay from ``lr``).
        kl_weight: weight of the KL terms relative to the expected log-likelihood (1 is eq. 90).
            The thesis' implementation sums the log-likelihood over the ``N`` samples instead
            of averaging, i.e. weighs the KLs by ``1/N = 0.02``; at full weight ``q(z)`` widens
            on the small benchmark sets until the data is explained as sensor noise.
        max_grad_norm: clip of the gradient norm of the per-sample loss (backpropagation
            through time occasionally spikes; unclipped, ballbeam diverged at lr 0.03).
        predict_samples: ``S`` trajectories for predictions.
        kernel: ``"se"`` or ``"linear"``.
        rollout_dtype: arithmetic of the SE rollout, ``"float32"`` or ``"float64"`` (the GP
            algebra outside it stays float64).
        seed: seeds initialization, minibatches and sampling.
        monitor_every: steps between the free-simulation RMSEs reported to a callback.
        average_fraction: the returned parameters are the mean of the Adam iterates over
            the last ``average_fraction`` of the steps (Polyak-Ruppert averaging; ``0``: the
            last iterate). Without it the minibatch noise of the final steps decides the
            model; see :func:`stratified_picks` for what both measured.
    """

    fit_note: str | None = None  # training divergence raises instead (FloatingPointError)

    def __init__(
        self,
        window: int,
        *,
        latent_dim: int | None = None,
        num_inducing: int = 20,
        num_samples: int = 50,
        batch_size: int = 10,
        subtrajectory_length: int | None = DEFAULT_SUBTRAJECTORY_LENGTH,
        num_steps: int = 150,
        lr: float = 0.03,
        lr_final: float = 0.01,
        kl_weight: float = 0.02,
        max_grad_norm: float = 1.0,
        predict_samples: int = 100,
        kernel: Literal["se", "linear"] = "se",
        rollout_dtype: Literal["float64", "float32"] = "float64",
        seed: int = 0,
        monitor_every: int = 100,
        average_fraction: float = 1 / 3,
    ) -> None:
        if window < 1:
            raise ValueError(f"recognition window must be >= 1, got {window}")
        self.window, self.requested_latent_dim, self.num_inducing = window, latent_dim, num_inducing
        self.num_samples, self.batch_size = num_samples, batch_size
        self.subtrajectory_length = subtrajectory_length
        self.num_steps, self.lr, self.predict_samples = num_steps, lr, predict_samples
        self.kl_weight, self.max_grad_norm, self.lr_final = kl_weight, max_grad_norm, lr_final
        self.kernel, self.seed, self.monitor_every = kernel, seed, monitor_every
        self.rollout_dtype = rollout_dtype
        if not 0.0 <= average_fraction <= 1.0:
            raise ValueError(f"average_fraction {average_fraction} is not in [0, 1]")
        self.average_fraction = average_fraction
        self.model: TransitionModel | None = None
        self.guide: VariationalPosterior | None = None

    @property
    def lag(self) -> int:
        return self.window

    @property
    def latent_dim(self) -> int | None:
        """``Dx`` of the built model (before :meth:`build`: the requested one, maybe ``None``)."""
        return self.requested_latent_dim if self.model is None else self.model.latent_dim

    def build(self, input_dim: int, output_dim: int, *, initialize: bool = True) -> None:
        """Fresh model and guide with the defaults of Table 5 (seeded; ``initialize=False``
        leaves the recognition network's weights to be loaded)."""
        latent_dim = self.requested_latent_dim or default_latent_dim(output_dim)
        if latent_dim < output_dim:
            raise ValueError(
                f"latent dimension Dx={latent_dim} is smaller than the output dimension "
                f"Dy={output_dim}; C = [I, 0] observes the first Dy states"
            )
        generator = torch.Generator().manual_seed(self.seed)
        dims = Dimensions(latent_dim, input_dim, output_dim, self.num_inducing)
        rollout_dtype = getattr(torch, self.rollout_dtype)
        self.model = TransitionModel(
            dims, kernel=self.kernel, generator=generator, rollout_dtype=rollout_dtype
        )
        self.guide = VariationalPosterior(
            dims, self.window, generator=generator, initialize=initialize
        )

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: the state dicts of model and guide, prefixed."""
        model, guide = self._parts()
        return {f"{prefix}.{key}": value.detach()
                for prefix, part in (("model", model), ("guide", guide))
                for key, value in part.state_dict().items()}  # fmt: skip

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors` into a model built for ``Du``, ``Dy``, without a draw
        from torch's global generator (a benchmark records one job while the next trains)."""
        self.build(input_dim, output_dim, initialize=False)
        model, guide = self._parts()
        for prefix, part in (("model", model), ("guide", guide)):
            start = len(prefix) + 1
            part.load_state_dict(
                {k[start:]: v for k, v in tensors.items() if k.startswith(f"{prefix}.")}
            )

    def _parts(self) -> tuple[TransitionModel, VariationalPosterior]:
        if self.model is None or self.guide is None:
            raise RuntimeError("PR-SSM used before build/fit")
        return self.model, self.guide

    def subtrajectories(self, recordings: list[Recording]) -> tuple[Tensor, Tensor]:
        """Every window of ``T_sub`` consecutive samples of every recording.

        Returns:
            Inputs ``(W, T_sub, Du)`` and outputs ``(W, T_sub, Dy)``.

        Raises:
            ValueError: for no recordings, mismatched dimensions, or ``T_sub`` longer than
                every recording or not longer than the recognition window.
        """
        if not recordings:
            raise ValueError("PR-SSM needs at least one training recording")
        du, dy = recordings[0][0].shape[-1], recordings[0][1].shape[-1]
        for i, (u, y) in enumerate(recordings):
            if u.ndim != 2 or y.ndim != 2 or u.shape[0] != y.shape[0]:
                raise ValueError(
                    f"recording {i}: u {tuple(u.shape)}, y {tuple(y.shape)} must be "
                    "(T, Du), (T, Dy)"
                )
            if (u.shape[1], y.shape[1]) != (du, dy):
                raise ValueError(
                    f"recording {i} has Du={u.shape[1]}, Dy={y.shape[1]}; the first "
                    f"has Du={du}, Dy={dy}"
                )
        lengths = sorted(y.shape[0] for _, y in recordings)
        longest, median = lengths[-1], lengths[len(lengths) // 2]
        length = self.subtrajectory_length
        # capped at the median so that most recordings contribute windows (SARCOS: 67)
        length = min(DEFAULT_SUBTRAJECTORY_LENGTH, median) if length is None else length
        if length > longest:
            raise ValueError(
                f"subtrajectory length T_sub={length} is longer than every training "
                f"recording (longest: {longest} samples)"
            )
        if length <= self.window:
            raise ValueError(
                f"subtrajectory length T_sub={length} must exceed the recognition "
                f"window L={self.window}"
            )
        us, ys = [], []
        for u, y in recordings:
            if y.shape[0] >= length:
                us.append(u.unfold(0, length, 1).transpose(-1, -2))
                ys.append(y.unfold(0, length, 1).transpose(-1, -2))
        return torch.cat(us), torch.cat(ys)

    def fit(
        self,
        recordings: list[Recording],
        *,
        callback: Callback | None = None,
        monitor: list[Recording] | None = None,
    ) -> list[float]:
        """Maximize the ELBO with Adam on random minibatches of subtrajectories.

        Args:
            recordings: normalized inputs ``(T, Du)`` and outputs ``(T, Dy)`` per experiment.
            callback: called as ``callback(step, {"loss", "elbo", "grad_norm"})`` every step,
                with ``train_rmse`` (and ``test_rmse`` for ``monitor``) of a free simulation
                in normalized units every ``monitor_every`` steps and after the last.
            monitor: held-out recordings whose free-simulation RMSE the callback reports.

        Returns:
            The loss (negative ELBO per training sample) per step.
        """
        # validation off: it checks the arguments and values of every site in every step,
        # about a tenth of a step; a diverging step still raises (the loss is checked)
        with seeded(self.seed), pyro.validation_enabled(False):
            return self._fit(recordings, callback, monitor)

    def _fit(
        self,
        recordings: list[Recording],
        callback: Callback | None,
        monitor: list[Recording] | None,
    ) -> list[float]:
        u_windows, y_windows = self.subtrajectories(recordings)
        self.build(u_windows.shape[-1], y_windows.shape[-1])
        model, guide = self._parts()
        generator = torch.Generator().manual_seed(self.seed)
        total = sum(y.shape[0] for _, y in recordings)
        data_scale = total / (self.batch_size * y_windows.shape[1])
        elbo = pyro.infer.TraceMeanField_ELBO(max_plate_nesting=2)  # type: ignore[no-untyped-call]
        loss_module = elbo(model, guide)
        parameters = list(loss_module.parameters())
        optimizer = torch.optim.Adam(parameters, lr=self.lr)
        # decay to lr_final: the minibatch noise in the last steps decides the final model
        decay = (self.lr_final / self.lr) ** (1 / max(1, self.num_steps - 1))
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, decay)
        losses = []
        iterate_means = [torch.zeros_like(p) for p in parameters]
        first_averaged = self.num_steps - round(self.average_fraction * self.num_steps)
        for step in range(self.num_steps):
            pick = stratified_picks(y_windows.shape[0], self.batch_size, generator)
            optimizer.zero_grad()
            batch = (u_windows[pick], y_windows[pick], self.num_samples, data_scale, self.kl_weight)
            loss = loss_module(*batch)
            loss = loss / self.num_samples  # the sum over the samples plate -> their mean
            if not torch.isfinite(loss):
                raise FloatingPointError(f"PR-SSM training diverged at step {step}")
            (loss / total).backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(parameters, self.max_grad_norm)
            optimizer.step()
            schedule.step()
            averaged = step - first_averaged  # 0, 1, ... over the averaged steps
            last = step == self.num_steps - 1
            if averaged >= 0:
                with torch.no_grad():
                    for mean, p in zip(iterate_means, parameters, strict=True):
                        mean += (p - mean) / (averaged + 1)
                        if last:  # the model is the average of the last iterates
                            p.copy_(mean)
            losses.append(float(loss.detach()) / total)
            if callback is not None:
                metrics = {
                    "loss": losses[-1],
                    "elbo": -float(loss.detach()),
                    "grad_norm": float(grad_norm),
                }
                if step % self.monitor_every == 0 or last:
                    metrics["train_rmse"] = self._rmse(recordings)
                    if monitor:
                        metrics["test_rmse"] = self._rmse(monitor)
                callback(step, metrics)
        return losses

    def _rmse(self, recordings: list[Recording]) -> float:
        w = self.window
        return pooled_rmse([(self.simulate(u, y[:w]).mean[w:], y[w:]) for u, y in recordings])

    def sample(
        self, u: Tensor, y_init: Tensor, num_samples: int | None = None
    ) -> SampledPrediction:
        """Free simulation from the recognition model's initial state.

        Args:
            u: inputs, shape ``(B, T, Du)``.
            y_init: the first ``L`` outputs, shape ``(B, L, Dy)``.
            num_samples: ``S`` (``None``: ``predict_samples``).

        Returns:
            Samples ``(S, B, T, Dy)`` and their mean and std ``(B, T, Dy)``.
        """
        model, guide = self._parts()
        if y_init.shape[-2] != self.window:
            raise ValueError(
                f"y_init has {y_init.shape[-2]} samples; the recognition model "
                f"needs L={self.window}"
            )
        if u.shape[-2] < self.window:
            raise ValueError(f"{u.shape[-2]} input samples are fewer than L={self.window}")
        count = num_samples or self.predict_samples
        generator = torch.Generator().manual_seed(self.seed)
        with torch.no_grad():
            chol = model.factor()
            loc, std = guide.recognition(u[:, : self.window], y_init)
            x1 = loc + std * _randn(generator, count, *loc.shape)
            q_z = guide.q_z()
            z = q_z.loc + q_z.stddev * _randn(generator, count, 1, *q_z.loc.shape)
            eps = _randn(generator, count, u.shape[0], u.shape[1] - 1, model.latent_dim)
            states = model.rollout(x1, z, eps, u, chol)[..., : model.output_dim]
            noise = model.obs_noise.sqrt() * _randn(generator, *states.shape)
            var = states.var(0, unbiased=False) + model.obs_noise
        return SampledPrediction(
            states + noise, states.mean(0), var.sqrt(), states, model.obs_noise.detach()
        )

    def draw_dynamics(self, generator: torch.Generator) -> SampledDynamics:
        """One function draw from ``q(z)`` to step by hand (:class:`SampledDynamics`)."""
        model, guide = self._parts()
        with torch.no_grad():
            q_z = guide.q_z()
            z = q_z.loc + q_z.stddev * _randn(generator, 1, 1, *q_z.loc.shape)
            return SampledDynamics(model, guide, model.factor(), z, generator)

    def simulate(self, u: Tensor, y_init: Tensor) -> Predictive:
        """Free simulation of one experiment: ``u (T, Du)``, ``y_init (L, Dy)`` -> ``(T, Dy)``,
        the mixture of the noise-free samples."""
        pred = self.sample(u.unsqueeze(0), y_init.unsqueeze(0))
        return Predictive(pred.mean[0], pred.std[0] ** 2, pred.noise_free[:, 0], pred.noise_var)


def _randn(generator: torch.Generator, *shape: int) -> Tensor:
    return torch.randn(shape, generator=generator, dtype=torch.float64)
