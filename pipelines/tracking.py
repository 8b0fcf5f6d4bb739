"""Where MLflow tracks runs, checked before any work starts.

Embedded by default: a SQLite store ``mlflow/mlflow.db`` with artifacts under
``mlflow/artifacts``; ``MLFLOW_TRACKING_URI`` points elsewhere (a shared tracking server
``http://...``, or a database such as ``postgresql://...`` used directly).
"""

from __future__ import annotations

import logging
import os
import subprocess
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

from pipelines.config import PROJECT_ROOT

MLFLOW_DIR = PROJECT_ROOT / "mlflow"
DEFAULT_TRACKING_URI = f"sqlite:///{MLFLOW_DIR / 'mlflow.db'}"
DEFAULT_ARTIFACTS = MLFLOW_DIR / "artifacts"
EXPERIMENT = "deft-sysid"
"""One experiment for every dynamics-model run, so the UI compares all model families."""


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message says which and why."""


def tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` or the embedded SQLite store.

    A plain ``postgresql://`` names the installed psycopg2 driver: SQLAlchemy 2.1 would
    otherwise look for psycopg 3.
    """
    uri = os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    if uri.startswith("postgresql://"):
        uri = "postgresql+psycopg2://" + uri.removeprefix("postgresql://")
    return uri


def artifact_root() -> str:
    """Artifact root for new experiments on a database store (a server chooses its own)."""
    return Path(os.environ.get("DEFT_MLFLOW_ARTIFACTS") or DEFAULT_ARTIFACTS).absolute().as_uri()


def check_tracking_store(uri: str, timeout: float = 5.0) -> None:
    """Fail fast, and clearly, where MLflow would retry for minutes or write somewhere else.

    Raises:
        TrackingError: for a SQLite file in a missing folder, a database or tracking server
            that does not answer, or a scheme MLflow cannot track to.
    """
    parsed = urlparse(uri)
    scheme = parsed.scheme.split("+")[0]
    if scheme == "sqlite":
        path = Path(uri.removeprefix(f"{parsed.scheme}:///"))
        if not path.is_absolute():
            path = Path.cwd() / path
        if not path.parent.is_dir():
            raise TrackingError(
                f"tracking store {uri}: the folder {path.parent} does not exist (create it, "
                "or unset MLFLOW_TRACKING_URI for the embedded store)"
            )
    elif scheme in ("postgresql", "mysql", "mssql"):
        import sqlalchemy

        engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": int(timeout)})
        try:
            with engine.connect():
                pass
        except sqlalchemy.exc.OperationalError as error:
            reason = str(error.orig).strip().splitlines()[0] if error.orig else str(error)
            raise TrackingError(
                f"tracking store {_redacted(uri)}: the database does not answer: {reason}"
            ) from None
        finally:
            engine.dispose()
    elif scheme in ("http", "https"):
        try:
            with urllib.request.urlopen(f"{uri.rstrip('/')}/health", timeout=timeout):
                pass
        except (urllib.error.URLError, OSError) as error:
            raise TrackingError(
                f"tracking server {uri} does not answer: {getattr(error, 'reason', error)}"
            ) from None
    elif scheme not in ("file", ""):
        raise TrackingError(f"tracking URI {uri}: unsupported scheme '{parsed.scheme}'")


def _redacted(uri: str) -> str:
    parsed = urlparse(uri)
    if parsed.password:
        return uri.replace(f":{parsed.password}@", ":***@")
    return uri


def use_tracking_store(experiment_name: str = EXPERIMENT) -> str:
    """Check the configured store, point MLflow at it and make sure the experiment exists.

    Returns:
        The experiment id of ``experiment_name`` (default :data:`EXPERIMENT`).
    """
    import mlflow

    uri = tracking_uri()
    check_tracking_store(uri)
    # MLflow narrates schema migrations and every registration at INFO; runs say it all
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    logging.getLogger("mlflow").setLevel(logging.WARNING)
    mlflow.set_tracking_uri(uri)
    experiment = mlflow.get_experiment_by_name(experiment_name)
    if experiment is not None:
        return str(experiment.experiment_id)
    served = urlparse(uri).scheme in ("http", "https")
    location = None if served else artifact_root()
    return str(mlflow.create_experiment(experiment_name, artifact_location=location))


def git_commit() -> str:
    """The project's commit (with ``-dirty`` for uncommitted changes), or ``unknown``."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True, text=True,
            check=True, timeout=10,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=PROJECT_ROOT,
            capture_output=True, text=True, check=True, timeout=10,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit
