"""The Parquet store: one hive-partitioned dataset for all datasets.

Layout: ``STORE/dataset=NAME/split=SPLIT/part-0.parquet``, one row per
sample with columns ``experiment``, ``t`` and one float64 column per channel
(``u.<name>``, ``y.<name>``). Channel units and roles sit in the field
metadata; the whole dataset description (channels, protocol, normalization,
experiments with provenance) sits as JSON under the schema metadata key
``deft``, identical in every split file.

Writes are atomic per dataset: the new ``dataset=NAME`` folder is written
beside the old one as ``.tmp-NAME-TOKEN`` and swapped in by renames (the old
folder goes aside as ``.old-NAME-TOKEN`` until the new one is in), so readers
see the old or the new dataset, never a mix. TOKEN is 12 hex digits and those
folders are found by matching the whole name, so one dataset's write never
touches the folders of another whose name it prefixes. Writers and readers of
one dataset take a lock on the file ``.lock-NAME`` (exclusive to write,
shared to read). A backup left by a kill mid-swap is put back by the next
write or read of its dataset. Dot-prefixed names are ignored by pyarrow and
DuckDB. A write whose bytes equal what is stored touches nothing; a write
re-reads what it swapped in before it reports it.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sysid.data.errors import DataError
from sysid.data.experiment import (
    SPLITS,
    Channel,
    Dataset,
    Experiment,
    Protocol,
    Provenance,
    Split,
)

FORMAT = "deft-dataset/1"
METADATA_KEY = b"deft"
PART_FILE = "part-0.parquet"
_TOKEN = "[0-9a-f]{12}"


@dataclass(frozen=True)
class WriteResult:
    """What :func:`write_dataset` did."""

    status: Literal["written", "replaced", "unchanged"]
    """``written``: a new dataset; ``replaced``: other bytes were stored under the name;
    ``unchanged``: the same bytes were."""
    rows: int
    """Samples over all splits."""
    sha256: str
    """Digest over the stored split files, in split order."""
    previous_sha256: str = ""
    """For ``replaced``, the digest of the dataset it replaced (empty when it was incomplete)."""


def dataset_dir(store: Path, name: str) -> Path:
    return Path(store) / f"dataset={name}"


def _description(dataset: Dataset) -> dict[str, Any]:
    norm = dataset.normalization
    stats = {
        c.column: {"mean": float(m), "std": float(s)}
        for channels, means, stds in (
            (dataset.inputs, norm.u_mean, norm.u_std),
            (dataset.outputs, norm.y_mean, norm.y_std),
        )
        for c, m, s in zip(channels, means, stds, strict=True)
    }
    return {
        "format": FORMAT,
        "dataset": dataset.name,
        "description": dataset.description,
        "dt": dataset.dt,
        "channels": [
            {"column": c.column, "name": c.name, "role": c.role, "unit": c.unit}
            for c in dataset.inputs + dataset.outputs
        ],
        "protocol": {
            "history_u": dataset.protocol.history_u,
            "history_y": dataset.protocol.history_y,
        },
        "normalization": stats,
        "experiments": [
            {
                "name": e.name,
                "split": e.split,
                "samples": e.num_samples,
                "source": e.provenance.source,
                "sha256": e.provenance.sha256,
            }
            for e in dataset.experiments
        ],
        "info": dataset.info,
    }


def _split_table(dataset: Dataset, split: Split, description: dict[str, Any]) -> pa.Table:
    experiments = dataset.split(split)
    fields = [
        pa.field("experiment", pa.string()),
        pa.field("t", pa.float64(), metadata={"unit": "s"}),
    ]
    fields += [
        pa.field(c.column, pa.float64(), metadata={"unit": c.unit, "role": c.role})
        for c in dataset.inputs + dataset.outputs
    ]
    metadata = {METADATA_KEY: json.dumps(description, sort_keys=True).encode()}
    schema = pa.schema(fields, metadata=metadata)
    if not experiments:
        return schema.empty_table()
    names = np.concatenate([np.full(e.num_samples, e.name, dtype=object) for e in experiments])
    u = np.concatenate([e.u for e in experiments])
    y = np.concatenate([e.y for e in experiments])
    columns = [pa.array(names, pa.string()), pa.array(np.concatenate([e.t for e in experiments]))]
    columns += [pa.array(u[:, i]) for i in range(u.shape[1])]
    columns += [pa.array(y[:, i]) for i in range(y.shape[1])]
    return pa.Table.from_arrays(columns, schema=schema)


def encode(dataset: Dataset) -> dict[Split, bytes]:
    """The Parquet bytes of each split file; deterministic for equal datasets."""
    description = _description(dataset)
    encoded: dict[Split, bytes] = {}
    for split in SPLITS:
        buffer = io.BytesIO()
        pq.write_table(_split_table(dataset, split, description), buffer, compression="zstd")
        encoded[split] = buffer.getvalue()
    return encoded


def _digest(files: dict[Split, bytes]) -> str:
    h = hashlib.sha256()
    for split in SPLITS:
        h.update(hashlib.sha256(files[split]).digest())
    return h.hexdigest()


def _aside(store: Path, kind: str, name: str) -> list[Path]:
    """A dataset's own ``.tmp-NAME-TOKEN`` or ``.old-NAME-TOKEN`` folders.

    The whole folder name must match, so ``NAME`` cannot stand for a longer name it prefixes.
    """
    pattern = re.compile(re.escape(f".{kind}-{name}-") + _TOKEN)
    return [p for p in store.iterdir() if pattern.fullmatch(p.name)] if store.is_dir() else []


@contextmanager
def _locked(store: Path, name: str, *, shared: bool = False) -> Iterator[None]:
    """Hold the dataset's lock: exclusive for writers, shared for readers.

    A reader of a store it may not write (no lock file, read-only) reads without the lock.
    """
    path = store / f".lock-{name}"
    try:
        handle = open(path, "rb" if shared else "a+b")  # noqa: SIM115 (closed below)
    except OSError:
        if not shared:
            raise
        yield
        return
    with handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield


def _recover(store: Path, name: str) -> None:
    """Put back a dataset folder left aside by an interrupted swap; drop stale folders.

    Call with the dataset's exclusive lock held.
    """
    final = dataset_dir(store, name)
    backups = sorted(_aside(store, "old", name), key=lambda p: p.lstat().st_ctime_ns)
    if not final.exists() and backups:
        os.rename(backups[-1], final)  # the latest; under the lock only one swap is cut short
        backups = backups[:-1]
    for path in [*backups, *_aside(store, "tmp", name)]:
        shutil.rmtree(path, ignore_errors=True)


def _restore_if_aside(store: Path, name: str) -> None:
    """For readers: put back the dataset when only its backup is there."""
    if not dataset_dir(store, name).exists() and _aside(store, "old", name):
        with _locked(store, name):
            _recover(store, name)


def _stored_files(final: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(final)): p.read_bytes() for p in sorted(final.rglob("*")) if p.is_file()
    }


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _swap_in(store: Path, name: str, wanted: dict[str, bytes]) -> None:
    """Write ``wanted`` (relative path -> bytes) as the dataset's folder, atomically.

    Raises:
        OSError: when a file is missing or differs after the swap.
    """
    final = dataset_dir(store, name)
    token = uuid.uuid4().hex[:12]
    tmp = store / f".tmp-{name}-{token}"
    try:
        for relative, data in wanted.items():
            path = tmp / relative
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
        if final.exists():
            old = store / f".old-{name}-{token}"
            os.rename(final, old)
            os.rename(tmp, final)
            shutil.rmtree(old)
        else:
            os.rename(tmp, final)
        _fsync_dir(store)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    stored = _stored_files(final)
    if bad := sorted(r for r, data in wanted.items() if stored.get(r) != data):
        raise OSError(f"{final}: after the swap {bad} are missing or differ from what was written")


def write_dataset(dataset: Dataset, store: str | Path) -> WriteResult:
    """Write a dataset into the store, atomically, unless identical bytes are there.

    Args:
        dataset: the dataset to store (validated on construction).
        store: store root folder; created if missing.

    Returns:
        Whether files were written (or replaced others), the number of rows and the
        content digests.

    Raises:
        OSError: on I/O errors, or when what was swapped in does not read back as written.
    """
    store = Path(store)
    store.mkdir(parents=True, exist_ok=True)
    files = encode(dataset)
    wanted = {f"split={split}/{PART_FILE}": data for split, data in files.items()}
    rows = sum(e.num_samples for e in dataset.experiments)
    final = dataset_dir(store, dataset.name)
    with _locked(store, dataset.name):
        _recover(store, dataset.name)
        stored = _stored_files(final) if final.is_dir() else None
        if stored == wanted:
            return WriteResult("unchanged", rows, _digest(files))
        _swap_in(store, dataset.name, wanted)
    if stored is None:
        return WriteResult("written", rows, _digest(files))
    try:
        previous = _digest({split: stored[f"split={split}/{PART_FILE}"] for split in SPLITS})
    except KeyError:  # the replaced folder was incomplete
        previous = ""
    return WriteResult("replaced", rows, _digest(files), previous)


def stored_sha256(store: str | Path, name: str) -> str:
    """The content digest of a stored dataset, as :func:`write_dataset` reported it.

    Raises:
        DataError: when the dataset is not in the store.
    """
    store = Path(store)
    folder = dataset_dir(store, name)
    _restore_if_aside(store, name)
    try:
        with _locked(store, name, shared=True):
            files = {s: (folder / f"split={s}" / PART_FILE).read_bytes() for s in SPLITS}
    except OSError as error:
        raise DataError(folder, f"no dataset '{name}' in store {store}: {error}") from error
    return _digest(files)


def list_datasets(store: str | Path) -> list[str]:
    """Names of the datasets in the store, sorted (a dataset left aside by a kill is put back)."""
    root = Path(store)
    if not root.is_dir():
        return []
    aside = re.compile(r"\.old-(?P<name>.+)-" + _TOKEN)
    for path in root.iterdir():
        if match := aside.fullmatch(path.name):
            _restore_if_aside(root, match["name"])
    return _names(root)


def _names(root: Path) -> list[str]:
    return sorted(p.name.removeprefix("dataset=") for p in root.glob("dataset=*") if p.is_dir())


def _read_description(store: Path, name: str) -> dict[str, Any]:
    path = dataset_dir(store, name) / "split=train" / PART_FILE
    if not path.is_file():
        known = ", ".join(_names(store) if store.is_dir() else []) or "none"
        raise DataError(path, f"no dataset '{name}' in store {store} (datasets: {known})")
    try:
        metadata = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException) as error:
        raise DataError(path, f"unreadable Parquet file: {error}") from error
    if METADATA_KEY not in metadata:
        raise DataError(path, "no Deft dataset metadata in the Parquet schema")
    description: dict[str, Any] = json.loads(metadata[METADATA_KEY])
    if description.get("format") != FORMAT:
        raise DataError(
            path, f"unsupported format {description.get('format')!r}, expected {FORMAT}"
        )
    return description


def read_description(store: str | Path, name: str) -> dict[str, Any]:
    """The JSON description stored with a dataset (channels, protocol, experiments).

    Raises:
        DataError: when the dataset is missing or its files carry no Deft metadata.
    """
    store = Path(store)
    _restore_if_aside(store, name)
    with _locked(store, name, shared=True):
        return _read_description(store, name)


def _matrix(columns: list[np.ndarray], length: int) -> np.ndarray:
    return np.column_stack(columns) if columns else np.empty((length, 0))


def read_dataset(store: str | Path, name: str) -> Dataset:
    """Load a dataset from the store.

    Raises:
        DataError: when the dataset is missing or its files are inconsistent.
    """
    store = Path(store)
    _restore_if_aside(store, name)
    with _locked(store, name, shared=True):  # all split files of one version
        description = _read_description(store, name)
        tables = {
            split: pq.read_table(dataset_dir(store, name) / f"split={split}" / PART_FILE)
            for split in SPLITS
        }
    channels = [Channel(c["name"], c["role"], c["unit"]) for c in description["channels"]]
    inputs = tuple(c for c in channels if c.role == "input")
    outputs = tuple(c for c in channels if c.role == "output")
    experiments = []
    for meta in description["experiments"]:
        table = tables[meta["split"]]
        rows = np.flatnonzero(
            table.column("experiment").to_numpy(zero_copy_only=False) == meta["name"]
        )

        def column(col: str, rows: np.ndarray = rows, table: pa.Table = table) -> np.ndarray:
            values: np.ndarray = np.asarray(table.column(col).to_numpy())
            picked: np.ndarray = values[rows]
            return picked

        experiments.append(
            Experiment(
                name=meta["name"],
                t=column("t"),
                u=_matrix([column(c.column) for c in inputs], rows.size),
                y=_matrix([column(c.column) for c in outputs], rows.size),
                inputs=inputs,
                outputs=outputs,
                dt=float(description["dt"]),
                split=meta["split"],
                provenance=Provenance(meta["source"], meta["sha256"]),
            )
        )
    protocol = Protocol(**description["protocol"])
    return Dataset(
        name=name,
        experiments=tuple(experiments),
        protocol=protocol,
        description=description["description"],
        info=dict(description["info"]),
    )
