"""The hand-written backward of PR-SSM's SE rollout against autograd at float64."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sysid.prssm import PRSSM, Dimensions, TransitionModel
from sysid.se_rollout import SERollout

F64 = torch.float64


def _relative_error(got: Tensor, expected: Tensor) -> float:
    got, expected = got.detach(), expected.detach()
    return float((got - expected).abs().max() / expected.abs().max())


def _perturbed_model(dims: Dimensions, seed: int) -> TransitionModel:
    model = TransitionModel(dims, generator=torch.Generator().manual_seed(seed))
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=F64))
    return model


@pytest.mark.parametrize(
    ("dx", "du", "samples", "batch", "steps"), [(4, 1, 6, 3, 15), (3, 2, 2, 5, 9)]
)
def test_states_and_gradients_equal_autograd(
    dx: int, du: int, samples: int, batch: int, steps: int
) -> None:
    model = _perturbed_model(Dimensions(dx, du, 1, 7), seed=dx)
    g = torch.Generator().manual_seed(0)
    x1 = torch.randn(samples, batch, dx, generator=g, dtype=F64).requires_grad_()
    z = torch.randn(samples, 1, dx, 7, generator=g, dtype=F64).requires_grad_()
    eps = torch.randn(samples, batch, steps - 1, dx, generator=g, dtype=F64).requires_grad_()
    u = torch.randn(batch, steps, du, generator=g, dtype=F64)
    weights = torch.randn(samples, batch, steps, dx, generator=g, dtype=F64)
    wrt = [x1, z, eps, *model.parameters()]

    def loss_and_grads(rollout: str) -> tuple[Tensor, list[Tensor | None]]:
        states = getattr(model, rollout)(x1, z, eps, u, model.factor())
        loss = (states * weights).sum() + 0.1 * (states**2).sum()
        return states.detach(), list(torch.autograd.grad(loss, wrt, allow_unused=True))

    states, grads = loss_and_grads("rollout")
    expected_states, expected_grads = loss_and_grads("rollout_autograd")
    assert _relative_error(states, expected_states) < 1e-10
    names = ["x1", "z", "eps", *(name for name, _ in model.named_parameters())]
    for name, grad, expected in zip(names, grads, expected_grads, strict=True):
        if expected is None:  # the observation noise does not enter the rollout
            assert grad is None, name
            continue
        assert grad is not None, name
        assert _relative_error(grad, expected) < 1e-10, name


def _autograd_loop(
    x1: Tensor, inputs: Tensor, noise: Tensor, weights: Tensor, offset: Tensor,
    log_variance: Tensor, variance: Tensor, alpha: Tensor, precision: Tensor,
    process_noise: Tensor,
) -> Tensor:  # fmt: skip
    """The forward loop of :class:`SERollout`, written plainly for autograd."""
    dx, trajectories = x1.shape
    samples = alpha.shape[1]
    x, states = x1, [x1]
    for t in range(len(noise)):
        f = torch.cat([x.T, inputs[t]], -1)
        features = torch.cat([f, f * f], -1).expand(dx, -1, -1)
        log_k = (offset[:, None, :] + features @ weights).clamp_max(log_variance[:, None, None])
        k = log_k.exp()
        var = variance[:, None] - ((k @ precision) * k).sum(-1)
        shift = (k.view(dx, samples, -1, k.shape[-1]) * alpha[:, :, None, :]).sum(-1)
        sd = (var.clamp_min(0.0) + process_noise[:, None]).sqrt()
        x = x + shift.view(dx, trajectories) + sd * noise[t]
        states.append(x)
    return torch.stack(states)


def test_clamped_cross_covariances_send_their_gradient_to_the_bound() -> None:
    """``log k`` above ``log sigma^2`` happens by rounding at an inducing input; here the
    offset is raised so that many entries are clamped, and the prior variance so that ``v``
    stays positive in some places and not in others."""
    dx, du, samples, batch, inducing, steps = 2, 1, 3, 2, 5, 8
    g = torch.Generator().manual_seed(5)

    def rand(*shape: int, scale: float = 1.0) -> Tensor:
        return (scale * torch.randn(*shape, generator=g, dtype=F64)).requires_grad_()

    a = torch.randn(dx, inducing, inducing, generator=g, dtype=F64)
    args = [
        rand(dx, samples * batch), torch.randn(steps, samples * batch, du, generator=g, dtype=F64),
        rand(steps - 1, dx, samples * batch), rand(dx, 2 * (dx + du), inducing, scale=0.3),
        rand(dx, inducing, scale=0.1), rand(dx, scale=0.1), rand(dx, scale=0.1).exp(),
        rand(dx, samples, inducing), (a @ a.transpose(-1, -2) / inducing).requires_grad_(),
        rand(dx).exp() * 1e-2,
    ]  # fmt: skip
    args[4] = (args[4] + 0.5).detach().requires_grad_()  # offset above log sigma^2: clamps
    wrt = [arg for arg in args if arg.requires_grad]
    weights = torch.randn(steps, dx, samples * batch, generator=g, dtype=F64)
    states = SERollout.apply(*args)  # type: ignore[no-untyped-call]
    expected = _autograd_loop(*args)
    assert _relative_error(states, expected) < 1e-12
    grads = torch.autograd.grad((states * weights).sum(), wrt)
    expected_grads = torch.autograd.grad((expected * weights).sum(), wrt)
    for grad, expected_grad in zip(grads, expected_grads, strict=True):
        assert _relative_error(grad, expected_grad) < 1e-10


def test_training_is_the_same_with_either_rollout(monkeypatch: pytest.MonkeyPatch) -> None:
    """A few Adam steps of a whole fit (ELBO, gradient clipping, averaging) agree to 1e-8."""
    g = torch.Generator().manual_seed(2)
    u = torch.randn(120, 1, generator=g, dtype=F64)
    y = torch.cumsum(0.2 * torch.randn(120, 1, generator=g, dtype=F64), 0)

    def fit() -> tuple[list[float], Tensor]:
        model = PRSSM(2, num_samples=6, batch_size=4, subtrajectory_length=30, num_steps=4)
        losses = model.fit([(u, y)])
        return losses, model.simulate(u, y[:2]).mean

    losses, mean = fit()
    monkeypatch.setattr(TransitionModel, "rollout", TransitionModel.rollout_autograd)
    expected_losses, expected_mean = fit()
    assert losses == pytest.approx(expected_losses, rel=1e-8)
    assert _relative_error(mean, expected_mean) < 1e-8


def test_a_float32_rollout_trains_like_float64() -> None:
    """The option for speed: the GP algebra stays float64; the losses of a few steps agree
    to 1e-4 (measured: 3e-5)."""
    g = torch.Generator().manual_seed(4)
    u = torch.randn(120, 1, generator=g, dtype=F64)
    y = torch.cumsum(0.2 * torch.randn(120, 1, generator=g, dtype=F64), 0)

    def fit(dtype: str) -> list[float]:
        model = PRSSM(2, num_samples=6, batch_size=4, subtrajectory_length=30, num_steps=4,
                      rollout_dtype=dtype)  # type: ignore[arg-type]  # fmt: skip
        return model.fit([(u, y)])

    assert fit("float32") == pytest.approx(fit("float64"), rel=1e-4)


def test_reused_buffers_keep_interleaved_passes_apart() -> None:
    """The buffers of a finished backward pass serve the next forward pass: two graphs
    alive at once (forward, forward, backward, backward) still get their own gradients, and
    a second backward pass through one graph is refused, not computed from reused memory."""
    model = _perturbed_model(Dimensions(3, 1, 1, 5), seed=7)
    g = torch.Generator().manual_seed(3)
    u = torch.randn(2, 12, 1, generator=g, dtype=F64)

    def draws() -> list[Tensor]:
        return [torch.randn(4, 2, 3, generator=g, dtype=F64).requires_grad_(),
                torch.randn(4, 1, 3, 5, generator=g, dtype=F64),
                torch.randn(4, 2, 11, 3, generator=g, dtype=F64)]  # fmt: skip

    first, second = draws(), draws()
    expected = [torch.autograd.grad(model.rollout_autograd(*d, u, model.factor()).sum(), d[0])
                for d in (first, second)]  # fmt: skip
    graphs = [model.rollout(*d, u, model.factor()).sum() for d in (first, second)]
    graphs[0].backward(retain_graph=True)
    graphs[1].backward()
    for d, (grad,) in zip((first, second), expected, strict=True):
        assert d[0].grad is not None
        assert _relative_error(d[0].grad, grad) < 1e-10
    with pytest.raises(RuntimeError, match="runs once"):
        graphs[0].backward()
