"""Checks a benchmark makes before any work. Free of Prefect and MLflow, so the CLI runs them
before it starts Prefect; the flows run them again for API callers."""

from __future__ import annotations

from pathlib import Path

from sysid.data import DataError
from sysid.data.store import dataset_dir, read_description


def require_test_data(store: str | Path, names: list[str]) -> None:
    """Fail on the first dataset the benchmark cannot score: one without test experiments
    (ingested with a test fraction of 0, say).

    Raises:
        DataError: naming the dataset's folder in the store, or a dataset not in it.
    """
    for name in names:
        splits = {e["split"] for e in read_description(store, name)["experiments"]}
        if "test" not in splits:
            raise DataError(
                dataset_dir(Path(store), name),
                f"dataset '{name}' has no test data, which the benchmark scores "
                "(ingest it with a test fraction above 0)",
            )
