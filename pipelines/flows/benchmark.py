"""What every benchmark flow does around its own computation: run its grid of jobs on the
flow's task runner with a progress line per job, keep each finished job (a resumed run
skips the ones it has), and write and log the outputs.

The flows differ in what a job computes, what its record holds and what their tables and
figures show; they share this skeleton (:func:`run_jobs`, :func:`publish`) and the resumable
parent run (:func:`pipelines.flows.partial.resumable_run`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import plotly.graph_objects as go
from prefect.futures import PrefectFuture
from rich.console import Console
from rich.markup import escape
from rich.progress import Progress, TimeElapsedColumn

from pipelines.flows.partial import Resumable
from pipelines.reports.figures import figure_html
from pipelines.runtime.files import write_text

Key = TypeVar("Key", bound=tuple[Any, ...])
Record = dict[str, Any]


class LiveStatus:
    """A job's latest training step and metrics, for the flow's progress line: a callback
    ``(step, metrics)`` that rewrites one short text file at most every ``every`` seconds.

    A file, because a job may run in another process (a local Dask worker). A worker on
    another machine writes its own copy, which the flow never sees: its job shows only its
    seconds; where the file cannot be written at all, the job stops trying.
    """

    def __init__(self, path: str | None, every: float = 1.0) -> None:
        self.path, self.every, self._last = path, every, float("-inf")

    def __call__(self, step: int, metrics: dict[str, float]) -> None:
        now = time.monotonic()
        if self.path is None or now - self._last < self.every:
            return
        self._last = now
        text = f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        try:
            write_text(Path(self.path), text)
        except OSError:
            self.path = None


def _result(future: PrefectFuture[Any], show: Callable[[float], None]) -> Any:
    """``future``'s result; ``show(seconds waited)`` every second until it is there."""
    finished, start = threading.Event(), time.monotonic()
    future.add_done_callback(lambda _: finished.set())
    while not finished.wait(1.0):
        show(time.monotonic() - start)
    return future.result()


def _read_status(path: Path) -> str:
    try:
        return path.read_text()
    except OSError:
        return ""


def run_jobs(
    bench: Resumable,
    grid: Sequence[Key],
    submit: Callable[[Key, dict[Key, Record], str], PrefectFuture[Any] | None],
    record: Callable[[Key, Any], Record],
    *,
    describe: Callable[[Key], str],
    outcome: Callable[[Record], str],
    console: Console | None = None,
) -> list[Record]:
    """Every job of ``grid``, in its order, as a record.

    A job a previous run finished comes from ``bench``'s partial file. The others are
    submitted up front, so a parallel runner works on them together: ``submit(key, done,
    live)`` returns the task's future, or ``None`` while a record it needs is not yet in
    ``done`` (it is asked again after each record); a job may report its training steps
    through ``LiveStatus(live)``. Each result is then turned into a record in grid order
    (``record(key, result)``: nested MLflow runs, registrations, figures) and appended to
    the partial file before the next one is waited for.

    Progress: a bar with the elapsed time that shows the awaited job, its seconds and its
    latest step, and one line per finished job, ``job n/N: <describe(key)>:
    <outcome(record)>``, on ``console`` (rich's default: the terminal).

    Raises:
        RuntimeError: a job waits on one that comes after it in ``grid``.
    """
    done: dict[Key, Record] = {key: bench.done[key] for key in grid if key in bench.done}
    futures: dict[Key, PrefectFuture[Any]] = {}
    live = Path(tempfile.mkdtemp(prefix="deft-jobs-"))
    status = {key: live / f"{number}.txt" for number, key in enumerate(grid)}

    def submit_ready() -> None:
        for key in grid:
            if key not in done and key not in futures:
                future = submit(key, done, str(status[key]))
                if future is not None:
                    futures[key] = future

    records = []
    try:
        submit_ready()
        columns = (*Progress.get_default_columns(), TimeElapsedColumn())
        with Progress(*columns, console=console) as progress:
            bar = progress.add_task("benchmark", total=len(grid))
            for number, key in enumerate(grid, start=1):
                job = f"job {number}/{len(grid)}: {describe(key)}"
                if key in done:
                    line = "done before (partial file)"
                elif key not in futures:
                    raise RuntimeError(f"{job} waits on a job that comes after it")
                else:

                    def show(waited: float, job: str = job, path: Path = status[key]) -> None:
                        step = _read_status(path)
                        text = f"{job}: {waited:.0f} s" + (f", {step}" if step else "")
                        progress.update(bar, description=escape(text))

                    done[key] = record(key, _result(futures.pop(key), show))
                    bench.append(done[key])
                    submit_ready()
                    line = outcome(done[key])
                records.append(done[key])
                progress.console.print(
                    f"{job}: {line}", highlight=False, soft_wrap=True, markup=False
                )
                progress.update(bar, advance=1)
    finally:
        shutil.rmtree(live, ignore_errors=True)
    return records


def publish(
    out: Path,
    result: dict[str, Any],
    pages: dict[str, str] | None = None,
    figures: dict[str, go.Figure] | None = None,
) -> None:
    """Write the benchmark's outputs and log them to the active MLflow run.

    Each page goes to ``out.with_suffix(suffix)`` (``{".md": markdown}``), each figure to
    ``<stem>-figures/<name>`` (logged as ``figures/<name>``, self-contained so it renders
    offline in MLflow's viewer), and ``result`` as JSON to ``out``, last: a JSON file on disk
    means its pages and figures are too. Every file is written whole or not at all.
    """
    import mlflow

    written = []
    for suffix, text in (pages or {}).items():
        written.append(write_text(out.with_suffix(suffix), text))
    for name, figure in (figures or {}).items():
        html = figure_html(figure)
        write_text(out.parent / f"{out.stem}-figures" / name, html)
        mlflow.log_text(html, f"figures/{name}")
    written.append(write_text(out, json.dumps(result, indent=2)))
    for path in written:
        mlflow.log_artifact(str(path))
