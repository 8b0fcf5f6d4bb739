"""Parquet store: exact round trip, idempotent writes, atomic replacement, readers."""

from __future__ import annotations

import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from sysid.data import DataError, Dataset, Protocol, read_dataset, write_dataset
from sysid.data.store import (
    METADATA_KEY,
    PART_FILE,
    list_datasets,
    read_description,
    stored_sha256,
)
from tests.conftest import make_experiment, snapshot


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
        tmp_path / "dataset=small", tmp_path / ".old-small-0123456789ab"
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


PREFIXED = ("synthetic4", "synthetic4-published")  # one name a prefix of the other


def versioned(name: str, version: int) -> Dataset:
    """A small dataset whose bytes differ per version, so every write swaps folders."""
    experiments = (
        make_experiment(seed=version),
        make_experiment("test", "test", 10, seed=version + 1000),
    )
    return Dataset(name, experiments, Protocol(history_u=2, history_y=3))


def same(a: Dataset, b: Dataset) -> bool:
    """Equal experiment names and values."""
    return [e.name for e in a.experiments] == [e.name for e in b.experiments] and all(
        np.array_equal(getattr(x, f), getattr(y, f))
        for x, y in zip(a.experiments, b.experiments, strict=True)
        for f in ("t", "u", "y")
    )


def problems(store: Path, expected: Dataset) -> list[str]:
    """What is wrong with a stored dataset compared with what was written (empty: intact)."""
    folder = store / f"dataset={expected.name}"
    missing = [s for s in ("train", "test") if not (folder / f"split={s}" / PART_FILE).is_file()]
    if missing:
        return [f"{expected.name}: split file(s) {missing} missing"]
    if not same(read_dataset(store, expected.name), expected):
        return [f"{expected.name}: read back differs from what was written"]
    return []


def test_parallel_writes_of_prefix_named_datasets_stay_intact(tmp_path: Path) -> None:
    # Two threads, 100 writes each, a new version every time: cleaning up 'synthetic4' once
    # removed the folders of 'synthetic4-published' (a name-prefix match) mid-write.
    barrier = threading.Barrier(len(PREFIXED))

    def writer(name: str) -> list[str]:
        barrier.wait()
        broken = []
        for version in range(100):
            dataset = versioned(name, version)
            try:
                status = write_dataset(dataset, tmp_path).status
            except OSError as error:
                broken.append(f"{name} version {version}: {error!r}")
                continue
            if status == "unchanged":
                broken.append(f"{name} version {version}: a new version reported unchanged")
            broken += [f"version {version}: {p}" for p in problems(tmp_path, dataset)]
        return broken

    with ThreadPoolExecutor(len(PREFIXED)) as pool:
        broken = [p for result in pool.map(writer, PREFIXED) for p in result]
    assert not broken, f"{len(broken)} of 200 writes broken, first: {broken[:3]}"
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == [
        "dataset=synthetic4",
        "dataset=synthetic4-published",
    ]


def test_backup_left_by_a_kill_is_restored_for_its_own_dataset_only(tmp_path: Path) -> None:
    # Earlier versions named backups the same way: .old-NAME-<12 hex digits>.
    a, b = (versioned(name, 0) for name in PREFIXED)
    write_dataset(a, tmp_path)
    write_dataset(b, tmp_path)
    files_b = snapshot(tmp_path / f"dataset={b.name}")
    backup = tmp_path / f".old-{b.name}-0123456789ab"  # a kill between B's two swap renames
    os.rename(tmp_path / f"dataset={b.name}", backup)
    statuses = [write_dataset(versioned(a.name, v), tmp_path).status for v in (1, 0)]
    assert snapshot(backup) == files_b  # writing A left B's backup alone
    assert statuses == ["replaced", "replaced"]
    assert b.name in list_datasets(tmp_path)
    assert not problems(tmp_path, b)  # reading B put its backup back
    assert snapshot(tmp_path / f"dataset={b.name}") == files_b and not backup.exists()
    os.rename(tmp_path / f"dataset={b.name}", backup)
    assert write_dataset(b, tmp_path).status == "unchanged"  # so does writing B
    assert snapshot(tmp_path / f"dataset={b.name}") == files_b and not backup.exists()


def test_parallel_writes_of_one_dataset_lose_nothing(tmp_path: Path) -> None:
    # Two ingests of one name at once: each write's clean-up removed the other's new folder.
    versions = {v: versioned("rig", v) for v in range(2)}
    barrier = threading.Barrier(2)

    def writer(version: int) -> list[str]:
        barrier.wait()
        broken = []
        for _ in range(50):
            try:
                write_dataset(versions[version], tmp_path)
            except OSError as error:
                broken.append(repr(error))
                continue
            try:
                back = read_dataset(tmp_path, "rig")
            except DataError as error:
                broken.append(f"version {version}: {error}")
                continue
            if not any(same(back, d) for d in versions.values()):
                broken.append(f"version {version}: read back equals neither version")
        return broken

    with ThreadPoolExecutor(2) as pool:
        broken = [p for result in pool.map(writer, versions) for p in result]
    assert not broken, f"{len(broken)} of 100 writes broken, first: {broken[:3]}"


def test_a_write_whose_files_vanish_during_the_swap_is_not_reported(
    tmp_path: Path, small_dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_rename = os.rename

    def rename_then_lose_a_file(src: str, dst: str) -> None:
        real_rename(src, dst)
        if Path(dst).name == "dataset=small":  # someone else deletes a file right after the swap
            (Path(dst) / "split=test" / PART_FILE).unlink()

    monkeypatch.setattr(os, "rename", rename_then_lose_a_file)
    with pytest.raises(OSError, match=r"split=test/part-0.parquet'\] are missing or differ"):
        write_dataset(small_dataset, tmp_path)


def test_replacing_a_dataset_says_so_with_both_digests(
    tmp_path: Path, small_dataset: Dataset
) -> None:
    first = write_dataset(small_dataset, tmp_path)
    assert first.status == "written" and first.previous_sha256 == ""
    changed = Dataset("small", small_dataset.experiments[:1], small_dataset.protocol)
    second = write_dataset(changed, tmp_path)
    assert second.status == "replaced"
    assert second.previous_sha256 == first.sha256 != second.sha256
    assert second.sha256 == stored_sha256(tmp_path, "small")
    assert write_dataset(changed, tmp_path).status == "unchanged"
