"""MLflow runs that end with the process that started them.

A run opened with :func:`tracked_run` carries the host, pid and process start time as tags
and ends ``KILLED`` when a ``KeyboardInterrupt`` or ``SystemExit`` (Ctrl-C, SIGTERM turned
into an interrupt), or any exception while the process is being interrupted, leaves it,
``FAILED`` on any other exception. MLflow's own ``with mlflow.start_run()`` marks an
interrupt ``FAILED``, and a SIGKILLed process ends nothing: :func:`mark_stale_runs` then
marks a run ``FAILED`` once its process is gone.
"""

from __future__ import annotations

import contextlib
import gc
import socket
import sys
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import psutil

from pipelines.runtime.processes import interrupted

if TYPE_CHECKING:
    from mlflow import ActiveRun

HOST_TAG, PID_TAG, STARTED_TAG = "deft.host", "deft.pid", "deft.pid_started"
STALE_TAG = "deft.stale"
START_TOLERANCE = 1.0
"""Seconds a live process' start time may differ from the tag (psutil rounds to ticks)."""


def process_tags() -> dict[str, str]:
    """This process' host, pid and start time (a reused pid has another start time)."""
    me = psutil.Process()
    return {
        HOST_TAG: socket.gethostname(),
        PID_TAG: str(me.pid),
        STARTED_TAG: repr(me.create_time()),
    }


@contextmanager
def tracked_run(*, started: float | None = None, **start_run: Any) -> Iterator[ActiveRun]:
    """``mlflow.start_run(**start_run)`` with :func:`process_tags`, ended ``FINISHED``,
    ``KILLED`` (interrupt or exit) or ``FAILED`` (any other exception).

    ``started`` (epoch seconds) dates the run back to when its work began (a training
    recorded after it ran), so the UI's duration is the work's."""
    import mlflow

    tags = process_tags() | (start_run.pop("tags", None) or {})
    if started is not None:
        parent = start_run.pop("parent_run_id", None)
        tags |= {"mlflow.parentRunId": parent} if parent else {}
        created = mlflow.MlflowClient().create_run(
            start_run.pop("experiment_id"), start_time=int(started * 1000), tags=tags,
            run_name=start_run.pop("run_name", None),
        )  # fmt: skip
        start_run |= {"run_id": created.info.run_id}
        tags = {}
    run = mlflow.start_run(tags=tags or None, **start_run)
    status, interrupt = "FINISHED", None  # type: tuple[str, BaseException | None]
    try:
        yield run
    except (KeyboardInterrupt, SystemExit) as stop:
        status, interrupt = "KILLED", stop
        raise
    except BaseException as error:
        # during a flow run SIGTERM arrives as Prefect's TerminationSignal
        status, interrupt = ("KILLED", error) if interrupted() is not None else ("FAILED", None)
        raise
    finally:
        _end(run.info.run_id, status, interrupt)


def _end(run_id: str, status: str, interrupt: BaseException | None) -> None:
    """End the run if it is still the active one; after an interrupt, never raise."""
    import mlflow

    if interrupt is not None:
        _end_interrupted(run_id, status, interrupt)
        return
    active = mlflow.active_run()
    if active is not None and active.info.run_id == run_id:
        mlflow.end_run(status)


def _end_interrupted(run_id: str, status: str, interrupt: BaseException) -> None:
    """End the run and every child it left open: an interrupt inside a nested
    ``start_run`` can leave the child on the stack, or created but never handed back."""
    import mlflow

    # an interrupt inside a database call leaves its statement, referenced from the frames
    # of the traceback (and of the exceptions it interrupted), holding the SQLite store's
    # lock: free it before the store is asked to end anything (else each call waits out
    # SQLite's 20 s busy timeout)
    _release_frames(interrupt)
    while (active := mlflow.active_run()) is not None:
        ours = active.info.run_id == run_id
        if not ours and active.data.tags.get("mlflow.parentRunId") != run_id:
            break
        with contextlib.suppress(Exception):  # pops the run even when the store fails
            mlflow.end_run(status)
        if ours:
            break
    for attempt in range(2):
        try:
            client = mlflow.MlflowClient()
            run = client.get_run(run_id)
            query = f"tags.mlflow.parentRunId = '{run_id}' and attributes.status = 'RUNNING'"
            for open_run in [run, *client.search_runs([run.info.experiment_id], query)]:
                if open_run.info.status == "RUNNING":
                    client.set_terminated(open_run.info.run_id, status)
            return
        except Exception as error:
            if attempt:
                print(
                    f"could not mark MLflow run {run_id} {status} ({error}); once this "
                    "process is gone the next benchmark or `deft models verify` marks it "
                    "FAILED",
                    file=sys.stderr,
                )
            _release_frames(interrupt)


def _release_frames(interrupt: BaseException) -> None:
    """Clear the locals of every frame the interrupt (and its chained exceptions) holds."""
    seen: set[int] = set()
    error: BaseException | None = interrupt
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        traceback.clear_frames(error.__traceback__)
        error = error.__cause__ or error.__context__
    gc.collect()


def _process_gone(tags: dict[str, str]) -> bool:
    """Whether the tagged process no longer runs (False when the tags are not ours)."""
    try:
        pid, started = int(tags[PID_TAG]), float(tags[STARTED_TAG])
    except (KeyError, ValueError):
        return False
    try:
        process = psutil.Process(pid)
        if process.status() == psutil.STATUS_ZOMBIE:
            return True
        started_here: float = process.create_time()
        return abs(started_here - started) > START_TOLERANCE
    except psutil.NoSuchProcess:
        return True
    except psutil.AccessDenied:  # another user's live process
        return False


def mark_stale_runs() -> int:
    """Mark ``FAILED`` every ``RUNNING`` run (all experiments of the configured store) whose
    process on this host is gone; print how many. Runs of other hosts are left alone: their
    processes cannot be checked from here.

    Returns:
        How many runs it marked.
    """
    import mlflow

    client = mlflow.MlflowClient()
    experiments = [e.experiment_id for e in client.search_experiments()]
    host = socket.gethostname().replace("'", "")
    query = f"attributes.status = 'RUNNING' and tags.`{HOST_TAG}` = '{host}'"
    stale: list[str] = []
    token = None
    while experiments:
        page = client.search_runs(experiments, query, max_results=1000, page_token=token)
        for run in page:
            if _process_gone(run.data.tags):
                stale.append(run.info.run_id)
        token = page.token
        if not token:
            break
    for run_id in stale:
        client.set_tag(run_id, STALE_TAG, "its process ended without ending the run")
        client.set_terminated(run_id, "FAILED")
    if stale:
        print(
            f"marked {len(stale)} stale MLflow run(s) FAILED (their process on {host} is gone)",
            file=sys.stderr,
        )
    return len(stale)
