"""The DD-OPG flows: the benchmark (rows, curves, figures, MLflow), the registry hand-over with
a resume in a fresh process, and bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.cli.common import split_list
from pipelines.flows.bench_ddopg import bench_ddopg, ratio_lines, ratios, run_benchmark, summarize
from pipelines.flows.ddopg_variants import (
    check_algorithms,
    ddopg_config,
    sb3_config,
)
from pipelines.flows.train_ddopg import load_registered, train_ddopg
from policies.ddopg import rollout
from policies.environments import make_env
from policies.learning_curve import LearningCurve
from tests.pages import assert_pages_self_contained

runner = CliRunner()


def test_bench_writes_rows_curves_figures_and_runs(tmp_path: Path, own_tracking_store: str) -> None:
    import mlflow

    out = tmp_path / "ddopg.json"
    # the flow's outputs, not learning: 300 steps (PPO still collects its first 2048-step batch)
    result = bench_ddopg(["cartpole"], ["ddopg", "reinforce", "ppo"], [404], 300, str(out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    rows = {r["algo"]: r for r in result["rows"]}
    assert set(rows) == {"ddopg", "reinforce", "ppo"}
    for row in rows.values():
        assert row["env_steps"] >= 250 and row["episodes"] >= 5
        assert "steps_to_95" in row and row["first_return"] > 0
        assert row["practice_first_return"] is None and row["practice_final_return"] is None
    summary = {s["algo"]: s for s in result["summary"]}
    for algo, row in rows.items():  # a seed that never reached 95 counts as its step budget
        assert summary[algo]["steps_to_95_median"] == (row["steps_to_95"] or row["env_steps"])
        assert summary[algo]["reached_95"] == int(row["steps_to_95"] is not None)
    assert result["config"]["ddopg"]["cartpole/ddopg"]["sigma"] == 1.0
    assert "| cartpole | ppo | 1 |" in out.with_suffix(".md").read_text()
    assert (tmp_path / "ddopg-figures" / "cartpole.html").stat().st_size > 1000
    assert assert_pages_self_contained(tmp_path) == 2 * 2  # written and logged
    runs = mlflow.search_runs(filter_string="tags.env = 'cartpole'", search_all_experiments=True)
    assert sorted(runs["tags.algo"]) == ["ddopg", "ppo", "reinforce"]
    ddopg_run = runs[runs["tags.algo"] == "ddopg"]["run_id"].iloc[0]
    history = mlflow.MlflowClient().get_metric_history(ddopg_run, "episode_return")
    assert len(history) == rows["ddopg"]["episodes"]
    history = sorted(history, key=lambda m: m.step)
    logged = LearningCurve([m.step for m in history], [m.value for m in history])
    assert logged.steps_to(95.0) == rows["ddopg"]["steps_to_95"]
    assert logged.steps[-1] == rows["ddopg"]["env_steps"]
    assert float(logged.smoothed()[-1]) == pytest.approx(rows["ddopg"]["final_return"])
    # the evaluation curve: step 0, every 500 training steps after an update, the end
    evaluations = {e["algo"]: e for e in result["evaluations"]}
    assert evaluations["ddopg"]["steps"] == [0, rows["ddopg"]["env_steps"]]
    assert evaluations["reinforce"]["steps"] == [0, 300]  # one batch, cut at the budget
    assert evaluations["ppo"]["steps"] == [0, 2048]  # the update after its first rollout
    for algo, row in rows.items():
        assert row["eval_first_return"] == evaluations[algo]["returns"][0]
        assert row["eval_final_return"] == evaluations[algo]["returns"][-1]
    history = mlflow.MlflowClient().get_metric_history(ddopg_run, "eval_return")
    assert [m.value for m in sorted(history, key=lambda m: m.step)] == evaluations["ddopg"][
        "returns"
    ]
    assert (tmp_path / "ddopg-figures" / "cartpole-training.html").stat().st_size > 1000


def test_the_benchmark_command_runs_against_the_local_server(
    tmp_path: Path, own_tracking_store: str
) -> None:
    """``deft bench ddopg`` in a fresh process finds Deft's local Prefect server by itself: no
    temporary server of Prefect's own, which ended under a 76-minute benchmark run (Prefect
    reads the API URL when it is imported, so the command must not import it before)."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_SERVER_ALLOW_EPHEMERAL_MODE"] = "false"  # no silent fallback to one
    command = [sys.executable, "-m", "pipelines.cli", "bench", "ddopg", "--envs", "cartpole",
               "--algos", "reinforce", "--seeds", "1", "--steps", "200",
               "--json", str(tmp_path / "b.json")]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "temporary server" not in output and "Traceback" not in output
    assert "cartpole reinforce: evaluation return" in done.stdout


def test_the_summary_counts_every_seed() -> None:
    """Median steps to 95 over all seeds, a seed that never reached it at its budget."""
    rows = [
        {"env": "cartpole", "algo": "ddopg", "steps_to_95": s, "env_steps": 3000,
         "final_return": f, "first_return": first,
         "eval_steps_to_95": s and s + 500, "eval_final_return": f + 1, "eval_first_return": first}
        for s, f, first in ((1000, 99.0, 100.0), (None, 40.0, 9.0), (2000, 97.0, 12.0),
                            (None, 60.0, 94.9))
    ]  # fmt: skip
    (entry,) = summarize(rows)
    assert entry["eval_steps_to_95_median"] == 2750.0  # median of 1500, 2500, 3000, 3000
    assert entry["eval_final_return_mean"] == 75.0 and entry["eval_reached_95"] == 2
    assert entry["seeds"] == 4 and entry["reached_95"] == 2
    assert entry["steps_to_95_median"] == 2500.0  # median of 1000, 2000, 3000, 3000
    assert entry["steps_to_95_mean"] == 1500.0 and entry["final_return_mean"] == 74.0
    # the seed whose random initial policy returned 100 at once measures no learning
    assert entry["seeds_started_below_95"] == 3
    assert entry["steps_to_95_median_started_below"] == 3000.0  # of 3000, 2000, 3000


def test_variants_parse_and_bad_names_are_refused() -> None:
    names = split_list("ddopg,ddopg[n_max=5,optimizer_steps=1],ppo")
    assert names == ["ddopg", "ddopg[n_max=5,optimizer_steps=1]", "ppo"]
    config = ddopg_config(names[1])
    assert (config.n_max, config.optimizer_steps, config.sigma) == (5, 1, 1.0)
    assert ddopg_config("ddopg", "swimmer").sigma == 3.0
    with pytest.raises(ValueError, match="no setting 'bogus'"):
        ddopg_config("ddopg[bogus=1]")
    with pytest.raises(ValueError, match="is not a int"):
        ddopg_config("ddopg[n_max=many]")
    with pytest.raises(ValueError, match="unknown algorithm 'sac'"):
        ddopg_config("sac")
    assert split_list("ppo[n_steps=512,learning_rate=0.001],trpo[tuned]") == [
        "ppo[n_steps=512,learning_rate=0.001]", "trpo[tuned]",
    ]  # fmt: skip
    config = sb3_config("ppo[n_steps=512,learning_rate=0.001,normalize=true]", "cartpole")
    assert config.hyperparameters == {"n_steps": 512, "learning_rate": 0.001}
    assert config.normalize and config.n_envs == 1
    assert "InvertedPendulum-v2" in sb3_config("ppo[tuned]", "cartpole").source
    assert sb3_config("trpo[tuned]", "swimmer").n_envs == 2
    with pytest.raises(ValueError, match="no published TRPO settings for cartpole-lag"):
        check_algorithms(["trpo[tuned]"], ["swimmer", "cartpole-lag"])
    with pytest.raises(ValueError, match=r"'trpo\[n_step=5\]': TRPO takes no setting"):
        sb3_config("trpo[n_step=5]", "cartpole")


def test_the_ratio_is_ddopg_over_the_best_tuned_baseline() -> None:
    summary = [
        {"env": "cartpole", "algo": a, "eval_steps_to_95_median": m}
        for a, m in (("ddopg", 4000.0), ("ppo", 1000.0), ("ppo[tuned]", 8000.0),
                     ("trpo[tuned]", 10000.0))
    ] + [{"env": "swimmer", "algo": "ddopg"}, {"env": "swimmer", "algo": "ppo[tuned]"}]  # fmt: skip
    assert ratios(summary) == [
        {"env": "cartpole", "baseline": "ppo[tuned]", "ddopg_median": 4000.0,
         "baseline_median": 8000.0, "ratio": 0.5},
    ]  # fmt: skip
    assert "(ppo[tuned]): 4000 / 8000 = 0.50" in ratio_lines(summary)


def test_sb3_variants_run_with_their_settings(tmp_path: Path, own_tracking_store: str) -> None:
    out = tmp_path / "b.json"
    result = bench_ddopg(["cartpole"], ["trpo", "ppo[tuned]"], [404], 600, str(out))
    evaluations = {e["algo"]: e["steps"] for e in result["evaluations"]}
    assert evaluations["trpo"] == [0, 2048]  # SB3's default rollout of 2048 steps
    assert evaluations["ppo[tuned]"][:3] == [0, 512, 608]  # rollouts of 32: due at 500, 1000
    sb3 = result["config"]["sb3"]
    assert sb3["cartpole/ppo[tuned]"]["normalize"] and sb3["cartpole/trpo"]["hyperparameters"] == {}
    assert result["ratios"] == []  # no DD-OPG in the run


@pytest.mark.usefixtures("one_thread")
def test_registered_policy_resumes_in_a_fresh_process(own_tracking_store: str) -> None:
    """The resumed run's first rollout is the registered policy's (not a fresh MLP's), and its
    buffer holds every stored trajectory plus the new ones. A mechanism check: 300 steps (about
    25 short episodes) train a policy that differs from the random MLP; learning is checked in
    tests/policies/test_ddopg.py."""
    import mlflow

    trained = train_ddopg("cartpole", 300, seed=11, progress=False)
    saved = load_registered("models:/cartpole-ddopg@latest")
    assert len(saved.buffer) == trained["trajectories"] and saved.total_steps >= 300
    env = make_env("cartpole")
    first = rollout(env, saved.shape, saved.params, seed=0 + len(saved.buffer))
    expected = first.ret
    fresh_first = trained["first_return"]
    command = [sys.executable, "-m", "pipelines.cli", "ddopg", "--env", "cartpole",
               "--steps", "100", "--resume", "models:/cartpole-ddopg@latest"]  # fmt: skip
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=600, env=os.environ.copy()
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"first return {expected:.1f}" in done.stdout
    assert expected != fresh_first  # the random MLP of seed 11 drops the pole at once
    client = mlflow.MlflowClient()
    latest = client.get_model_version_by_alias("cartpole-ddopg", "latest")
    assert str(latest.version) == "2"
    resumed = load_registered("models:/cartpole-ddopg/2")
    assert len(resumed.buffer) > len(saved.buffer)
    assert resumed.total_steps >= saved.total_steps + 100
    assert resumed.curve.returns[: len(saved.curve.returns)] == saved.curve.returns
    n = len(saved.buffer)
    for old, kept in zip(saved.buffer.trajectories, resumed.buffer.trajectories[:n], strict=True):
        np.testing.assert_array_equal(kept.states, old.states)
    # the first new rollout acted with the registered parameters, from the reset seed it names
    np.testing.assert_array_equal(resumed.buffer.trajectories[n].params, saved.params.numpy())
    np.testing.assert_array_equal(resumed.buffer.trajectories[n].states, first.states)
    policy = mlflow.pyfunc.load_model("models:/cartpole-ddopg@latest")
    import pandas as pd

    acted = policy.predict(pd.DataFrame({f"obs.{k}": [0.0, 0.01] for k in range(4)}))
    assert list(acted.columns) == ["action.0"] and acted.abs().max().max() <= 3.0


def test_bad_input_is_refused_with_a_clear_message(own_tracking_store: str) -> None:
    missing = runner.invoke(app, ["ddopg", "--resume", "models:/no-such-policy@latest"])
    assert missing.exit_code == 1 and "no-such-policy" in missing.output
    discrete = runner.invoke(app, ["ddopg", "--env", "CartPole-v1"])
    assert discrete.exit_code == 1 and "Discrete action space" in discrete.output
    zero = runner.invoke(app, ["ddopg", "--steps", "0"])
    assert zero.exit_code == 1 and "step budget must be positive" in zero.output
    bench = runner.invoke(app, ["bench", "ddopg", "--steps", "0"])
    assert bench.exit_code == 2 and "--steps must be positive" in bench.output
    variant = runner.invoke(app, ["bench", "ddopg", "--algos", "ddopg[bogus=1]"])
    assert variant.exit_code == 2 and "no setting" in variant.output
    unknown = runner.invoke(app, ["bench", "ddopg", "--envs", "acrobot"])
    assert unknown.exit_code == 2 and "unknown environment 'acrobot'" in unknown.output


def test_dask_gives_the_rows_of_the_sequential_runner(
    tmp_path: Path, own_tracking_store: str
) -> None:
    def rows(runner: str) -> list[dict[str, object]]:
        result = run_benchmark(
            ["cartpole"], ["ddopg", "reinforce"], [404], 300, str(tmp_path / f"{runner}.json"),
            runner=runner, workers=1,  # type: ignore[arg-type]
        )  # fmt: skip
        return [
            {k: v for k, v in r.items() if k not in ("seconds", "run_id")} for r in result["rows"]
        ]

    assert rows("dask") == rows("sequential")
