"""The ``ingest`` flow: catalog entries (or ad-hoc files) into the Parquet store.

One task per dataset; each reads and validates its source completely before
it writes, and writes atomically, so a bad source leaves its dataset in the
store as it was. I/O errors are retried; bad data is not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypedDict

from prefect import flow, task
from prefect.client.schemas.objects import State, TaskRun
from prefect.tasks import Task

from sysid.data import DataError, build_dataset, write_dataset


class ManifestRow(TypedDict):
    """One dataset's outcome."""

    dataset: str
    rows: int
    sha256: str
    status: str
    """``written`` (new), ``replaced`` (other bytes were stored under the name),
    ``unchanged`` or ``failed``."""
    error: str
    previous_sha256: str
    """For ``replaced``, the digest of the dataset it replaced; empty otherwise."""


class IngestFailed(Exception):
    """Some datasets could not be ingested; ``manifest`` has every dataset's outcome."""

    def __init__(self, manifest: list[ManifestRow]) -> None:
        self.manifest = manifest
        failures = [
            f"  {row['dataset']}: {row['error']}" for row in manifest if row["status"] == "failed"
        ]
        super().__init__("ingest failed for:\n" + "\n".join(failures))

    def __reduce__(self) -> tuple[type[IngestFailed], tuple[list[ManifestRow]]]:
        return (type(self), (self.manifest,))


def _retry_on_io_error(task: Task[Any, Any], task_run: TaskRun, state: State[Any]) -> bool:
    """Retry transient I/O failures (a busy disk, a network file system), not bad data."""
    try:
        state.result()
    except DataError:
        return False
    except OSError:
        return True
    except Exception:
        return False
    return False


@task(
    retries=2,
    retry_delay_seconds=1,
    retry_condition_fn=_retry_on_io_error,
    task_run_name="ingest-{name}",
)
def ingest_dataset(name: str, entry: dict[str, Any], raw_root: str, store: str) -> ManifestRow:
    """Build one dataset from its entry and write it to the store."""
    dataset = build_dataset(name, entry, raw_root)
    result = write_dataset(dataset, store)
    return ManifestRow(
        dataset=name,
        rows=result.rows,
        sha256=result.sha256,
        status=result.status,
        error="",
        previous_sha256=result.previous_sha256,
    )


@flow(name="ingest")
def ingest(entries: dict[str, dict[str, Any]], store: str, raw_root: str) -> list[ManifestRow]:
    """Ingest datasets into a Parquet store.

    Args:
        entries: dataset name -> catalog entry (see :mod:`sysid.data.catalog`).
        store: store root folder.
        raw_root: folder that relative paths in entries resolve against.

    Returns:
        The manifest: one row per dataset, in the order given.

    Raises:
        IngestFailed: after all tasks ran, when any dataset failed.
    """
    store, raw_root = str(Path(store)), str(Path(raw_root))
    futures = {
        name: ingest_dataset.submit(name, entry, raw_root, store) for name, entry in entries.items()
    }
    manifest: list[ManifestRow] = []
    for name, future in futures.items():
        future.wait()
        if future.state.is_completed():
            manifest.append(future.result())
        else:
            error = future.state.result(raise_on_failure=False)
            manifest.append(
                ManifestRow(
                    dataset=name,
                    rows=0,
                    sha256="",
                    status="failed",
                    error=str(error),
                    previous_sha256="",
                )
            )
    if any(row["status"] == "failed" for row in manifest):
        raise IngestFailed(manifest)
    return manifest
