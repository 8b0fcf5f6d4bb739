"""MLflow runs end KILLED on an interrupt, and a run whose process died is marked FAILED."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import textwrap
import threading
from types import FrameType

import pytest

from pipelines.tracking.liveness import (
    HOST_TAG,
    PID_TAG,
    STARTED_TAG,
    mark_stale_runs,
    process_tags,
    tracked_run,
)
from pipelines.tracking.store import use_tracking_store
from tests.conftest import REPO

CHILD = textwrap.dedent(
    """
    import time
    from pipelines.tracking.liveness import tracked_run
    from pipelines.tracking.store import use_tracking_store

    with tracked_run(experiment_id=use_tracking_store(), run_name="doomed") as run:
        print(run.info.run_id, flush=True)
        time.sleep(600)
    """
)


def _status(run_id: str) -> str:
    import mlflow

    return str(mlflow.get_run(run_id).info.status)


@pytest.mark.parametrize(
    ("error", "status"),
    [(KeyboardInterrupt, "KILLED"), (SystemExit, "KILLED"), (ValueError, "FAILED")],
)
def test_an_interrupt_ends_parent_and_nested_runs_killed(
    own_tracking_store: str, error: type[BaseException], status: str
) -> None:
    experiment = use_tracking_store()
    ids = []
    with pytest.raises(error), tracked_run(experiment_id=experiment, run_name="parent") as parent:
        ids.append(parent.info.run_id)
        with tracked_run(experiment_id=experiment, run_name="child", nested=True) as child:
            ids.append(child.info.run_id)
            raise error()
    assert [_status(i) for i in ids] == [status, status]
    with tracked_run(experiment_id=experiment, run_name="fine") as run:
        pass
    assert _status(run.info.run_id) == "FINISHED"


def test_an_interrupt_inside_a_store_call_still_ends_the_runs_killed(
    own_tracking_store: str,
) -> None:
    """Ctrl-C lands in whatever runs, here mostly MLflow's SQLite calls: the interrupted
    statement keeps the store locked (``end_run`` failed with 'database is locked' and hid
    the interrupt), or a nested run is created but never handed back (left RUNNING)."""
    import mlflow

    experiment = use_tracking_store()
    armed = False

    def one_interrupt(signum: int, frame: FrameType | None) -> None:
        nonlocal armed
        if armed:  # once: a second one would land in the handling under test
            armed = False
            raise KeyboardInterrupt

    progress = [0]  # nested runs the loop has finished

    def interrupt(stop: threading.Event) -> None:
        nonlocal armed
        stop.wait(random.uniform(0.05, 0.5))
        while not stop.is_set():
            armed = True
            os.kill(os.getpid(), signal.SIGINT)
            seen = progress[0]
            stop.wait(2.0)
            # again only if Python lost it (raised in a __del__): the loop still runs; a
            # slow handling of the one it got (a loaded machine) must not get a second
            while not stop.is_set() and progress[0] == seen:
                stop.wait(0.5)

    previous = signal.signal(signal.SIGINT, one_interrupt)
    try:
        for _ in range(3):
            stop = threading.Event()
            sender = threading.Thread(target=interrupt, args=(stop,), daemon=True)
            try:
                busy = tracked_run(experiment_id=experiment, run_name="busy")
                with pytest.raises(KeyboardInterrupt), busy as parent:
                    sender.start()
                    for step in range(100_000):
                        with tracked_run(experiment_id=experiment, nested=True):
                            mlflow.log_param("step", step)
                        progress[0] += 1
            finally:
                stop.set()
                sender.join()
            query = f"tags.mlflow.parentRunId = '{parent.info.run_id}'"
            children = mlflow.MlflowClient().search_runs([experiment], query)
            assert _status(parent.info.run_id) == "KILLED"
            assert {c.info.status for c in children} <= {"FINISHED", "KILLED"}
            assert mlflow.active_run() is None
    finally:
        signal.signal(signal.SIGINT, previous)


def test_runs_of_a_killed_process_are_marked_failed(
    own_tracking_store: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import mlflow

    experiment = use_tracking_store()
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None
    doomed = child.stdout.readline().strip()
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert _status(doomed) == "RUNNING"
    client = mlflow.MlflowClient()
    here = process_tags()
    reused = client.create_run(experiment, tags=here | {STARTED_TAG: "0.0"}).info.run_id
    elsewhere = client.create_run(
        experiment, tags=here | {HOST_TAG: f"not-{socket.gethostname()}", PID_TAG: "1"}
    ).info.run_id
    with tracked_run(experiment_id=experiment, run_name="alive") as alive:
        assert mark_stale_runs() == 2
        assert _status(alive.info.run_id) == "RUNNING"
    assert _status(doomed) == "FAILED" and _status(reused) == "FAILED"
    assert mlflow.get_run(doomed).data.tags["deft.stale"]
    assert _status(elsewhere) == "RUNNING"  # another host's process cannot be checked
    assert "marked 2 stale MLflow run(s) FAILED" in capsys.readouterr().err
    assert mark_stale_runs() == 0
    client.set_terminated(elsewhere)
