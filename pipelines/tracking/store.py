"""Where MLflow tracks runs, checked before any work starts.

Embedded by default: a SQLite store ``mlflow/mlflow.db`` with artifacts under
``mlflow/artifacts``; ``MLFLOW_TRACKING_URI`` points elsewhere (a shared tracking server
``http://...``, or a database such as ``postgresql://...`` used directly). Artifacts follow
the store (:func:`artifact_root`). Messages never show a URI's password (:func:`redacted`).
"""

from __future__ import annotations

import base64
import logging
import os
import subprocess
import urllib.error
import urllib.request
import warnings
from pathlib import Path
from urllib.parse import unquote, urlparse

from pipelines.runtime.config import PROJECT_ROOT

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


def artifact_root(uri: str | None = None) -> str | None:
    """Artifact root for new experiments on the tracking store ``uri`` (default: the configured).

    ``None`` for a tracking server: it chooses its own. For a database,
    ``DEFT_MLFLOW_ARTIFACTS`` when set; else the folder ``artifacts`` beside a SQLite file (so
    the embedded store keeps ``mlflow/artifacts``), or the project's ``mlflow/artifacts`` for
    another database used directly.
    """
    uri = tracking_uri() if uri is None else uri
    scheme = urlparse(uri).scheme.split("+")[0]
    if scheme in ("http", "https"):
        return None
    if configured := os.environ.get("DEFT_MLFLOW_ARTIFACTS"):
        folder = Path(configured)
    elif scheme == "sqlite" and (db := _sqlite_path(uri)) is not None:
        folder = db.parent / "artifacts"
    else:
        folder = DEFAULT_ARTIFACTS
    return folder.absolute().as_uri()


def redacted(uri: str) -> str:
    """``uri`` with its password, if it has one, shown as ``***``."""
    parsed = urlparse(uri)
    if parsed.password is None:
        return uri
    userinfo, _, host = parsed.netloc.rpartition("@")
    user = userinfo.partition(":")[0]
    return uri.replace(parsed.netloc, f"{user}:***@{host}", 1)


def _refused(what: str, uri: str, problem: str) -> TrackingError:
    """``what uri: problem``, the password hidden wherever it shows (a driver may echo it)."""
    message = f"{what} {redacted(uri)}: {problem}"
    if password := urlparse(uri).password:
        for form in {password, unquote(password)}:
            message = message.replace(form, "***")
    return TrackingError(message)


def _sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (relative to the working folder), or
    ``None`` for an in-memory database."""
    parsed = urlparse(uri)
    name = uri.removeprefix(f"{parsed.scheme}://").partition("?")[0].removeprefix("/")
    if name in ("", ":memory:"):
        return None
    path = Path(name)
    return path if path.is_absolute() else Path.cwd() / path


def check_tracking_store(uri: str, timeout: float = 5.0) -> None:
    """Fail fast, and clearly, where MLflow would retry for minutes or write somewhere else.

    Raises:
        TrackingError: for a SQLite file in a missing folder, a database or tracking server
            that does not answer, a database without its driver, or a scheme MLflow cannot
            track to. The message never shows the URI's password.
    """
    parsed = urlparse(uri)
    scheme = parsed.scheme.split("+")[0]
    if scheme == "sqlite":
        path = _sqlite_path(uri)
        if path is not None and not path.parent.is_dir():
            raise _refused(
                "tracking store", uri, f"the folder {path.parent} does not exist (create it, "
                "or unset MLFLOW_TRACKING_URI for the embedded store)",
            )  # fmt: skip
    elif scheme in ("postgresql", "mysql", "mssql"):
        _check_database(uri, timeout)
    elif scheme in ("http", "https"):
        _check_server(uri, timeout)
    elif scheme not in ("file", ""):
        raise _refused("tracking URI", uri, f"unsupported scheme '{parsed.scheme}'")


def _check_database(uri: str, timeout: float) -> None:
    import sqlalchemy

    try:
        engine = sqlalchemy.create_engine(uri, connect_args={"connect_timeout": int(timeout)})
    except ModuleNotFoundError as error:
        # SQLAlchemy imports the dialect's driver here: mysql:// wants MySQLdb (mysqlclient)
        raise _refused(
            "tracking store", uri, f"no database driver '{error.name}' installed (install it, "
            "or name an installed one: postgresql+psycopg2://...)",
        ) from None  # fmt: skip
    try:
        with engine.connect():
            pass
    except sqlalchemy.exc.OperationalError as error:
        reason = str(error.orig).strip().splitlines()[0] if error.orig else str(error)
        raise _refused("tracking store", uri, f"the database does not answer: {reason}") from None
    finally:
        engine.dispose()


def _check_server(uri: str, timeout: float) -> None:
    """GET ``/health``, the URI's credentials as a basic-auth header: urllib would take
    ``user:password@`` for part of the host name."""
    parsed = urlparse(uri)
    host = f"[{parsed.hostname}]" if ":" in (parsed.hostname or "") else parsed.hostname or ""
    netloc = host if parsed.port is None else f"{host}:{parsed.port}"
    bare = parsed._replace(netloc=netloc).geturl()
    request = urllib.request.Request(f"{bare.rstrip('/')}/health")
    if parsed.username is not None or parsed.password is not None:
        pair = f"{unquote(parsed.username or '')}:{unquote(parsed.password or '')}"
        request.add_header("Authorization", "Basic " + base64.b64encode(pair.encode()).decode())
    try:
        with urllib.request.urlopen(request, timeout=timeout):
            pass
    except urllib.error.HTTPError as error:
        raise _refused(
            "tracking server", uri, f"/health answers HTTP {error.code} {error.reason}"
        ) from None
    except (urllib.error.URLError, OSError) as error:
        reason = getattr(error, "reason", error)
        raise _refused("tracking server", uri, f"does not answer: {reason}") from None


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
    return str(mlflow.create_experiment(experiment_name, artifact_location=artifact_root(uri)))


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


def log_dataset_input(store: str | Path, name: str, sha256: str, context: str) -> None:
    """Record a stored dataset as an input of the active run (MLflow's Dataset column and
    lineage): its frame's schema, name, the store folder as its source, and its content
    digest (MLflow keeps 36 characters of it; the tag ``dataset_sha256`` all 64)."""
    import mlflow
    import pandas as pd
    from mlflow.data.pandas_dataset import from_pandas

    from sysid.data.store import dataset_dir

    folder = dataset_dir(Path(store), name)
    frame = pd.read_parquet(folder)
    with warnings.catch_warnings():  # MLflow registers its local source class twice
        warnings.filterwarnings("ignore", "The specified dataset source can be interpreted")
        dataset = from_pandas(frame, source=str(folder), name=name, digest=sha256[:36])
    mlflow.log_input(dataset, context=context)
    mlflow.set_tags({"dataset": name, "dataset_sha256": sha256})
