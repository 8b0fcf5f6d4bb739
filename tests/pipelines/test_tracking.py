"""The tracking store is checked before work starts; `deft ui` serves the embedded store."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.tracking import TrackingError, check_tracking_store, tracking_uri
from tests.conftest import free_port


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


def test_ui_serves_the_store_on_loopback(tmp_path: Path) -> None:
    port = free_port()
    ui = subprocess.Popen(
        [sys.executable, "-m", "pipelines.cli", "ui", "--port", str(port)],
        env=os.environ.copy(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline, status = time.monotonic() + 90, None
        while time.monotonic() < deadline and status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                    status = r.status
            except OSError:
                assert ui.poll() is None, "deft ui exited"
                time.sleep(0.5)
        assert status == 200
    finally:
        os.killpg(ui.pid, signal.SIGTERM)
        ui.wait(timeout=30)
