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

For a controlled plant (PILCO-PID's loop, thesis Sec. 7.1.4) the model takes PILCO's GP-NARX
structure (``narx_options``: change targets, a least-squares linear part, standardized
training on data in physical units): the pseudo data and hyperparameters then live in the GP's
standardized space, the linear part stays the GP-NARX's, and every prediction is in the
data's units. Closed-loop recordings are scored under the closed loop of the policy that
produced them, memory included; with ``window``, over stretches of ``window`` steps (each
started from its recorded outputs, all of a length propagated as one batch) instead of whole
recordings, which is what makes the loss affordable on minutes of 25 Hz rollouts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import pyro
import pyro.distributions as dist
import torch
from pyro.nn import PyroParam
from torch import Tensor
from torch.distributions import constraints

from sysid.evaluate import pooled_rmse
from sysid.gp import GPPosterior, SquaredExponential, jitter_cholesky
from sysid.gp.fused_simulation import fused_free_simulation, supports
from sysid.gp.local_params import LocalParamModule
from sysid.gp.sparse import Callback
from sysid.narx import GPNARX, gp_step
from sysid.recorded_loops import Policy, Segment, policy_memories, predict_segments, segment_loops
from sysid.simulate import Predictive, Recording, Step, free_simulation

Policies = list[Policy | None] | None
"""Per recording, the feedback policy that produced its inputs (closed loop, eq. 66), or
``None`` for open-loop (given) inputs."""


_STRUCTURE = ("input_scale", "output_scale", "linear", "bias")
"""Fixed tensors of a model with PILCO's GP-NARX structure (module docstring)."""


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

    def forward(
        self, recordings: list[Recording], policies: Policies = None, segments: object = None
    ) -> None:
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
        narx_options: options of the initializing :class:`GPNARX` (``target``, ``linear``,
            ``standardize``, ``snr_max``, ``lengthscale_max``); its structure is the model's.
        window: score stretches of this many predicted steps (module docstring) rather than
            whole recordings; ``None``: whole recordings.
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
        narx_options: Mapping[str, Any] | None = None,
        window: int | None = None,
    ) -> None:
        super().__init__()
        if window is not None and window < 1:
            raise ValueError(f"window {window} must be at least 1 step")
        self.narx_options, self.window = dict(narx_options or {}), window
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
        self.selection_note: str | None = None
        """Which model validation chose and on what scores (``None`` without validation)."""
        self.error_scale = torch.ones(1, dtype=torch.float64)
        """Per output, the unit of the held-out error (the data's spread when standardizing)."""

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
            **self.narx_options,
        )
        losses = narx.fit(recordings, callback=callback)
        self.narx, self.fit_note = narx, narx.fit_note
        post = narx.posterior
        if post is None:
            raise RuntimeError("GP-NARX initialization produced no posterior")
        scales: dict[str, Tensor] = {}
        if narx.scales is not None:  # refined where it was trained: the standardized space
            x_scale, t_scale = narx.scales
            post = post.rescaled(1 / x_scale, 1 / t_scale)
            scales = {"input_scale": x_scale, "output_scale": t_scale}
        linear, bias = narx.output_map()
        if linear is not None:
            scales |= {"linear": linear, "bias": torch.zeros_like(post.noise) if bias is None
                       else bias}  # fmt: skip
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
            **scales,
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
        # the fixed structure of PILCO's GP-NARX, if any: the standardization the GP lives
        # in and the linear part in the data's units (module docstring)
        for name in _STRUCTURE:
            if name in tensors:
                self.register_buffer(name, tensors[name].clone())
            elif name in self._buffers:
                del self._buffers[name]

    def state_tensors(self) -> dict[str, Tensor]:
        """What a trained model is: pseudo data, noises and kernel hyperparameters, or the
        selected GP-NARX's tensors under ``narx.``."""
        if self.selected == "gp-narx" and self.narx is not None:
            return {f"narx.{k}": v for k, v in self.narx.state_tensors().items()}
        if self.kernel is None:
            raise RuntimeError("MSGP.state_tensors before fit")
        names: tuple[str, ...] = ("inducing", "targets", "process_noise", "obs_noise")
        names = names + tuple(n for n in _STRUCTURE if n in self._buffers)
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
        """The latent GP as a predictor on its pseudo data (differentiable), in the data's
        units (rescaled from the standardized space when the model has one); its noise is
        the observation noise.

        Args:
            chol: :meth:`factor`, when the caller has it already.
        """
        chol = self.factor() if chol is None else chol
        eye = torch.eye(chol.shape[-1], dtype=chol.dtype).expand_as(chol)
        precision = torch.cholesky_solve(eye, chol)
        beta = (precision @ self.targets.T[..., None]).squeeze(-1)
        if self.kernel is None:
            raise RuntimeError("MSGP used before initialize/fit")
        posterior = GPPosterior(
            inducing=self.inducing,
            beta=beta,
            precision=precision,
            lengthscale=self.kernel.lengthscale,
            variance=self.kernel.variance,
            noise=self.obs_noise,
        )
        if "input_scale" in self._buffers:
            return posterior.rescaled(self.input_scale, self.output_scale)
        return posterior

    def noises(self) -> tuple[Tensor, Tensor]:
        """Process and observation noise variances ``(Dy,)`` in the data's units."""
        if "output_scale" in self._buffers:
            square = self.output_scale**2
            return self.process_noise * square, self.obs_noise * square
        return self.process_noise, self.obs_noise

    def output_map(self) -> tuple[Tensor | None, Tensor | None]:
        """The linear part ``(L, b)`` of ``x_{t+1} = L r + b + f(r)`` (:meth:`GPNARX.output_map`),
        or ``(None, None)``."""
        if "linear" in self._buffers:
            return self.linear, self.bias
        return None, None

    def step(self, posterior: GPPosterior | None = None) -> Step:
        """The one-step moments of the latent output (:func:`gp_step`, linear part included)."""
        return gp_step(self.posterior() if posterior is None else posterior, *self.output_map())

    def as_narx(self) -> GPNARX:
        """The trained model as a one-step GP-NARX in the data's units, fed back its process
        noise (what a closed loop on the measured plant adds each step; the observation noise
        is left out), or the GP-NARX itself when validation chose it."""
        if self.selected == "gp-narx" and self.narx is not None:
            self.narx.origin = self.selection_note
            return self.narx
        with torch.no_grad():
            process, _ = self.noises()
            posterior = dataclasses.replace(self.posterior().detached(), noise=process.detach())
            linear, bias = self.output_map()
        narx = GPNARX(self.history_u, self.history_y, target="output", linear=linear is not None)
        narx.posterior, narx.origin = posterior, self.selection_note
        if linear is not None and bias is not None:
            narx.linear_part, narx.bias = linear.detach().clone(), bias.detach().clone()
        return narx

    def complexity(self, chol: Tensor | None = None) -> Tensor:
        """``0.5 log|K|`` summed over outputs (eq. 69), from :meth:`factor` if given."""
        chol = self.factor() if chol is None else chol
        half_logdet: Tensor = chol.diagonal(dim1=-2, dim2=-1).log().sum()
        return half_logdet

    def _open_loop(self, posterior: GPPosterior, u: Tensor, y_init: Tensor) -> Predictive:
        """Free simulation over given inputs ``(T, Du)`` from ``L`` outputs ``(L, Dy)``."""
        process, obs = self.noises()
        if "linear" not in self._buffers and supports(posterior, self.history_y):
            return fused_free_simulation(
                posterior, u, y_init, self.history_u, self.history_y,
                feedback_noise=process, output_noise=obs, init_var=obs,
            )  # fmt: skip
        return free_simulation(
            self.step(posterior), u, y_init, self.history_u, self.history_y,
            feedback_noise=process, output_noise=obs, init_var=obs,
        )  # fmt: skip

    def _closed_loops(self, posterior: GPPosterior, segments: list[Segment]) -> list[Predictive]:
        """The latent model's predictions of segments of one length ``T``, one batch."""
        process, obs = self.noises()
        return segment_loops(self.step(posterior), segments, self.history_y, self.history_u,
                             feedback_noise=process, output_noise=obs, init_var=obs)  # fmt: skip

    def segments(self, recordings: list[Recording], policies: Policies) -> list[Segment]:
        """What the loss scores: whole recordings, or with :attr:`window` stretches of
        ``L + window`` samples (the last one ending with the recording), each with its
        policy's memory from the recorded outputs (:data:`Policy`)."""
        out: list[Segment] = []
        lag = self.lag
        for i, (u, y) in enumerate(recordings):
            policy = policies[i] if policies is not None else None
            steps = y.shape[0]
            length = steps if self.window is None else min(steps, lag + self.window)
            if length <= lag:
                continue
            starts = list(range(0, steps - length + 1, length - lag))
            if starts[-1] != steps - length:
                starts.append(steps - length)
            # before each stretch's first predicted command, at t = start + L - 1
            memories = None if policy is None else policy_memories(policy, y[: starts[-1] + lag])
            for start in starts:
                memory = None if memories is None else memories[start + lag - 1]
                end = start + length
                out.append((u[start:end], y[start:end], policy, memory))
        return out

    def predict_segments(self, segments: list[Segment], posterior: GPPosterior | None = None
                         ) -> list[Predictive]:  # fmt: skip
        """Predictions of :meth:`segments`: open-loop ones one by one, closed-loop ones (and,
        with a :attr:`window`, open-loop ones too, as a feedback that replays the recorded
        commands) batched by length."""
        posterior = self.posterior() if posterior is None else posterior
        return predict_segments(
            segments, self.lag, lambda u, y_init: self._open_loop(posterior, u, y_init),
            lambda group: self._closed_loops(posterior, group), batch_open=self.window is not None,
        )  # fmt: skip

    def forward(
        self,
        recordings: list[Recording],
        policies: Policies = None,
        segments: list[Segment] | None = None,
    ) -> None:
        """The generative model: observations of each recording (or, with :attr:`window`,
        each stretch of one) under its predictive marginals.

        Args:
            recordings: inputs ``(T, Du)`` and outputs ``(T, Dy)`` per experiment (normalized,
                or in physical units with a standardizing ``narx_options``).
            policies: per recording its feedback policy (closed loop: predicted inputs replace
                all but the first ``L`` given ones), or ``None`` for all open loop.
            segments: :meth:`segments` of these, when the caller has them already.
        """
        chol = self.factor()
        segments = self.segments(recordings, policies) if segments is None else segments
        predictions = self.predict_segments(segments, self.posterior(chol))
        for i, ((_, y, _, _), pred) in enumerate(zip(segments, predictions, strict=True)):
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
        outputs = torch.cat([y for _, y in recordings])
        self.error_scale = torch.ones(outputs.shape[1], dtype=outputs.dtype)
        if self.narx_options.get("standardize"):
            self.error_scale = outputs.std(0).clamp_min(1e-12)
        if self.validation_fraction > 0:
            heads, tails = self._split(recordings, policies)
            self.selected, self.selected_steps, note, losses = self._select(heads, tails, callback)
        offset, chose_narx = len(losses), self.selected == "gp-narx"
        # the chosen GP-NARX is the final model: its training reports as the final run
        report = (lambda k, m: callback(offset + k, m)) if chose_narx and callback else None
        narx_losses = self.initialize(recordings, callback=report)
        self.fit_note = "; ".join(n for n in (self.fit_note, note) if n) or None
        self.selection_note = note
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
        held_out = self.segments([r for r, _ in tails], [p for _, p in tails])

        def msgp() -> list[Predictive]:
            with torch.no_grad():
                return self.predict_segments(held_out)

        start = self._held_out_rmse(held_out, msgp())
        narx = math.inf
        if initial is not None:
            narx = self._held_out_rmse(held_out, narx_predictions(initial, held_out, self.window))
        if callback is not None:
            first = {"validation_rmse_gp_narx": narx} if math.isfinite(narx) else {}
            callback(0, first | {"validation_rmse_start": start})
        best, best_steps, since_best = start, 0, 0

        def check(step: int) -> bool:
            nonlocal best, best_steps, since_best
            rmse = self._held_out_rmse(held_out, msgp())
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

    def _held_out_rmse(self, segments: list[Segment], predictions: list[Predictive]) -> float:
        """Free-simulation RMSE over the held-out samples, per output in units of the data's
        spread when the model standardizes (normalized data: as it is); ``inf`` when a
        prediction overflowed."""
        lag, scale = self.lag, self.error_scale
        pairs = [(p.mean[lag:] / scale, y[lag:] / scale)
                 for (_, y, _, _), p in zip(segments, predictions, strict=True)]  # fmt: skip
        rmse = pooled_rmse(pairs)
        return rmse if math.isfinite(rmse) else math.inf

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
        segments = self.segments(recordings, policies)
        samples = sum(y.shape[0] - self.lag for _, y, _, _ in segments)
        loss_module = pyro.infer.Trace_ELBO()(self, _EmptyGuide())  # type: ignore[no-untyped-call]
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=self.lr)
        losses = []
        for step in range(num_steps):
            optimizer.zero_grad()
            loss = loss_module(recordings, policies, segments) / samples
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

        Closed loop with ``policy``, only the first ``L`` inputs are used (the policy's memory
        starts from ``y_init``, :data:`Policy`).
        """
        segment = (u, y_init, policy, None if policy is None else
                   policy_memories(policy, y_init[: self.lag - 1])[-1])  # fmt: skip
        if self.selected == "gp-narx" and self.narx is not None:
            return narx_predictions(self.narx, [segment], None)[0]
        with torch.no_grad():
            return self.predict_segments([segment])[0]


def narx_predictions(narx: GPNARX, segments: list[Segment], window: int | None) -> list[Predictive]:
    """A GP-NARX's predictions of MSGP's segments (:meth:`MSGP.predict_segments`), its noise
    fed back, none added to the outputs."""
    if narx.posterior is None:
        raise RuntimeError("narx_predictions before the GP-NARX is fitted")
    noise = narx.posterior.noise
    zero = torch.zeros_like(noise)

    def closed(group: list[Segment]) -> list[Predictive]:
        return segment_loops(narx.step(), group, narx.history_y, narx.history_u,
                             feedback_noise=noise, output_noise=zero, init_var=zero)  # fmt: skip

    return predict_segments(segments, narx.lag, narx.simulate, closed, window is not None)
