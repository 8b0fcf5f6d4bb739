"""The dataset catalog: human-editable YAML entries that build :class:`Dataset` objects.

An entry is one of three kinds (see ``datasets/catalog.yaml`` for real ones):

- a raw file (``file:``) with ``channels`` (``u.NAME``/``y.NAME`` -> column
  reference and unit), sampling period ``dt`` and a ``split``:
  ``{train: N, test: M}`` (first N / last M samples of one recording),
  ``{experiment_rows: R, train: N, test: M}`` (the file concatenates
  experiments; experiment k spans rows ``ceil(R k) .. ceil(R (k+1)) - 1``;
  the first N train, the last M test), ``{test_fraction: F}`` (the last F of
  the samples test) or ``by_column`` (test data in each channel's
  ``test_column``); an optional ``time`` column is checked against ``dt``; an optional
  ``test_noise_std`` (one number, or one per output) says the test outputs are recorded
  noise-free and what noise a measurement of them carries (NLL and coverage score such a
  measurement, :mod:`sysid.evaluate`);
- a ROS bag (``bag:`` and ``mapping:``, see :mod:`sysid.data.bags`);
- a synthetic system of Table 3 (``synthetic: {system: K, seed: S}``).

Relative paths resolve against the raw-data folder, whose
``provenance.yaml`` lists the sha256 of each vendored file; a vendored file
whose bytes differ is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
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
from sysid.data.values import history, number, whole

_KINDS = ("file", "bag", "synthetic")
_KEYS = {
    "file": {
        "file",
        "channels",
        "dt",
        "split",
        "history",
        "time",
        "period_known",
        "description",
        "test_noise_std",
    },
    "bag": {"bag", "mapping", "description"},  # the rest is in the mapping file
    "synthetic": {"synthetic", "history", "description"},
}
_SPLIT_FORMS = (
    "{train: N, test: M}, {experiment_rows: R, train: N, test: M}, {test_fraction: F} or by_column"
)


@dataclass(frozen=True)
class _Blame:
    """Where errors about an entry's keys point: the catalog file and the entry, or the
    entry alone (an entry that comes from no file)."""

    source: str
    prefix: str

    @classmethod
    def of(cls, name: str, catalog: str | Path | None) -> _Blame:
        if catalog is None:
            return cls(f"catalog entry '{name}'", "")
        return cls(str(catalog), f"entry '{name}': ")

    def key(self, key: str) -> str:
        return f"{self.prefix}'{key}'"

    def error(self, problem: str) -> DataError:
        return DataError(self.source, f"{self.prefix}{problem}")


@dataclass(frozen=True)
class _Split:
    """A checked ``split`` (module docstring)."""

    by_column: bool = False
    train: int = 0
    test: int = 0
    experiment_rows: float | None = None
    test_fraction: float | None = None


def _kind(entry: dict[str, Any], blame: _Blame) -> str:
    kinds = [k for k in _KINDS if k in entry]
    if len(kinds) != 1:
        raise blame.error("needs exactly one of file, bag, synthetic")
    if unknown := set(entry) - _KEYS[kinds[0]]:
        raise blame.error(
            f"unknown keys {sorted(unknown)} for a {kinds[0]} entry "
            f"(known: {sorted(_KEYS[kinds[0]])})"
        )
    return kinds[0]


def _dt(entry: dict[str, Any], blame: _Blame) -> float:
    if "dt" not in entry:
        raise blame.error("needs the sampling period 'dt' in seconds")
    return number(
        entry["dt"], blame.key("dt"), blame.source, "a positive number of seconds", lambda v: v > 0
    )


def _split(entry: dict[str, Any], blame: _Blame) -> _Split:
    spec = entry.get("split")
    if spec == "by_column":
        return _Split(by_column=True)
    forms = ({"train", "test"}, {"train"}, {"experiment_rows", "train", "test"}, {"test_fraction"})
    if not isinstance(spec, dict) or set(spec) not in forms:
        raise blame.error(f"'split' must be {_SPLIT_FORMS}, got {spec!r}")
    if "test_fraction" in spec:
        fraction = number(
            spec["test_fraction"],
            blame.key("split.test_fraction"),
            blame.source,
            "a number in [0, 1)",
            lambda v: 0 <= v < 1,
        )
        return _Split(test_fraction=fraction)
    unit = "experiments" if "experiment_rows" in spec else "samples"
    counts = {
        k: whole(spec.get(k, 0), blame.key(f"split.{k}"), blame.source, what=f"number of {unit}")
        for k in ("train", "test")
    }
    rows = None
    if "experiment_rows" in spec:
        rows = number(
            spec["experiment_rows"],
            blame.key("split.experiment_rows"),
            blame.source,
            "a number of rows >= 1",
            lambda v: v >= 1,
        )
    return _Split(train=counts["train"], test=counts["test"], experiment_rows=rows)


def _period_known(entry: dict[str, Any], blame: _Blame) -> bool:
    known = entry.get("period_known", True)
    if not isinstance(known, bool):
        raise blame.error(f"'period_known' must be true or false, got {known!r}")
    return known


def _test_noise_std(entry: dict[str, Any], outputs: int, blame: _Blame) -> str | None:
    """``info["test_noise_std"]``: one positive std per output, comma-separated."""
    given = entry.get("test_noise_std")
    if given is None:
        return None
    values = given if isinstance(given, list) else [given] * outputs
    if len(values) != outputs:
        raise blame.error(f"'test_noise_std' has {len(values)} values for {outputs} outputs")
    key = blame.key("test_noise_std")
    stds = [number(v, key, blame.source, "a positive number", lambda x: x > 0) for v in values]
    return ",".join(repr(float(v)) for v in stds)


def _time(entry: dict[str, Any], blame: _Blame) -> ColumnRef | None:
    ref = entry.get("time")
    if ref is not None and (isinstance(ref, bool) or not isinstance(ref, str | int)):
        raise blame.error(f"'time' must be a column name or index, got {ref!r}")
    return ref


def _synthetic(entry: dict[str, Any], blame: _Blame) -> tuple[int, int]:
    spec = entry["synthetic"]
    if not isinstance(spec, dict) or set(spec) != {"system", "seed"}:
        raise blame.error(f"'synthetic' must be {{system: 1..5, seed: INT}}, got {spec!r}")
    system = whole(spec["system"], blame.key("synthetic.system"), blame.source, 1)
    if system not in SYSTEMS:
        raise blame.error(f"synthetic system {system} not in {sorted(SYSTEMS)}")
    return system, whole(spec["seed"], blame.key("synthetic.seed"), blame.source, 0)


def _protocol(entry: dict[str, Any], default_u: int, default_y: int, blame: _Blame) -> Protocol:
    return history(entry.get("history", {}), default_u, default_y, blame.prefix, blame.source)


def _check_entry(entry: Any, blame: _Blame) -> None:
    """Refuse an entry whose keys or values are malformed (what can be told without data)."""
    if not isinstance(entry, dict):
        raise blame.error("must be a table")
    kind = _kind(entry, blame)
    if kind == "synthetic":
        _synthetic(entry, blame)
    if kind == "file":
        _dt(entry, blame)
        _split(entry, blame)
        _period_known(entry, blame)
        _time(entry, blame)
    if kind != "bag":
        _protocol(entry, 0, 1, blame)


def load_catalog(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read the catalog file: dataset name -> entry.

    Raises:
        DataError: missing file, invalid YAML or malformed entries (naming the file, the
            entry and the key).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "catalog not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        where = " ".join(str(error).split())  # yaml's multi-line report, on one line
        raise DataError(path, f"invalid YAML: {where}") from error
    entries = raw.get("datasets") if isinstance(raw, dict) else None
    if not isinstance(entries, dict):
        raise DataError(path, "the catalog needs a top-level 'datasets' table")
    for name, entry in entries.items():
        _check_entry(entry, _Blame.of(str(name), path))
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
    for key in ("column", "test_column"):
        used: dict[str, dict[ColumnRef, str]] = {"input": {}, "output": {}}
        for channel, spec in channels:
            ref = spec.get(key)
            if ref is not None and (isinstance(ref, bool) or not isinstance(ref, str | int)):
                raise DataError(
                    source, f"channel '{channel.column}': '{key}' must be a name or index"
                )
            if ref is not None:
                used[channel.role].setdefault(ref, channel.column)
        if both := sorted(used["input"].keys() & used["output"].keys(), key=str):
            raise DataError(
                source,
                f"column {both[0]!r} is both input '{used['input'][both[0]]}' and output "
                f"'{used['output'][both[0]]}': an output cannot be its own input",
            )
    # Inputs before outputs: the column order of an experiment's matrix.
    return sorted(channels, key=lambda item: item[0].role != "input")


def _segments(split: _Split, rows: int, source: str) -> list[tuple[str, Split, int, int, bool]]:
    """(name, split, first row, end row, time restarts) for each experiment of one recording."""
    if split.experiment_rows is not None:
        length = split.experiment_rows
        starts = [math.ceil(length * k - 1e-9) for k in range(int(rows / length) + 2)]
        edges = [s for s in starts if s < rows] + [rows]
        count = len(edges) - 1
        if split.train + split.test != count:
            raise DataError(
                source, f"split {split.train}+{split.test} experiments, but the file holds {count}"
            )
        return [
            (
                f"exp{k + 1:02d}",
                "train" if k < split.train else "test",
                edges[k],
                edges[k + 1],
                True,
            )
            for k in range(count)
        ]
    n_train, n_test = split.train, split.test
    if split.test_fraction is not None:
        n_test = round(split.test_fraction * rows)
        n_train = rows - n_test
    if n_train + n_test != rows or n_train < 1:
        raise DataError(
            source, f"split {n_train} train + {n_test} test samples, but the file has {rows}"
        )
    segments: list[tuple[str, Split, int, int, bool]] = [("train", "train", 0, n_train, False)]
    if n_test:
        segments.append(("test", "test", n_train, rows, False))
    return segments


def _file_dataset(
    name: str, entry: dict[str, Any], raw_root: Path, expected: dict[str, str], blame: _Blame
) -> Dataset:
    dt, split = _dt(entry, blame), _split(entry, blame)
    protocol, time_ref = _protocol(entry, 2, 2, blame), _time(entry, blame)
    period_known = _period_known(entry, blame)
    path, source, checked = _resolve(raw_root, str(entry["file"]), expected)
    channels = _channels(entry, str(path))
    inputs = tuple(c for c, _ in channels if c.role == "input")
    outputs = tuple(c for c, _ in channels if c.role == "output")
    recordings: list[tuple[Split | None, list[ColumnRef]]] = [
        (None if not split.by_column else "train", [spec["column"] for _, spec in channels])
    ]
    if split.by_column:
        if any("test_column" not in spec for _, spec in channels):
            raise DataError(path, "split 'by_column' needs a 'test_column' for every channel")
        recordings.append(("test", [spec["test_column"] for _, spec in channels]))
    sha256 = checked or (sha256_file(path) if path.is_file() else "")
    experiments = []
    for split_name, refs in recordings:
        columns = read_columns(path, [*refs, time_ref] if time_ref is not None else refs)
        matrix = np.column_stack([columns[r] for r in refs])
        rows = matrix.shape[0]
        segments = (
            [(split_name, split_name, 0, rows, True)]
            if split_name is not None
            else _segments(split, rows, str(path))
        )
        for exp_name, exp_split, lo, hi, restart in segments:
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
                    split=exp_split,
                    provenance=Provenance(source, sha256),
                )
            )
    info = {"period_known": str(period_known).lower()}
    if (noise := _test_noise_std(entry, len(outputs), blame)) is not None:
        info["test_noise_std"] = noise
    return Dataset(
        name=name,
        experiments=tuple(experiments),
        protocol=protocol,
        description=str(entry.get("description", "")),
        info=info,
    )


def _synthetic_dataset(name: str, entry: dict[str, Any], blame: _Blame) -> Dataset:
    number, seed = _synthetic(entry, blame)
    system = SYSTEMS[number]
    protocol = _protocol(entry, system.history_u, system.history_y, blame)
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
        protocol=protocol,
        description=str(entry.get("description", f"Table 3 system {number}, seed {seed}")),
        info={
            "period_known": "false",
            "seed": str(seed),
            "equation": system.equation,
            "test_noise_std": repr(system.noise_std),  # the test output is noise-free
        },
    )


def build_dataset(name: str, entry: dict[str, Any], raw_root: str | Path) -> Dataset:
    """Build one catalog entry into a validated dataset.

    Args:
        name: dataset name.
        entry: the catalog entry (module docstring).
        raw_root: folder that relative file paths resolve against.

    Raises:
        DataError: naming the file (or entry and key) and the problem; also for an
            experiment too short for the history (:meth:`Dataset.require_history`).
    """
    raw_root = Path(raw_root)
    blame = _Blame.of(name, None)
    _check_entry(entry, blame)
    expected = load_provenance(raw_root)
    if "synthetic" in entry:
        dataset = _synthetic_dataset(name, entry, blame)
    elif "bag" in entry:
        if "mapping" not in entry:
            raise blame.error("a bag entry needs a 'mapping' file")
        bag, source, _ = _resolve(raw_root, str(entry["bag"]), expected)
        mapping, _, _ = _resolve(raw_root, str(entry["mapping"]), expected)
        dataset = read_bag(bag, mapping, name, source=source)
    else:
        dataset = _file_dataset(name, entry, raw_root, expected, blame)
    dataset.require_history()
    return dataset
