"""DD-OPG pretrained on a learned simulator: white-noise rollouts recorded as a dataset, a PR-SSM
trained and registered on them by the model benchmark, and the ddopg flow practising on it
before the plant, with the model's data counted and its lineage on the run."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipelines.flows.bench_sysid import bench_sysid
from pipelines.flows.record_rollouts import record_rollouts
from pipelines.flows.train_ddopg import Pretraining, train_ddopg
from policies.ddopg import DdopgConfig

TINY_PRSSM = {"num_steps": 5, "num_samples": 4, "batch_size": 4, "subtrajectory_length": 20}
QUICK = DdopgConfig(optimizer_steps=5, hidden=(4,))


def test_ddopg_practises_on_a_registered_prssm_then_meets_the_plant(
    tmp_path: Path, own_tracking_store: str
) -> None:
    import mlflow

    store = str(tmp_path / "store")
    recorded = record_rollouts("cartpole-lag", store, episodes=3, command_std=1.0, seed=1)
    assert recorded["dataset"] == "cartpole-lag-noise-seed1" and recorded["steps"] > 30
    again = record_rollouts("cartpole-lag", store, episodes=3, command_std=1.0, seed=1)
    assert again["sha256"] == recorded["sha256"]  # re-running rewrites the same data
    bench_sysid(
        [recorded["dataset"]], ["arx", "prssm"], [1], str(tmp_path / "sysid.json"), store,
        options={"prssm": TINY_PRSSM},
    )  # fmt: skip
    uri = "models:/cartpole-lag-noise-seed1-prssm@champion"
    outcome = train_ddopg(
        "cartpole-lag", 60, seed=2, config=QUICK, progress=False,
        pretraining=Pretraining(uri, 60, store),
    )  # fmt: skip
    assert outcome["model_data_steps"] == recorded["steps"]
    assert outcome["real_steps_with_data"] == outcome["total_env_steps"] + recorded["steps"]
    assert outcome["total_env_steps"] >= 60  # a fresh real learner: only real steps
    run = mlflow.get_run(outcome["run_id"])
    assert run.data.params["pretrain_model"] == uri
    assert run.data.tags["dataset_sha256"] == recorded["sha256"]
    assert run.data.tags["source_model"] == uri
    assert "pretrain_final_return" in run.data.metrics
    with pytest.raises(ValueError, match="is 'arx', not a PR-SSM"):
        train_ddopg(
            "cartpole-lag", 10, config=QUICK, progress=False,
            pretraining=Pretraining("models:/cartpole-lag-noise-seed1-arx@champion", 10, store),
        )  # fmt: skip
    with pytest.raises(ValueError, match="only cartpole-lag observes a plant"):
        train_ddopg("cartpole", 10, config=QUICK, progress=False,
                    pretraining=Pretraining(uri, 10, store))  # fmt: skip
    with pytest.raises(ValueError, match="not both"):
        train_ddopg("cartpole-lag", 10, resume=outcome["registered"],
                    pretraining=Pretraining(uri, 10, store))  # fmt: skip


@pytest.mark.slow  # a PR-SSM of its own and DD-OPG on two environments: about a minute
def test_the_benchmark_variant_counts_the_models_data_as_real_steps(
    tmp_path: Path, own_tracking_store: str
) -> None:
    from pipelines.flows.bench_ddopg import bench_ddopg
    from policies.plants.cartpole_lag import CartpoleLag
    from policies.recording import white_noise_dataset

    # two rounds: the model refitted after one real episode
    name = "ddopg-pretrained[episodes=2,pretrain_steps=50,model_steps=50,rounds=2,round_episodes=1]"
    result = bench_ddopg(["cartpole-lag"], [name], [404], 400, str(tmp_path / "b.json"))
    (row,) = result["rows"]
    _, rollouts = white_noise_dataset(CartpoleLag(404), 2, 1.0, 404, 4)  # the job's data
    data_steps = sum(len(r.t) for r in rollouts)
    curve = result["curves"][0]
    assert curve["steps"][0] > data_steps  # the first real episode ends after the data
    assert row["env_steps"] >= 400 and row["env_steps"] == curve["steps"][-1]
    # the policy practised on the refitted model, after the first real episode
    assert result["evaluations"][0]["steps"][0] == curve["steps"][0]
    # the practised policy's return on the simulator, beside the same policy's on the plant
    assert row["practice_first_return"] > 0 and row["practice_final_return"] > 0


def test_pretraining_names_are_checked_before_anything_runs() -> None:
    from pipelines.flows.ddopg_variants import (
        check_algorithms,
        model_options,
        pretraining_settings,
    )

    assert pretraining_settings("ddopg-pretrained") == {
        "episodes": 10, "pretrain_steps": 5000, "rounds": 1, "round_episodes": 5
    }  # fmt: skip
    settings = pretraining_settings("ddopg-pretrained[model_steps=50,rounds=2]")
    assert model_options(settings) == {"num_steps": 50} and settings["rounds"] == 2
    assert pretraining_settings("ddopg-pretrained[pretrain_steps=200]")["pretrain_steps"] == 200
    with pytest.raises(ValueError, match="'steps=3' is not one of episodes, pretrain_steps, "):
        pretraining_settings("ddopg-pretrained[steps=3]")
    with pytest.raises(ValueError, match="positive integer"):
        pretraining_settings("ddopg-pretrained[episodes=0]")
    with pytest.raises(ValueError, match="needs a plant behind the environment"):
        check_algorithms(["ddopg-pretrained"], ["cartpole"])
    check_algorithms(["ddopg", "ddopg-pretrained"], ["cartpole-lag"])
