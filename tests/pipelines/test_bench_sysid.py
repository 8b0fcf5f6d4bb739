"""The sysid benchmark writes rows, a summary, a Table 2 style table and figures."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import typer

from pipelines.cli import parse_seeds
from pipelines.flows.bench_sysid import bench_sysid, markdown_table, run_benchmark
from pipelines.flows.training import train_and_evaluate
from sysid.data import DataError, Dataset, Protocol, read_dataset, write_dataset
from sysid.models import model_configuration
from sysid.prssm import PRSSM
from tests.conftest import make_experiment, store_with
from tests.pages import assert_pages_self_contained


def test_benchmark_outputs(tmp_path: Path) -> None:
    store = store_with(tmp_path / "store", "synthetic3")
    out = tmp_path / "bench.json"
    result = run_benchmark(["synthetic3"], ["arx", "gp-narx"], [1, 2], out, store)
    saved = json.loads(out.read_text())
    assert len(saved["rows"]) == 4 and len(result["rows"]) == 4
    for entry in saved["summary"]:  # mean and std over the seeds of the rows it summarizes
        rmse = [r["rmse"] for r in saved["rows"]
                if (r["dataset"], r["model"]) == (entry["dataset"], entry["model"])]  # fmt: skip
        assert entry["seeds"] == [1, 2] and len(rmse) == 2
        assert entry["rmse_mean"] == pytest.approx(np.mean(rmse), rel=1e-12)
        assert entry["rmse_std"] == pytest.approx(np.std(rmse), rel=1e-9, abs=1e-15)
    for row in saved["rows"]:
        assert set(row) == {
            "dataset",
            "model",
            "seed",
            "rmse",
            "nll",
            "coverage95",
            "train_seconds",
            "predict_seconds",
            "iterations",
            "seconds_per_1000_iterations",
            "failure",
            "note",
            "per_output",
            "scored_from",
            "run_id",
            "registered_model",
            "registered_version",
        }
        assert row["rmse"] > 0 and 0 <= row["coverage95"] <= 1
        assert row["note"] is None  # no GP fit had to restart
        assert row["scored_from"] == "gaussian, expected over measurement noise"
    gp = [r for r in saved["rows"] if r["model"] == "gp-narx"]
    assert max(r["rmse"] for r in gp) < 0.5  # Table 1: GP-NARX 0.157 on system 3
    summary = {(s["dataset"], s["model"]): s for s in saved["summary"]}
    assert summary["synthetic3", "arx"]["rmse_std"] == 0.0  # least squares has no seed
    table = out.with_suffix(".md").read_text()
    assert table.splitlines()[0] == "| dataset | arx | gp-narx |" and "**" in table
    assert (tmp_path / "bench-figures" / "synthetic3-gp-narx.html").stat().st_size > 1000
    assert assert_pages_self_contained(tmp_path) == 2 + 1  # figures, the summary table
    assert "<table" in out.with_suffix(".html").read_text()


def test_benchmark_is_tracked_as_parent_and_nested_runs(tmp_path: Path) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "synthetic2")
    out = tmp_path / "tracked.json"
    result = run_benchmark(["synthetic2"], ["arx", "gp-narx"], [1], out, store)
    parent = mlflow.search_runs(
        filter_string="attributes.run_name = 'bench-tracked'", search_all_experiments=True
    )
    assert len(parent) == 1
    parent_id = parent.run_id[0]
    children = mlflow.search_runs(
        filter_string=f"tags.mlflow.parentRunId = '{parent_id}'", search_all_experiments=True
    )
    assert sorted(children["tags.model"]) == ["arx", "gp-narx"]
    by_model = {r["model"]: r for r in result["rows"]}
    for _, child in children.iterrows():
        assert child["metrics.rmse"] == by_model[child["tags.model"]]["rmse"]
        assert child["params.dataset"] == "synthetic2" and len(child["params.dataset_sha256"]) == 64
        assert child["tags.scored_from"] == "gaussian, expected over measurement noise"
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(parent_id)}
    assert {"tracked.json", "tracked.md", "tracked.html"} <= artifacts


def test_multi_output_rows_tables_and_runs_carry_per_output_scores(tmp_path: Path) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "jackal")  # yaw rate (rad/s), acceleration (m/s^2)
    out = tmp_path / "robot.json"
    result = run_benchmark(["jackal"], ["mean", "arx"], [1], out, store)
    outputs = ["y.yaw_rate", "y.accel_x"]
    train = np.concatenate([e.y for e in read_dataset(store, "jackal").split("train")])
    for row in result["rows"]:
        scores = row["per_output"]
        assert list(scores) == outputs
        # equal sample counts per output: the pooled MSE is the mean of the outputs' MSEs
        pooled = np.mean([scores[o]["rmse"] ** 2 for o in outputs])
        assert row["rmse"] ** 2 == pytest.approx(pooled, rel=1e-12)
        for k, o in enumerate(outputs):
            nrmse = scores[o]["rmse"] / train[:, k].std()
            assert scores[o]["nrmse"] == pytest.approx(nrmse, rel=1e-12)
            assert 0 <= scores[o]["coverage95"] <= 1
        run = mlflow.get_run(row["run_id"])
        assert run.data.metrics["nrmse/y.yaw_rate"] == scores["y.yaw_rate"]["nrmse"]
    mean_row = next(r for r in result["rows"] if r["model"] == "mean")
    # predicting the training mean: NRMSE is about 1 on each output, whatever its unit
    for o in outputs:
        assert 0.5 < mean_row["per_output"][o]["nrmse"] < 2.0
    summary = {s["model"]: s for s in result["summary"]}
    assert (
        summary["arx"]["per_output"]["y.accel_x"]["rmse_mean"]
        == (result["rows"][1]["per_output"]["y.accel_x"]["rmse"])
    )
    table = out.with_suffix(".md").read_text()
    assert "| dataset | output | model | RMSE | NRMSE | NLL | coverage95 |" in table
    assert sum(line.startswith("| jackal | y.") for line in table.splitlines()) == 4
    assert "NRMSE" in out.with_suffix(".html").read_text()


def test_prssm_rows_report_iteration_speed(tmp_path: Path) -> None:
    assert model_configuration("prssm", 2, 2, seed=1)["num_steps"] == 150  # the default budget
    store = store_with(tmp_path / "store", "synthetic3")
    options = {"prssm": {"num_steps": 20, "num_samples": 10}}
    result = run_benchmark(
        ["synthetic3"], ["prssm"], [1], tmp_path / "b.json", store, options=options
    )
    (row,) = result["rows"]
    assert row["iterations"] == 20
    assert row["seconds_per_1000_iterations"] == pytest.approx(50 * row["train_seconds"])
    assert math.isfinite(row["rmse"]) and math.isfinite(row["nll"])
    # synthetic3's test output is noise-free: scored as a measurement, from the samples
    assert row["scored_from"] == "sample mixture, expected over measurement noise"
    assert (
        "sample mixture, expected over measurement noise (prssm)" in (tmp_path / "b.md").read_text()
    )


def test_history_longer_than_a_test_experiment_fails_before_training(
    small_dataset: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    def never(*args: object, **kwargs: object) -> list[float]:
        raise AssertionError("training started")

    monkeypatch.setattr(PRSSM, "fit", never)
    short = Dataset("short", small_dataset.experiments, Protocol(history_u=12, history_y=1))
    with pytest.raises(ValueError, match="'short': test experiment 'test' has 10 samples"):
        train_and_evaluate(short, "prssm", 1)


def _unstable_dataset() -> Dataset:
    """y_t = 1.5 y_{t-1} + u_t: ARX identifies the unstable pole, and 1.5^2000 overflows."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal(40)
    y = np.zeros(40)
    for t in range(1, 40):
        y[t] = 1.5 * y[t - 1] + u[t - 1]
    train = make_experiment("train", samples=40)
    test = make_experiment("test", "test", samples=2000, seed=1)
    return Dataset(
        name="unstable",
        experiments=(
            dataclasses.replace(train, u=np.column_stack([u, u]), y=y[:, None]),
            test,
        ),
        protocol=Protocol(history_u=1, history_y=1),
    )


def test_a_diverging_free_simulation_is_a_row_not_a_crash(tmp_path: Path) -> None:
    store = tmp_path / "store"
    write_dataset(_unstable_dataset(), store)
    result = run_benchmark(["unstable"], ["arx"], [1], tmp_path / "b.json", store)
    (row,) = result["rows"]
    assert row["rmse"] is None and "non-finite prediction" in row["failure"]
    (summary,) = result["summary"]
    assert summary["rmse_mean"] is None and summary["diverged"] == 1
    assert "| unstable | diverged (1/1 seeds) |" in (tmp_path / "b.md").read_text()


def test_markdown_marks_the_best_per_row() -> None:
    summary = [
        {"dataset": "a", "model": "m1", "rmse_mean": 1.0, "rmse_std": 0.1},
        {"dataset": "a", "model": "m2", "rmse_mean": 0.5, "rmse_std": 0.2},
    ]
    assert "| a | 1.000 (0.100) | **0.500 (0.200)** |" in markdown_table(summary)


def test_seed_shorthands() -> None:
    assert parse_seeds("5") == [1, 2, 3, 4, 5]
    assert parse_seeds("404,931") == [404, 931]
    with pytest.raises(typer.BadParameter):
        parse_seeds("many")


def test_dask_gives_the_sequential_numbers(tmp_path: Path) -> None:
    store = store_with(tmp_path / "store", "synthetic2")
    options = {"gp-narx": {"num_steps": 50}}  # seeded training, not its result, is the point
    one = run_benchmark(
        ["synthetic2"], ["gp-narx"], [1, 2], tmp_path / "one.json", store, options=options
    )
    two = run_benchmark(
        ["synthetic2"], ["gp-narx"], [1, 2], tmp_path / "two.json", store, runner="dask",
        options=options,
    )  # fmt: skip
    assert [r["rmse"] for r in one["rows"]] == [r["rmse"] for r in two["rows"]]
    assert [r["nll"] for r in one["rows"]] == [r["nll"] for r in two["rows"]]
    assert one["rows"][0]["rmse"] != one["rows"][1]["rmse"]  # the seeds reach the training


def test_cli_runs_the_benchmark(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from pipelines.cli import app

    out = tmp_path / "b.json"
    command = ["bench", "sysid", "--datasets", "furnace", "--models", "arx", "--seeds", "1",
               "--json", str(out), "--store", str(tmp_path / "store")]  # fmt: skip
    result = CliRunner().invoke(app, command)
    assert result.exit_code == 0, result.output
    row = json.loads(out.read_text())["rows"][0]
    assert row["dataset"] == "furnace"
    # a line per finished job; MLflow's registration messages only with --verbose
    assert f"job 1/1: furnace / arx / seed 1: RMSE {row['rmse']:.4g}" in result.output
    assert "Created version" not in result.output
    verbose = CliRunner().invoke(app, ["--verbose", *command])
    assert verbose.exit_code == 0 and "Created version" in verbose.output
    bad = CliRunner().invoke(app, ["bench", "sysid", "--models", "nope", "--json", str(out)])
    assert bad.exit_code == 2 and "unknown models" in bad.output


def test_an_existing_dask_scheduler_runs_the_grid(tmp_path: Path) -> None:
    from distributed import LocalCluster

    store = store_with(tmp_path / "store", "furnace")
    one = run_benchmark(["furnace"], ["arx"], [1], tmp_path / "one.json", store)
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        two = run_benchmark(
            ["furnace"], ["arx"], [1], tmp_path / "two.json", store,
            runner="dask", dask_address=cluster.scheduler_address,
        )  # fmt: skip
    assert [r["rmse"] for r in one["rows"]] == [r["rmse"] for r in two["rows"]]


def test_a_dataset_without_test_data_is_refused_before_training(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``deft ingest --csv`` takes ``--test-fraction 0``; the benchmark cannot score that."""
    from typer.testing import CliRunner

    from pipelines.cli import app

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("training started")

    store = store_with(tmp_path / "store", "furnace")
    untested = Dataset("untested", (make_experiment(samples=40),), Protocol(2, 2))
    write_dataset(untested, store)
    monkeypatch.setattr("pipelines.flows.bench_sysid.train_and_evaluate", never)
    out = tmp_path / "b.json"
    with pytest.raises(DataError, match="dataset=untested: dataset 'untested' has no test data"):
        bench_sysid(["furnace", "untested"], ["arx"], [1], str(out), str(store))
    result = CliRunner().invoke(
        app,
        ["bench", "sysid", "--datasets", "furnace,untested", "--models", "arx", "--seeds", "1",
         "--json", str(out), "--store", str(store)],
    )  # fmt: skip
    assert result.exit_code == 1
    (line,) = result.output.strip().splitlines()
    assert "dataset 'untested' has no test data" in line and "Traceback" not in result.output
    assert not out.exists()
