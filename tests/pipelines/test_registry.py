"""Runs, registered models and the champion alias in a real (SQLite) MLflow store."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from pipelines.flows.bench_sysid import run_benchmark
from pipelines.flows.training import train_and_evaluate
from pipelines.tracking.registry import CHAMPION, DeftModel, log_pyfunc, register
from sysid.data import read_dataset
from sysid.persistence import save_model
from tests.conftest import REPO, store_with
from tests.pages import assert_pages_self_contained

TINY = {
    "gp-narx": {"num_inducing": 20, "num_steps": 20},
    "msgp": {"num_inducing": 20, "num_steps": 2, "init_steps": 10},
    "prssm": {"num_steps": 10, "num_samples": 4, "predict_samples": 20},
}


def test_champion_moves_only_to_a_lower_rmse(tmp_path: Path, own_tracking_store: str) -> None:
    import mlflow

    from pipelines.tracking.store import use_tracking_store

    experiment = use_tracking_store()
    store = store_with(tmp_path / "store", "synthetic3")
    result = train_and_evaluate(read_dataset(store, "synthetic3"), "arx", 1)
    with mlflow.start_run(experiment_id=experiment) as run:
        folder = save_model(result.trained_model(), tmp_path / "model")
        uri = log_pyfunc(folder, result.spec)
    run_id = run.info.run_id
    assert register(uri, "m", 0.5, run_id) == ("1", True)
    assert register(uri, "m", 0.7, run_id) == ("2", False)
    assert register(uri, "m", 0.5, run_id) == ("3", False)  # a tie keeps the champion
    assert register(uri, "m", 0.4, run_id) == ("4", True)
    assert register(uri, "m", None, run_id) == ("5", False)  # diverged: never champion
    champion = mlflow.MlflowClient().get_model_version_by_alias("m", CHAMPION)
    assert str(champion.version) == "4" and champion.tags["rmse"] == "0.4"


def test_a_model_logged_before_the_subpackages_still_loads(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """Logged models hold a copy of their code file; copies logged before ``pipelines/`` had
    subpackages import ``pipelines.registry``."""
    import mlflow

    from pipelines.tracking import registry
    from pipelines.tracking.store import use_tracking_store

    old_code = tmp_path / "pyfunc_model.py"
    old_code.write_text(
        "from mlflow.models import set_model\n\n"
        "from pipelines.registry import DeftModel\n\n"
        "set_model(DeftModel())\n"
    )
    experiment = use_tracking_store()
    store = store_with(tmp_path / "store", "synthetic3")
    dataset = read_dataset(store, "synthetic3")
    result = train_and_evaluate(dataset, "arx", 1)
    folder = save_model(result.trained_model(), tmp_path / "model")
    with mlflow.start_run(experiment_id=experiment):
        uris = [log_pyfunc(folder, result.spec, "now")]
        registry.PYFUNC_CODE, current = old_code, registry.PYFUNC_CODE
        try:
            uris.append(log_pyfunc(folder, result.spec, "before"))
        finally:
            registry.PYFUNC_CODE = current
    now, before = (mlflow.pyfunc.load_model(uri) for uri in uris)
    test = dataset.split("test")[0]
    frame = pd.DataFrame(test.u, columns=[c.column for c in dataset.inputs])
    frame[[c.column for c in dataset.outputs]] = test.y
    assert isinstance(before.unwrap_python_model(), DeftModel)
    pd.testing.assert_frame_equal(before.predict(frame), now.predict(frame))


def test_runs_record_everything_and_champions_reload_in_a_fresh_process(
    tmp_path: Path, own_tracking_store: str
) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "synthetic3")
    models = ["arx", "gp-narx", "msgp", "prssm"]
    run_benchmark(["synthetic3"], models, [1], tmp_path / "b.json", store, options=TINY)
    runs = mlflow.search_runs(
        filter_string="tags.dataset = 'synthetic3'", search_all_experiments=True
    )
    assert sorted(runs["tags.model"]) == sorted(models)
    for column in ("metrics.rmse", "metrics.nll", "metrics.coverage95", "metrics.train_seconds"):
        assert runs[column].notna().all(), column
    assert runs["metrics.curve/loss"].notna().all()
    assert (runs["params.seed"] == "1").all() and runs["params.git_commit"].str.len().min() >= 7
    assert sorted(runs["params.model"]) == sorted(models)  # a column the UI can compare by
    duration = (runs["end_time"] - runs["start_time"]).dt.total_seconds()
    assert (duration >= runs["metrics.train_seconds"]).all()  # dated from the training's start
    client = mlflow.MlflowClient()
    for run_id in runs["run_id"]:
        (used,) = client.get_run(run_id).inputs.dataset_inputs
        assert used.dataset.name == "synthetic3" and used.tags[0].value == "training"
    registered = client.get_registered_model("synthetic3-gp-narx")
    assert "dynamics model of the dataset 'synthetic3'" in registered.description
    (logged,) = mlflow.search_logged_models(
        experiment_ids=list(runs["experiment_id"].unique()),
        filter_string="name = 'synthetic3-gp-narx'", output_format="list",
    )  # fmt: skip
    assert logged.source_run_id in set(runs["run_id"])
    prssm = runs[runs["tags.model"] == "prssm"].iloc[0]
    assert prssm["params.num_steps"] == "10" and prssm["params.kl_weight"] == "0.02"
    client = mlflow.MlflowClient()
    history = client.get_metric_history(prssm.run_id, "curve/loss")
    assert [m.step for m in history] == list(range(10))
    artifacts = {a.path for a in client.list_artifacts(prssm.run_id)}
    expected = {"prediction.html", "predictions.parquet", "learning_curve.parquet", "model"}
    assert expected <= artifacts | {"model"}
    assert "learning_curve.html" in artifacts
    # every page renders offline: per model the two logged figures and the one written beside
    # the JSON; the summary page, written and logged
    assert assert_pages_self_contained(tmp_path) == 3 * len(models) + 2
    # a new interpreter with nothing of this one's state: the logged RMSE comes back exactly
    names = [f"synthetic3-{m}" for m in models]
    verify = subprocess.run(
        [sys.executable, "-m", "pipelines.cli", "models", "verify", "--store", str(store), *names],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, env=os.environ.copy(),
    )  # fmt: skip
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert verify.stdout.count("ok synthetic3-") == 4


def test_a_killed_flow_leaves_no_dangling_version_and_reruns(
    tmp_path: Path, own_tracking_store: str
) -> None:
    import mlflow

    store = store_with(tmp_path / "store", "synthetic3")
    command = [
        sys.executable, "-m", "pipelines.cli", "bench", "sysid", "--datasets", "synthetic3",
        "--models", "arx", "--seeds", "8", "--json", str(tmp_path / "b.json"),
        "--store", str(store),
    ]  # fmt: skip
    env = os.environ.copy()
    client = mlflow.MlflowClient()
    # the store's tables first: two processes creating them at once on a new SQLite file
    # collide (SQLAlchemy's CircularDependencyError under load)
    client.search_experiments()
    flow = subprocess.Popen(command, cwd=REPO, env=env, start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and flow.poll() is None:
        versions = client.search_model_versions("name = 'synthetic3-arx'")
        if versions:  # the first model is registered: kill during the second job
            time.sleep(0.4)
            break
        time.sleep(0.1)
    assert flow.poll() is None, "the flow finished before it could be killed"
    os.killpg(flow.pid, signal.SIGKILL)
    flow.wait(timeout=30)
    for version in client.search_model_versions("name = 'synthetic3-arx'"):
        loaded = mlflow.pyfunc.load_model(f"models:/synthetic3-arx/{version.version}")
        assert loaded.metadata.signature is not None
    rerun = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert len(client.search_model_versions("name = 'synthetic3-arx'")) >= 8
