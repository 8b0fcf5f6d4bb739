"""Deft's local Prefect server, in a Prefect home of the test session's own, for the pipeline
tests: flows in this process and ``deft`` subprocesses run against it; stopped at the end."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator

import pytest

from pipelines.runtime.config import apply_prefect_defaults
from pipelines.runtime.prefect_server import ensure_prefect_api, stop_server

# Before anything imports Prefect: its settings (and so its home) are read at import.
os.environ["PREFECT_HOME"] = tempfile.mkdtemp(prefix="deft-test-prefect-")
os.environ.pop("PREFECT_API_URL", None)
# a server left by a killed test session stops by itself soon
os.environ["DEFT_PREFECT_IDLE_SECONDS"] = "120"


@pytest.fixture(scope="session", autouse=True)
def prefect_server() -> Iterator[str]:
    apply_prefect_defaults()
    url = ensure_prefect_api()
    from prefect.settings import PREFECT_API_URL, temporary_settings

    # in case Prefect was imported (and its settings read) before the server was known
    with temporary_settings(updates={PREFECT_API_URL: url}):
        yield url
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):  # send what is queued while the server is up
        worker.drain_all(timeout=30)
    stop_server()
    os.environ.pop("PREFECT_API_URL", None)
    shutil.rmtree(os.environ["PREFECT_HOME"], ignore_errors=True)
