"""The five synthetic benchmark systems of the thesis' Table 3 (appendix B.1.2).

Each system is a difference equation in one input and one output. Training
data: a random input, the output simulated from rest (``y = 0`` before the
first step) with white Gaussian measurement noise added (output error, the
convention of the published realizations). Test data: the deterministic
input of Table 3 and the noise-free output. The noise level of Table 3 is a
standard deviation: the published realizations' noise has standard deviation
0.27, 0.61, 0.066 and 0.18 for systems 1-4 against 0.29, 0.65, 0.07, 0.18.

System 4 is Narendra & Parthasarathy's example with
``f(u) = 0.6 sin(pi u) + 0.3 sin(3 pi u) + 0.1 sin(5 pi u)``: the thesis' Table 3
as transcribed lacks the ``0.6 sin(pi u)`` term, but the published realization
(identificationExample1.mat) satisfies the full equation to 1e-15 and not the
shortened one; the tests check this.

References:
    Doerr (2021), Table 3; Mattos et al. (2016), Narendra & Parthasarathy (1990).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SyntheticSystem:
    """One system of Table 3."""

    number: int
    equation: str
    step: Callable[[Array, float], float]
    """``y_t`` from the past outputs ``(y_{t-1}, y_{t-2})`` and the input ``u_{t-1}``."""
    train_input: Callable[[np.random.Generator, int], Array]
    test_input: Callable[[np.random.Generator, int], Array]
    train_samples: int
    test_samples: int
    noise_std: float
    history_y: int
    history_u: int = 1

    def simulate(self, u: Array) -> Array:
        """Noise-free response from rest to the input ``u`` of shape ``(T,)``; returns ``(T,)``.

        The first ``history_y`` outputs are the rest state 0; the recursion starts
        at ``t = history_y``, as in the published realizations.
        """
        y = np.zeros(u.size)
        for t in range(self.history_y, u.size):
            past = np.array([y[t - 1], y[t - 2] if t >= 2 else 0.0])
            y[t] = self.step(past, float(u[t - 1]))
        return y


def _uniform(low: float, high: float) -> Callable[[np.random.Generator, int], Array]:
    return lambda rng, n: rng.uniform(low, high, size=n)


def _sines(*periods: float) -> Callable[[np.random.Generator, int], Array]:
    # Table 3 counts time from t = 1, as the published realizations do.
    return lambda rng, n: sum(
        (np.sin(2 * np.pi * np.arange(1, n + 1) / p) for p in periods), np.zeros(n)
    )


def _clipped_normal(rng: np.random.Generator, n: int) -> Array:
    return np.clip(rng.standard_normal(n), -1.0, 1.0)


SYSTEMS: dict[int, SyntheticSystem] = {
    1: SyntheticSystem(
        1,
        "y_t = y_{t-1} y_{t-2} (y_{t-1} + 2.5) / (1 + y_{t-1}^2 + y_{t-2}^2) + u_{t-1}",
        lambda y, u: y[0] * y[1] * (y[0] + 2.5) / (1 + y[0] ** 2 + y[1] ** 2) + u,
        _uniform(-2, 2),
        _sines(25),
        300,
        100,
        0.29,
        history_y=2,
    ),
    2: SyntheticSystem(
        2,
        "y_t = y_{t-1} / (1 + y_{t-1}^2) + u_{t-1}^3",
        lambda y, u: y[0] / (1 + y[0] ** 2) + u**3,
        _uniform(-2, 2),
        _sines(25, 10),
        300,
        100,
        0.65,
        history_y=1,
    ),
    3: SyntheticSystem(
        3,
        "y_t = (u_{t-1} - 0.8) u_{t-1} (u_{t-1} + 0.5) + 0.8 y_{t-1}",
        lambda y, u: (u - 0.8) * u * (u + 0.5) + 0.8 * y[0],
        _uniform(-1, 1),
        _sines(25),
        300,
        100,
        0.07,
        history_y=1,
    ),
    4: SyntheticSystem(
        4,
        "y_t = 0.3 y_{t-1} + 0.6 y_{t-2} + 0.6 sin(pi u_{t-1}) + 0.3 sin(3 pi u_{t-1})"
        " + 0.1 sin(5 pi u_{t-1})",
        lambda y, u: (
            0.3 * y[0]
            + 0.6 * y[1]
            + 0.6 * np.sin(np.pi * u)
            + 0.3 * np.sin(3 * np.pi * u)
            + 0.1 * np.sin(5 * np.pi * u)
        ),
        _uniform(-1, 1),
        _sines(250),
        500,
        500,
        0.18,
        history_y=2,
    ),
    5: SyntheticSystem(
        5,
        "y_t = y_{t-1} - 0.5 tanh(y_{t-1} + u_{t-1}^3)",
        lambda y, u: y[0] - 0.5 * np.tanh(y[0] + u**3),
        _clipped_normal,
        _clipped_normal,
        150,
        100,
        0.0025,
        history_y=1,
    ),
}


@dataclass(frozen=True)
class Realization:
    """Generated training and test signals of one system, each of shape ``(T,)``."""

    u_train: Array
    y_train: Array
    u_test: Array
    y_test: Array
    spec_sha256: str
    """sha256 of the canonical JSON generator specification (system, seed, counts)."""


def generate(number: int, seed: int) -> Realization:
    """Generate the training (noisy) and test (noise-free) data of a Table 3 system.

    Args:
        number: system 1 to 5.
        seed: seed of the ``numpy`` generator that draws inputs and noise.

    Raises:
        ValueError: for an unknown system number.
    """
    if number not in SYSTEMS:
        raise ValueError(f"synthetic system {number} is not one of {sorted(SYSTEMS)}")
    system = SYSTEMS[number]
    rng = np.random.default_rng(seed)
    u_train = system.train_input(rng, system.train_samples)
    noise = system.noise_std * rng.standard_normal(system.train_samples)
    u_test = system.test_input(rng, system.test_samples)
    spec = {
        "system": number,
        "seed": seed,
        "train": system.train_samples,
        "test": system.test_samples,
    }
    return Realization(
        u_train=u_train,
        y_train=system.simulate(u_train) + noise,
        u_test=u_test,
        y_test=system.simulate(u_test),
        spec_sha256=hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest(),
    )
