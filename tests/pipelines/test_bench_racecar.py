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
    import mlflow

    out = tmp_path / "racecar.json"
    result = run_benchmark([4], str(out), iterations=2, overrides=TINY)
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    (row,) = result["rows"]
    assert row["seed"] == 4 and row["iterations"] == 2 and row["rollouts"] == 2 + 2
    assert row["success"] == (row["laps_completed"] == 3 and row["seconds_off_track"] == 0.0)
    assert 0.0 <= row["laps"] <= 3.0 and row["lateral_max"] >= row["lateral_rms"] >= 0.0
    assert len(row["final_gains"]) == 9 and row["best_iteration"] in (0, 1)
    assert result["summary"][0]["seeds"] == 1 and len(result["curves"][0]) == 2
    figures = tmp_path / "racecar-figures"
    assert (figures / "track.html").stat().st_size > 1000
    assert (figures / "cost.html").stat().st_size > 1000
    assert assert_pages_self_contained(tmp_path) == 4  # the two written and the two logged
    runs = mlflow.search_runs(filter_string="tags.plant = 'racecar'", search_all_experiments=True)
    assert list(runs["tags.method"]) == ["pilco-pid"]
    assert float(runs["metrics.laps"].iloc[0]) == row["laps"]


def test_the_cli_refuses_what_is_not_built_for_the_race_car(tmp_path: Path) -> None:
    printed = CliRunner().invoke(
        app, ["bench", "pilco-pid", "--plant", "racecar", "--json", str(tmp_path / "r.json")]
    )
    assert printed.exit_code == 2
    words = " ".join(printed.output.replace("│", " ").split())
    assert "only pilco-pid is built so far: pass --methods pilco-pid" in words
    assert not (tmp_path / "r.json").exists()
