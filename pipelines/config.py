"""Where things live on an embedded (one-machine) install, and Prefect's defaults for it."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DATASETS = PROJECT_ROOT / "datasets"
CATALOG = DATASETS / "catalog.yaml"
RAW_DATA = DATASETS / "raw"
DEFAULT_STORE = DATASETS / "parquet"

# Prefect runs flows against a temporary local server it starts itself; no
# server to start by hand. Telemetry cannot reach out from our machines.
PREFECT_DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    # The temporary server logs cancelled event flushes as errors when it stops
    # at the end of every embedded run; they are harmless and drown the output.
    "PREFECT_SERVER_LOGGING_LEVEL": "CRITICAL",
}


def apply_prefect_defaults() -> None:
    """Set Prefect's embedded-mode defaults unless the environment overrides them."""
    for key, value in PREFECT_DEFAULTS.items():
        os.environ.setdefault(key, value)
