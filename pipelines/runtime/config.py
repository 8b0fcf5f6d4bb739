"""Where things live on an embedded (one-machine) install, and Prefect's defaults for it."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]
DATASETS = PROJECT_ROOT / "datasets"
CATALOG = DATASETS / "catalog.yaml"
RAW_DATA = DATASETS / "raw"
DEFAULT_STORE = Path(os.environ.get("DEFT_STORE") or DATASETS / "parquet")
"""The Parquet store every command uses unless given ``--store``; ``DEFT_STORE`` moves it."""

# Flows run against the local Prefect server that Deft starts once and reuses
# (pipelines.runtime.prefect_server); no server to start by hand. Telemetry cannot reach out from
# our machines.
PREFECT_DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    # A server logs cancelled event flushes as errors when it stops; they are harmless and
    # drown the output.
    "PREFECT_SERVER_LOGGING_LEVEL": "CRITICAL",
}
PREFECT_LOGGING = Path(__file__).with_name("prefect_logging.yml")


def debugging() -> bool:
    """``deft --debug`` or ``DEFT_DEBUG=1``: tracebacks and Prefect's own run logs."""
    return os.environ.get("DEFT_DEBUG", "") not in ("", "0", "false")


def verbose() -> bool:
    """``deft --verbose``, ``DEFT_VERBOSE=1`` or debugging: MLflow's own messages too (each
    registration's "Created version ..." lines)."""
    return debugging() or os.environ.get("DEFT_VERBOSE", "") not in ("", "0", "false")


def apply_prefect_defaults() -> None:
    """Set Prefect's defaults for Deft unless the environment overrides them: run logs go
    to the Prefect API, not the terminal (unless debugging)."""
    for key, value in PREFECT_DEFAULTS.items():
        os.environ.setdefault(key, value)
    if not debugging():
        os.environ.setdefault("PREFECT_LOGGING_SETTINGS_PATH", str(PREFECT_LOGGING))
    elif os.environ.get("PREFECT_LOGGING_SETTINGS_PATH") == str(PREFECT_LOGGING):
        del os.environ["PREFECT_LOGGING_SETTINGS_PATH"]  # inherited from a Deft parent
