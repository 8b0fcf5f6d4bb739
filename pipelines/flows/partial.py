"""A benchmark's finished rows, written as they finish, so an interrupted run keeps them.

``OUT.partial.jsonl`` beside the benchmark's ``OUT.json``: a header line (the configuration
and the parent MLflow run), then one JSON line per finished row, appended and fsynced. A
row counts once its newline is on disk: a torn last line (the process died while writing
it) is ignored on reading. ``--resume`` reads the rows of a previous run with the same
configuration and skips their jobs; the file goes once the final outputs are written.

A resumed benchmark is a new parent MLflow run tagged ``resumed_from`` (the previous
parent, left as it ended); the nested runs of the rows it resumed stay under that previous
parent, and every row names its run (``run_id``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipelines.runtime.files import write_text
from pipelines.tracking.liveness import tracked_run
from sysid.data import DataError

if TYPE_CHECKING:
    from mlflow import ActiveRun

FORMAT = "deft-partial/1"


def partial_path(out_json: str | Path) -> Path:
    """``bench/sysid.json`` -> ``bench/sysid.partial.jsonl``."""
    return Path(out_json).with_suffix(".partial.jsonl")


def _differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Keys whose values differ, one level into nested dicts (``dataset_sha256.furnace``)."""
    out = []
    for key in dict.fromkeys([*current, *stored]):
        old, new = stored.get(key), current.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            out += [f"{key}.{k}" for k in dict.fromkeys([*new, *old]) if old.get(k) != new.get(k)]
        elif old != new:
            out.append(key)
    return out


@dataclass(frozen=True)
class Finished:
    """What a previous run of the same configuration left."""

    parent_run_id: str | None
    """Its parent MLflow run (``None``: nothing to resume)."""
    records: list[dict[str, Any]] = field(default_factory=list)
    """Its finished rows, in the order they finished."""


def read_finished(path: Path, config: dict[str, Any]) -> Finished:
    """The finished rows in ``path`` (none if it does not exist).

    Raises:
        DataError: when the file was written for another configuration (a changed dataset
            has another sha256) or a line before the last one is not JSON.
    """
    if not path.exists():
        return Finished(None)
    text = path.read_text()
    lines = text.split("\n")
    complete = lines[:-1]  # the last piece has no newline: empty, or a torn row
    records = []
    for number, line in enumerate(complete, start=1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise DataError(path, f"line {number} is not JSON ({error.msg})") from None
    if not records or records[0].get("format") != FORMAT:
        raise DataError(path, f"no {FORMAT} header line; delete it or run without --resume")
    header, rows = records[0], records[1:]
    current = json.loads(json.dumps(config))  # tuples become lists, as stored
    if differences := _differences(header.get("config", {}), current):
        raise DataError(
            path,
            f"written for another configuration ({', '.join(differences)} changed); "
            "run without --resume to start over",
        )
    return Finished(header.get("parent_run_id"), rows)


class PartialRows:
    """The partial file of one benchmark run, started with the rows it resumes."""

    def __init__(
        self,
        path: Path,
        config: dict[str, Any],
        parent_run_id: str,
        records: list[dict[str, Any]] | None = None,
    ) -> None:
        """Write the header and ``records`` (temp file, then rename): a previous file's torn
        line is gone, and an interrupted start leaves the previous file whole."""
        self.path = path
        header = {"format": FORMAT, "config": config, "parent_run_id": parent_run_id}
        lines = [json.dumps(header)] + [json.dumps(r) for r in records or []]
        write_text(path, "\n".join(lines) + "\n", sync=True)

    def append(self, record: dict[str, Any]) -> None:
        """Add one finished row, on disk when this returns."""
        with self.path.open("a") as file:
            file.write(json.dumps(record) + "\n")
            file.flush()
            os.fsync(file.fileno())

    def remove(self) -> None:
        """Delete the file: the final outputs hold every row."""
        self.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class Resumable:
    """A benchmark's parent run, the rows a previous run finished and where new ones go."""

    parent: ActiveRun
    done: dict[tuple[Any, ...], dict[str, Any]]
    """Finished records by job key (the ``key`` fields of their ``row``)."""
    rows: PartialRows

    def append(self, record: dict[str, Any]) -> None:
        """Keep a finished job's record (a JSON-able dict with its ``row``)."""
        self.rows.append(record)


@contextmanager
def resumable_run(
    out_json: str | Path,
    config: dict[str, Any],
    key: tuple[str, ...],
    *,
    resume: bool,
    **start_run: Any,
) -> Iterator[Resumable]:
    """The benchmark's parent MLflow run (:func:`pipelines.tracking.liveness.tracked_run` with
    ``start_run``) and its partial file, removed when the block ends without an error.

    Args:
        out_json: the benchmark's JSON path; the partial file goes beside it.
        config: everything the rows depend on (dataset digests included); a resumed run
            must have the same.
        key: the ``row`` fields that name a job, e.g. ``("dataset", "model", "seed")``.
        resume: take the finished rows of a previous run of ``config``.

    Raises:
        DataError: on resuming a partial file of another configuration (before any run).
    """
    path = partial_path(out_json)
    finished = read_finished(path, config) if resume else Finished(None)
    tags = dict(start_run.pop("tags", None) or {})
    if finished.parent_run_id is not None:
        tags["resumed_from"] = finished.parent_run_id
    with tracked_run(tags=tags, **start_run) as parent:
        rows = PartialRows(path, config, parent.info.run_id, finished.records)
        done = {tuple(r["row"][k] for k in key): r for r in finished.records}
        yield Resumable(parent, done, rows)
        rows.remove()
