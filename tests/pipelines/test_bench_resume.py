"""An interrupted ``deft bench sysid`` keeps its finished rows; ``--resume`` does the rest."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from mlflow.entities import Run
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_ddopg import bench_ddopg
from pipelines.flows.bench_pilco_pid import bench_pilco_pid
from pipelines.flows.bench_sysid import run_benchmark
from pipelines.flows.partial import partial_path
from sysid.data import read_dataset, stored_sha256, write_dataset
from sysid.data.store import dataset_dir
from tests.conftest import REPO, store_with

# ARX trains in milliseconds; recording a row (MLflow run, pyfunc model, registration) takes
# seconds: time to kill the process between two rows
GRID = ["--datasets", "furnace", "--models", "arx", "--seeds", "1,2,3"]


@pytest.fixture
def prefect_api(monkeypatch: pytest.MonkeyPatch) -> str:
    """The test harness' Prefect API, for subprocesses and the CLI in this process."""
    from prefect.settings import PREFECT_API_URL

    url = str(PREFECT_API_URL.value())
    monkeypatch.setenv("PREFECT_API_URL", url)
    return url


def _finished_lines(path: Path) -> list[str]:
    text = path.read_text() if path.exists() else ""
    return text.split("\n")[:-1]  # only lines with their newline


def _kill_after_first_row(args: list[str], partial: Path, timeout: float = 180.0) -> None:
    """Run ``deft ARGS`` and SIGKILL it once the partial file holds a row (header + 1)."""
    child = subprocess.Popen(
        [sys.executable, "-m", "pipelines.cli", *args],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + timeout
    try:
        while len(_finished_lines(partial)) < 2:
            if child.poll() is not None:
                pytest.fail(f"the benchmark ended ({child.returncode}) first: {child.stderr}")
            if time.monotonic() > deadline:
                pytest.fail("no finished row in time")
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()


@contextmanager
def interrupt_when(condition: Callable[[], bool]) -> Iterator[None]:
    """SIGINT this process (what Ctrl-C does) once ``condition()`` holds, polled meanwhile.

    SIGINT raises ``KeyboardInterrupt`` through a handler of the test's own, as under
    ``deft`` (:func:`pipelines.runtime.processes.install_signal_handlers`): Python's default
    handler lets an ``asyncio.run`` in the main thread take SIGINT over and only cancel its
    task.
    """
    done = threading.Event()

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    def watch() -> None:
        while not done.is_set():
            if condition():
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.02)

    previous = signal.signal(signal.SIGINT, interrupt)
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        yield
    finally:
        done.set()
        watcher.join()
        signal.signal(signal.SIGINT, previous)


def _runs(name: str, status: str | None = None) -> list[Run]:
    import mlflow

    return list(
        mlflow.MlflowClient().search_runs(
            [e.experiment_id for e in mlflow.MlflowClient().search_experiments()],
            f"attributes.run_name = '{name}'"
            + (f" and attributes.status = '{status}'" if status else ""),
        )
    )


def test_a_killed_benchmark_keeps_its_rows_and_resume_finishes_the_rest(
    tmp_path: Path, own_tracking_store: str, prefect_api: str
) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "furnace")
    out = tmp_path / "bench.json"
    args = ["bench", "sysid", *GRID, "--json", str(out), "--store", str(store)]
    partial = partial_path(out)
    _kill_after_first_row(args, partial)

    assert not out.exists()  # the final outputs come at the end
    header, *finished = (json.loads(line) for line in _finished_lines(partial))
    assert [r["row"]["seed"] for r in finished] == [1]
    killed_parent = mlflow.get_run(header["parent_run_id"])
    assert killed_parent.info.status == "RUNNING"  # SIGKILL ends nothing
    with partial.open("a") as file:  # the process may die in the middle of a line
        file.write('{"row": {"dataset": "furn')

    # a changed dataset is not resumed: its rows would mix two datasets
    saved = tmp_path / "furnace-saved"
    shutil.copytree(dataset_dir(store, "furnace"), saved)
    original = read_dataset(store, "furnace")
    first = original.experiments[0]
    changed = dataclasses.replace(first, y=first.y + 0.01)
    write_dataset(dataclasses.replace(original, experiments=(changed, *original.experiments[1:])),
                  store)  # fmt: skip
    refused = CliRunner().invoke(app, [*args, "--resume"])
    assert refused.exit_code == 1, refused.output
    assert "bench.partial.jsonl" in refused.output and "dataset_sha256.furnace" in refused.output
    shutil.rmtree(dataset_dir(store, "furnace"))
    shutil.copytree(saved, dataset_dir(store, "furnace"))
    assert stored_sha256(store, "furnace") == header["config"]["dataset_sha256"]["furnace"]

    resumed = CliRunner().invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output

    rows = json.loads(out.read_text())["rows"]
    assert [r["seed"] for r in rows] == [1, 2, 3]  # grid order
    kept = {k: v for k, v in rows[0].items() if k in finished[0]["row"]}
    assert kept == finished[0]["row"]  # the same row, timings included: not trained again
    assert rows[0]["run_id"] == finished[0]["run_id"]
    # one finished run per row; the killed process may have opened the next row's run just
    # before it died, and that one never finished
    assert [len(_runs(f"furnace-arx-seed{s}", "FINISHED")) for s in (1, 2, 3)] == [1, 1, 1]
    assert len(_runs("furnace-arx-seed1")) == 1
    versions = mlflow.MlflowClient().search_model_versions("name = 'furnace-arx'")
    assert sorted(str(v.version) for v in versions) == ["1", "2", "3"]  # each row once
    assert [r["registered_version"] for r in rows] == ["1", "2", "3"]
    (new_parent,) = [r for r in _runs("bench-bench") if r.info.run_id != killed_parent.info.run_id]
    assert new_parent.data.tags["resumed_from"] == killed_parent.info.run_id
    assert new_parent.info.status == "FINISHED"
    stale = mlflow.get_run(killed_parent.info.run_id)
    assert stale.info.status == "FAILED" and "deft.stale" in stale.data.tags
    assert not partial.exists()  # the final JSON holds every row
    assert "| furnace |" in out.with_suffix(".md").read_text()


def test_an_interrupt_ends_the_runs_killed_and_keeps_the_finished_row(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """A real SIGINT to this process while it records the second row (what Ctrl-C does)."""
    import mlflow

    store = store_with(tmp_path / "store", "furnace")
    out = tmp_path / "bench.json"
    partial = partial_path(out)

    with interrupt_when(lambda: bool(_runs("furnace-arx-seed2"))), pytest.raises(KeyboardInterrupt):
        run_benchmark(["furnace"], ["arx"], [1, 2, 3], out, store)  # seed 2's run is open
    header, finished = (json.loads(line) for line in _finished_lines(partial))
    parent = header["parent_run_id"]
    assert mlflow.get_run(parent).info.status == "KILLED"
    children = {
        r.info.run_name: r.info.status
        for r in mlflow.MlflowClient().search_runs(
            [mlflow.get_run(parent).info.experiment_id], f"tags.mlflow.parentRunId = '{parent}'"
        )
    }
    # the row recorded when the interrupt came is KILLED, none is left RUNNING or FAILED
    assert children == {"furnace-arx-seed1": "FINISHED", "furnace-arx-seed2": "KILLED"}
    assert finished["row"]["seed"] == 1 and not out.exists()


def _check_resumed(
    rows: list[dict[str, Any]], finished: list[dict[str, Any]], header: dict[str, Any], run: str
) -> None:
    """The finished rows came back unchanged (timings too: not run again), the others are
    new, each job has one finished run, and the new parent names the interrupted one."""
    import mlflow

    assert 1 <= len(finished) < len(rows)
    for record in finished:
        assert record["row"] | {"run_id": record["run_id"]} in rows
    for row in rows:
        assert len(_runs(run.format(**row), "FINISHED")) == 1
    previous = header["parent_run_id"]
    assert mlflow.get_run(previous).info.status == "KILLED"
    (parent,) = mlflow.MlflowClient().search_runs(
        [mlflow.get_run(previous).info.experiment_id], f"tags.resumed_from = '{previous}'"
    )
    assert parent.info.status == "FINISHED"


def test_pilco_pid_resumes_the_seeds_an_interrupted_run_finished(
    tmp_path: Path, own_tracking_store: str
) -> None:
    out, store = tmp_path / "pid.json", tmp_path / "store"
    partial = partial_path(out)
    args = ("double-integrator", [1, 2, 3], str(out), str(store), ["bayes-opt"], 2)
    with (
        interrupt_when(lambda: len(_finished_lines(partial)) >= 2),
        pytest.raises(KeyboardInterrupt),
    ):
        bench_pilco_pid(*args)
    header, *finished = (json.loads(line) for line in _finished_lines(partial))
    result = bench_pilco_pid(*args, resume=True)
    assert [r["seed"] for r in result["rows"]] == [1, 2, 3]
    _check_resumed(result["rows"], finished, header, "double-integrator-{method}-seed{seed}")
    assert len(result["curves"]) == 3 and not partial.exists()


def test_ddopg_resumes_the_jobs_an_interrupted_run_finished(
    tmp_path: Path, own_tracking_store: str
) -> None:
    out = tmp_path / "pg.json"
    partial = partial_path(out)
    args = (["cartpole"], ["reinforce"], [404, 931], 600, str(out))
    with (
        interrupt_when(lambda: len(_finished_lines(partial)) >= 2),
        pytest.raises(KeyboardInterrupt),
    ):
        bench_ddopg(*args)
    header, *finished = (json.loads(line) for line in _finished_lines(partial))
    result = bench_ddopg(*args, resume=True)
    assert [r["seed"] for r in result["rows"]] == [404, 931]
    _check_resumed(result["rows"], finished, header, "{env}-{algo}-seed{seed}")
    assert "| cartpole | reinforce | 2 |" in out.with_suffix(".md").read_text()
