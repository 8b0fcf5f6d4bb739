"""Shared fixtures: repository paths, the shared folder beside the project, small datasets."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sysid.data import (
    Channel,
    Dataset,
    Experiment,
    Protocol,
    Provenance,
    build_dataset,
    load_catalog,
    write_dataset,
)

REPO = Path(__file__).resolve().parents[1]
RAW = REPO / "datasets" / "raw"
CATALOG = REPO / "datasets" / "catalog.yaml"
# ../shared (or $DEFT_SHARED) holds data we may test against but never ship (GPL bags); optional.
SHARED = Path(os.environ.get("DEFT_SHARED", REPO.parent / "shared"))


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` (relative path -> bytes), to compare a store before and after."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def store_with(store: Path, *names: str) -> Path:
    """A Parquet store holding the named catalog datasets."""
    catalog = load_catalog(CATALOG)
    for name in names:
        write_dataset(build_dataset(name, catalog[name], RAW), store)
    return store


def make_experiment(
    name: str = "train", split: str = "train", samples: int = 20, dt: float = 0.1, seed: int = 0
) -> Experiment:
    rng = np.random.default_rng(seed)
    return Experiment(
        name=name,
        t=dt * np.arange(samples),
        u=rng.standard_normal((samples, 2)),
        y=rng.standard_normal((samples, 1)),
        inputs=(Channel("force", "input", "N"), Channel("valve", "input", "a.u.")),
        outputs=(Channel("angle", "output", "rad"),),
        dt=dt,
        split=split,  # type: ignore[arg-type]
        provenance=Provenance("made-up.csv", "0" * 64),
    )


@pytest.fixture
def small_dataset() -> Dataset:
    return Dataset(
        name="small",
        experiments=(make_experiment(), make_experiment("test", "test", 10, seed=1)),
        protocol=Protocol(history_u=2, history_y=3),
        description="a made-up dataset",
        info={"note": "test"},
    )


@pytest.fixture(scope="session", autouse=True)
def tracking_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One SQLite MLflow store for the session: tests never write to mlflow/ in the repo."""
    root = tmp_path_factory.mktemp("mlflow")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    saved = {k: os.environ.get(k) for k in ("MLFLOW_TRACKING_URI", "DEFT_MLFLOW_ARTIFACTS")}
    os.environ["MLFLOW_TRACKING_URI"] = uri
    os.environ["DEFT_MLFLOW_ARTIFACTS"] = str(root / "artifacts")
    yield uri
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture(autouse=True)
def _fresh_pyro_state() -> None:
    """Pyro's global param store starts empty in every test."""
    import pyro

    pyro.clear_param_store()
