"""``deft bench speed``: real timings through the CLI, the JSON rows, the offline figure, the
MLflow run, and the refusals."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_speed import EXPERIMENT, time_steps
from tests.conftest import store_with
from tests.pages import assert_self_contained

runner = CliRunner()
CHEAP = ("moment-matching", "prssm-reference")


def test_a_training_step_is_timed_without_the_set_up_and_the_last_step() -> None:
    def train(steps: int, callback: Callable[[int, dict[str, float]], None]) -> None:
        time.sleep(0.5)  # building the model: before the first step's callback
        for step in range(steps):
            time.sleep(0.3 if step == steps - 1 else 0.01)  # the last step monitors
            callback(step, {})

    seconds = time_steps(train, 3)(2)
    assert len(seconds) == 2 and all(0.01 <= s < 0.1 for s in seconds), seconds
    sparse = time_steps(lambda steps, callback: [callback(s, {}) for s in range(0, steps, 2)], 1)
    with pytest.raises(RuntimeError, match="callbacks for 4 steps"):
        sparse(2)


def test_speed_rows_figure_and_run_through_the_cli(tmp_path: Path, own_tracking_store: str) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "actuator")
    out = tmp_path / "bench" / "speed.json"
    arguments = ["--json", str(out), "--only", ",".join(CHEAP), "--repeats", "2"]
    result = runner.invoke(app, ["bench", "speed", *arguments, "--store", str(store)])
    assert result.exit_code == 0, result.output
    assert "prssm-reference" in result.output and "s / 1000" in result.output  # the table
    data = json.loads(out.read_text())
    threads = sorted({1, torch.get_num_threads()})
    rows = {(r["name"], r["threads"]): r for r in data["rows"]}
    assert list(rows) == [(name, count) for name in CHEAP for count in threads]
    for row in rows.values():
        assert (row["device"], row["dtype"], row["repeats"]) == ("cpu", "float64", 2)
        assert 0 < row["min_seconds"] <= row["median_seconds"] <= row["max_seconds"] < 10
        assert row["seconds_per_1000"] == pytest.approx(1000 * row["median_seconds"])
    prssm = rows["prssm-reference", 1]
    assert prssm["unit"] == "step" and prssm["per_repeat"] == 10
    wanted = {"latent_dim": 4, "num_inducing": 20, "num_samples": 50, "batch_size": 10}
    wanted |= {"subtrajectory_length": 50, "dataset": "actuator"}
    assert wanted.items() <= prssm["configuration"].items()
    matching = rows["moment-matching", 1]
    assert matching["unit"] == "call" and matching["configuration"]["batch"] == 100
    assert (matching["configuration"]["inducing"], matching["configuration"]["input_dim"]) == (
        100, 20,
    )  # fmt: skip
    machine = data["machine"]
    for key in ("date", "hostname", "cpu_count", "torch_version", "git_commit"):
        assert machine[key], key
    html = out.with_suffix(".html").read_text()
    assert_self_contained(html, "speed.html")
    assert "prssm-reference" in html
    run = mlflow.get_run(data["run_id"])
    assert run.info.status == "FINISHED"
    assert mlflow.get_experiment(run.info.experiment_id).name == EXPERIMENT
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(run.info.run_id)}
    assert artifacts == {"speed.json", "speed.html"}
    metric = run.data.metrics["prssm-reference/threads1/seconds_per_1000"]
    assert metric == pytest.approx(prssm["seconds_per_1000"])


def test_cuda_unknown_cases_and_no_repeats_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "speed.json"
    cuda = runner.invoke(app, ["bench", "speed", "--device", "cuda", "--json", str(out)])
    assert cuda.exit_code == 1 and "do not run on a device yet" in cuda.output
    assert len(cuda.output.strip().splitlines()) == 1, cuda.output
    unknown = runner.invoke(app, ["bench", "speed", "--only", "moment-matching,warp-drive"])
    assert unknown.exit_code == 2 and "warp-drive" in unknown.output
    none = runner.invoke(app, ["bench", "speed", "--repeats", "0", "--json", str(out)])
    assert none.exit_code == 2 and "--repeats" in none.output
    tpu = runner.invoke(app, ["bench", "speed", "--device", "tpu", "--json", str(out)])
    assert tpu.exit_code == 2 and "tpu" in tpu.output
    assert not out.exists()
