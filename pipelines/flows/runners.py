"""Where a benchmark's jobs run: one at a time in the flow's process, or on Dask; and on how
many torch threads."""

from __future__ import annotations

import logging
import os
from typing import Any, Literal

from prefect.task_runners import ThreadPoolTaskRunner

Runner = Literal["sequential", "dask"]


def task_runner(
    runner: Runner, workers: int = 2, dask_address: str | None = None
) -> ThreadPoolTaskRunner[Any] | Any:
    """One job at a time in this process, or Dask (local cluster of ``workers`` processes
    with one thread each, or the scheduler at ``dask_address``)."""
    if runner == "sequential":
        return ThreadPoolTaskRunner(max_workers=1)
    if runner != "dask":
        raise ValueError(f"unknown runner '{runner}' (known: sequential, dask)")
    # distributed narrates every worker start and stop at INFO (workers inherit the env)
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")
    logging.getLogger("distributed").setLevel(logging.WARNING)
    from prefect_dask.task_runners import DaskTaskRunner

    if dask_address:
        return DaskTaskRunner(address=dask_address)
    return DaskTaskRunner(
        cluster_kwargs={
            "n_workers": workers, "threads_per_worker": 1, "processes": True,
            "dashboard_address": None,
        }
    )  # fmt: skip
