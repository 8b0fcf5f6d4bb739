"""Scheduled work, served by ``deft serve`` through Prefect's ``serve``.

- ``nightly-ingest`` (cron, default 02:00 UTC): every catalog file ``*.yaml`` in a watched
  folder (same format as ``datasets/catalog.yaml``; relative paths resolve against the
  folder) is ingested; datasets whose bytes did not change are left alone, so dropping a
  new recording and its entry into the folder is all it takes.
- ``weekly-retrain`` (cron, default Sunday 03:00 UTC): each registered champion is trained
  again on the current data of its dataset with its recorded configuration and seed; the
  alias moves only when the new version is better.
- ``benchmark`` (no schedule): the sysid benchmark, run on demand from the Prefect UI or
  ``prefect deployment run bench-sysid/benchmark``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, serve

from pipelines.flows.bench_sysid import bench_sysid
from pipelines.flows.ingest import ManifestRow, ingest
from sysid.data import DataError, load_catalog

NIGHTLY = "0 2 * * *"
WEEKLY = "0 3 * * 0"


@flow(name="ingest-watched-folder")
def ingest_watched_folder(folder: str, store: str) -> list[ManifestRow]:
    """Ingest every catalog file in ``folder`` into ``store``.

    Raises:
        DataError: for a missing folder, two files defining one dataset or a bad catalog.
        IngestFailed: when a dataset could not be ingested (the others are).
    """
    root = Path(folder)
    if not root.is_dir():
        raise DataError(root, "watched folder does not exist")
    entries: dict[str, dict[str, Any]] = {}
    for catalog_file in sorted(root.glob("*.yaml")):
        for name, entry in load_catalog(catalog_file).items():
            if name in entries:
                raise DataError(catalog_file, f"dataset '{name}' is defined twice in {root}")
            entries[name] = entry
    if not entries:
        return []
    manifest: list[ManifestRow] = ingest(entries, store, str(root))
    return manifest


@flow(name="retrain-champions")
def retrain_champions(store: str, out_dir: str) -> list[dict[str, Any]]:
    """Train each champion's configuration again; returns the benchmark rows."""
    import mlflow

    from pipelines.tracking.registry import champions
    from pipelines.tracking.store import use_tracking_store

    use_tracking_store()
    client = mlflow.MlflowClient()
    rows: list[dict[str, Any]] = []
    for name, version, _ in champions():
        run = client.get_run(client.get_model_version(name, version).tags["run_id"])
        dataset, model = run.data.params["dataset"], run.data.tags["model"]
        options = json.loads(run.data.params.get("options", "{}"))
        result = bench_sysid(
            [dataset], [model], [int(run.data.params["seed"])],
            str(Path(out_dir) / f"retrain-{name}.json"), store, {model: options},
        )  # fmt: skip
        rows.extend(result["rows"])
    return rows


def serve_deployments(
    watch: Path,
    store: Path,
    out_dir: Path,
    *,
    ingest_cron: str = NIGHTLY,
    retrain_cron: str = WEEKLY,
    benchmark: dict[str, Any] | None = None,
) -> None:
    """Serve the three deployments until interrupted (needs a Prefect API: ``PREFECT_API_URL``
    or Prefect's temporary local server)."""
    deployments = [
        ingest_watched_folder.to_deployment(
            "nightly-ingest",
            cron=ingest_cron,
            parameters={"folder": str(watch), "store": str(store)},
        ),
        retrain_champions.to_deployment(
            "weekly-retrain",
            cron=retrain_cron,
            parameters={"store": str(store), "out_dir": str(out_dir)},
        ),
        bench_sysid.to_deployment(
            "benchmark",
            parameters={"store": str(store), "out_json": str(out_dir / "sysid.json")}
            | (benchmark or {}),
        ),
    ]
    serve(*deployments, print_starting_message=True)  # type: ignore[arg-type]
