"""Experiment and Dataset validation: every bad shape or value is refused, naming the source."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sysid.data import Channel, DataError, Dataset, Protocol
from tests.conftest import make_experiment


def replace(**changes: object) -> None:
    dataclasses.replace(make_experiment(), **changes)


def test_valid_experiment_has_shapes() -> None:
    e = make_experiment(samples=7)
    assert e.u.shape == (7, 2) and e.y.shape == (7, 1) and e.num_samples == 7
    assert [c.column for c in e.channels] == ["u.force", "u.valve", "y.angle"]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"u": np.zeros((20, 3))}, r"inputs u has shape \(20, 3\), expected \(T, 2\)"),
        ({"y": np.zeros(20)}, r"outputs y has shape \(20,\)"),
        ({"t": np.arange(19) * 0.1}, "lengths differ"),
        ({"y": np.full((20, 1), np.nan)}, "20 NaN/Inf value.* in y; first in channel 'y.angle'"),
        ({"u": np.where(np.eye(20, 2) > 0, np.inf, 0.0)}, "NaN/Inf value.* in u"),
        (
            {"t": np.r_[0.0, 0.1, 0.1, 0.3, np.arange(4, 20) * 0.1]},
            "duplicate timestamps at samples 1 and 2",
        ),
        ({"t": np.r_[0.0, 0.2, 0.1, np.arange(3, 20) * 0.1]}, "non-monotonic timestamps"),
        ({"t": np.arange(20) * 0.01}, "not uniform with period 0.1 s"),
        ({"dt": -1.0}, "sampling period -1.0 must be positive"),
        ({"split": "validation"}, "split 'validation'"),
        ({"outputs": (), "y": np.zeros((20, 0))}, "no output channel"),
    ],
)
def test_bad_experiment_is_refused_naming_the_source(
    changes: dict[str, object], message: str
) -> None:
    with pytest.raises(DataError, match=message) as info:
        replace(**changes)
    assert "made-up.csv" in str(info.value)


def test_channel_column_names_need_a_role_prefix() -> None:
    assert Channel.from_column("y.elbow_angle", "rad").role == "output"
    with pytest.raises(DataError, match=r"must be named 'u\.<name>'"):
        Channel.from_column("elbow_angle", "rad", "m.yaml")


def test_dataset_checks_consistency_and_normalizes_on_train() -> None:
    train = make_experiment(samples=50)
    test = make_experiment("test", "test", 30, seed=3)
    dataset = Dataset("d", (train, test), Protocol(1, 1))
    np.testing.assert_allclose(dataset.normalization.y_mean, train.y.mean(axis=0))
    np.testing.assert_allclose(dataset.normalization.u_std, train.u.std(axis=0))
    other = dataclasses.replace(make_experiment("x"), dt=0.2, t=0.2 * np.arange(20))
    with pytest.raises(DataError, match="channels/period"):
        Dataset("d", (train, other), Protocol(1, 1))
    with pytest.raises(DataError, match="no training experiment"):
        Dataset("d", (test,), Protocol(1, 1))
    with pytest.raises(DataError, match="duplicate experiment names"):
        Dataset("d", (train, train), Protocol(1, 1))


def test_constant_channel_normalizes_with_unit_scale() -> None:
    e = dataclasses.replace(make_experiment(), u=np.ones((20, 2)))
    assert np.all(Dataset("d", (e,), Protocol(1, 1)).normalization.u_std == 1.0)
