"""The PILCO-PID benchmark flow on the double-integrator: rows, figures, store, MLflow."""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.bench_pilco_pid import bench_pilco_pid
from sysid.data import list_datasets, read_dataset


def test_benchmark_rows_figures_store_and_runs(tmp_path: Path, own_tracking_store: str) -> None:
    import mlflow

    out, store = tmp_path / "pid.json", tmp_path / "store"
    result = bench_pilco_pid(
        "double-integrator", [1], str(out), str(store), ["pilco-pid", "bayes-opt"], 4
    )
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    rows = {r["method"]: r for r in result["rows"]}
    pilco = rows["pilco-pid"]
    assert pilco["success"] and pilco["rollouts_to_success"] == 4 + pilco["iterations"]
    assert set(pilco["final_gains"]) == {"Kp", "Kd"} and pilco["interaction_seconds"] > 0
    assert rows["bayes-opt"]["rollouts_to_success"] is not None
    figures = tmp_path / "pid-figures"
    assert (figures / "cost.html").stat().st_size > 1000
    assert (figures / "prediction.html").stat().st_size > 1000
    assert list_datasets(store) == [
        "double-integrator-bayes-opt-seed1", "double-integrator-pilco-pid-seed1",
    ]  # fmt: skip
    stored = read_dataset(store, "double-integrator-pilco-pid-seed1")
    assert len(stored.experiments) == pilco["rollouts_to_success"]  # every rollout kept
    runs = mlflow.search_runs(
        filter_string="tags.plant = 'double-integrator'", search_all_experiments=True
    )
    assert sorted(runs["tags.method"]) == ["bayes-opt", "pilco-pid"]
    assert runs["metrics.interaction_seconds"].notna().all()
