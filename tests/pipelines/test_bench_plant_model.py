"""``deft bench plant-model``: the one-step against free-simulation error of PILCO-PID's
GP-NARX through the CLI, the JSON, the offline figure, the MLflow run, and the refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_plant_model import EXPERIMENT
from tests.pages import assert_self_contained

runner = CliRunner()
pytestmark = pytest.mark.mujoco


def test_the_latent_plant_hides_what_one_step_training_misses(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """On seed 1 (measured: cart-position RMSE one step 0.0009 / 0.0015 m, free simulation
    0.0022 / 0.0182 m for cartpole-lag / cartpole-latent): the hidden drive barely shows one
    step ahead and dominates a free simulation."""
    import mlflow

    out = tmp_path / "bench" / "plant-model.json"
    result = runner.invoke(app, ["bench", "plant-model", "--seeds", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "free-simulation RMSE" in result.output and "cartpole-latent" in result.output
    data = json.loads(out.read_text())
    rows = {r["plant"]: r for r in data["rows"]}
    assert set(rows) == {"cartpole-lag", "cartpole-latent"}
    for row in rows.values():
        assert len(row["one_step_rmse"]) == len(row["free_simulation_rmse"]) == 2
        assert len(row["train_steps"]) == len(row["test_steps"]) == 4
    lag, latent = rows["cartpole-lag"], rows["cartpole-latent"]
    assert latent["one_step_rmse"][0] < 3 * lag["one_step_rmse"][0]
    assert latent["free_simulation_rmse"][0] > 4 * lag["free_simulation_rmse"][0]
    summary = {s["plant"]: s for s in data["summary"]}
    ratio = summary["cartpole-latent"]["ratio/cart_position"]["mean"]
    assert ratio == pytest.approx(latent["free_simulation_rmse"][0] / latent["one_step_rmse"][0])
    assert_self_contained(out.with_suffix(".html").read_text(), "plant-model.html")
    run = mlflow.get_run(data["run_id"])
    assert mlflow.get_experiment(run.info.experiment_id).name == EXPERIMENT
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(run.info.run_id)}
    assert artifacts == {"plant-model.json", "plant-model.html"}


@pytest.mark.parametrize(
    ("plants", "message"),
    [("nope", "unknown plant 'nope'"), ("inverted-pendulum,nope", "unknown plant 'nope'")],
)
def test_unknown_plants_are_refused(tmp_path: Path, plants: str, message: str) -> None:
    out = tmp_path / "plant-model.json"
    result = runner.invoke(app, ["bench", "plant-model", "--plants", plants, "--json", str(out)])
    assert result.exit_code == 2 and message in result.output
    assert not out.exists()
