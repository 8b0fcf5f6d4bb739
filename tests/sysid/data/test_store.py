"""Parquet store: exact round trip, idempotent writes, atomic replacement, readers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from sysid.data import Dataset, read_dataset, write_dataset
from sysid.data.store import METADATA_KEY, list_datasets, read_description
from tests.conftest import snapshot


def test_round_trip_preserves_values_channels_and_metadata(
    tmp_path: Path, small_dataset: Dataset
) -> None:
    assert write_dataset(small_dataset, tmp_path).status == "written"
    back = read_dataset(tmp_path, "small")
    assert back.protocol == small_dataset.protocol
    assert back.description == small_dataset.description and back.info == small_dataset.info
    assert back.inputs == small_dataset.inputs and back.outputs == small_dataset.outputs
    for a, b in zip(small_dataset.experiments, back.experiments, strict=True):
        assert (a.name, a.split, a.dt, a.provenance) == (b.name, b.split, b.dt, b.provenance)
        for field in ("t", "u", "y"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            assert getattr(b, field).dtype == np.float64
    np.testing.assert_array_equal(back.normalization.y_std, small_dataset.normalization.y_std)


def test_schema_layout_types_and_field_metadata(tmp_path: Path, small_dataset: Dataset) -> None:
    write_dataset(small_dataset, tmp_path)
    path = tmp_path / "dataset=small" / "split=train" / "part-0.parquet"
    schema = pq.read_schema(path)
    assert schema.names == ["experiment", "t", "u.force", "u.valve", "y.angle"]
    assert schema.field("experiment").type == pa.string()
    assert all(schema.field(n).type == pa.float64() for n in schema.names[1:])
    assert schema.field("y.angle").metadata == {b"unit": b"rad", b"role": b"output"}
    description = json.loads(schema.metadata[METADATA_KEY])
    assert description["protocol"] == {"history_u": 2, "history_y": 3}
    assert [e["samples"] for e in description["experiments"]] == [20, 10]
    assert read_description(tmp_path, "small") == description


def test_rewrite_of_equal_data_leaves_bytes_and_times_alone(
    tmp_path: Path, small_dataset: Dataset
) -> None:
    first = write_dataset(small_dataset, tmp_path)
    before = snapshot(tmp_path)
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.parquet")}
    second = write_dataset(small_dataset, tmp_path)
    assert second.status == "unchanged" and second.sha256 == first.sha256
    assert snapshot(tmp_path) == before
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.parquet")} == mtimes


def test_interrupted_write_leaves_the_old_dataset(
    tmp_path: Path, small_dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    write_dataset(small_dataset, tmp_path)
    before = snapshot(tmp_path)
    changed = Dataset("small", small_dataset.experiments[:1], small_dataset.protocol)

    def crash(*args: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "rename", crash)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(changed, tmp_path)
    monkeypatch.undo()
    assert snapshot(tmp_path) == before  # temporary folder removed, old files untouched


def test_swap_interrupted_between_renames_is_recovered(
    tmp_path: Path, small_dataset: Dataset
) -> None:
    write_dataset(small_dataset, tmp_path)
    before = snapshot(tmp_path / "dataset=small")
    os.rename(
        tmp_path / "dataset=small", tmp_path / ".old-small-abc"
    )  # as a crash mid-swap leaves it
    assert write_dataset(small_dataset, tmp_path).status == "unchanged"
    assert snapshot(tmp_path / "dataset=small") == before
    assert not list(tmp_path.glob(".old-*"))


def test_pandas_pyarrow_and_duckdb_read_the_store(tmp_path: Path, small_dataset: Dataset) -> None:
    write_dataset(small_dataset, tmp_path)
    frame = pd.read_parquet(tmp_path, filters=[("dataset", "=", "small")])
    assert len(frame) == 30 and set(frame["split"]) == {"train", "test"}
    table = ds.dataset(tmp_path, partitioning="hive").to_table(filter=ds.field("split") == "test")
    assert table.num_rows == 10
    count = duckdb.sql(
        f"select count(*) from read_parquet('{tmp_path}/**/*.parquet', hive_partitioning=true, "
        "union_by_name=true) where dataset = 'small' and split = 'train'"
    ).fetchall()
    assert count == [(20,)]
    assert list_datasets(tmp_path) == ["small"]


def test_missing_dataset_names_the_store(tmp_path: Path) -> None:
    from sysid.data import DataError

    with pytest.raises(DataError, match="no dataset 'nope' in store"):
        read_dataset(tmp_path, "nope")
