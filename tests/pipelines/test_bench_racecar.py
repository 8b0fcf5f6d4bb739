"""The race-car benchmark flow on a tiny budget: rows, figures, MLflow; the CLI's refusals."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.bench_racecar import run_benchmark
from tests.pages import assert_pages_self_contained

TINY = {"pairs": 2, "horizon_seconds": 1.0, "drive_seconds": 2.0, "random_rollouts": 2,
        "num_inducing": 20, "gp_steps": 5, "policy_steps": 2}  # fmt: skip


def test_rows_figures_and_runs(tmp_path: Path, own_tracking_store: str) -> None:
    """Both methods and both controllers on one seed: BO gets the interaction time of
    PILCO-PID's run with the same controller."""
    import mlflow

    out = tmp_path / "racecar.json"
    result = run_benchmark([4], str(out), iterations=2, overrides=TINY,
                           methods=("pilco-pid", "bayes-opt"),
                           controllers=("pid", "scheduled-pid"))  # fmt: skip
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    rows = {(r["method"], r["controller"]): r for r in result["rows"]}
    assert list(rows) == [("pilco-pid", "pid"), ("pilco-pid", "scheduled-pid"),
                          ("bayes-opt", "pid"), ("bayes-opt", "scheduled-pid")]  # fmt: skip
    for (method, controller), row in rows.items():
        assert row["seed"] == 4
        assert row["success"] == (row["laps_completed"] == 3 and row["seconds_off_track"] == 0)
        assert 0.0 <= row["laps"] <= 3.0 and row["lateral_max"] >= row["lateral_rms"] >= 0.0
        assert len(row["final_gains"]) == (9 if controller == "pid" else 18)
        if method == "pilco-pid":
            assert row["iterations"] == 2 and row["rollouts"] == 2 + 2
            assert row["best_iteration"] in (0, 1) and row["budget_seconds"] is None
        else:
            budget = rows[("pilco-pid", controller)]["interaction_seconds"]
            assert row["budget_seconds"] == budget <= row["interaction_seconds"]
    assert [(e["method"], e["controller"], e["seeds"]) for e in result["summary"]] == [
        (m, c, 1) for m, c in rows
    ]
    figures = tmp_path / "racecar-figures"
    assert (figures / "track.html").stat().st_size > 1000
    assert (figures / "cost.html").stat().st_size > 1000
    assert (figures / "prediction.html").stat().st_size > 1000
    assert assert_pages_self_contained(tmp_path) == 6  # the three written and the three logged
    runs = mlflow.search_runs(filter_string="tags.plant = 'racecar'", search_all_experiments=True)
    assert sorted(zip(runs["tags.method"], runs["tags.controller"], strict=True)) == sorted(rows)
    ran = runs.set_index(["tags.method", "tags.controller"])["metrics.laps"]
    assert float(ran.loc[("pilco-pid", "pid")]) == rows[("pilco-pid", "pid")]["laps"]


def test_the_cli_refuses_what_is_not_built(tmp_path: Path) -> None:
    out = str(tmp_path / "r.json")
    for args, message in (
        (["--plant", "racecar", "--methods", "bayes-opt"], "add pilco-pid"),
        (["--plant", "cartpole-lag", "--controller", "scheduled-pid"], "racecar only"),
        (["--plant", "racecar", "--controller", "gain-pid"], "unknown controllers"),
    ):
        printed = CliRunner().invoke(app, ["bench", "pilco-pid", *args, "--json", out])
        assert printed.exit_code == 2
        assert message in " ".join(printed.output.replace("│", " ").split())
    assert not (tmp_path / "r.json").exists()
