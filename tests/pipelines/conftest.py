"""Prefect's test harness: one temporary Prefect server (SQLite) for the pipeline tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from pipelines.config import apply_prefect_defaults


@pytest.fixture(scope="session", autouse=True)
def prefect_server() -> Iterator[None]:
    apply_prefect_defaults()
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield
