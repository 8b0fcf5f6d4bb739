"""The policy-gradient benchmark flow (thesis Sec. 11.2-11.3): DD-OPG, REINFORCE and SB3 PPO
per (environment, seed) on the same step budget; rows, learning curves (mean +/- std of the
return against environment steps, thesis Fig. 31), the ablations of Figs. 32-34, MLflow.
The algorithm names are those of :mod:`pipelines.flows.ddopg_variants`.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import plotly.graph_objects as go
from prefect import flow, task
from prefect.cache_policies import NO_CACHE
from prefect.task_runners import ThreadPoolTaskRunner

from pipelines.flows.benchmark import publish, run_jobs
from pipelines.flows.ddopg_variants import (
    PRETRAINED,
    SB3,
    base_algorithm,
    check_algorithms,
    ddopg_config,
    ddopg_settings,
    model_options,
    pretraining_settings,
    sb3_config,
)
from pipelines.flows.partial import resumable_run
from pipelines.flows.runners import Runner, task_runner
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import git_commit, use_tracking_store
from policies.ddopg import Ddopg, pretrained
from policies.environments import horizon_of, learned_env, make_env, plant_rollout
from policies.evaluation import Evaluator, default_protocol
from policies.learning_curve import LearningCurve
from policies.plants.base import white_noise_rollouts
from policies.plants.cartpole_lag import CartpoleLag
from policies.plants.learned import identify
from policies.reinforce import train_reinforce
from policies.sb3_baseline import train_sb3
from policies.trajectory_buffer import Trajectory
from sysid.reproducible import one_torch_thread

SUCCESS_RETURN = {"cartpole": 95.0, "cartpole-lag": 475.0}
"""Return thresholds for ``steps_to_95``: 95 % of the largest return (cartpole 100,
cartpole-lag 500)."""


@dataclass(frozen=True)
class PolicyGradientRow:
    """One run. The ``eval_`` fields come from the evaluation curve
    (:mod:`policies.evaluation`: the deterministic policy on fixed evaluation episodes), the
    others from the training episodes (stochastic for PPO and REINFORCE)."""

    env: str
    algo: str
    seed: int
    env_steps: int
    """Training steps (evaluation episodes count none)."""
    episodes: int
    first_return: float
    """Return of the first training episode (DD-OPG: its random initial MLP, deterministic)."""
    final_return: float
    """Mean of the last 5 training-episode returns."""
    steps_to_95: int | None
    """Cartpole: training steps until the mean of the last 5 training returns reached 95."""
    seconds: float
    eval_first_return: float = float("nan")
    """Mean evaluation return of the initial policy (training step 0)."""
    eval_final_return: float = float("nan")
    """Mean evaluation return of the final policy."""
    eval_steps_to_95: int | None = None
    """Cartpole: training steps at the first evaluation whose mean return reached 95."""
    eval_mean_return: float = float("nan")
    """Mean over the evaluation curve (the accumulated average return the thesis tunes its
    baselines' settings for)."""
    practice_first_return: float | None = None
    """``ddopg-pretrained``: the first return on the learned simulator (the initial MLP's)."""
    practice_final_return: float | None = None
    """``ddopg-pretrained``: the mean of the last 5 returns on the learned simulator; beside
    ``eval_first_return`` (the same policy on the plant) it measures the simulator's bias."""


class JobCurves(NamedTuple):
    """What one run of :func:`train` learned, as learning curves."""

    training: LearningCurve
    evaluations: LearningCurve
    practice: LearningCurve | None = None
    """``ddopg-pretrained``: the simulator's learner's curve (simulated steps)."""


def train(env_name: str, algorithm: str, seed: int, steps: int) -> JobCurves:
    """One run of ``algorithm`` on a fresh ``env_name`` for ``steps`` environment steps, on one
    torch thread (runs are small; one thread each keeps parallel runs fair): the training
    episodes' curve, the evaluation curve (:func:`policies.evaluation.default_protocol`) and,
    for :data:`PRETRAINED`, the curve of its deterministic rollouts on the learned simulator."""
    with one_torch_thread():
        evaluator = Evaluator(env_name, default_protocol(env_name))
        if base_algorithm(algorithm) in SB3:
            config = sb3_config(algorithm, env_name)
            curve = train_sb3(lambda: make_env(env_name), config, seed, steps, evaluator=evaluator)
        elif algorithm == "reinforce":
            curve = train_reinforce(make_env(env_name), seed, steps, evaluator=evaluator)
        elif base_algorithm(algorithm) == PRETRAINED:
            return _train_pretrained(env_name, algorithm, seed, steps, evaluator)
        else:
            agent = Ddopg.fresh(make_env(env_name), ddopg_config(algorithm, env_name), seed)
            curve = agent.train(steps, evaluator=evaluator)
        return JobCurves(curve, evaluator.curve)


def _train_pretrained(
    env_name: str, algorithm: str, seed: int, steps: int, evaluator: Evaluator
) -> JobCurves:
    """:data:`PRETRAINED`: the model's data, then the real learner, both in the real budget
    (the curves start at the data's steps); a model per round, fitted on the white noise
    and the real rollouts so far."""
    settings = pretraining_settings(algorithm)
    plant = CartpoleLag(seed)
    noise = white_noise_rollouts(plant, settings["episodes"], 1.0, seed)
    data_steps = sum(len(r.t) for r in noise)
    options = model_options(settings)

    def simulator(real: list[Trajectory]) -> gym.Env[Any, Any]:
        # the newest white-noise episode stays the model's held-out recording, as before
        rollouts = [plant_rollout(t, plant) for t in real] + noise
        return learned_env(env_name, identify(plant, rollouts, seed, options=options), plant.dt)

    practices, agent = pretrained(
        simulator, make_env(env_name), ddopg_config("ddopg", env_name), seed,
        settings["pretrain_steps"], rounds=settings["rounds"],
        round_episodes=settings["round_episodes"],
    )  # fmt: skip
    curve = agent.train(max(steps - data_steps - agent.total_steps, 1), evaluator=evaluator)
    practice = LearningCurve()
    for p in practices:
        offset = practice.steps[-1] if practice.steps else 0
        for s, r in zip(p.curve.steps, p.curve.returns, strict=True):
            practice.add(offset + s, r)
    return JobCurves(curve.shifted(data_steps), evaluator.curve.shifted(data_steps), practice)


@task(task_run_name="{algorithm}-{env_name}-seed{seed}", cache_policy=NO_CACHE)
def train_job(env_name: str, algorithm: str, seed: int, steps: int) -> dict[str, Any]:
    start = time.perf_counter()
    curve, evaluations, practice = train(env_name, algorithm, seed, steps)
    threshold = SUCCESS_RETURN.get(env_name)
    row = PolicyGradientRow(
        env=env_name,
        algo=algorithm,
        seed=seed,
        env_steps=curve.steps[-1] if curve.steps else 0,
        episodes=len(curve.returns),
        first_return=curve.returns[0] if curve.returns else float("nan"),
        final_return=float(curve.smoothed()[-1]) if curve.returns else float("nan"),
        steps_to_95=curve.steps_to(threshold) if threshold is not None else None,
        seconds=time.perf_counter() - start,
        eval_first_return=evaluations.returns[0],
        eval_final_return=evaluations.returns[-1],
        eval_mean_return=float(np.mean(evaluations.returns)),
        eval_steps_to_95=(
            evaluations.steps_to(threshold, window=1) if threshold is not None else None
        ),
        practice_first_return=practice.returns[0] if practice is not None else None,
        practice_final_return=float(practice.smoothed()[-1]) if practice is not None else None,
    )
    return {
        "row": asdict(row),
        "curve": {"steps": curve.steps, "returns": curve.returns},
        "evaluations": {"steps": evaluations.steps, "returns": evaluations.returns},
    }


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (env, algo): final return mean and std over seeds; for cartpole the median of
    the steps to 95 (a seed that never reached 95 counts as the step budget), how many seeds
    reached it, and the median over the seeds whose initial policy returned less than 95
    (a random initial policy can start balanced: those seeds measure no learning). Each from
    the evaluation curve (``eval_`` keys) and from the training episodes (the others)."""
    out = []
    for key in dict.fromkeys((r["env"], r["algo"]) for r in rows):
        group = [r for r in rows if (r["env"], r["algo"]) == key]
        entry: dict[str, Any] = {"env": key[0], "algo": key[1], "seeds": len(group)}
        for prefix in ("eval_", ""):
            if any(f"{prefix}final_return" not in r for r in group):
                continue  # rows written before the evaluation protocol
            finals = [r[f"{prefix}final_return"] for r in group]
            entry[f"{prefix}final_return_mean"] = float(np.mean(finals))
            entry[f"{prefix}final_return_std"] = float(np.std(finals))
            if prefix == "eval_" and all("eval_mean_return" in r for r in group):
                means = [r["eval_mean_return"] for r in group]
                entry["eval_mean_return_mean"] = float(np.mean(means))
                entry["eval_mean_return_std"] = float(np.std(means))
            if key[0] in SUCCESS_RETURN:
                entry |= _steps_to_success(group, prefix, SUCCESS_RETURN[key[0]])
        out.append(entry)
    return out


def _steps_to_success(group: list[dict[str, Any]], prefix: str, threshold: float) -> dict[str, Any]:
    steps = [r[f"{prefix}steps_to_95"] for r in group]
    reached = [s for s in steps if s is not None]
    censored = [s or r["env_steps"] for s, r in zip(steps, group, strict=True)]
    below = [
        c for c, r in zip(censored, group, strict=True) if r[f"{prefix}first_return"] < threshold
    ]
    return {
        f"{prefix}reached_95": len(reached),
        f"{prefix}steps_to_95_median": float(statistics.median(censored)),
        f"{prefix}seeds_started_below_95": len(below),
        f"{prefix}steps_to_95_median_started_below": (
            float(statistics.median(below)) if below else None
        ),
        f"{prefix}steps_to_95_mean": float(np.mean(reached)) if reached else None,
        f"{prefix}steps_to_95_std": float(np.std(reached)) if reached else None,
    }


CURVES = {
    "evaluations": (1, "evaluation return (deterministic policy, mean of 5 episodes)"),
    "curve": (5, "training return (mean of the last 5 training episodes)"),
}
"""Figure per kind of curve: the smoothing window and what the y axis shows."""


def curve_figure(
    env_name: str, jobs: list[dict[str, Any]], steps: int, kind: str = "evaluations"
) -> go.Figure:
    """Mean +/- std over seeds of the evaluation return (``kind="evaluations"``) or of the
    smoothed training return (``"curve"``) against training steps, one band per algorithm
    (thesis Fig. 31)."""
    window, label = CURVES[kind]
    grid = np.linspace(0, steps, 101)[1:]
    figure = go.Figure()
    for algo in dict.fromkeys(j["row"]["algo"] for j in jobs if j["row"]["env"] == env_name):
        curves = [
            LearningCurve(j[kind]["steps"], j[kind]["returns"]).value_at(grid, window)
            for j in jobs
            if (j["row"]["env"], j["row"]["algo"]) == (env_name, algo)
        ]
        values = np.array(curves)
        known = ~np.isnan(values).all(axis=0)
        mean = np.nanmean(values[:, known], axis=0)
        std = np.nanstd(values[:, known], axis=0)
        x = grid[known]
        figure.add_trace(go.Scatter(x=x, y=mean + std, line={"width": 0}, showlegend=False))
        figure.add_trace(
            go.Scatter(x=x, y=mean - std, fill="tonexty", line={"width": 0}, showlegend=False)
        )
        figure.add_trace(go.Scatter(x=x, y=mean, name=f"{algo} ({len(curves)} seeds)"))
    figure.update_layout(
        title=f"{env_name}: {label}, mean +/- std over seeds",
        xaxis_title="training steps",
        yaxis_title="return",
        template="plotly_white",
    )
    return figure


def log_curve(run_id: str, curve: dict[str, list[Any]], name: str = "episode_return") -> None:
    """Every return of ``curve`` as the step metric ``name`` (step: training steps), in
    batches: one call per episode would take minutes for thousands of episodes."""
    import mlflow
    from mlflow.entities import Metric

    now = int(time.time() * 1000)
    metrics = [
        Metric(name, float(r), now, int(s))
        for s, r in zip(curve["steps"], curve["returns"], strict=True)
    ]
    client = mlflow.MlflowClient()
    for start in range(0, len(metrics), 1000):  # MLflow's limit per batch
        client.log_batch(run_id, metrics=metrics[start : start + 1000])


def ratios(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per environment with a success return: DD-OPG's median evaluation steps to it over the
    best tuned baseline's (``<algo>[tuned]`` with the lowest median), where both ran."""
    out = []
    for env in dict.fromkeys(s["env"] for s in summary):
        here = {s["algo"]: s for s in summary if s["env"] == env}
        tuned = [s for a, s in here.items() if a.endswith("[tuned]")]
        if "ddopg" not in here or not tuned or "eval_steps_to_95_median" not in here["ddopg"]:
            continue
        best = min(tuned, key=lambda s: s["eval_steps_to_95_median"])
        out.append({
            "env": env, "baseline": best["algo"],
            "ddopg_median": here["ddopg"]["eval_steps_to_95_median"],
            "baseline_median": best["eval_steps_to_95_median"],
            "ratio": here["ddopg"]["eval_steps_to_95_median"] / best["eval_steps_to_95_median"],
        })  # fmt: skip
    return out


def ratio_lines(summary: list[dict[str, Any]]) -> str:
    """:func:`ratios` as sentences (the thesis' goal: at most one fifth)."""
    return "".join(
        f"\n{r['env']}: DD-OPG's median evaluation steps to 95 over the best tuned baseline's "
        f"({r['baseline']}): {r['ddopg_median']:.0f} / {r['baseline_median']:.0f} = "
        f"{r['ratio']:.2f} (the thesis' goal: at most 0.2).\n"
        for r in ratios(summary)
    )


def markdown_table(summary: list[dict[str, Any]]) -> str:
    """Evaluation-curve columns, then the same from the training episodes."""
    head = (
        "final return | steps to 95 (median) | reached 95 "
        "| median over the seeds that started below 95"
    )
    lines = [
        f"| env | algo | seeds | evaluation: {head} | training episodes: {head} |",
        "|---|---|---|" + "---|" * 8,
    ]
    for s in summary:
        cells = [s["env"], s["algo"], str(s["seeds"])]
        for prefix in ("eval_", ""):
            if f"{prefix}final_return_mean" not in s:
                cells += [""] * 4
                continue
            median = s.get(f"{prefix}steps_to_95_median")
            below = s.get(f"{prefix}steps_to_95_median_started_below")
            below_text = (
                "" if below is None
                else f"{below:.0f} ({s[f'{prefix}seeds_started_below_95']} seeds)"
            )  # fmt: skip
            cells += [
                f"{s[f'{prefix}final_return_mean']:.1f} ({s[f'{prefix}final_return_std']:.1f})",
                "" if median is None else f"{median:.0f}",
                str(s.get(f"{prefix}reached_95", "")),
                below_text,
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _job_line(record: dict[str, Any]) -> str:
    """What a finished job printed: its final evaluation return, when it reached the success
    return (cartpole), and its time."""
    row = record["row"]
    threshold, reached = SUCCESS_RETURN.get(row["env"]), row["eval_steps_to_95"]
    when = (
        "" if threshold is None
        else f", did not reach {threshold:g}" if reached is None
        else f", reached {threshold:g} after {reached} steps"
    )  # fmt: skip
    practice = (
        "" if row.get("practice_final_return") is None
        else f"; on the learned simulator {row['practice_final_return']:.1f}, the same policy "
        f"on the plant {row['eval_first_return']:.1f}"
    )  # fmt: skip
    return (
        f"evaluation return {row['eval_final_return']:.1f} (training episodes "
        f"{row['final_return']:.1f}){when}{practice}; {row['seconds']:.0f} s"
    )


def _record_job(experiment: str, parent_run_id: str, job: dict[str, Any]) -> str:
    """One (env, algorithm, seed) as a nested run with its learning curve; its id."""
    import mlflow

    row = job["row"]
    with tracked_run(
        experiment_id=experiment, run_name=f"{row['env']}-{row['algo']}-seed{row['seed']}",
        nested=True, parent_run_id=parent_run_id, tags={"env": row["env"], "algo": row["algo"]},
    ) as child:  # fmt: skip
        mlflow.log_params({"env": row["env"], "algo": row["algo"], "seed": row["seed"]})
        log_curve(child.info.run_id, job["curve"])
        log_curve(child.info.run_id, job["evaluations"], "eval_return")
        final = {
            "final_return": row["final_return"],
            "eval_final_return": row["eval_final_return"],
            "seconds": row["seconds"],
        }
        for key in ("steps_to_95", "eval_steps_to_95"):
            if row[key] is not None:
                final[key] = float(row[key])
        mlflow.log_metrics(final)
        return str(child.info.run_id)


@flow(name="bench-ddopg", task_runner=ThreadPoolTaskRunner(max_workers=1))
def bench_ddopg(
    envs: list[str], algorithms: list[str], seeds: list[int], steps: int, out_json: str,
    resume: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Run every (env, algorithm, seed); write ``out_json``, ``<stem>.md`` and
    ``<stem>-figures/<env>.html``; track a parent run with a nested run per job.

    Each finished job is recorded as it finishes and kept in ``<stem>.partial.jsonl``
    (:mod:`pipelines.flows.partial`); ``resume`` skips the ones an interrupted run of the same
    configuration finished.
    """
    import mlflow

    for name in envs:
        make_env(name)  # unknown names and bad action spaces fail before any work
    check_algorithms(algorithms, envs)
    if steps < 1:
        raise ValueError(f"the step budget must be positive, got {steps}")
    out = Path(out_json)
    config = {
        "envs": envs, "algorithms": algorithms, "seeds": seeds, "steps": steps,
        "horizons": {e: horizon_of(e) for e in envs},
        "evaluation": {e: asdict(default_protocol(e)) for e in envs},
        "ddopg": {
            f"{e}/{a}": ddopg_settings(a, e)
            for e in envs
            for a in algorithms
            if a.startswith("ddopg")
        },
        "sb3": {
            f"{e}/{a}": asdict(sb3_config(a, e))
            for e in envs
            for a in algorithms
            if base_algorithm(a) in SB3
        },
    }  # fmt: skip
    experiment = use_tracking_store("deft-policies")
    mark_stale_runs()
    grid = [(e, a, s) for e in envs for a in algorithms for s in seeds]
    with resumable_run(
        out, config, ("env", "algo", "seed"), resume=resume,
        experiment_id=experiment, run_name=f"bench-ddopg-{out.stem}",
    ) as bench:  # fmt: skip
        mlflow.log_params(
            {"envs": ",".join(envs), "algorithms": ",".join(algorithms),
             "seeds": json.dumps(seeds), "steps": steps, "git_commit": git_commit()}
        )  # fmt: skip
        records = run_jobs(
            bench, grid,
            lambda key, _, __: train_job.submit(*key, steps),
            lambda _, job: job | {"run_id": _record_job(experiment, bench.parent.info.run_id, job)},
            describe=lambda key: f"{key[0]} / {key[1]} / seed {key[2]}",
            outcome=_job_line,
        )  # fmt: skip
        rows = [r["row"] | {"run_id": r["run_id"]} for r in records]
        summary = summarize(rows)
        result = {
            "rows": rows,
            "summary": summary,
            "curves": [
                r["curve"] | {k: r["row"][k] for k in ("env", "algo", "seed")} for r in records
            ],
            "evaluations": [
                r["evaluations"] | {k: r["row"][k] for k in ("env", "algo", "seed")}
                for r in records
            ],
            "ratios": ratios(summary),
            "config": config,
        }
        figures = {f"{e}.html": curve_figure(e, records, steps) for e in envs} | {
            f"{e}-training.html": curve_figure(e, records, steps, "curve") for e in envs
        }
        publish(out, result, {".md": markdown_table(summary) + ratio_lines(summary)}, figures)
    return result


def run_benchmark(
    envs: list[str], algorithms: list[str], seeds: list[int], steps: int, out_json: str,
    resume: bool = False, *, runner: Runner = "sequential", workers: int = 2,
) -> dict[str, Any]:  # fmt: skip
    """:func:`bench_ddopg` on the chosen task runner (every job on one torch thread and
    seeded, so the runner does not change the numbers)."""
    configured = bench_ddopg.with_options(task_runner=task_runner(runner, workers))
    result: dict[str, Any] = configured(envs, algorithms, seeds, steps, out_json, resume)
    return result
