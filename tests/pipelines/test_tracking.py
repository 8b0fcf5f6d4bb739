"""The tracking store is checked before work starts; `deft ui` serves the embedded store."""

from __future__ import annotations

import base64
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.tracking.store import (
    TrackingError,
    artifact_root,
    check_tracking_store,
    tracking_uri,
    use_tracking_store,
)
from tests.conftest import REPO, free_port


def test_sqlite_store_in_a_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(TrackingError, match=r"folder .*nowhere does not exist"):
        check_tracking_store(f"sqlite:///{tmp_path / 'nowhere' / 'mlflow.db'}")


def test_a_database_that_is_down_is_named_quickly() -> None:
    start = time.monotonic()
    with pytest.raises(TrackingError, match=r"postgres:\*\*\*@127.0.0.1.*does not answer"):
        check_tracking_store(f"postgresql+psycopg2://postgres:secret@127.0.0.1:{free_port()}/x")
    assert time.monotonic() - start < 10


def test_a_server_that_is_down_is_named(tmp_path: Path) -> None:
    with pytest.raises(TrackingError, match=r"tracking server .* does not answer"):
        check_tracking_store(f"http://127.0.0.1:{free_port()}")


def test_plain_postgresql_uris_use_the_installed_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "postgresql://u@h:5432/db")
    assert tracking_uri() == "postgresql+psycopg2://u@h:5432/db"


def test_cli_bad_input_fails_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = tmp_path / "store"
    base = ["bench", "sysid", "--json", str(tmp_path / "b.json"), "--store", str(store)]
    unknown = CliRunner().invoke(app, [*base, "--datasets", "nope", "--models", "arx"])
    assert unknown.exit_code == 1 and "no datasets ['nope'] in the store" in unknown.output
    model = CliRunner().invoke(app, [*base, "--datasets", "furnace", "--models", "gp"])
    assert model.exit_code == 2 and "unknown models ['gp']" in model.output
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'gone' / 'mlflow.db'}")
    missing = CliRunner().invoke(app, [*base, "--datasets", "furnace", "--models", "arx"])
    assert missing.exit_code == 1 and "does not exist" in missing.output
    assert not store.exists()  # nothing was ingested


def command_lines(pid: int) -> list[str]:
    """The command lines of a process and all its descendants, each joined by spaces."""
    import psutil

    root = psutil.Process(pid)
    lines = []
    for process in [root, *root.children(recursive=True)]:
        with contextlib.suppress(psutil.NoSuchProcess):  # a worker may come and go
            lines.append(" ".join(process.cmdline()))
    return lines


def start_ui(port: int, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """``deft ui`` in its own process group, output to ``log``."""
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "pipelines.cli", "ui", "--port", str(port)],
            env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip


def wait_for_health(ui: subprocess.Popen[bytes], port: int, log: Path) -> None:
    deadline, status = time.monotonic() + 180, None
    while time.monotonic() < deadline and status is None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                status = r.status
        except OSError:
            assert ui.poll() is None, f"deft ui exited:\n{log.read_text()}"
            time.sleep(0.5)
    assert status == 200, log.read_text()


def test_ui_serves_the_store_on_loopback_and_keeps_its_uri_off_command_lines(
    tmp_path: Path,
) -> None:
    """The store URI (a database's carries its password) reaches MLflow through the
    environment: no process of the tree shows it to `ps`."""
    port, log, db = free_port(), tmp_path / "ui.log", tmp_path / "store" / "ui.db"
    db.parent.mkdir()
    env = os.environ | {"MLFLOW_TRACKING_URI": f"sqlite:///{db}"}
    ui = start_ui(port, env, log)
    try:
        wait_for_health(ui, port, log)
        lines = command_lines(ui.pid)
        assert len(lines) >= 3, lines  # deft ui, mlflow server, uvicorn (and job runners)
        assert not [line for line in lines if str(db) in line], lines
        assert f"MLflow UI on http://127.0.0.1:{port}" in log.read_text()
    finally:
        os.killpg(ui.pid, signal.SIGTERM)
        ui.wait(timeout=30)
    assert db.is_file()  # it served the configured store


def test_a_password_never_shows_and_the_reason_is_right() -> None:
    """user:secret@ is the server's credentials, not part of the host to resolve."""
    port = free_port()
    with pytest.raises(TrackingError) as refused:
        check_tracking_store(f"http://user:secret@127.0.0.1:{port}")
    message = str(refused.value)
    assert "secret" not in message and f"user:***@127.0.0.1:{port}" in message
    assert "does not answer" in message and "Connection refused" in message
    with pytest.raises(TrackingError, match=r"unsupported scheme 'ftp'") as ftp:
        check_tracking_store("ftp://user:secret@127.0.0.1/runs")
    assert "secret" not in str(ftp.value) and "user:***@" in str(ftp.value)


def test_a_database_uri_without_its_driver_names_the_driver() -> None:
    with pytest.raises(TrackingError) as refused:
        check_tracking_store(f"mysql://user:secret@127.0.0.1:{free_port()}/mlflow")
    message = str(refused.value)
    assert "no database driver 'MySQLdb'" in message and "user:***@127.0.0.1" in message
    assert "secret" not in message


class _HealthWithBasicAuth(BaseHTTPRequestHandler):
    """/health answers 200 to user:secret only, as a server behind basic auth does."""

    def do_GET(self) -> None:
        expected = "Basic " + base64.b64encode(b"user:s3cr%t").decode()
        ok = self.path == "/health" and self.headers.get("Authorization") == expected
        self.send_response(200 if ok else 401)
        self.end_headers()

    def log_message(self, format: str, *args: object) -> None:
        pass


def test_a_server_behind_basic_auth_gets_the_uris_credentials() -> None:
    server = HTTPServer(("127.0.0.1", 0), _HealthWithBasicAuth)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    port = server.server_address[1]
    try:
        check_tracking_store(f"http://user:s3cr%25t@127.0.0.1:{port}")  # %25: a quoted '%'
        with pytest.raises(TrackingError, match=r"user:\*\*\*@.*HTTP 401") as wrong:
            check_tracking_store(f"http://user:wrong@127.0.0.1:{port}")
        assert "wrong" not in str(wrong.value)
    finally:
        server.shutdown()
        server.server_close()


def test_artifacts_land_beside_the_sqlite_store(
    tmp_path: Path, own_tracking_store: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No DEFT_MLFLOW_ARTIFACTS: a run's artifacts go to <folder of the db>/artifacts."""
    import mlflow

    monkeypatch.delenv("DEFT_MLFLOW_ARTIFACTS")
    db = tmp_path / "elsewhere" / "runs.db"
    db.parent.mkdir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    assert artifact_root() == (db.parent / "artifacts").as_uri()
    experiment = use_tracking_store("artifacts-follow-the-store")
    with mlflow.start_run(experiment_id=experiment) as run:
        mlflow.log_text("hello", "note.txt")
    stored = db.parent / "artifacts" / run.info.run_id / "artifacts" / "note.txt"
    assert stored.read_text() == "hello"
    assert not list((REPO / "mlflow").glob(f"**/{run.info.run_id}"))


def test_the_artifact_root_follows_the_store(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DEFT_MLFLOW_ARTIFACTS")
    assert artifact_root("sqlite:////srv/mlflow/mlflow.db") == "file:///srv/mlflow/artifacts"
    assert artifact_root("http://127.0.0.1:5000") is None  # the server chooses
    monkeypatch.setenv("DEFT_MLFLOW_ARTIFACTS", "/srv/artifacts")
    assert artifact_root("sqlite:////srv/mlflow/mlflow.db") == "file:///srv/artifacts"
    assert artifact_root("postgresql+psycopg2://u@h/db") == "file:///srv/artifacts"
    assert artifact_root("https://u:pw@mlflow.example.org") is None  # even so
