"""The job loop every benchmark flow shares, on a real Prefect flow and MLflow store."""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import Any

import pytest
from prefect import flow, task
from prefect.task_runners import ThreadPoolTaskRunner
from rich.console import Console

from pipelines.flows.benchmark import LiveStatus, run_jobs
from pipelines.flows.partial import resumable_run


@task
def square(x: int, live: str, seconds: float, fail: bool = False) -> int:
    LiveStatus(live, every=0.0)(7, {"loss": 0.5})
    time.sleep(seconds)
    if fail:
        raise FloatingPointError(f"job {x} failed")
    return x * x


def _run(
    tmp_path: Path, grid: list[tuple[int]], submit: Any, resume: bool = False
) -> tuple[list[dict[str, Any]], str]:
    from pipelines.tracking.store import use_tracking_store

    experiment = use_tracking_store()
    screen = io.StringIO()
    console = Console(file=screen, force_terminal=True, width=200)

    @flow(task_runner=ThreadPoolTaskRunner(max_workers=2))
    def squares() -> list[dict[str, Any]]:
        with resumable_run(
            tmp_path / "out.json", {"grid": grid}, ("x",), resume=resume,
            experiment_id=experiment, run_name="squares",
        ) as bench:  # fmt: skip
            return run_jobs(
                bench, grid, submit, lambda key, y: {"row": {"x": key[0]}, "y": y},
                describe=lambda key: f"x[{key[0]}]", outcome=lambda r: f"y = {r['y']}",
                console=console,
            )  # fmt: skip

    return squares(), screen.getvalue()


def test_jobs_run_in_grid_order_and_show_their_latest_step_while_awaited(
    tmp_path: Path, own_tracking_store: str
) -> None:
    grid = [(3,), (1,), (2,)]

    def submit(key: tuple[int], done: dict[Any, Any], live: str) -> Any:
        # x = 3 needs x = 1's record: submitted once it is in
        if key == (3,) and (1,) not in done:
            return None
        return square.submit(key[0], live, 2.5 if key == (1,) else 0.0)

    with pytest.raises(RuntimeError, match=r"job 1/3: x\[3\] waits on a job that comes after"):
        _run(tmp_path, grid, submit)
    records, screen = _run(tmp_path, [(1,), (3,), (2,)], submit)
    assert [r["y"] for r in records] == [1, 9, 4]
    assert "job 1/3: x[1]: y = 1" in screen and "job 3/3: x[2]: y = 4" in screen
    assert "job 1/3: x[1]: 1 s, step 7: loss 0.5" in screen  # the live line, [ ] shown as is


def test_a_resumed_run_takes_the_finished_jobs_from_the_partial_file(
    tmp_path: Path, own_tracking_store: str
) -> None:
    calls: list[int] = []

    def submit(key: tuple[int], _: dict[Any, Any], live: str) -> Any:
        calls.append(key[0])  # the first run's second job fails
        return square.submit(key[0], live, 0.0, fail=calls == [1, 2])

    with pytest.raises(FloatingPointError, match="job 2 failed"):
        _run(tmp_path, [(1,), (2,)], submit)
    assert (tmp_path / "out.partial.jsonl").exists()
    records, screen = _run(tmp_path, [(1,), (2,)], submit, resume=True)
    assert [r["y"] for r in records] == [1, 4]
    assert calls == [1, 2, 2]
    assert "job 1/2: x[1]: done before (partial file)" in screen
