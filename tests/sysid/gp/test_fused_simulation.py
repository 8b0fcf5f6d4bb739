"""The fused free simulation against free simulation through the torch moment matching."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sysid.gp import GPPosterior
from sysid.gp.fused_simulation import fused_free_simulation, supports
from sysid.narx import gp_step
from sysid.simulate import free_simulation
from tests.sysid.gp.test_gp import random_posterior


def _leaves(post: GPPosterior) -> dict[str, Tensor]:
    return {k: getattr(post, k).clone().requires_grad_() for k in post.__dataclass_fields__}


def _simulate(
    fused: bool,
    leaves: dict[str, Tensor],
    noises: Tensor,
    u: Tensor,
    y_init: Tensor,
    history: tuple[int, int],
    noisy_start: bool,
) -> tuple[Tensor, list[Tensor]]:
    """Means and variances side by side ``(T, 2)``, and the gradients of a loss on them."""
    post = GPPosterior(**leaves)
    process, observation = noises[0:1], noises[1:2]
    start = observation if noisy_start else torch.zeros_like(observation)
    simulate = fused_free_simulation if fused else free_simulation
    first = (post,) if fused else (gp_step(post),)
    pred = simulate(*first, u, y_init, *history, feedback_noise=process,  # type: ignore[operator]
                    output_noise=observation, init_var=start)  # fmt: skip
    g = torch.Generator().manual_seed(7)
    weights = torch.randn(2, *pred.mean.shape, generator=g, dtype=torch.float64)
    # a loss that reads every mean and variance, as the trajectory likelihood does
    loss = (weights[0] * pred.mean).sum() + (weights[1] * pred.var.log()).sum()
    inputs = [*leaves.values(), noises]
    grads = torch.autograd.grad(loss, inputs, allow_unused=True)
    stacked = torch.cat([pred.mean, pred.var], 1)
    filled = [torch.zeros_like(x) if g is None else g for x, g in zip(inputs, grads, strict=True)]
    return stacked, filled


# (seed, L_u, L_y, D_u, the given outputs' variance: MSGP's observation noise or GP-NARX's 0)
CASES = [(0, 2, 2, 1, True), (1, 1, 3, 2, True), (2, 3, 1, 1, False), (3, 0, 2, 1, True),
         (4, 10, 10, 1, False), (5, 10, 10, 1, True)]  # fmt: skip


@pytest.mark.parametrize(("seed", "history_u", "history_y", "input_dim", "noisy_start"), CASES)
def test_fused_simulation_equals_the_torch_one_with_gradients(
    seed: int, history_u: int, history_y: int, input_dim: int, noisy_start: bool
) -> None:
    dim = history_y + history_u * input_dim
    post = random_posterior(seed, dim, 1, inducing=12)
    g = torch.Generator().manual_seed(50 + seed)
    steps, lag = 40, max(history_u, history_y)
    u = torch.randn(steps, input_dim, generator=g, dtype=torch.float64)
    y_init = torch.randn(lag, 1, generator=g, dtype=torch.float64)
    noises = torch.tensor([0.01, 0.02], dtype=torch.float64, requires_grad=True)
    assert supports(post, history_y)
    history = (history_u, history_y)
    reference, reference_grads = _simulate(False, _leaves(post), noises, u, y_init, history,
                                           noisy_start)  # fmt: skip
    fused, fused_grads = _simulate(True, _leaves(post), noises, u, y_init, history, noisy_start)
    names = [*post.__dataclass_fields__, "noises"]
    torch.testing.assert_close(fused, reference, rtol=1e-10, atol=1e-12)
    for name, a, b in zip(names, fused_grads, reference_grads, strict=True):
        scale = b.abs().max().clamp_min(1e-8)
        torch.testing.assert_close(a / scale, b / scale, rtol=0, atol=1e-10, msg=name)


def test_the_compiled_factorization_escalates_jitter_as_the_torch_one() -> None:
    from sysid.gp.fused_simulation import _jitter_cholesky
    from sysid.gp.linalg import jitter_cholesky

    g = torch.Generator().manual_seed(3)
    a = torch.randn(6, 3, generator=g, dtype=torch.float64)
    singular = a @ a.T - 1e-10 * torch.eye(6, dtype=torch.float64)  # rank 3, rounded below
    expected = jitter_cholesky(singular)
    assert expected.jitter > 0
    factor = torch.from_numpy(_jitter_cholesky(singular.numpy()))
    # the same jitter: the same product (the factor itself is ill-conditioned here)
    product = expected.factor @ expected.factor.T
    torch.testing.assert_close(factor @ factor.T, product, rtol=0, atol=1e-14)
    assert (factor - expected.factor).abs().max() < 1e-10
    with pytest.raises(ValueError, match="not positive definite"):
        _jitter_cholesky(-torch.eye(3, dtype=torch.float64).numpy())


def test_only_single_output_float64_models_with_fed_back_outputs_take_the_fused_path() -> None:
    assert supports(random_posterior(0, 3, 1), history_y=2)
    assert not supports(random_posterior(0, 3, 2), history_y=2)
    assert not supports(random_posterior(0, 3, 1), history_y=0)


def test_msgp_and_gp_narx_simulate_through_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import sysid.msgp
    import sysid.narx
    from sysid.msgp import MSGP
    from sysid.narx import GPNARX
    from tests.sysid.test_narx import linear_system

    calls: list[str] = []

    def counted(module: str) -> object:
        def call(*args: object, **kwargs: object) -> object:
            calls.append(module)
            return fused_free_simulation(*args, **kwargs)  # type: ignore[arg-type]

        return call

    monkeypatch.setattr(sysid.msgp, "fused_free_simulation", counted("msgp"))
    monkeypatch.setattr(sysid.narx, "fused_free_simulation", counted("narx"))
    u, y = linear_system(60, 3, noise=0.05)
    narx = GPNARX(2, 2, num_inducing=10, num_steps=20)
    narx.fit([(u, y)])
    assert narx.posterior is not None
    fused = narx.simulate(u, y[:2])
    torch_path = free_simulation(narx.step(), u, y[:2], 2, 2, feedback_noise=narx.posterior.noise,
                                 output_noise=torch.zeros(1, dtype=torch.float64))  # fmt: skip
    torch.testing.assert_close(fused.mean, torch_path.mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fused.var, torch_path.var, rtol=1e-9, atol=1e-12)
    msgp = MSGP(1, 1, num_inducing=10, num_steps=2, init_steps=10, validation_fraction=0.0)
    msgp.fit([(u, y)])
    assert calls.count("narx") == 1 and calls.count("msgp") == 2  # one per Adam step
