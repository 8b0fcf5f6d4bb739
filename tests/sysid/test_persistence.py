"""Saved models predict exactly as the trained ones, from safetensors weights and a JSON spec."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch

from sysid.data import build_dataset, load_catalog
from sysid.evaluate import predict_test, training_recordings
from sysid.models import MODEL_NAMES
from sysid.persistence import ModelSpec, TrainedModel, load_model, save_model
from tests.conftest import CATALOG, RAW

SMALL_BUDGET = {
    "mean": {},
    "arx": {},
    "gp-narx": {"num_inducing": 20, "num_steps": 5},
    "msgp": {"num_inducing": 20, "num_steps": 3, "init_steps": 5},
    "prssm": {"num_steps": 3, "num_samples": 4, "predict_samples": 8},
}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_round_trip_predicts_identically(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    dataset = build_dataset("synthetic3", load_catalog(CATALOG)["synthetic3"], RAW)
    spec = ModelSpec.for_dataset(dataset, name, seed=3, options=SMALL_BUDGET[name])
    model = spec.build()
    model.fit(training_recordings(dataset))
    save_model(TrainedModel(spec, model), tmp_path / "model")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temporary left
    legacy = np.random.get_state()[1].copy()  # noqa: NPY002 -- the global one must stay
    generators = torch.get_rng_state(), legacy
    # ``random``'s state is watched by its setters: threads that earlier tests left (Dask,
    # Prefect) draw from it at any time, so comparing its state was flaky under xdist
    reseeded: list[str] = []
    for setter in ("seed", "setstate"):
        monkeypatch.setattr(random, setter, lambda *_, _name=setter, **__: reseeded.append(_name))
    loaded = load_model(tmp_path / "model")
    loaded_predictions = predict_test(loaded.model, dataset)
    # a benchmark loads one job's model while the next job trains on the global generators
    assert torch.equal(torch.get_rng_state(), generators[0])
    assert np.array_equal(np.random.get_state()[1], generators[1])  # noqa: NPY002
    assert reseeded == []
    assert loaded.spec == spec
    for before, after in zip(predict_test(model, dataset), loaded_predictions, strict=True):
        np.testing.assert_array_equal(before.mean, after.mean)
        np.testing.assert_array_equal(before.std, after.std)
    test = dataset.split("test")[0]
    mean, _ = loaded.predict(test.u, test.y[: loaded.lag])
    np.testing.assert_array_equal(mean, predict_test(model, dataset)[0].mean)


def test_corrupt_files_name_the_file(tmp_path: Path) -> None:
    dataset = build_dataset("synthetic3", load_catalog(CATALOG)["synthetic3"], RAW)
    spec = ModelSpec.for_dataset(dataset, "arx", seed=1)
    model = spec.build()
    model.fit(training_recordings(dataset))
    folder = save_model(TrainedModel(spec, model), tmp_path / "model")
    weights = folder / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(ValueError, match=r"weights\.safetensors: unreadable weights"):
        load_model(folder)
    (folder / "spec.json").write_text("{")
    with pytest.raises(ValueError, match=r"spec\.json: unreadable model spec"):
        load_model(folder)
    with pytest.raises(ValueError, match=r"spec\.json: unreadable"):
        load_model(tmp_path / "missing")


def test_wrong_shapes_are_refused(tmp_path: Path) -> None:
    dataset = build_dataset("synthetic3", load_catalog(CATALOG)["synthetic3"], RAW)
    spec = ModelSpec.for_dataset(dataset, "arx", seed=1)
    model = spec.build()
    model.fit(training_recordings(dataset))
    trained = TrainedModel(spec, model)
    test = dataset.split("test")[0]
    with pytest.raises(ValueError, match="u has shape"):
        trained.predict(test.u[:, None, :], test.y[: trained.lag])
    with pytest.raises(ValueError, match="y_init has shape"):
        trained.predict(test.u, test.y[: trained.lag + 1])
