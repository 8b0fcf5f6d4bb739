"""The PILCO-PID benchmark flow on the double-integrator: rows, figures, store, MLflow."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_pilco_pid import bench_pilco_pid
from sysid.data import list_datasets, read_dataset, stored_sha256
from tests.console import unboxed
from tests.pages import assert_pages_self_contained


def test_benchmark_rows_figures_store_and_runs(tmp_path: Path, own_tracking_store: str) -> None:
    import mlflow

    out, store = tmp_path / "pid.json", tmp_path / "store"
    command = ["bench", "pilco-pid", "--plant", "double-integrator", "--seeds", "1",
               "--iterations", "4", "--models", "gp-narx,msgp", "--json", str(out),
               "--store", str(store)]  # fmt: skip
    printed = CliRunner().invoke(app, command)
    assert printed.exit_code == 0, printed.output
    result = json.loads(out.read_text())
    assert [(s["method"], s["model"]) for s in result["summary"]] == [
        ("pilco-pid", "gp-narx"), ("pilco-pid", "msgp"), ("bayes-opt", None),
    ]  # fmt: skip
    for s in result["summary"]:  # what it prints is the summary it wrote
        label = s["method"] + (f" ({s['model']})" if s["model"] else "")
        line = (
            f"{label}: {s['successes']}/1 seeds succeeded; over all seeds (a failure with "
            f"its budget) rollouts {s['rollouts_mean']:.1f} ({s['rollouts_std']:.1f}), "
            f"interaction s {s['interaction_seconds_mean']:.1f} (0.0)"
        )
        assert line in printed.output
    rows = {r["method"]: r for r in result["rows"] if r["model"] != "msgp"}
    pilco = rows["pilco-pid"]
    # on MSGP every iteration says which model validation kept, on what scores
    on_msgp = result["curves"][[r["model"] for r in result["rows"]].index("msgp")]
    assert all("validation chose" in c["note"] for c in on_msgp), on_msgp
    assert pilco["success"] and pilco["rollouts_to_success"] == 4 + pilco["iterations"]
    assert set(pilco["final_gains"]) == {"Kp", "Kd"} and pilco["interaction_seconds"] > 0
    assert rows["bayes-opt"]["rollouts_to_success"] is not None
    # Bayesian optimization's budget is what PILCO-PID used on the same seed
    assert rows["bayes-opt"]["budget_rollouts"] == pilco["rollouts"]
    assert rows["bayes-opt"]["budget_seconds"] == pilco["interaction_seconds"]
    figures = tmp_path / "pid-figures"
    assert (figures / "cost.html").stat().st_size > 1000
    assert (figures / "prediction.html").stat().st_size > 1000
    assert "msgp predicted" in (figures / "cost-by-model.html").read_text()
    assert assert_pages_self_contained(tmp_path) == 6  # the three written and logged
    assert list_datasets(store) == [
        "double-integrator-bayes-opt-seed1", "double-integrator-pilco-pid-msgp-seed1",
        "double-integrator-pilco-pid-seed1",
    ]  # fmt: skip
    stored = read_dataset(store, "double-integrator-pilco-pid-seed1")
    assert len(stored.experiments) == pilco["rollouts_to_success"]  # every rollout kept
    runs = mlflow.search_runs(
        filter_string="tags.plant = 'double-integrator'", search_all_experiments=True
    )
    assert sorted(zip(runs["tags.method"], runs["tags.model"], strict=True)) == [
        ("bayes-opt", "none"), ("pilco-pid", "gp-narx"), ("pilco-pid", "msgp"),
    ]  # fmt: skip
    assert runs["metrics.interaction_seconds"].notna().all()


def test_registered_models_hand_over_to_tune_pid_in_a_fresh_process(
    tmp_path: Path, own_tracking_store: str
) -> None:
    import os
    import subprocess
    import sys

    import mlflow
    import numpy as np
    import pandas as pd

    store = tmp_path / "store"
    # the hand-over, not tuning: one iteration after the random rollouts registers the models
    bench_pilco_pid(
        "double-integrator", [2], str(tmp_path / "p.json"), str(store), ["pilco-pid"], 1
    )
    client = mlflow.MlflowClient()
    for name in ("double-integrator-gp-narx", "double-integrator-pid"):
        assert client.get_model_version_by_alias(name, "champion")
    policy = mlflow.pyfunc.load_model("models:/double-integrator-pid@champion")
    commands = policy.predict(pd.DataFrame({"y.position": np.linspace(1.0, 0.5, 10)}))
    assert list(commands.columns) == ["u.acceleration"] and np.isfinite(commands.to_numpy()).all()
    assert np.abs(commands.to_numpy()).max() <= 2.0  # clipped to the command limit
    # lineage: the controller names the model version it was tuned on and the rollouts
    name = "double-integrator-pilco-pid-seed2"
    pid = client.get_model_version_by_alias("double-integrator-pid", "champion")
    dynamics = client.get_model_version_by_alias("double-integrator-gp-narx", "champion")
    assert pid.tags["dynamics_model"] == f"models:/double-integrator-gp-narx/{dynamics.version}"
    for version in (pid, dynamics):
        assert version.tags["dataset"] == name and version.tags["rollouts"] == "4"
        assert version.tags["dataset_sha256"] == stored_sha256(store, name)
    inputs = mlflow.get_run(pid.run_id).inputs.dataset_inputs
    assert [(i.dataset.name, i.dataset.digest) for i in inputs] == [
        (name, stored_sha256(store, name)[:36])
    ]
    command = [
        sys.executable, "-m", "pipelines.cli", "tune-pid", "--plant", "double-integrator",
        "--model-uri", "models:/double-integrator-gp-narx@champion", "--iterations", "1",
        "--store", str(store),
    ]  # fmt: skip
    tuned = subprocess.run(
        command, capture_output=True, text=True, timeout=600, env=os.environ.copy()
    )
    assert tuned.returncode == 0, tuned.stdout + tuned.stderr
    runs = mlflow.search_runs(filter_string="attributes.run_name = 'tune-pid-double-integrator'",
                              search_all_experiments=True)  # fmt: skip
    # what it prints is what it recorded: the outcome, one iteration, the seconds on the plant
    outcome = "balanced" if runs["metrics.success"][0] == 1.0 else "not balanced"
    seconds = runs["metrics.interaction_seconds"][0]
    assert f"\n{outcome} after 1 iteration(s), {seconds:.1f} s on the plant" in "\n" + tuned.stdout
    recorded = read_dataset(store, "double-integrator-pilco-pid-seed2").experiments
    assert len(runs) == 1 and runs["params.earlier_rollouts"][0] == str(len(recorded))
    tuned_pid = client.get_model_version("double-integrator-pid", str(int(pid.version) + 1))
    assert tuned_pid.tags["source_model"] == "models:/double-integrator-gp-narx@champion"
    assert tuned_pid.tags["rollouts"] == str(len(recorded))
    assert tuned_pid.tags["dataset_sha256"] == stored_sha256(store, tuned_pid.tags["dataset"])
    missing = CliRunner().invoke(app, [*command[3:7], "models:/no-such-model@champion",
                                       "--store", str(store)])  # fmt: skip
    assert missing.exit_code == 1 and "no-such-model" in missing.output
    plant = subprocess.run(
        [sys.executable, "-m", "pipelines.cli", "tune-pid", "--plant", "moon-lander",
         "--model-uri", "models:/x@champion"], capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert plant.returncode == 2 and "unknown plant 'moon-lander'" in plant.stdout + plant.stderr


def test_a_model_for_other_channels_or_another_period_is_refused() -> None:
    from pipelines.flows.tune_pid import check_fits
    from policies.plants import make_plant

    plant = make_plant("cartpole-lag")
    fits = {"plant": "cartpole-lag", "inputs": ["cart_acceleration_command"],
            "outputs": ["cart_position", "pole_angle"], "dt": 0.04}  # fmt: skip
    check_fits("models:/m@champion", fits, plant, 4)
    wrong = [
        ({"plant": "double-integrator"},
         "trained on plant 'double-integrator', not 'cartpole-lag'"),
        ({"outputs": ["cart_position"]},
         "trained with outputs ['cart_position']; plant 'cartpole-lag' has ['cart_position', "
         "'pole_angle']"),
        ({"dt": 0.01}, "period of 0.01 s; plant 'cartpole-lag' is controlled every 0.04 s (4 x"),
    ]  # fmt: skip
    for change, message in wrong:
        with pytest.raises(ValueError, match=re.escape(message)):
            check_fits("models:/m@champion", fits | change, plant, 4)


def test_the_summary_counts_every_seed_a_failure_with_its_budget() -> None:
    from pipelines.flows.bench_pilco_pid import summarize

    def row(method: str, model: str | None, success: bool, rollouts: int, seconds: float) -> dict:
        return {"method": method, "model": model, "success": success, "rollouts": rollouts,
                "interaction_seconds": seconds}  # fmt: skip

    rows = [
        row("pilco-pid", "gp-narx", True, 7, 40.0),
        row("pilco-pid", "msgp", True, 5, 30.0),
        row("pilco-pid", "gp-narx", False, 12, 70.0),
        row("bayes-opt", None, False, 12, 9.0),
    ]
    pilco, msgp, bo = summarize(rows)  # per method and model
    assert msgp["seeds"] == 1 and msgp["rollouts_mean"] == 5.0
    assert pilco == {
        "method": "pilco-pid", "model": "gp-narx", "seeds": 2, "successes": 1, "success_rate": 0.5,
        "rollouts_mean": 9.5, "rollouts_std": 2.5,
        "interaction_seconds_mean": 55.0, "interaction_seconds_std": 15.0,
    }  # fmt: skip
    assert bo["successes"] == 0 and bo["success_rate"] == 0.0 and bo["rollouts_mean"] == 12.0


def test_a_model_from_white_noise_rollouts_is_registered_and_tuned_from(
    tmp_path: Path, own_tracking_store: str
) -> None:
    import mlflow

    from pipelines.flows.tune_pid import identify_plant, tune_pid
    from pipelines.reports.report import policy_section

    store = tmp_path / "store"
    identified = identify_plant("double-integrator", str(store), 3)
    assert identified["model_uri"] == "models:/double-integrator-gp-narx/1"
    client = mlflow.MlflowClient()
    version = client.get_model_version("double-integrator-gp-narx", "1")
    assert version.aliases == []  # no controller was tuned on it: no score, never champion
    dataset = "double-integrator-random-seed3"
    assert version.tags["dataset"] == identified["dataset"] == dataset
    assert version.tags["rollouts"] == "4" == str(len(read_dataset(store, dataset).experiments))
    assert version.tags["dataset_sha256"] == stored_sha256(store, dataset)

    tuned = tune_pid("double-integrator", identified["model_uri"], str(store), 1, 3)
    assert [c["iteration"] for c in tuned["curve"]] == list(range(1, tuned["iterations"] + 1))
    assert tuned["curve"][-1]["success"] == tuned["success"]
    name, number = tuned["controller"].removeprefix("models:/").split("/")
    controller = client.get_model_version(name, number)
    assert controller.tags["source_model"] == identified["model_uri"]
    assert controller.tags["rollouts"] == str(4 + tuned["iterations"] - 1)
    # the first iteration optimized on the registered model: its version is the next one
    first = client.get_model_version("double-integrator-gp-narx", "2")
    assert first.tags["rollouts"] == "4"

    ddopg = {"env": "cartpole", "first_return": 9.0, "final_return": 99.5, "env_steps": 5012,
             "registered": "models:/cartpole-ddopg/1"}  # fmt: skip
    trials = {"largest_push": 0.3, "tracking_survived": True, "tracking_rms": [0.0123, 0.001]}
    figures = tmp_path / "figures"
    figures.mkdir()
    (figures / "cost.html").write_text("<html></html>")
    page = policy_section(
        {"identified": identified, "tuned": tuned, "trials": trials, "ddopg": ddopg}, figures
    )
    verdict = "balanced" if tuned["success"] else "did not balance"
    seconds = identified["interaction_seconds"] + tuned["interaction_seconds"]
    assert f"PILCO-PID {verdict} after {tuned['iterations']} iteration(s), {seconds:.1f} s" in page
    assert f"registered {tuned['controller']} with Kp = " in page
    assert page.count("<tr><td>") == tuned["iterations"]
    assert "pushes up to 0.3 rad/s" in page and "cart RMS error 12.3 mm" in page
    assert "final return (mean of the last 5) 99.5 after 5012 environment steps" in page
    assert 'src="figures/cost.html"' in page


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_a_lost_prediction_is_a_gap_in_the_band_figure_not_a_warning() -> None:
    import math

    from pipelines.flows.bench_pilco_pid import band_figure

    inf = math.inf
    band = {"iteration": 1, "mean": [[0.0, 0.0], [inf, inf]], "std": [[0.1, 0.2], [inf, inf]],
            "y": [[0.0, 0.0], [0.1, 0.1]], "dt": 0.04}  # fmt: skip
    figure = band_figure({"row": {"seed": 1}, "bands": [band]}, ["x", "theta"])
    upper = figure.data[0].y
    assert upper[0] == pytest.approx(0.2) and math.isinf(upper[1])


def test_a_benchmark_model_of_the_rollouts_starts_tune_pid_in_a_fresh_process(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """``deft bench sysid`` on a plant's rollouts registers a GP-NARX that ``deft tune-pid``
    starts from (in the plant's units)."""
    import os
    import subprocess
    import sys

    import mlflow
    import torch

    from pipelines.flows.tune_pid import identify_plant
    from pipelines.tracking.registry import download_deft_artifact
    from policies.persistence import load_dynamics
    from sysid.in_units import narx_in_units
    from sysid.persistence import load_model

    store = tmp_path / "store"
    dataset = identify_plant("double-integrator", str(store), 3)["dataset"]
    splits = [e.split for e in read_dataset(store, dataset).experiments]
    assert splits == ["train", "train", "train", "test"]  # the newest rollout is the test
    cli = [sys.executable, "-m", "pipelines.cli"]

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*cli, *args, "--store", str(store)], capture_output=True,
                              text=True, timeout=600, env=os.environ.copy())  # fmt: skip

    trained = run("bench", "sysid", "--datasets", dataset, "--models", "gp-narx", "--seeds", "1",
                  "--json", str(tmp_path / "sysid.json"))  # fmt: skip
    assert trained.returncode == 0, trained.stdout + trained.stderr
    uri = f"models:/{dataset}-gp-narx@champion"
    tuned = run("tune-pid", "--plant", "double-integrator", "--model-uri", uri,
                "--iterations", "1")  # fmt: skip
    assert tuned.returncode == 0, tuned.stdout + tuned.stderr
    assert "after 1 iteration(s)" in tuned.stdout
    client = mlflow.MlflowClient()
    controller = client.get_model_version("double-integrator-pid", "1")
    assert controller.tags["source_model"] == uri
    assert controller.tags["dataset_sha256"] == stored_sha256(store, controller.tags["dataset"])
    # the first iteration's registered dynamics is the benchmark's model in the plant's units
    first = client.get_model_version("double-integrator-gp-narx", "2")
    saved = load_dynamics(download_deft_artifact(f"models:/{first.name}/2", "pilco_dynamics", ""))
    converted = narx_in_units(load_model(download_deft_artifact(uri, "model", "")))
    dim = converted.posterior.inducing.shape[1]  # the regressor window's
    window = torch.linspace(-0.5, 0.5, dim, dtype=torch.float64)[None]
    cov = 0.01 * torch.eye(dim, dtype=torch.float64)[None]
    for got, expected in zip(saved.model.step()(window, cov), converted.step()(window, cov),
                             strict=True):  # fmt: skip
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=0)


def test_a_benchmark_model_of_no_rollouts_or_without_a_one_step_gp_is_refused(
    tmp_path: Path, own_tracking_store: str
) -> None:
    from pipelines.flows.tune_pid import load_registered_dynamics
    from tests.conftest import store_with

    store = store_with(tmp_path / "store", "synthetic3")
    command = ["bench", "sysid", "--datasets", "synthetic3", "--models", "arx,gp-narx",
               "--seeds", "1", "--json", str(tmp_path / "s.json"),
               "--store", str(store)]  # fmt: skip
    done = CliRunner().invoke(app, command)
    assert done.exit_code == 0, done.output
    refusals = {
        "arx": "is arx; a closed loop takes gp-narx or msgp",
        "gp-narx": "was trained on dataset 'synthetic3', which holds no plant's rollouts",
    }
    for model, message in refusals.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            load_registered_dynamics(f"models:/synthetic3-{model}@champion", str(store))


def test_a_plant_variant_is_refused_where_names_are_built_from_the_plant(tmp_path: Path) -> None:
    out = tmp_path / "latent.json"
    variant = "cartpole-latent[damping=0.3]"
    result = CliRunner().invoke(app, ["bench", "pilco-pid", "--plant", variant, "--json", str(out)])
    assert result.exit_code == 2 and "variants are for measurements" in unboxed(result.output)
    assert not out.exists()
