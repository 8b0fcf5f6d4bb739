"""Shared fixtures: repository paths, the shared folder beside the project, small datasets."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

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


def free_port() -> int:
    """A loopback port nobody listens on (for servers the tests start)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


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


@pytest.fixture
def own_tracking_store(
    tmp_path: Path, tracking_store: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[str]:
    """A tracking store of one test alone (registry versions count from 1), for this process
    and the subprocesses it starts; the session store is back afterwards."""
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("DEFT_MLFLOW_ARTIFACTS", str(tmp_path / "artifacts"))
    mlflow.set_tracking_uri(uri)  # clients made without a URI follow this, not the env
    yield uri
    mlflow.set_tracking_uri(tracking_store)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """The benchmark's setting: reductions in one order, so the run is reproducible."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _fresh_pyro_state() -> None:
    """Pyro's global param store starts empty in every test."""
    import pyro

    pyro.clear_param_store()
