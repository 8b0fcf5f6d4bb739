"""``deft ui`` and ``deft serve``: the MLflow UI and the scheduled deployments."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from pipelines.cli.bench import DATASET_GROUPS
from pipelines.cli.common import (
    StoreOption,
    app,
    check_tracking,
    console,
    fail,
    parse_seeds,
    use_prefect,
)
from pipelines.runtime.config import DEFAULT_STORE
from sysid.data import DataError


@app.command("ui")
def ui(
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 5000,
) -> None:
    """The MLflow UI on the configured tracking store (embedded SQLite by default)."""
    import subprocess

    from pipelines.tracking.store import artifact_root, redacted, tracking_uri

    check_tracking()
    uri = tracking_uri()
    # The store URI (a database's holds its password) goes in the environment, where `ps`
    # does not show it; mlflow hands it to its uvicorn workers the same way.
    env = os.environ | {"MLFLOW_BACKEND_STORE_URI": uri}
    # its job runner (GenAI scorers, a Huey consumer per core) serves nothing of Deft's
    env.setdefault("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")
    if (root := artifact_root(uri)) is not None:
        env["MLFLOW_DEFAULT_ARTIFACT_ROOT"] = root
    # One worker: uvicorn's supervisor kills workers still importing after 5 s on a busy
    # machine, and restarts them forever; one user needs no more.
    command = [
        sys.executable, "-m", "mlflow", "ui", "--host", "127.0.0.1", "--port", str(port),
        "--workers", "1",
    ]  # fmt: skip
    console.print(f"MLflow UI on http://127.0.0.1:{port} ({redacted(uri)}); Ctrl-C stops it")
    server = subprocess.Popen(command, env=env)
    try:
        raise typer.Exit(server.wait())
    except KeyboardInterrupt:  # `main` stops the server and its workers, tree intact
        raise typer.Exit(0) from None


@app.command("serve")
def serve(
    watch: Annotated[Path, typer.Option(help="Folder of catalog *.yaml files to ingest.")] = Path(
        "datasets/incoming"
    ),
    store: StoreOption = DEFAULT_STORE,
    out: Annotated[Path, typer.Option(help="Folder of the benchmark files.")] = Path("bench"),
    ingest_cron: Annotated[str, typer.Option(help="Cron of the watched-folder ingest (UTC).")] = (
        "0 2 * * *"
    ),
    retrain_cron: Annotated[str, typer.Option(help="Cron of champion retraining (UTC).")] = (
        "0 3 * * 0"
    ),
) -> None:
    """Serve the scheduled deployments (nightly ingest, weekly retraining, the benchmark on
    demand) until Ctrl-C; runs show in the Prefect UI of the server at PREFECT_API_URL."""
    check_tracking()
    if not watch.is_dir():
        fail(DataError(watch, "watched folder does not exist (create it or pass --watch)"))
    if not os.environ.get("PREFECT_API_URL"):
        # the local server Deft starts runs no scheduler: schedules would never fire
        fail(
            RuntimeError(
                "deft serve needs a Prefect server with its scheduler: run "
                "`prefect server start` and set PREFECT_API_URL to its /api"
            )
        )
    use_prefect()
    from pipelines.flows.deployments import serve_deployments

    benchmark = {
        "datasets": DATASET_GROUPS["real"], "models": ["arx", "gp-narx", "msgp"],
        "seeds": parse_seeds("5"),
    }  # fmt: skip
    serve_deployments(
        watch.absolute(), store.absolute(), out.absolute(),
        ingest_cron=ingest_cron, retrain_cron=retrain_cron, benchmark=benchmark,
    )  # fmt: skip
