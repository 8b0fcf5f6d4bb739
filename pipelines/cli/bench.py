"""``deft bench``: the benchmarks that print and write JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from pipelines.cli.common import (
    ResumeOption,
    RunnerOption,
    StoreOption,
    WorkersOption,
    app,
    check_plant,
    check_runner,
    check_tracking,
    console,
    fail,
    parse_seeds,
    split_list,
    use_prefect,
)
from pipelines.cli.data import run_ingest
from pipelines.runtime.config import CATALOG, DEFAULT_STORE
from sysid.data import DataError, list_datasets, load_catalog

bench_app = typer.Typer(help="Benchmarks that print and write JSON.", no_args_is_help=True)


app.add_typer(bench_app, name="bench")


DATASET_GROUPS = {
    "real": ["actuator", "ballbeam", "drive", "furnace", "dryer"],
    "synthetic": [f"synthetic{k}" for k in range(1, 6)],
}


DATASET_GROUPS["all"] = DATASET_GROUPS["real"] + DATASET_GROUPS["synthetic"]


def _ensure_datasets(names: list[str], store: Path) -> None:
    """Ingest catalog datasets missing from the store; fail on names neither knows."""
    catalog = load_catalog(CATALOG)
    if missing := [n for n in names if n not in list_datasets(store)]:
        if unknown := [n for n in missing if n not in catalog]:
            raise DataError(
                CATALOG,
                f"no datasets {unknown} in the store {store} or the catalog "
                f"(catalog: {', '.join(catalog)})",
            )
        run_ingest({n: catalog[n] for n in missing}, store)


def _check_models(names: list[str]) -> None:
    from sysid.models import MODEL_NAMES

    if unknown := [m for m in names if m not in MODEL_NAMES]:
        raise typer.BadParameter(f"unknown models {unknown} (known: {', '.join(MODEL_NAMES)})")


@bench_app.command("sysid")
def bench_sysid(
    datasets: Annotated[
        str, typer.Option(help="Comma-separated names, or a group: real, synthetic, all.")
    ] = "real",
    models: Annotated[
        str,
        typer.Option(
            help="Comma-separated: mean (the training-mean baseline), arx, gp-narx, msgp, prssm."
        ),
    ] = "mean,arx,gp-narx,msgp",
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/sysid.json"
    ),
    runner: RunnerOption = "sequential",
    workers: WorkersOption = 2,
    dask_address: Annotated[
        str | None, typer.Option(help="Scheduler of an existing Dask cluster (tcp://...).")
    ] = None,
    store: StoreOption = DEFAULT_STORE,
    resume: ResumeOption = False,
) -> None:
    """Train and free-simulate models over datasets and seeds; track them in MLflow, write
    JSON, markdown and HTML."""
    names = [n for part in split_list(datasets) for n in DATASET_GROUPS.get(part, [part])]
    model_names = split_list(models)
    _check_models(model_names)
    check_runner(runner)
    seed_list = parse_seeds(seeds)
    check_tracking()
    from pipelines.flows.preflight import require_test_data

    try:
        _ensure_datasets(names, store)
        require_test_data(store, names)
    except DataError as error:
        fail(error)
    use_prefect()
    from pipelines.flows.bench_sysid import benchmark_markdown, run_benchmark

    try:
        result = run_benchmark(
            names, model_names, seed_list, json_path, store,
            runner=runner,  # type: ignore[arg-type]
            workers=workers, dask_address=dask_address, resume=resume,
        )  # fmt: skip
    except DataError as error:  # a partial file of another configuration to resume
        fail(error)
    console.print(benchmark_markdown(result["summary"]), soft_wrap=True, markup=False)
    console.print(
        f"wrote {json_path}, {json_path.with_suffix('.md')}, .html and figures; "
        "runs in MLflow (`deft ui`)",
        soft_wrap=True,
    )


@bench_app.command("speed")
def bench_speed_command(
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/speed.json"
    ),
    repeats: Annotated[int, typer.Option(help="Timed repeats per case (after a warm-up).")] = 5,
    only: Annotated[str | None, typer.Option(help="Comma-separated subset of the cases.")] = None,
    store: StoreOption = DEFAULT_STORE,
    device: Annotated[str, typer.Option(help="cpu (the models run on no other yet).")] = "cpu",
) -> None:
    """Seconds per 1000 training steps or calls of PR-SSM, MSGP, GP-NARX, moment matching and
    PILCO-PID on one and on all torch threads; JSON, HTML figure, an MLflow run."""
    from pipelines.flows.bench_speed import DATASET, NAMES, NEEDS_DATASET, bench_speed, speed_table

    names = split_list(only) or list(NAMES)
    if unknown := [n for n in names if n not in NAMES]:
        raise typer.BadParameter(f"unknown cases {unknown} (known: {', '.join(NAMES)})")
    if repeats < 1:
        raise typer.BadParameter(f"--repeats must be positive, got {repeats}")
    if device == "cuda":
        import torch

        seen = "" if torch.cuda.is_available() else "; torch sees no CUDA device either"
        fail(RuntimeError(f"--device cuda: the models do not run on a device yet{seen}"))
    if device != "cpu":
        raise typer.BadParameter(f"unknown device '{device}' (known: cpu)")
    check_tracking()
    if set(names) & set(NEEDS_DATASET):
        try:
            _ensure_datasets([DATASET], store)
        except DataError as error:
            fail(error)
    result = bench_speed(names, repeats, store, json_path)
    console.print(speed_table(result["rows"]))
    console.print(
        f"wrote {json_path} and {json_path.with_suffix('.html')}; MLflow run {result['run_id']}",
        soft_wrap=True, highlight=False,
    )  # fmt: skip


def _check_pilco_plant(plant: str, variants: bool = False) -> None:
    """Refuse a plant that is unknown or has no PILCO-PID problem (:func:`check_plant`)."""
    from policies.pilco_pid import default_config

    check_plant(plant, variants)
    try:
        default_config(plant)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None


@bench_app.command("plant-model")
def bench_plant_model_command(
    plants: Annotated[
        str,
        typer.Option(
            help="Comma-separated PILCO-PID plants or variants in quotes, such as "
            "'cartpole-latent[delay_seconds=0.06,damping=0.3]' (the plant's numeric "
            "keyword arguments)."
        ),
    ] = "cartpole-lag,cartpole-latent",
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    pid_samples: Annotated[
        int, typer.Option(min=0, help="Random PIDs run per cart-pole and seed (0: none).")
    ] = 400,
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/plant-model.json"
    ),
) -> None:
    """PILCO-PID's GP-NARX, fitted on a plant's white-noise rollouts: its one-step against
    its free-simulation error on held-out ones, and on the cart-poles the share of random
    PIDs that balance; JSON, HTML figure, an MLflow run."""
    from pipelines.flows.bench_plant_model import bench_plant_model, errors_table

    plant_list = split_list(plants)
    for plant in plant_list:
        _check_pilco_plant(plant, variants=True)
    check_tracking()
    result = bench_plant_model(plant_list, parse_seeds(seeds), json_path, pid_samples)
    console.print(errors_table(result["summary"]))
    console.print(
        f"wrote {json_path} and {json_path.with_suffix('.html')}; MLflow run {result['run_id']}",
        soft_wrap=True, highlight=False,
    )  # fmt: skip


@bench_app.command("pilco-pid")
def bench_pilco_pid_command(
    plant: Annotated[
        str,
        typer.Option(
            help="cartpole-lag, cartpole-latent, inverted-pendulum, double-integrator, or "
            "racecar (tracking its track)."
        ),
    ] = ("cartpole-lag"),
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    methods: Annotated[str, typer.Option(help="Comma-separated: pilco-pid, bayes-opt.")] = (
        "pilco-pid,bayes-opt"
    ),
    models: Annotated[
        str,
        typer.Option(
            help="PILCO-PID's dynamics models, comma-separated: gp-narx (trained on one-step "
            "errors), msgp (refined on the rollouts' closed-loop trajectories)."
        ),
    ] = "gp-narx",
    iterations: Annotated[
        int, typer.Option(help="Policy iterations after the random rollouts.")
    ] = 8,
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/pilco-pid.json"
    ),
    controller: Annotated[
        str,
        typer.Option(
            help="racecar only, comma-separated: pid (static gains) and/or scheduled-pid "
            "(gains affine in the measured speed)."
        ),
    ] = "pid",
    runner: RunnerOption = "sequential",
    workers: WorkersOption = 2,
    store: StoreOption = DEFAULT_STORE,
    resume: ResumeOption = False,
) -> None:
    """PILCO-PID and Bayesian optimization from zero gains per seed: rollouts and interaction
    time to success, final cost and gains; JSON, figures, MLflow runs. On racecar: learning
    to follow the track (BO with PILCO-PID's interaction time), and a 3-lap test of each
    run's best controller."""
    method_list = split_list(methods)
    if unknown := [m for m in method_list if m not in ("pilco-pid", "bayes-opt")]:
        raise typer.BadParameter(f"unknown methods {unknown} (known: pilco-pid, bayes-opt)")
    controllers = split_list(controller)
    if unknown := [c for c in controllers if c not in ("pid", "scheduled-pid")]:
        raise typer.BadParameter(f"unknown controllers {unknown} (known: pid, scheduled-pid)")
    if plant != "racecar" and controllers != ["pid"]:
        raise typer.BadParameter("a scheduled PID is built for racecar only")
    model_list = split_list(models)
    if not model_list or (unknown := [m for m in model_list if m not in ("gp-narx", "msgp")]):
        raise typer.BadParameter(f"unknown models '{models}' (known: gp-narx, msgp)")
    if plant == "racecar" and model_list != ["gp-narx"]:
        raise typer.BadParameter("on racecar PILCO-PID runs on gp-narx only")
    if plant == "racecar":
        if "pilco-pid" not in method_list:
            raise typer.BadParameter(
                "on racecar bayes-opt gets PILCO-PID's interaction time: add pilco-pid"
            )
        check_runner(runner)
        check_tracking()
        use_prefect()
        from pipelines.flows.bench_racecar import run_benchmark as run_racecar

        try:
            tracked = run_racecar(
                parse_seeds(seeds), str(json_path), iterations, runner=runner,  # type: ignore[arg-type]
                workers=workers, resume=resume, methods=tuple(method_list),
                controllers=tuple(controllers),
            )  # fmt: skip
        except DataError as error:
            fail(error)
        for entry in tracked["summary"]:
            rms = entry["lateral_rms_mean"]
            console.print(
                f"racecar {entry['method']} ({entry['controller']}): {entry['successes']}/"
                f"{entry['seeds']} seeds drove 3 laps without leaving the track"
                + (f", lateral RMS {rms:.2f} m" if rms is not None else "")
                + f"; interaction s {entry['interaction_seconds_mean']:.1f} "
                f"({entry['interaction_seconds_std']:.1f})",
                highlight=False, soft_wrap=True,
            )  # fmt: skip
        console.print(f"wrote {json_path} and its figures; runs in MLflow", highlight=False)
        return
    _check_pilco_plant(plant)
    check_runner(runner)
    check_tracking()
    use_prefect()
    from pipelines.flows.bench_pilco_pid import run_benchmark

    try:
        result = run_benchmark(
            plant, parse_seeds(seeds), str(json_path), str(store), method_list, iterations,
            runner=runner, workers=workers, resume=resume, models=model_list,  # type: ignore[arg-type]
        )  # fmt: skip
    except DataError as error:  # a partial file of another configuration to resume
        fail(error)
    for entry in result["summary"]:
        label = entry["method"] + (f" ({entry['model']})" if entry["model"] else "")
        console.print(
            f"{label}: {entry['successes']}/{entry['seeds']} seeds succeeded; over all "
            f"seeds (a failure with its budget) rollouts {entry['rollouts_mean']:.1f} "
            f"({entry['rollouts_std']:.1f}), interaction s {entry['interaction_seconds_mean']:.1f} "
            f"({entry['interaction_seconds_std']:.1f})",
            highlight=False, soft_wrap=True,
        )  # fmt: skip
    console.print(f"wrote {json_path} and figures; runs in MLflow", soft_wrap=True)


def _ddopg_seeds(text: str) -> list[int]:
    """A count N means the first N of the thesis' seeds; a list names them."""
    from pipelines.flows.ddopg_variants import THESIS_SEEDS

    if "," in text:
        return parse_seeds(text)
    try:
        count = int(text)
    except ValueError as error:
        raise typer.BadParameter(f"'{text}' is not a count or a comma-separated list") from error
    if not 1 <= count <= len(THESIS_SEEDS):
        raise typer.BadParameter(f"a seed count must be 1..{len(THESIS_SEEDS)}, got {count}")
    return list(THESIS_SEEDS[:count])


@bench_app.command("ddopg")
def bench_ddopg_command(
    envs: Annotated[
        str, typer.Option(help="Comma-separated: cartpole, mountaincar, swimmer, cartpole-lag.")
    ] = "cartpole",
    algos: Annotated[
        str,
        typer.Option(
            help="Comma-separated: ddopg, reinforce, ppo, trpo, ppo\\[tuned], trpo\\[tuned], "
            "ddopg\\[key=value,...], ppo\\[key=value,...], trpo\\[key=value,...]."
        ),
    ] = "ddopg,reinforce,ppo",
    seeds: Annotated[
        str, typer.Option(help="A count N (the first N thesis seeds) or a list '404,931'.")
    ] = "10",
    steps: Annotated[int, typer.Option(help="Environment steps per run.")] = 25_000,
    ablation: Annotated[
        str | None,
        typer.Option(
            help="nmax, sigma or temperature: the thesis' ablation on cartpole "
            "(replaces --envs and --algos)."
        ),
    ] = None,
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/ddopg.json"
    ),
    runner: RunnerOption = "sequential",
    workers: WorkersOption = 2,
    resume: ResumeOption = False,
) -> None:
    """DD-OPG against REINFORCE and SB3 PPO on the same step budget: steps to a return of 95
    on cartpole, final returns, learning curves; JSON, markdown, figures, MLflow runs."""
    from pipelines.flows.ddopg_variants import ABLATIONS, check_algorithms
    from policies.environments import make_env

    if ablation is not None:
        if ablation not in ABLATIONS:
            raise typer.BadParameter(
                f"unknown ablation '{ablation}' (known: {', '.join(ABLATIONS)})"
            )
        env_list, algo_list = ["cartpole"], ABLATIONS[ablation]
    else:
        env_list, algo_list = split_list(envs), split_list(algos)
    try:
        for name in env_list:
            make_env(name)
        check_algorithms(algo_list, env_list)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from error
    if steps < 1:
        raise typer.BadParameter(f"--steps must be positive, got {steps}")
    check_runner(runner)
    check_tracking()
    use_prefect()
    # Prefect after its API is known
    from pipelines.flows.bench_ddopg import ratio_lines, run_benchmark

    try:
        result = run_benchmark(
            env_list, algo_list, _ddopg_seeds(seeds), steps, str(json_path), resume,
            runner=runner, workers=workers,  # type: ignore[arg-type]
        )  # fmt: skip
    except DataError as error:  # a partial file of another configuration to resume
        fail(error)
    for entry in result["summary"]:
        extra = (
            f", steps to 95: median {entry['eval_steps_to_95_median']:.0f} "
            f"({entry['eval_reached_95']}/{entry['seeds']} reached; the others count as the "
            f"budget; training episodes: median {entry['steps_to_95_median']:.0f})"
            if "eval_steps_to_95_median" in entry
            else ""
        )
        if entry.get("eval_steps_to_95_median_started_below") is not None:
            extra += (
                f"; over the {entry['eval_seeds_started_below_95']} seeds that started below "
                f"95: median {entry['eval_steps_to_95_median_started_below']:.0f}"
            )
        console.print(
            f"{entry['env']} {escape(entry['algo'])}: evaluation return "
            f"{entry['eval_final_return_mean']:.1f} +/- {entry['eval_final_return_std']:.1f} "
            f"(training episodes {entry['final_return_mean']:.1f}){extra}",
            highlight=False,
        )
    if lines := ratio_lines(result["summary"]).strip():
        console.print(lines, highlight=False, soft_wrap=True)
    console.print(f"wrote {json_path}, its .md and figures; runs in MLflow", soft_wrap=True)
