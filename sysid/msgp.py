r"""MSGP: a latent autoregressive GP trained on whole-trajectory predictions.

The latent, noise-free output :math:`x_t` follows a GP on its own history and the inputs,
parametrized by pseudo data (inducing inputs :math:`\bar X` and targets :math:`\bar y`);
observations add noise:

.. math::
    x_t = f(x_{t-1}, \dots, x_{t-L_y}, u_{t-1}, \dots, u_{t-L_u}) + \epsilon_t,\quad
    \epsilon_t \sim \mathcal N(0, \Sigma_x), \qquad y_t = x_t + \gamma_t,\quad
    \gamma_t \sim \mathcal N(0, \Sigma_y)

    f(x) \mid \bar X, \bar y \sim \mathcal N\big(k(x)^\top K^{-1}\bar y,\;
        k(x, x) - k(x)^\top K^{-1} k(x)\big), \quad K = K_{\bar X \bar X} + \Sigma_x

The loss is the negative log-likelihood of every observed trajectory under the
moment-matched predictive marginals (free simulation from the first ``L`` outputs, eq. 65)
plus the complexity penalty :math:`\tfrac12 \log|K|` (eqs. 69-70; written with the sign
that penalizes complexity, as in the log marginal likelihood, eq. 68). As a Pyro program:
the parameters are ``PyroParam``s, each trajectory's observations one ``pyro.sample``
site under its marginals, the penalty a ``pyro.factor``; the empty guide makes the ELBO
the log-likelihood, so maximizing it is maximum likelihood.

References:
    Doerr et al. (2017), "Optimizing long-term predictions for model-based policy search";
    Doerr (2021), Sec. 7.1, eqs. 65-79, appendix B.1.1 (v).

Longer training overfits on some datasets and keeps improving on others, and on some
recordings the trajectory likelihood leads away from a good GP-NARX. With
``validation_fraction > 0`` (the default: 0.2, at most 150 steps) the training data
choose, never the test data: the last whole recordings are held out when there are several
(that share of them, at least one), else the final segment of the one recording; a
selection run fits the GP-NARX on the rest and free-simulates the held-out data with it,
with the initialization and every ``check_every`` Adam steps; the final model is trained
afresh on all the data, and is the GP-NARX itself when that simulated the held-out data
best (:attr:`MSGP.selected`), else MSGP for the best step count. So MSGP never ends worse
on held-out training data than the GP-NARX it starts from.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroParam
from torch import Tensor
from torch.distributions import constraints

from sysid.closed_loop import LinearFeedback, closed_loop
from sysid.evaluate import pooled_rmse
from sysid.gp import GPPosterior, SquaredExponential, jitter_cholesky
from sysid.gp.fused_simulation import fused_free_simulation, supports
from sysid.gp.local_params import LocalParamModule
from sysid.gp.sparse import Callback
from sysid.narx import GPNARX, gp_step
from sysid.simulate import Predictive, Recording, free_simulation

Policy = LinearFeedback
"""A memoryless linear feedback on the measured outputs (:meth:`LinearFeedback.static`,
optionally clipped)."""
Policies = list[Policy | None] | None
"""Per recording, the feedback policy that produced its inputs (closed loop, eq. 66), or
``None`` for open-loop (given) inputs."""


def _likelihood(pred: Predictive, lag: int, joint: bool) -> dist.TorchDistribution:
    """The observations' predictive distribution per time step from row ``lag`` on (eq. 65):
    with ``joint``, the Gaussian of all outputs with their moment-matched covariance, else
    the product of the per-output marginals."""
    mean = pred.mean[lag:]
    if not joint or pred.cov is None or mean.shape[1] == 1:
        marginals = dist.Normal(mean, pred.var[lag:].sqrt())
        independent: dist.TorchDistribution = marginals.to_event(1)  # type: ignore[no-untyped-call]
        return independent
    cov = pred.cov[lag:]
    factor = jitter_cholesky((cov + cov.transpose(1, 2)) / 2).factor
    return dist.MultivariateNormal(mean, scale_tril=factor)


class _EmptyGuide(LocalParamModule):
    """Maximum likelihood: no latent sample sites to approximate."""

    def forward(self, recordings: list[Recording], policies: Policies = None) -> None:
        return None


class MSGP(LocalParamModule):
    """Multi-step GP model.

    Args:
        history_u: ``L_u``.
        history_y: ``L_y``.
        num_inducing: ``P`` pseudo inputs (the benchmark uses 100).
        num_steps: Adam steps on the trajectory likelihood (without validation), or the most
            the selection run may take (with validation, the default).
        lr: Adam learning rate.
        validation_fraction: share of the recordings (or of the one recording's tail) held
            out to choose between GP-NARX and MSGP's step counts (module docstring); ``0``
            trains MSGP for ``num_steps`` on everything.
        check_every: steps between validation checks (and one after the last step).
        patience: checks without a new validation minimum before the selection run stops.
        init_steps: L-BFGS steps of the sparse GP-NARX that initializes the model.
        process_noise_fraction: the share of the GP-NARX's noise variance that starts as
            process noise; the rest starts as observation noise.
        output_covariance: with several outputs, score each time step under the joint
            Gaussian of all outputs with their moment-matched covariance (eq. 65); ``False``
            drops the cross-output covariance (the product of the per-output marginals).
        seed: seeds the initialization.
        jitter: base relative jitter on ``K``.
    """

    inducing: Tensor
    """Pseudo inputs, shape ``(P, D)``."""
    targets: Tensor
    """Pseudo targets, shape ``(P, Dy)``."""
    process_noise: Tensor
    """``Sigma_x`` diagonal, shape ``(Dy,)``."""
    obs_noise: Tensor
    """``Sigma_y`` diagonal, shape ``(Dy,)``."""

    def __init__(
        self,
        history_u: int,
        history_y: int,
        *,
        num_inducing: int = 100,
        num_steps: int = 150,
        lr: float = 0.01,
        validation_fraction: float = 0.2,
        check_every: int = 10,
        patience: int = 3,
        init_steps: int = 300,
        process_noise_fraction: float = 0.1,
        output_covariance: bool = True,
        seed: int = 0,
        jitter: float = 1e-6,
    ) -> None:
        super().__init__()
        self.output_covariance = output_covariance
        self.history_u, self.history_y = history_u, history_y
        self.num_inducing, self.num_steps, self.lr = num_inducing, num_steps, lr
        self.init_steps, self.seed, self.jitter = init_steps, seed, jitter
        if not 0.0 <= validation_fraction < 1.0:
            raise ValueError(f"validation_fraction {validation_fraction} is not in [0, 1)")
        if not 0.0 < process_noise_fraction < 1.0:
            raise ValueError(f"process_noise_fraction {process_noise_fraction} is not in (0, 1)")
        self.process_noise_fraction = process_noise_fraction
        self.fit_note: str | None = None
        """The GP-NARX initialization's training restarts (:attr:`GPNARX.fit_note`), if any."""
        if check_every < 1 or patience < 1:
            raise ValueError(f"check_every {check_every} and patience {patience} must be >= 1")
        self.validation_fraction, self.check_every = validation_fraction, check_every
        self.patience = patience
        self.kernel: SquaredExponential | None = None
        self.selected_steps: int | None = None
        """Adam steps of the final training (chosen on held-out data, or ``num_steps``)."""
        self.selected = "msgp"
        """``gp-narx`` when validation chose the initializing GP-NARX, which then is the model."""
        self.narx: GPNARX | None = None
        """The GP-NARX of the last :meth:`initialize`."""

    @property
    def lag(self) -> int:
        return max(self.history_u, self.history_y)

    def initialize(
        self, recordings: list[Recording], *, callback: Callback | None = None
    ) -> list[float]:
        """Start from a sparse GP-NARX trained on the observations (appendix B.1.1 (v)).

        Returns:
            The GP-NARX training's losses (reported to ``callback`` as they come).
        """
        narx = GPNARX(
            self.history_u,
            self.history_y,
            num_inducing=self.num_inducing,
            num_steps=self.init_steps,
            seed=self.seed,
        )
        losses = narx.fit(recordings, callback=callback)
        self.narx, self.fit_note = narx, narx.fit_note
        post = narx.posterior
        if post is None:
            raise RuntimeError("GP-NARX initialization produced no posterior")
        with torch.no_grad():
            mean_at_inducing, _ = post.predict(post.inducing)
        # mostly observation noise: small process noise keeps the predicted states correlated
        # over time (the thesis' reason for PR-SSM's initialization, appendix C.1.2); an even
        # split gave dryer 0.155 (0.010) instead of 0.149 after the 50 steps
        process = post.noise * self.process_noise_fraction
        self._set_state(
            inducing=post.inducing,
            targets=mean_at_inducing,
            process_noise=process,
            obs_noise=post.noise - process,
            lengthscale=post.lengthscale,
            variance=post.variance,
        )
        return losses

    def _set_state(self, **tensors: Tensor) -> None:
        """The parameters, shapes as the class attributes, kernel ``(E, D)`` and ``(E,)``."""
        out, dim = tensors["lengthscale"].shape
        self.kernel = SquaredExponential(dim, out)
        self.kernel.lengthscale = tensors["lengthscale"].clone()
        self.kernel.variance = tensors["variance"].clone()
        # fixed at the GP-NARX's: appendix B.1.1 (v) optimizes hyperparameters and targets
        # only; moving the P x D inputs as well overfits the training trajectories
        self.register_buffer("inducing", tensors["inducing"].clone())
        self.targets = PyroParam(tensors["targets"].clone())  # type: ignore[assignment]
        for name in ("process_noise", "obs_noise"):
            setattr(self, name, PyroParam(tensors[name].clone(), constraints.positive))

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: pseudo data, noises and kernel hyperparameters, or the
        selected GP-NARX's tensors under ``narx.``."""
        if self.selected == "gp-narx" and self.narx is not None:
            return {f"narx.{k}": v for k, v in self.narx.state_tensors().items()}
        if self.kernel is None:
            raise RuntimeError("MSGP.state_tensors before fit")
        names = ("inducing", "targets", "process_noise", "obs_noise")
        state = {name: getattr(self, name).detach() for name in names}
        state["lengthscale"] = self.kernel.lengthscale.detach()
        state["variance"] = self.kernel.variance.detach()
        return state

    def load_state_tensors(
        self, tensors: dict[str, Tensor], input_dim: int, output_dim: int
    ) -> None:
        """Restore :meth:`state_tensors` (the dimensions follow from the shapes)."""
        if any(k.startswith("narx.") for k in tensors):
            self.narx = GPNARX(self.history_u, self.history_y, num_inducing=self.num_inducing)
            narx_tensors = {k.removeprefix("narx."): v for k, v in tensors.items()}
            self.narx.load_state_tensors(narx_tensors, input_dim, output_dim)
            self.selected = "gp-narx"
            return
        self._set_state(**tensors)

    def _gram(self) -> Tensor:
        if self.kernel is None:
            raise RuntimeError("MSGP used before initialize/fit")
        k = self.kernel(self.inducing, self.inducing)  # (E, P, P)
        eye = torch.eye(k.shape[-1], dtype=k.dtype)
        scale = self.process_noise + self.jitter * self.kernel.variance
        gram: Tensor = k + scale[:, None, None] * eye
        return gram

    def factor(self) -> Tensor:
        """Cholesky factor of ``K``, shape ``(E, P, P)``."""
        return jitter_cholesky(self._gram()).factor

    def posterior(self, chol: Tensor | None = None) -> GPPosterior:
        """The latent GP as a predictor on its pseudo data (differentiable).

        Args:
            chol: :meth:`factor`, when the caller has it already.
        """
        chol = self.factor() if chol is None else chol
        eye = torch.eye(chol.shape[-1], dtype=chol.dtype).expand_as(chol)
        precision = torch.cholesky_solve(eye, chol)
        beta = (precision @ self.targets.T[..., None]).squeeze(-1)
        if self.kernel is None:
            raise RuntimeError("MSGP used before initialize/fit")
        return GPPosterior(
            inducing=self.inducing,
            beta=beta,
            precision=precision,
            lengthscale=self.kernel.lengthscale,
            variance=self.kernel.variance,
            noise=self.obs_noise,
        )

    def complexity(self, chol: Tensor | None = None) -> Tensor:
        """``0.5 log|K|`` summed over outputs (eq. 69), from :meth:`factor` if given."""
        chol = self.factor() if chol is None else chol
        half_logdet: Tensor = chol.diagonal(dim1=-2, dim2=-1).log().sum()
        return half_logdet

    def _simulate(
        self, posterior: GPPosterior, u: Tensor, y_init: Tensor, policy: Policy | None = None
    ) -> Predictive:
        if policy is None:
            if supports(posterior, self.history_y):
                return fused_free_simulation(
                    posterior, u, y_init, self.history_u, self.history_y,
                    feedback_noise=self.process_noise, output_noise=self.obs_noise,
                    init_var=self.obs_noise,
                )  # fmt: skip
            return free_simulation(
                gp_step(posterior), u, y_init, self.history_u, self.history_y,
                feedback_noise=self.process_noise, output_noise=self.obs_noise,
                init_var=self.obs_noise,
            )  # fmt: skip
        if policy.memory_dim:
            raise ValueError("MSGP's closed loop takes a feedback without memory")
        # from t = L - 1, whose command is the recording's: the window of given outputs
        # (latent, each with the observation noise's variance) and the commands before it
        lag, (ly, lu), dy = self.lag, (self.history_y, self.history_u), y_init.shape[1]
        window = torch.flip(y_init[lag - ly :], [0]).reshape(-1)
        commands = torch.flip(u[lag - lu : lag - 1], [0]).reshape(-1)
        start_cov = torch.block_diag(  # type: ignore[no-untyped-call]
            torch.diag(self.obs_noise.repeat(ly)),
            torch.zeros(commands.numel(), commands.numel(), dtype=u.dtype),
        )
        loop = closed_loop(
            gp_step(posterior), policy, torch.cat([window, commands])[None], start_cov[None],
            u.shape[0] - lag, history_y=ly, history_u=lu, feedback_noise=self.process_noise,
            output_noise=self.obs_noise, given_commands=u[lag - 1 : lag],
        )  # fmt: skip
        # next_cov's first block is Cov(x_{t+1}), process noise included
        cov = torch.cat(
            [
                torch.diag(self.obs_noise).expand(lag, dy, dy),
                loop.next_cov[0, :, :dy, :dy] + torch.diag(self.obs_noise),
            ]
        )
        return Predictive(
            mean=torch.cat([y_init, loop.x_mean[0, 1:]]),
            var=cov.diagonal(dim1=1, dim2=2),
            cov=cov,
        )

    def forward(self, recordings: list[Recording], policies: Policies = None) -> None:
        """The generative model: observations of each recording under its predictive marginals.

        Args:
            recordings: normalized inputs ``(T, Du)`` and outputs ``(T, Dy)`` per experiment.
            policies: per recording its feedback policy (closed loop: predicted inputs replace
                all but the first ``L`` given ones), or ``None`` for all open loop.
        """
        chol = self.factor()
        posterior = self.posterior(chol)
        for i, (u, y) in enumerate(recordings):
            policy = policies[i] if policies is not None else None
            pred = self._simulate(posterior, u, y[: self.lag], policy)
            with pyro.plate(f"time_{i}", pred.mean.shape[0] - self.lag):
                likelihood = _likelihood(pred, self.lag, self.output_covariance)
                pyro.sample(f"y_{i}", likelihood, obs=y[self.lag :])
        pyro.factor("complexity", -self.complexity(chol))

    def fit(
        self,
        recordings: list[Recording],
        *,
        policies: Policies = None,
        callback: Callback | None = None,
    ) -> list[float]:
        """Initialize from GP-NARX, then minimize the trajectory NLL (eq. 70) with Adam.

        With a ``validation_fraction``, a selection run on the fit part comes first (module
        docstring), then the final run on all of the data (none when GP-NARX was chosen).

        Args:
            recordings: normalized inputs ``(T, Du)`` and outputs ``(T, Dy)`` per experiment.
            policies: per recording the policy that closed the loop, or ``None`` (open loop).
            callback: called as ``callback(step, metrics)`` with one step count over both runs:
                at step 0 ``validation_rmse_gp_narx`` and ``validation_rmse_start`` (the
                GP-NARX's and the initialization's held-out RMSE, normalized units), then
                ``selection_loss`` and, every ``check_every`` steps, ``validation_rmse``
                during selection; ``loss`` during the final run (the GP-NARX's evidence
                loss and ``jitter`` when it was chosen).

        Returns:
            The loss (negative log-likelihood plus penalty, per observed sample) of every Adam
            step taken: the selection run's, then the final run's (the GP-NARX's training
            losses when it was chosen).

        Raises:
            ValueError: when validation is asked for but there is one recording, too short
                to split.
        """
        losses: list[float] = []
        self.selected, self.selected_steps, note = "msgp", self.num_steps, None
        if self.validation_fraction > 0:
            heads, tails = self._split(recordings, policies)
            self.selected, self.selected_steps, note, losses = self._select(heads, tails, callback)
        offset, chose_narx = len(losses), self.selected == "gp-narx"
        # the chosen GP-NARX is the final model: its training reports as the final run
        report = (lambda k, m: callback(offset + k, m)) if chose_narx and callback else None
        narx_losses = self.initialize(recordings, callback=report)
        self.fit_note = "; ".join(n for n in (self.fit_note, note) if n) or None
        if chose_narx:
            return losses + narx_losses
        final = self._train(recordings, policies, self.selected_steps, "loss", offset, callback)
        return losses + final

    def _split(
        self, recordings: list[Recording], policies: Policies
    ) -> tuple[list[tuple[Recording, Policy | None]], list[tuple[Recording, Policy | None]]]:
        """The fit part and the held-out part: the last whole recordings when there are
        several, else the tail of the one recording (with the ``L`` samples it starts from)."""
        pairs = [
            (r, policies[i] if policies is not None else None) for i, r in enumerate(recordings)
        ]
        if len(pairs) > 1:
            held = min(max(1, round(self.validation_fraction * len(pairs))), len(pairs) - 1)
            return pairs[:-held], pairs[-held:]
        heads, tails = [], []
        for (u, y), policy in pairs:
            steps = y.shape[0]
            cut = steps - round(self.validation_fraction * steps)
            if cut <= self.lag or cut >= steps:  # too short to split: train on all of it
                heads.append(((u, y), policy))
                continue
            heads.append(((u[:cut], y[:cut]), policy))
            tails.append(((u[cut - self.lag :], y[cut - self.lag :]), policy))
        if not tails:
            raise ValueError(
                f"no recording is long enough to hold out {self.validation_fraction:.0%} after "
                f"a history of {self.lag} samples; use validation_fraction=0"
            )
        return heads, tails

    def _select(
        self,
        heads: list[tuple[Recording, Policy | None]],
        tails: list[tuple[Recording, Policy | None]],
        callback: Callback | None,
    ) -> tuple[str, int, str, list[float]]:
        """Fit on the heads; the model (``gp-narx`` or ``msgp``) and MSGP step count whose
        free simulation of the tails is best, a note saying so, and the selection losses."""
        self.initialize([r for r, _ in heads])
        initial = self.narx

        def msgp(u: Tensor, y_init: Tensor, policy: Policy | None) -> Predictive:
            return self.simulate(u, y_init, policy=policy)

        start = self._held_out_rmse(tails, msgp)
        # the GP-NARX simulates open loop only; with closed-loop tails it is no candidate
        narx = float("inf")
        if initial is not None and all(p is None for _, p in tails):
            narx = self._held_out_rmse(tails, lambda u, y_init, _: initial.simulate(u, y_init))
        if callback is not None:
            first = {"validation_rmse_gp_narx": narx} if math.isfinite(narx) else {}
            callback(0, first | {"validation_rmse_start": start})
        best, best_steps, since_best = start, 0, 0

        def check(step: int) -> bool:
            nonlocal best, best_steps, since_best
            rmse = self._held_out_rmse(tails, msgp)
            if callback is not None:
                callback(step, {"validation_rmse": rmse})
            if rmse < best:
                best, best_steps, since_best = rmse, step + 1, 0
            else:
                since_best += 1
            return since_best >= self.patience

        losses = self._train(
            [r for r, _ in heads],
            [p for _, p in heads],
            self.num_steps,
            "selection_loss",
            0,
            callback,
            check,
        )
        scores = f"held-out RMSE: GP-NARX {narx:.4g}, MSGP {best:.4g} after {best_steps} steps"
        if narx <= best:
            return "gp-narx", 0, f"validation chose gp-narx ({scores})", losses
        return "msgp", best_steps, f"validation chose msgp ({scores})", losses

    def _held_out_rmse(
        self,
        tails: list[tuple[Recording, Policy | None]],
        simulate: Callable[[Tensor, Tensor, Policy | None], Predictive],
    ) -> float:
        """Free-simulation RMSE of ``simulate(u, y_init, policy)`` over the held-out samples
        (normalized units)."""
        lag = self.lag
        return pooled_rmse([(simulate(u, y[:lag], p).mean[lag:], y[lag:]) for (u, y), p in tails])

    def _train(
        self,
        recordings: list[Recording],
        policies: Policies,
        num_steps: int,
        metric: str,
        offset: int,
        callback: Callback | None,
        stop: Callable[[int], bool] | None = None,
    ) -> list[float]:
        """Adam on the trajectory loss from the current parameters; ``stop(step)``, called
        every ``check_every`` steps and after the last, ends the run early on ``True``."""
        samples = sum(y.shape[0] - self.lag for _, y in recordings)
        loss_module = pyro.infer.Trace_ELBO()(self, _EmptyGuide())  # type: ignore[no-untyped-call]
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=self.lr)
        losses = []
        for step in range(num_steps):
            optimizer.zero_grad()
            loss = loss_module(recordings, policies) / samples
            if not torch.isfinite(loss):
                raise FloatingPointError(f"MSGP training diverged at step {step}")
            loss.backward()
            optimizer.step()
            losses.append(float(loss.detach()))
            if callback is not None:
                callback(offset + step, {metric: losses[-1]})
            checkpoint = (step + 1) % self.check_every == 0 or step + 1 == num_steps
            if stop is not None and checkpoint and stop(step):
                break
        return losses

    def simulate(self, u: Tensor, y_init: Tensor, *, policy: Policy | None = None) -> Predictive:
        """Free simulation from ``L`` observed outputs ``(L, Dy)`` over inputs ``(T, Du)``.

        Closed loop with ``policy``, only the first ``L`` inputs are used (not when validation
        selected the GP-NARX, which simulates open loop only).
        """
        if self.selected == "gp-narx" and self.narx is not None:
            if policy is not None:
                raise ValueError("the selected GP-NARX simulates open loop only")
            return self.narx.simulate(u, y_init)
        with torch.no_grad():
            return self._simulate(self.posterior(), u, y_init, policy)
