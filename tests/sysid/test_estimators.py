"""The notebook API: the README's quick start runs as written and reproduces the benchmark;
frames in, frames out, no global state touched."""

from __future__ import annotations

import json
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from sysid import ARX, GPNARX, MSGP, PRSSM, Dataset, TrainingMean, read_dataset
from sysid.data import DataError
from tests.conftest import REPO, store_with


def readme_quick_start() -> str:
    """The Python block after ``<!-- tested: tests/sysid/test_estimators.py -->``."""
    text = (REPO / "README.md").read_text()
    found = re.search(
        r"<!-- tested: tests/sysid/test_estimators.py -->\s*```python\n(.*?)```", text, re.S
    )
    assert found, "README.md lost its tested quick start"
    return found.group(1)


def test_the_readme_quick_start_runs_and_reproduces_the_benchmark(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store_with(tmp_path / "datasets" / "parquet", "dryer")
    monkeypatch.chdir(tmp_path)
    names: dict[str, object] = {}
    exec(compile(readme_quick_start(), "README.md", "exec"), names)
    frame, model, pred = names["frame"], names["model"], names["pred"]
    assert isinstance(frame, pd.DataFrame) and isinstance(model, PRSSM)
    assert isinstance(pred, pd.DataFrame)
    test = frame[frame.split == "test"]
    column = "y.air_temperature"
    assert list(pred.columns) == [f"{k}.{column}" for k in ("mean", "std", "q05", "q95")]
    assert pred.index.equals(test.index)
    error = (test[column] - pred[f"mean.{column}"]).to_numpy()[model.lag :]
    rmse = float(np.sqrt(np.mean(error**2)))
    # the committed benchmark (deft bench sysid --models prssm, README), seed 1 on dryer
    rows = json.loads((REPO / "bench" / "sysid-prssm.json").read_text())["rows"]
    (benchmark,) = [r for r in rows if (r["dataset"], r["seed"]) == ("dryer", 1)]
    assert rmse == pytest.approx(benchmark["rmse"], rel=1e-9)
    reloaded = PRSSM.load(tmp_path / "models" / "dryer")
    pd.testing.assert_frame_equal(reloaded.predict(test), pred)
    # the interval is the sample mixture's, not a Gaussian's around the mean
    z = ((pred[f"q95.{column}"] - pred[f"mean.{column}"]) / pred[f"std.{column}"]).to_numpy()
    assert not np.allclose(z, 1.6448536269514722, atol=1e-3)


def _frames(store: Path, name: str) -> tuple[Dataset, pd.DataFrame, pd.DataFrame]:
    dataset = read_dataset(store, name)
    frame = dataset.to_frame()
    return dataset, frame[frame.split == "train"], frame[frame.split == "test"]


@pytest.mark.parametrize(
    ("estimator", "name", "options"),
    [(ARX, "arx", {}), (GPNARX, "gp-narx", {"num_steps": 30}),
     (MSGP, "msgp", {"num_steps": 3, "num_inducing": 20}), (TrainingMean, "mean", {})],
)  # fmt: skip
def test_each_estimator_scores_as_the_benchmark_job(
    tmp_path: Path, estimator: type[GPNARX], name: str, options: dict[str, int]
) -> None:
    from pipelines.flows.training import train_and_evaluate

    store = store_with(tmp_path / "store", "synthetic3")
    dataset, train_frame, test_frame = _frames(store, "synthetic3")
    history = (dataset.protocol.history_u, dataset.protocol.history_y)
    # the user's own column names, float32 and integer columns: converted at the boundary
    renamed = train_frame.rename(columns={"u.u": "force", "y.y": "angle"})
    renamed = renamed.astype({"force": np.float32})
    train = Dataset.from_frame(
        renamed, inputs=["force"], outputs=["angle"], dt=dataset.dt, history=history
    )
    assert [c.column for c in train.inputs] == ["u.force"]
    assert train.experiments[0].u.dtype == np.float64
    model = estimator.for_dataset(train, seed=2, **options).fit(
        Dataset.from_frame(train_frame, ["u.u"], ["y.y"], dataset.dt, history)
    )
    pred = model.predict(test_frame)
    error = (test_frame["y.y"] - pred["mean.y.y"]).to_numpy()[model.lag :]
    row = train_and_evaluate(dataset, name, 2, options).row
    assert float(np.sqrt(np.mean(error**2))) == pytest.approx(row.rmse, rel=1e-9)
    z = (pred["q95.y.y"] - pred["mean.y.y"]) / pred["std.y.y"]
    assert np.allclose(z[pred["std.y.y"] > 0], 1.6448536269514722)


def test_fit_leaves_the_global_generators_as_they_were(tmp_path: Path) -> None:
    store = store_with(tmp_path / "store", "synthetic3")
    dataset = read_dataset(store, "synthetic3")

    # numpy's legacy global generator is the state a fit must not touch
    def seed_all() -> None:
        torch.manual_seed(123)
        np.random.seed(123)  # noqa: NPY002
        random.seed(123)

    def draw() -> tuple[torch.Tensor, np.ndarray, float]:
        return torch.rand(3), np.random.rand(3), random.random()  # noqa: NPY002

    seed_all()
    expected = draw()
    threads = torch.get_num_threads()
    seed_all()
    PRSSM.for_dataset(dataset, seed=5, num_steps=2).fit(dataset)
    assert torch.get_num_threads() == threads
    drawn = draw()
    assert torch.equal(drawn[0], expected[0]) and np.array_equal(drawn[1], expected[1])
    assert drawn[2] == expected[2]


def test_bad_frames_and_misuse_are_refused_clearly(tmp_path: Path) -> None:
    store = store_with(tmp_path / "store", "synthetic3")
    dataset, train_frame, test_frame = _frames(store, "synthetic3")
    args = {"dt": dataset.dt, "history": (2, 2)}
    with pytest.raises(DataError, match=r"no columns \['y.nope'\]"):
        Dataset.from_frame(train_frame, ["u.u"], ["y.nope"], **args)
    with pytest.raises(DataError, match=r"column 'split' is (object|str), not numeric"):
        Dataset.from_frame(train_frame, ["split"], ["y.y"], **args)
    broken = train_frame.copy()
    broken.iloc[7, broken.columns.get_loc("y.y")] = np.nan
    with pytest.raises(DataError, match="NaN/Inf"):
        Dataset.from_frame(broken, ["u.u"], ["y.y"], **args)
    train = Dataset.from_frame(train_frame, ["u.u"], ["y.y"], **args)
    with pytest.raises(RuntimeError, match="not fitted"):
        ARX.for_dataset(train).predict(test_frame)
    with pytest.raises(ValueError, match="no options"):
        GPNARX.for_dataset(train, num_stepz=3)
    model = ARX.for_dataset(train).fit(train)
    with pytest.raises(DataError, match=r"no column 'u\.u'"):
        model.predict(test_frame.drop(columns="u.u"))
    with pytest.raises(DataError, match="needs more than"):
        model.predict(test_frame.iloc[:2])
    folder = model.save(tmp_path / "arx")
    with pytest.raises(ValueError, match="holds a 'arx' model, not 'prssm'"):
        PRSSM.load(folder)


def test_importing_sysid_loads_neither_torch_nor_pyro() -> None:
    code = (
        "import sys, sysid, sysid.data; "
        "assert 'torch' not in sys.modules and 'pyro' not in sys.modules; print('ok')"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
        env=os.environ.copy(), timeout=60,
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
