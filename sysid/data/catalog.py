"""The dataset catalog: human-editable YAML entries that build :class:`Dataset` objects.

An entry is one of three kinds (see ``datasets/catalog.yaml`` for real ones):

- a raw file (``file:``) with ``channels`` (``u.NAME``/``y.NAME`` -> column
  reference and unit), sampling period ``dt`` and a ``split``:
  ``{train: N, test: M}`` (first N / last M samples of one recording),
  ``{experiment_rows: R, train: N, test: M}`` (the file concatenates
  experiments; experiment k spans rows ``ceil(R k) .. ceil(R (k+1)) - 1``;
  the first N train, the last M test), ``{test_fraction: F}`` (the last F of
  the samples test) or ``by_column`` (test data in each channel's
  ``test_column``); an optional ``time`` column is checked against ``dt``;
- a ROS bag (``bag:`` and ``mapping:``, see :mod:`sysid.data.bags`);
- a synthetic system of Table 3 (``synthetic: {system: K, seed: S}``).

Relative paths resolve against the raw-data folder, whose
``provenance.yaml`` lists the sha256 of each vendored file; a vendored file
whose bytes differ is refused.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sysid.data.bags import read_bag
from sysid.data.errors import DataError
from sysid.data.experiment import (
    Channel,
    Dataset,
    Experiment,
    Protocol,
    Provenance,
    Split,
)
from sysid.data.raw import ColumnRef, read_columns, sha256_file
from sysid.data.synthetic import SYSTEMS, generate

_KEYS = {
    "description",
    "file",
    "bag",
    "mapping",
    "synthetic",
    "channels",
    "dt",
    "split",
    "history",
    "time",
    "period_known",
}


def load_catalog(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read the catalog file: dataset name -> entry.

    Raises:
        DataError: missing file, invalid YAML or malformed entries.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "catalog not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise DataError(path, f"invalid YAML: {error}") from error
    entries = raw.get("datasets") if isinstance(raw, dict) else None
    if not isinstance(entries, dict):
        raise DataError(path, "the catalog needs a top-level 'datasets' table")
    for name, entry in entries.items():
        if not isinstance(entry, dict):
            raise DataError(path, f"entry '{name}' must be a table")
        if unknown := set(entry) - _KEYS:
            raise DataError(path, f"entry '{name}': unknown keys {sorted(unknown)}")
        if sum(k in entry for k in ("file", "bag", "synthetic")) != 1:
            raise DataError(path, f"entry '{name}' needs exactly one of file, bag, synthetic")
    return {str(k): v for k, v in entries.items()}


def load_provenance(raw_root: Path) -> dict[str, str]:
    """Vendored file (relative to ``raw_root``) -> expected sha256."""
    path = raw_root / "provenance.yaml"
    if not path.is_file():
        return {}
    records = yaml.safe_load(path.read_text()) or {}
    return {str(k): str(v["sha256"]) for k, v in records.get("files", {}).items()}


def _resolve(
    raw_root: Path, relative: str, expected: dict[str, str]
) -> tuple[Path, str, str | None]:
    """Absolute path, provenance name and, for a vendored file, its checked sha256."""
    path = Path(relative)
    if not path.is_absolute():
        path = raw_root / relative
    if relative not in expected or not path.is_file():
        return path, relative, None
    actual = sha256_file(path)
    if actual != expected[relative]:
        raise DataError(
            path,
            f"sha256 {actual} differs from provenance.yaml ({expected[relative]}): corrupt copy?",
        )
    return path, relative, actual


def _protocol(entry: dict[str, Any], default_u: int, default_y: int, source: str) -> Protocol:
    history = entry.get("history", {})
    try:
        return Protocol(
            history_u=int(history.get("u", default_u)), history_y=int(history.get("y", default_y))
        )
    except (ValueError, AttributeError) as error:
        raise DataError(source, f"bad history {history!r}: {error}") from error


def _channels(entry: dict[str, Any], source: str) -> list[tuple[Channel, dict[str, Any]]]:
    specs = entry.get("channels")
    if not isinstance(specs, dict) or not specs:
        raise DataError(source, "needs 'channels': {u.NAME|y.NAME: {column, unit}}")
    channels = []
    for column, spec in specs.items():
        if not isinstance(spec, dict) or "column" not in spec:
            raise DataError(source, f"channel '{column}' needs a 'column' reference")
        channels.append(
            (Channel.from_column(str(column), str(spec.get("unit", "a.u.")), source), spec)
        )
    if not any(c.role == "output" for c, _ in channels):
        raise DataError(source, "no output channel: name at least one channel 'y.<name>'")
    # Inputs before outputs: the column order of an experiment's matrix.
    return sorted(channels, key=lambda item: item[0].role != "input")


def _segments(split: Any, rows: int, source: str) -> list[tuple[str, Split, int, int, bool]]:
    """(name, split, first row, end row, time restarts) for each experiment of one recording."""
    if not isinstance(split, dict):
        raise DataError(source, f"unknown split {split!r}")
    if "experiment_rows" in split:
        length = float(split["experiment_rows"])
        starts = [math.ceil(length * k - 1e-9) for k in range(int(rows / length) + 2)]
        edges = [s for s in starts if s < rows] + [rows]
        count = len(edges) - 1
        n_train, n_test = int(split["train"]), int(split["test"])
        if n_train + n_test != count:
            raise DataError(
                source, f"split {n_train}+{n_test} experiments, but the file holds {count}"
            )
        return [
            (f"exp{k + 1:02d}", "train" if k < n_train else "test", edges[k], edges[k + 1], True)
            for k in range(count)
        ]
    if "test_fraction" in split:
        fraction = float(split["test_fraction"])
        if not 0 <= fraction < 1:
            raise DataError(source, f"test_fraction must be in [0, 1), got {fraction}")
        n_test = round(fraction * rows)
        split = {"train": rows - n_test, "test": n_test}
    n_train, n_test = int(split.get("train", 0)), int(split.get("test", 0))
    if n_train + n_test != rows or n_train < 1:
        raise DataError(
            source, f"split {n_train} train + {n_test} test samples, but the file has {rows}"
        )
    segments: list[tuple[str, Split, int, int, bool]] = [("train", "train", 0, n_train, False)]
    if n_test:
        segments.append(("test", "test", n_train, rows, False))
    return segments


def _file_dataset(
    name: str, entry: dict[str, Any], raw_root: Path, expected: dict[str, str]
) -> Dataset:
    path, source, checked = _resolve(raw_root, str(entry["file"]), expected)
    channels = _channels(entry, str(path))
    if "dt" not in entry:
        raise DataError(path, f"entry '{name}' needs the sampling period 'dt' in seconds")
    dt = float(entry["dt"])
    inputs = tuple(c for c, _ in channels if c.role == "input")
    outputs = tuple(c for c, _ in channels if c.role == "output")
    by_column = entry.get("split") == "by_column"
    recordings: list[tuple[Split | None, list[ColumnRef]]] = [
        (None if not by_column else "train", [spec["column"] for _, spec in channels])
    ]
    if by_column:
        if any("test_column" not in spec for _, spec in channels):
            raise DataError(path, "split 'by_column' needs a 'test_column' for every channel")
        recordings.append(("test", [spec["test_column"] for _, spec in channels]))
    time_ref = entry.get("time")
    sha256 = checked or (sha256_file(path) if path.is_file() else "")
    experiments = []
    for split_name, refs in recordings:
        columns = read_columns(path, [*refs, time_ref] if time_ref is not None else refs)
        matrix = np.column_stack([columns[r] for r in refs])
        rows = matrix.shape[0]
        segments = (
            [(split_name, split_name, 0, rows, True)]
            if split_name is not None
            else _segments(entry.get("split"), rows, str(path))
        )
        for exp_name, split, lo, hi, restart in segments:
            if time_ref is not None:
                t = columns[time_ref][lo:hi]
            else:
                t = dt * (np.arange(hi - lo) if restart else np.arange(lo, hi))
            n_u = len(inputs)
            experiments.append(
                Experiment(
                    name=exp_name,
                    t=t,
                    u=matrix[lo:hi, :n_u],
                    y=matrix[lo:hi, n_u:],
                    inputs=inputs,
                    outputs=outputs,
                    dt=dt,
                    split=split,
                    provenance=Provenance(source, sha256),
                )
            )
    info = {"period_known": str(bool(entry.get("period_known", True))).lower()}
    return Dataset(
        name=name,
        experiments=tuple(experiments),
        protocol=_protocol(entry, 2, 2, str(path)),
        description=str(entry.get("description", "")),
        info=info,
    )


def _synthetic_dataset(name: str, entry: dict[str, Any]) -> Dataset:
    spec = entry["synthetic"]
    if not isinstance(spec, dict) or "system" not in spec or "seed" not in spec:
        raise DataError(f"catalog entry '{name}'", "synthetic needs {system: 1..5, seed: INT}")
    number, seed = int(spec["system"]), int(spec["seed"])
    if number not in SYSTEMS:
        raise DataError(
            f"catalog entry '{name}'", f"synthetic system {number} not in {sorted(SYSTEMS)}"
        )
    system = SYSTEMS[number]
    data = generate(number, seed)
    inputs, outputs = (Channel("u", "input", "a.u."),), (Channel("y", "output", "a.u."),)
    provenance = Provenance(f"generated: Table 3 system {number}, seed {seed}", data.spec_sha256)
    recordings: tuple[tuple[Split, np.ndarray, np.ndarray], ...] = (
        ("train", data.u_train, data.y_train),
        ("test", data.u_test, data.y_test),
    )
    experiments = tuple(
        Experiment(
            name=split,
            t=np.arange(u.size, dtype=np.float64),
            u=u[:, None],
            y=y[:, None],
            inputs=inputs,
            outputs=outputs,
            dt=1.0,
            split=split,
            provenance=provenance,
        )
        for split, u, y in recordings
    )
    return Dataset(
        name=name,
        experiments=experiments,
        protocol=_protocol(entry, system.history_u, system.history_y, name),
        description=str(entry.get("description", f"Table 3 system {number}, seed {seed}")),
        info={"period_known": "false", "seed": str(seed), "equation": system.equation},
    )


def build_dataset(name: str, entry: dict[str, Any], raw_root: str | Path) -> Dataset:
    """Build one catalog entry into a validated dataset.

    Args:
        name: dataset name.
        entry: the catalog entry (module docstring).
        raw_root: folder that relative file paths resolve against.

    Raises:
        DataError: naming the file (or entry) and the problem.
    """
    raw_root = Path(raw_root)
    expected = load_provenance(raw_root)
    if "synthetic" in entry:
        return _synthetic_dataset(name, entry)
    if "bag" in entry:
        if "mapping" not in entry:
            raise DataError(f"catalog entry '{name}'", "a bag entry needs a 'mapping' file")
        bag, source, _ = _resolve(raw_root, str(entry["bag"]), expected)
        mapping, _, _ = _resolve(raw_root, str(entry["mapping"]), expected)
        return read_bag(bag, mapping, name, source=source)
    return _file_dataset(name, entry, raw_root, expected)
