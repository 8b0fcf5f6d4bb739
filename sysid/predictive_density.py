"""A free simulation's predictive distribution at each time step: its log density and its
central 95 % interval, the two things NLL and coverage are scored from.

Two kinds (:attr:`Marginals.kind`):

- ``gaussian``: the moment-matched models (ARX, GP-NARX, MSGP, the training mean) predict
  ``N(mean, std^2)`` per output; where the model gives the outputs' joint covariance
  (moment matching of several outputs), the output vector's density is that joint Gaussian's,
  else the product of the marginals (the training mean);
- ``sample mixture``: a sample-based model (PR-SSM) predicts ``S`` noise-free output
  trajectories ``f_s`` and a sensor noise std ``r``; its predictive distribution at a time
  step is the equal-weight mixture ``(1/S) sum_s N(f_s, diag(r^2))``, which is exactly the
  distribution its noisy samples are drawn from. Density and quantiles are the mixture's,
  not those of a Gaussian fitted to it.

Where a dataset's test output is recorded noise-free while the model predicts a measurement
(the synthetic systems), :func:`expected_under_measurement` scores the prediction against a
measurement ``y + e``, ``e ~ N(0, measurement_std^2)``, in expectation over ``e``: Gauss-Hermite
quadrature for the log density (closed form for a joint Gaussian's), closed form for the
coverage.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from numpy.typing import NDArray
from scipy.special import logsumexp, ndtr, ndtri

Array = NDArray[np.float64]
Kind = Literal["gaussian", "sample mixture"]

LEVEL = 0.95
QUADRATURE_NODES = 20
"""Gauss-Hermite nodes per output for expectations over measurement noise (the integrand is
a smooth log density; 20 nodes agree with the closed form of a Gaussian to 1e-12)."""
MAX_GRID_OUTPUTS = 2
"""A mixture's joint expectation takes ``QUADRATURE_NODES ** Dy`` density evaluations."""
BISECTION_STEPS = 60
"""Halvings of the bracket of a mixture quantile (its width shrinks by 2^-60)."""


@dataclass(frozen=True)
class Marginals:
    """The predictive distribution at ``N`` points (time steps) of ``Dy`` outputs."""

    mean: Array
    """``(N, Dy)``."""
    std: Array
    """``(N, Dy)``; a mixture's includes the spread of its components."""
    samples: Array | None = None
    """A sample mixture's noise-free components ``(S, N, Dy)``; ``None`` for a Gaussian."""
    noise_std: Array | None = None
    """A sample mixture's component std per output, ``(Dy,)``."""
    cov: Array | None = None
    """A Gaussian's joint covariance of the outputs ``(N, Dy, Dy)`` (its diagonal is
    ``std^2``), or ``None`` for independent outputs."""

    def __post_init__(self) -> None:
        if (self.samples is None) != (self.noise_std is None):
            raise ValueError("a sample mixture needs both its samples and its noise std")
        if self.cov is not None and (
            self.samples is not None or self.cov.shape != (*self.mean.shape, self.mean.shape[1])
        ):
            raise ValueError(
                f"a joint covariance {self.cov.shape} belongs to a Gaussian of mean "
                f"{self.mean.shape}"
            )
        if self.samples is not None and self.samples.shape[1:] != self.mean.shape:
            raise ValueError(
                f"samples {self.samples.shape} do not match the mean {self.mean.shape}"
            )

    @property
    def kind(self) -> Kind:
        return "gaussian" if self.samples is None else "sample mixture"

    def log_density(self, y: Array) -> tuple[Array, Array]:
        """Log predictive density of ``y (N, Dy)``: per output ``(N, Dy)`` (marginals) and
        of the whole output vector ``(N,)``: a Gaussian's with its joint covariance where
        it has one, else the product of its marginals; a mixture's is the mixture's own."""
        if self.samples is None:
            per_output = _normal_log_pdf(y, self.mean, self.std)
            if self.cov is None or y.shape[1] == 1:
                return per_output, per_output.sum(axis=1)
            return per_output, _mvn_log_pdf(y, self.mean, self.cov)
        assert self.noise_std is not None
        components = _normal_log_pdf(y[None], self.samples, self.noise_std)  # (S, N, Dy)
        count = math.log(self.samples.shape[0])
        per_output = logsumexp(components, axis=0) - count
        return per_output, logsumexp(components.sum(axis=2), axis=0) - count

    def interval(self, level: float = LEVEL) -> tuple[Array, Array]:
        """The central interval of probability ``level`` per output, lower and upper
        ``(N, Dy)``."""
        tail = (1 - level) / 2
        if self.samples is None:
            half = float(-ndtri(tail)) * self.std
            return self.mean - half, self.mean + half
        return self._mixture_quantile(tail), self._mixture_quantile(1 - tail)

    def _mixture_quantile(self, q: float) -> Array:
        assert self.samples is not None and self.noise_std is not None
        samples, noise = self.samples, self.noise_std
        low = samples.min(axis=0) - 10 * noise  # the mixture's CDF is 0 and 1 to 1e-23
        high = samples.max(axis=0) + 10 * noise
        for _ in range(BISECTION_STEPS):
            middle = (low + high) / 2
            below = ndtr((middle[None] - samples) / noise).mean(axis=0) < q
            low, high = np.where(below, middle, low), np.where(below, high, middle)
        return np.asarray((low + high) / 2, dtype=np.float64)


def _normal_log_pdf(y: Array, mean: Array, std: Array) -> Array:
    return -0.5 * (((y - mean) / std) ** 2 + np.log(2 * math.pi * std**2))


def _mvn_log_pdf(y: Array, mean: Array, cov: Array) -> Array:
    """``log N(y_n; mean_n, cov_n)`` per row, ``(N,)``."""
    factor = np.linalg.cholesky(cov)
    white = np.linalg.solve(factor, (y - mean)[..., None])[..., 0]
    half_logdet = np.log(np.diagonal(factor, axis1=1, axis2=2)).sum(axis=1)
    return np.asarray(
        -0.5 * (white**2).sum(axis=1) - half_logdet - 0.5 * y.shape[1] * math.log(2 * math.pi)
    )


@dataclass(frozen=True)
class PointScores:
    """Scores per point, to be pooled by the caller."""

    log_density: Array
    """Per output, ``(N, Dy)``."""
    joint_log_density: Array
    """Of the output vector, ``(N,)``."""
    inside: Array
    """Probability (0 or 1 for a measured ``y``) that the point is inside the central 95 %
    interval, ``(N, Dy)``."""


def scores(marginals: Marginals, y: Array) -> PointScores:
    """Log densities and interval membership of measured outputs ``y (N, Dy)``."""
    per_output, joint = marginals.log_density(y)
    lower, upper = marginals.interval()
    inside = ((lower <= y) & (y <= upper)).astype(np.float64)
    return PointScores(per_output, joint, inside)


def expected_under_measurement(
    marginals: Marginals, y: Array, measurement_std: Array
) -> PointScores:
    """Scores of a measurement ``y + e`` of noise-free outputs ``y (N, Dy)``, in expectation
    over ``e ~ N(0, diag(measurement_std^2))`` (``(Dy,)``)."""
    nodes, weights = hermegauss(QUADRATURE_NODES)
    weights = weights / weights.sum()  # the standard normal's expectation
    sigma = np.asarray(measurement_std, dtype=np.float64)
    per_output = sum(
        w * marginals.log_density(y + x * sigma)[0] for x, w in zip(nodes, weights, strict=True)
    )
    if marginals.samples is None and marginals.cov is not None and y.shape[1] > 1:
        # E log N(y + e; m, C) = log N(y; m, C) - tr(C^-1 diag(sigma^2)) / 2
        trace = np.einsum("nii->n", np.linalg.inv(marginals.cov) * sigma**2)
        joint = marginals.log_density(y)[1] - 0.5 * trace
    elif marginals.samples is None:  # a product of marginals: the expectation factors
        joint = per_output.sum(axis=1)
    else:  # the mixture's joint density needs the grid over all outputs
        if y.shape[1] > MAX_GRID_OUTPUTS:
            raise ValueError(
                f"a sample mixture of {y.shape[1]} outputs against noise-free outputs: the "
                f"expectation grid covers at most {MAX_GRID_OUTPUTS} outputs"
            )
        joint = np.zeros(y.shape[0])
        grid = itertools.product(range(QUADRATURE_NODES), repeat=y.shape[1])
        for index in grid:
            shift = nodes[list(index)] * sigma
            joint += np.prod(weights[list(index)]) * marginals.log_density(y + shift)[1]
    lower, upper = marginals.interval()
    inside = ndtr((upper - y) / sigma) - ndtr((lower - y) / sigma)
    return PointScores(np.asarray(per_output), joint, inside)
