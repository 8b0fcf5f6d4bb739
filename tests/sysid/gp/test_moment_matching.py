"""The fast moment matching and its hand-written adjoint against the textbook formulas."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sysid.gp import GPPosterior, MomentMatcher, moment_match
from tests.sysid.gp.test_gp import random_posterior


def textbook_moment_match(post: GPPosterior, mean: Tensor, cov: Tensor) -> tuple[Tensor, ...]:
    """Appendix B.2 as written (LU solves, log-determinants of R), under autograd."""
    z, beta, lengthscale, sf2 = post.inducing, post.beta, post.lengthscale, post.variance
    dim = lengthscale.shape[1]
    eye = torch.eye(dim, dtype=mean.dtype)
    nu = z[None, :, :] - mean[:, None, :]  # (B, P, D)
    lam = lengthscale**2
    s_plus = cov[:, None] + torch.diag_embed(lam)[None]
    sol = torch.linalg.solve(s_plus, nu[:, None].transpose(-1, -2)).transpose(-1, -2)
    _, logdet_plus = torch.linalg.slogdet(s_plus)
    log_q = (
        sf2.log()[None, :, None]
        - 0.5 * (logdet_plus - lam.log().sum(-1)[None])[..., None]
        - 0.5 * (nu[:, None] * sol).sum(-1)
    )
    bq = beta[None] * log_q.exp()
    out_mean = bq.sum(-1)
    input_gain = (bq[..., None] * sol).sum(-2).transpose(-1, -2)
    inv_lam = 1 / lam
    zeta = nu[:, None] * inv_lam[None, :, None, :]  # (B, E, P, D)
    log_k = sf2.log()[None, :, None] - 0.5 * (nu[:, None] * zeta).sum(-1)
    r = cov[:, None, None] * (inv_lam[:, None, :] + inv_lam[None, :, :])[None, :, :, None, :] + eye
    t = torch.linalg.solve(r, cov[:, None, None].expand_as(r))
    _, logdet_r = torch.linalg.slogdet(r)
    zeta_a, zeta_b = zeta[:, :, None], zeta[:, None]
    quad = ((zeta_a[..., :, None, :] + zeta_b[..., None, :, :]) @ t[..., None, :, :]) * (
        zeta_a[..., :, None, :] + zeta_b[..., None, :, :]
    )
    log_qq = (
        log_k[:, :, None, :, None] + log_k[:, None, :, None, :] - 0.5 * logdet_r[..., None, None]
    ) + 0.5 * quad.sum(-1)
    qq = log_qq.exp()  # (B, E, E, P, P)
    second = torch.einsum("ai,baeij,ej->bae", beta, qq, beta)
    diag_qq = qq.diagonal(dim1=1, dim2=2).permute(0, 3, 1, 2)
    expected_var = sf2[None] - (post.precision[None] * diag_qq).sum((-1, -2))
    out_cov = second - out_mean[:, :, None] * out_mean[:, None, :] + torch.diag_embed(expected_var)
    return out_mean, out_cov, cov @ input_gain, input_gain


# (seed, D, E, B): B = E = 1 takes the single-output path
CASES = [
    (0, 1, 1, 1),
    (1, 3, 2, 2),
    (2, 4, 3, 1),
    (3, 6, 2, 3),
    (4, 5, 1, 1),
    (5, 20, 1, 1),
    (6, 3, 1, 2),
]


def _inputs(seed: int, dim: int, batch: int) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(50 + seed)
    mean = torch.randn(batch, dim, generator=g, dtype=torch.float64)
    a = 0.5 * torch.randn(batch, dim, dim, generator=g, dtype=torch.float64)
    cov = a @ a.mT
    cov[0, -1, :] = cov[0, :, -1] = 0.0  # a known input: singular Sigma
    return mean, cov


@pytest.mark.parametrize(("seed", "dim", "outputs", "batch"), CASES)
def test_moments_equal_the_textbook_formulas(seed: int, dim: int, outputs: int, batch: int) -> None:
    post = random_posterior(seed, dim, outputs)
    mean, cov = _inputs(seed, dim, batch)
    fast = moment_match(post, mean, cov)
    for got, want in zip(
        (fast.mean, fast.cov, fast.input_cov, fast.input_gain),
        textbook_moment_match(post, mean, cov),
        strict=True,
    ):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(("seed", "dim", "outputs", "batch"), CASES)
def test_the_adjoint_equals_autograd_through_the_textbook_formulas(
    seed: int, dim: int, outputs: int, batch: int
) -> None:
    """Gradients of a random functional of all four outputs with respect to every input."""
    base = random_posterior(seed, dim, outputs)
    mean, cov = _inputs(seed, dim, batch)
    g = torch.Generator().manual_seed(seed)
    weights = [
        torch.randn(s, generator=g, dtype=torch.float64)
        for s in ((batch, outputs), (batch, outputs, outputs), (batch, dim, outputs),
                  (batch, dim, outputs))
    ]  # fmt: skip

    def gradients(fn: object) -> list[Tensor]:
        leaves = {
            "mean": mean.clone().requires_grad_(),
            "root": torch.linalg.cholesky(cov + 1e-3 * torch.eye(dim, dtype=torch.float64))
            .clone()
            .requires_grad_(),  # Sigma = R R^T: symmetric perturbations only
            "inducing": base.inducing.clone().requires_grad_(),
            "beta": base.beta.clone().requires_grad_(),
            "precision": base.precision.clone().requires_grad_(),
            "lengthscale": base.lengthscale.clone().requires_grad_(),
            "variance": base.variance.clone().requires_grad_(),
        }
        post = GPPosterior(
            inducing=leaves["inducing"], beta=leaves["beta"], precision=leaves["precision"],
            lengthscale=leaves["lengthscale"], variance=leaves["variance"], noise=base.noise,
        )  # fmt: skip
        sigma = leaves["root"] @ leaves["root"].mT
        outputs = fn(post, leaves["mean"], sigma)  # type: ignore[operator]
        total = sum((w * o).sum() for w, o in zip(weights, outputs, strict=True))
        return list(torch.autograd.grad(total, list(leaves.values())))

    def fast(post: GPPosterior, m: Tensor, c: Tensor) -> tuple[Tensor, ...]:
        mm = MomentMatcher(post)(m, c)
        return mm.mean, mm.cov, mm.input_cov, mm.input_gain

    for got, want in zip(gradients(fast), gradients(textbook_moment_match), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-11)


def test_an_input_covariance_made_indefinite_by_rounding_still_factorizes() -> None:
    """Sigma + Lambda_ab just indefinite in one direction: jitter, finite moments."""
    post = random_posterior(4, 3, 2)
    lam = post.lengthscale**2
    lam_ab = 1 / (1 / lam[:, None] + 1 / lam[None])  # (E, E, D)
    cov = torch.diag(torch.tensor([0.3, 0.1, 0.0], dtype=torch.float64))
    cov[2, 2] = -float(lam_ab[..., 2].min()) * (1 + 1e-9)
    with pytest.raises(RuntimeError):
        torch.linalg.cholesky(cov + torch.diag_embed(lam_ab))
    mm = moment_match(post, torch.zeros(1, 3, dtype=torch.float64), cov[None])
    assert torch.isfinite(mm.cov).all() and torch.isfinite(mm.mean).all()
    # beside a healthy input, only the indefinite one takes jitter: the healthy one's
    # moments are what it gets alone (each loop of a batched closed loop stays itself)
    healthy = torch.diag(torch.tensor([0.3, 0.1, 0.2], dtype=torch.float64))
    both = moment_match(post, torch.zeros(2, 3, dtype=torch.float64), torch.stack([cov, healthy]))
    alone = moment_match(post, torch.zeros(2, 3, dtype=torch.float64), healthy.expand(2, 3, 3))
    torch.testing.assert_close(both.cov[1], alone.cov[0], rtol=1e-13, atol=0.0)
    torch.testing.assert_close(both.input_gain[1], alone.input_gain[0], rtol=1e-13, atol=0.0)


@pytest.mark.parametrize("outputs", [1, 2])
def test_free_simulation_through_it_equals_the_textbook_one_with_gradients(outputs: int) -> None:
    """40 moment-matched steps of a GP-NARX window (L_y = L_u = 2): the trajectory's moments
    and their gradients in the GP's tensors, as MSGP trains them."""
    from sysid.simulate import free_simulation

    dim = 2 * outputs + 2
    base = random_posterior(7 + outputs, dim, outputs)
    g = torch.Generator().manual_seed(outputs)
    u = torch.randn(40, 1, generator=g, dtype=torch.float64)
    y_init = 0.3 * torch.randn(2, outputs, generator=g, dtype=torch.float64)
    noise = torch.full((outputs,), 0.01, dtype=torch.float64)

    def trajectory_gradients(fn: object) -> list[Tensor]:
        leaves = [base.beta.clone().requires_grad_(), base.lengthscale.clone().requires_grad_(),
                  base.variance.clone().requires_grad_()]  # fmt: skip
        post = GPPosterior(inducing=base.inducing, beta=leaves[0], precision=base.precision,
                           lengthscale=leaves[1], variance=leaves[2], noise=noise)  # fmt: skip

        def step(mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            out = fn(post, mean, cov)  # type: ignore[operator]
            return out[0], out[1], out[-1]  # the gain

        pred = free_simulation(step, u, y_init, 2, 2, feedback_noise=noise, output_noise=noise)
        total = pred.mean.sin().sum() + pred.var.log().sum()
        return [total.detach(), *torch.autograd.grad(total, leaves)]

    def fast(post: GPPosterior, m: Tensor, c: Tensor) -> tuple[Tensor, ...]:
        mm = MomentMatcher(post)(m, c)
        return mm.mean, mm.cov, mm.input_gain

    for got, want in zip(
        trajectory_gradients(fast), trajectory_gradients(textbook_moment_match), strict=True
    ):
        torch.testing.assert_close(got, want, rtol=1e-8, atol=1e-10)
