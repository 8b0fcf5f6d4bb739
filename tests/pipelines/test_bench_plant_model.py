"""``deft bench plant-model``: the one-step against free-simulation error of PILCO-PID's
GP-NARX through the CLI, the JSON, the offline figure, the MLflow run, and the refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_plant_model import EXPERIMENT
from tests.console import unboxed
from tests.pages import assert_self_contained

runner = CliRunner()
pytestmark = pytest.mark.mujoco


HARD_DRIVE = "cartpole-latent[delay_seconds=0.1,natural_frequency=3,damping=0.2]"


def test_a_hidden_drive_shows_in_free_simulation_and_pid_reach(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """cartpole-lag against a variant of cartpole-latent with a 100 ms dead time and a 3 Hz
    drive, seed 1 (measured: cart-position RMSE one step 0.0009 / 0.0015 m, free simulation
    0.0022 / 0.0182 m; 32 of 200 random PIDs balance cartpole-lag, none the variant): the
    hidden drive barely shows one step ahead, dominates a free simulation, and leaves no PID
    of the thesis' structure that balances."""
    import mlflow

    out = tmp_path / "bench" / "plant-model.json"
    result = runner.invoke(app, [
        "bench", "plant-model", "--plants", f"cartpole-lag,{HARD_DRIVE}", "--seeds", "1",
        "--pid-samples", "60", "--json", str(out),
    ])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "free-simulation RMSE" in result.output and "random PIDs that balance" in result.output
    assert f"{HARD_DRIVE}: one-step" in unboxed(result.output)  # titles wrap
    data = json.loads(out.read_text())
    rows = {r["plant"]: r for r in data["rows"]}
    assert set(rows) == {"cartpole-lag", HARD_DRIVE}
    for row in rows.values():
        assert len(row["one_step_rmse"]) == len(row["free_simulation_rmse"]) == 2
        assert len(row["train_steps"]) == len(row["test_steps"]) == 4
        assert row["pid_reach"]["samples"] == 60
    lag, latent = rows["cartpole-lag"], rows[HARD_DRIVE]
    assert latent["one_step_rmse"][0] < 3 * lag["one_step_rmse"][0]
    assert latent["free_simulation_rmse"][0] > 4 * lag["free_simulation_rmse"][0]
    assert lag["pid_reach"]["balanced"] >= 3 and lag["pid_reach"]["longest_seconds"] == 20.0
    assert latent["pid_reach"]["balanced"] == 0 and latent["pid_reach"]["example"] is None
    assert latent["pid_reach"]["longest_seconds"] < 10.0
    summary = {s["plant"]: s for s in data["summary"]}
    ratio = summary[HARD_DRIVE]["ratio/cart_position"]["mean"]
    assert ratio == pytest.approx(latent["free_simulation_rmse"][0] / latent["one_step_rmse"][0])
    share = summary["cartpole-lag"]["pid_balanced_share"]["mean"]
    assert share == lag["pid_reach"]["balanced"] / 60
    page = out.with_suffix(".html").read_text()
    assert_self_contained(page, "plant-model.html")
    assert "random PIDs that balance the episode" in page  # the lower panel
    run = mlflow.get_run(data["run_id"])
    assert mlflow.get_experiment(run.info.experiment_id).name == EXPERIMENT
    assert run.data.metrics["cartpole-lag/pid_balanced_share"] == share
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(run.info.run_id)}
    assert artifacts == {"plant-model.json", "plant-model.html"}


@pytest.mark.parametrize(
    ("plants", "message"),
    [
        ("nope", "unknown plant 'nope'"),
        ("inverted-pendulum,nope", "unknown plant 'nope'"),
        ("cartpole-latent[lag=1]", "cartpole-latent has no parameter 'lag'"),
        ("cartpole-latent[delay_seconds=0.0625]", "multiple of the 0.001 s physics step"),
    ],
)
def test_unknown_plants_are_refused(tmp_path: Path, plants: str, message: str) -> None:
    out = tmp_path / "plant-model.json"
    result = runner.invoke(app, ["bench", "plant-model", "--plants", plants, "--json", str(out)])
    assert result.exit_code == 2
    assert message in unboxed(result.output)
    assert not out.exists()
