"""Synthetic systems: our difference equations reproduce the published realizations exactly."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from sysid.data.synthetic import SYSTEMS, generate
from tests.conftest import RAW

# thesis system -> published file (datasets/raw/sysid_benchmarks/README in the shared folder)
PUBLISHED = {
    1: "identificationExample2",
    2: "identificationExample3",
    3: "identificationExample4",
    4: "identificationExample1",
}


@pytest.mark.parametrize("number", sorted(PUBLISHED))
def test_equation_reproduces_published_noise_free_test_output(number: int) -> None:
    data = scipy.io.loadmat(RAW / "sysid_benchmarks" / f"{PUBLISHED[number]}.mat", squeeze_me=True)
    np.testing.assert_allclose(
        SYSTEMS[number].simulate(data["uNew"]), data["yNew"], rtol=0, atol=1e-12
    )
    # and our deterministic test input is the published one
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(
        SYSTEMS[number].test_input(rng, data["uNew"].size), data["uNew"], atol=1e-12
    )


@pytest.mark.parametrize("number", sorted(SYSTEMS))
def test_generated_noise_level_and_counts(number: int) -> None:
    system = SYSTEMS[number]
    data = generate(number, seed=11)
    assert data.u_train.shape == (system.train_samples,) and data.y_test.shape == (
        system.test_samples,
    )
    noise = data.y_train - system.simulate(data.u_train)
    # sample std of n Gaussian draws: relative standard error 1/sqrt(2n); allow 4 of them
    assert abs(noise.std() / system.noise_std - 1) < 4 / np.sqrt(2 * noise.size)
    np.testing.assert_array_equal(
        data.y_test, system.simulate(data.u_test)
    )  # test output noise-free


def test_same_seed_same_data_other_seed_other_data() -> None:
    a, b, c = generate(5, 1), generate(5, 1), generate(5, 2)
    np.testing.assert_array_equal(a.y_train, b.y_train)
    assert a.spec_sha256 == b.spec_sha256 != c.spec_sha256
    assert not np.allclose(a.u_train, c.u_train)
    assert np.all(np.abs(a.u_train) <= 1)


def test_unknown_system_is_refused() -> None:
    with pytest.raises(ValueError, match="synthetic system 6"):
        generate(6, 0)


@pytest.mark.parametrize("number", sorted(PUBLISHED))
def test_published_noise_free_training_output_satisfies_the_equation(number: int) -> None:
    data = scipy.io.loadmat(RAW / "sysid_benchmarks" / f"{PUBLISHED[number]}.mat", squeeze_me=True)
    clean, u = data["y"] - data["n"], data["u"]
    predicted = [SYSTEMS[number].step(clean[[t - 1, t - 2]], u[t - 1]) for t in range(2, u.size)]
    np.testing.assert_allclose(predicted, clean[2:], rtol=0, atol=1e-12)
