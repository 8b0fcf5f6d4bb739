"""The predictive distributions' densities, intervals and measurement-noise expectations
against closed forms (scipy's normal) and Monte Carlo."""

import math

import numpy as np
import pytest
from scipy.stats import norm

from sysid.predictive_density import Marginals, expected_under_measurement, scores


def _mixture(seed: int, samples: int = 7, points: int = 5, outputs: int = 2) -> Marginals:
    rng = np.random.default_rng(seed)
    components = rng.normal(size=(samples, points, outputs)) * np.array([1.0, 3.0])[:outputs]
    noise = np.array([0.3, 0.8])[:outputs]
    std = np.sqrt(components.var(axis=0) + noise**2)
    return Marginals(components.mean(axis=0), std, components, noise)


def test_a_gaussian_prediction_is_scored_by_the_normal_density_and_its_central_interval() -> None:
    mean, std = np.array([[0.0, 1.0]]), np.array([[2.0, 0.5]])
    y = np.array([[1.0, 2.5]])
    per_output, joint = Marginals(mean, std).log_density(y)
    np.testing.assert_allclose(per_output, norm.logpdf(y, mean, std), rtol=1e-13)
    np.testing.assert_allclose(joint, norm.logpdf(y, mean, std).sum(axis=1), rtol=1e-13)
    lower, upper = Marginals(mean, std).interval()
    np.testing.assert_allclose(lower, norm.ppf(0.025, mean, std), rtol=1e-12)
    np.testing.assert_allclose(upper, norm.ppf(0.975, mean, std), rtol=1e-12)
    assert scores(Marginals(mean, std), y).inside.tolist() == [[1.0, 0.0]]  # 0.5 and 3 std


def test_a_mixture_density_is_the_mean_of_its_components_and_its_joint_keeps_them_together() -> (
    None
):
    m = _mixture(1)
    assert m.samples is not None and m.noise_std is not None
    y = np.random.default_rng(2).normal(size=(5, 2))
    per_output, joint = m.log_density(y)
    component = norm.pdf(y[None], m.samples, m.noise_std)  # (S, N, Dy)
    np.testing.assert_allclose(np.exp(per_output), component.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(np.exp(joint), component.prod(axis=2).mean(axis=0), rtol=1e-12)
    # not the product of the marginals: the components tie the outputs together
    assert np.abs(joint - per_output.sum(axis=1)).max() > 1e-3


def test_a_mixture_of_one_sample_is_that_gaussian() -> None:
    samples, noise = np.array([[[0.5], [-1.0]]]), np.array([0.7])
    mixture = Marginals(samples[0], np.full((2, 1), 0.7), samples, noise)
    gaussian = Marginals(samples[0], np.full((2, 1), 0.7))
    y = np.array([[0.0], [1.0]])
    np.testing.assert_allclose(mixture.log_density(y)[0], gaussian.log_density(y)[0], rtol=1e-13)
    for a, b in zip(mixture.interval(), gaussian.interval(), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_a_mixture_interval_holds_95_percent_of_its_mass() -> None:
    m = _mixture(3)
    assert m.samples is not None and m.noise_std is not None
    lower, upper = m.interval()
    cdf = lambda x: norm.cdf((x[None] - m.samples) / m.noise_std).mean(axis=0)  # noqa: E731
    np.testing.assert_allclose(cdf(lower), 0.025, atol=1e-12)
    np.testing.assert_allclose(cdf(upper), 0.975, atol=1e-12)
    # Monte Carlo draws from the mixture land inside 95 % of the time (std 2e-4 at 1e6 draws)
    rng = np.random.default_rng(4)
    pick = rng.integers(0, m.samples.shape[0], size=1_000_000)
    draws = m.samples[pick, 2, 1] + m.noise_std[1] * rng.standard_normal(pick.size)
    share = np.mean((lower[2, 1] <= draws) & (draws <= upper[2, 1]))
    assert abs(share - 0.95) < 1e-3


def test_scores_against_a_measurement_of_noise_free_outputs_match_the_closed_form() -> None:
    mean, std, sigma = np.array([[0.0], [1.0]]), np.array([[1.0], [0.2]]), np.array([0.5])
    y = np.array([[0.3], [1.1]])
    point = expected_under_measurement(Marginals(mean, std), y, sigma)
    # E[-log N(y + e; m, s^2)] = ((y - m)^2 + sigma^2) / (2 s^2) + log(2 pi s^2) / 2
    expected = ((y - mean) ** 2 + sigma**2) / (2 * std**2) + 0.5 * np.log(2 * math.pi * std**2)
    np.testing.assert_allclose(-point.log_density, expected, rtol=1e-12)
    np.testing.assert_allclose(-point.joint_log_density, expected[:, 0], rtol=1e-12)
    half = 1.959963984540054 * std
    inside = norm.cdf((mean + half - y) / sigma) - norm.cdf((mean - half - y) / sigma)
    np.testing.assert_allclose(point.inside, inside, rtol=1e-12)
    # the noise-free target alone would count the narrow second point as inside for sure
    assert scores(Marginals(mean, std), y).inside[1, 0] == 1.0 > point.inside[1, 0]


@pytest.mark.parametrize("outputs", [1, 2])
def test_a_mixture_scored_against_a_measurement_agrees_with_monte_carlo(outputs: int) -> None:
    m = _mixture(5, outputs=outputs)
    y = np.random.default_rng(6).normal(size=(5, outputs))
    sigma = np.array([0.4, 1.0])[:outputs]
    point = expected_under_measurement(m, y, sigma)
    rng = np.random.default_rng(7)
    draws = 20_000
    noisy = y[None] + sigma * rng.standard_normal((draws, *y.shape))
    assert m.samples is not None
    repeated = Marginals(
        np.tile(m.mean, (draws, 1)), np.tile(m.std, (draws, 1)),
        np.tile(m.samples, (1, draws, 1)), m.noise_std,
    )  # fmt: skip
    per_output, joint = repeated.log_density(noisy.reshape(-1, outputs))
    lower, upper = m.interval()
    inside = ((lower <= noisy) & (noisy <= upper)).mean(axis=0)
    # Monte Carlo's standard error is under 0.01 for these log densities, 0.0035 for shares
    np.testing.assert_allclose(
        point.log_density, per_output.reshape(draws, 5, outputs).mean(axis=0), atol=0.03
    )
    np.testing.assert_allclose(
        point.joint_log_density, joint.reshape(draws, 5).mean(axis=0), atol=0.05
    )
    np.testing.assert_allclose(point.inside, inside, atol=0.015)


def test_a_mixture_without_its_noise_std_is_refused() -> None:
    with pytest.raises(ValueError, match="both its samples and its noise std"):
        Marginals(np.zeros((2, 1)), np.ones((2, 1)), np.zeros((3, 2, 1)))


def _correlated_gaussian(seed: int, points: int = 4) -> Marginals:
    rng = np.random.default_rng(seed)
    roots = rng.normal(size=(points, 2, 2))
    cov = roots @ roots.transpose(0, 2, 1) + 0.1 * np.eye(2)
    std = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return Marginals(rng.normal(size=(points, 2)), std, cov=cov)


def test_a_joint_gaussian_scores_the_output_vector_under_its_covariance() -> None:
    from scipy.stats import multivariate_normal

    m = _correlated_gaussian(8)
    assert m.cov is not None
    y = np.random.default_rng(9).normal(size=(4, 2))
    per_output, joint = m.log_density(y)
    want = [multivariate_normal(m.mean[n], m.cov[n]).logpdf(y[n]) for n in range(4)]
    np.testing.assert_allclose(joint, want, rtol=1e-12)
    np.testing.assert_allclose(per_output, norm.logpdf(y, m.mean, m.std), rtol=1e-12)
    independent = Marginals(m.mean, m.std).log_density(y)[1]
    assert np.abs(joint - independent).max() > 0.1  # the covariance matters here


def test_a_joint_gaussian_scored_against_a_measurement_agrees_with_monte_carlo() -> None:
    m = _correlated_gaussian(10)
    y = np.random.default_rng(11).normal(size=(4, 2))
    sigma = np.array([0.4, 1.0])
    point = expected_under_measurement(m, y, sigma)
    draws = 200_000
    noisy = y[None] + sigma * np.random.default_rng(12).standard_normal((draws, 4, 2))
    assert m.cov is not None
    repeated = Marginals(
        np.tile(m.mean, (draws, 1)), np.tile(m.std, (draws, 1)), cov=np.tile(m.cov, (draws, 1, 1))
    )
    joint = repeated.log_density(noisy.reshape(-1, 2))[1].reshape(draws, 4)
    # Monte Carlo's standard error is under 0.01 here
    np.testing.assert_allclose(point.joint_log_density, joint.mean(axis=0), atol=0.03)


def test_a_joint_covariance_of_the_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="joint covariance"):
        Marginals(np.zeros((3, 2)), np.ones((3, 2)), cov=np.zeros((3, 2, 3)))
