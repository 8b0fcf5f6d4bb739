"""`deft serve` against a real local Prefect server: a schedule one minute ahead runs by itself."""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from pipelines.flows.deployments import ingest_watched_folder
from sysid.data import DataError, list_datasets
from tests.conftest import RAW, free_port


def _post(url: str, body: dict[str, Any]) -> Any:
    request = urllib.request.Request(
        url, json.dumps(body).encode(), {"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


def _stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=30)


@pytest.fixture
def prefect_api(tmp_path: Path) -> Iterator[str]:
    """A Prefect server of its own (SQLite in ``tmp_path``) on a free loopback port."""
    port = free_port()
    env = os.environ | {
        "PREFECT_HOME": str(tmp_path / "prefect-home"),
        "PREFECT_API_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{tmp_path / 'prefect.db'}",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_UI_ENABLED": "false",
    }
    env.pop("PREFECT_API_URL", None)
    prefect = Path(sys.executable).with_name("prefect")
    server = subprocess.Popen(
        [str(prefect), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    api = f"http://127.0.0.1:{port}/api"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{api}/health", timeout=2):
                    break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, "no server"
                time.sleep(0.5)
        yield api
    finally:
        _stop(server)


def _watched_folder(root: Path) -> Path:
    """A catalog file naming a vendored recording by absolute path."""
    root.mkdir()
    entry = {
        "description": "gas furnace dropped into the watched folder",
        "file": str(RAW / "sysid_benchmarks" / "gas_furnace.csv"),
        "channels": {
            "u.gas_rate": {"column": "InputGasRate"},
            "y.co2": {"column": "CO2", "unit": "%"},
        },
        "dt": 1.0,
        "split": {"train": 148, "test": 148},
        "history": {"u": 3, "y": 3},
    }
    (root / "new.yaml").write_text(yaml.safe_dump({"datasets": {"watched-furnace": entry}}))
    return root


def test_a_scheduled_ingest_runs_by_itself(tmp_path: Path, prefect_api: str) -> None:
    watch, store = _watched_folder(tmp_path / "watch"), tmp_path / "store"
    now = dt.datetime.now(dt.UTC)
    # the next minute, or the one after when the next starts too soon to register
    at = (now + dt.timedelta(minutes=1 if now.second < 45 else 2)).replace(second=0, microsecond=0)
    cron = f"{at.minute} {at.hour} * * *"
    env = os.environ | {"PREFECT_API_URL": prefect_api}
    served = subprocess.Popen(
        [
            sys.executable, "-m", "pipelines.cli", "serve", "--watch", str(watch),
            "--store", str(store), "--out", str(tmp_path / "bench"), "--ingest-cron", cron,
        ],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + (at - now).total_seconds() + 120
        states: list[str] = []
        while time.monotonic() < deadline:
            assert served.poll() is None, "deft serve exited"
            runs = _post(f"{prefect_api}/flow_runs/filter", {"limit": 20})
            scheduled = [r for r in runs if r["deployment_id"]]  # not the ingest subflow
            states = [r["state_type"] for r in scheduled]
            ingested = [r for r in scheduled if r["state_type"] == "COMPLETED"]
            if ingested:
                break
            time.sleep(2)
        assert ingested, f"no completed scheduled run; states {states}"
        (run,) = ingested
        assert dt.datetime.fromisoformat(run["expected_start_time"]) >= at
        deployment = _post(f"{prefect_api}/deployments/filter", {"limit": 10})
        names = {d["id"]: d["name"] for d in deployment}
        assert names[run["deployment_id"]] == "nightly-ingest"
        assert {"nightly-ingest", "weekly-retrain", "benchmark"} <= set(names.values())
        assert list_datasets(store) == ["watched-furnace"]
    finally:
        _stop(served)


def test_watched_folder_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="watched folder does not exist"):
        ingest_watched_folder(str(tmp_path / "missing"), str(tmp_path / "store"))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert ingest_watched_folder(str(empty), str(tmp_path / "store")) == []
