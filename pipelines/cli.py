"""The ``deft`` command line."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from pipelines.config import CATALOG, DEFAULT_STORE, RAW_DATA, apply_prefect_defaults, debugging
from sysid.data import DataError, list_datasets, load_catalog
from sysid.data.raw import header
from sysid.data.store import read_description

app = typer.Typer(
    help="Deft: system identification and data-efficient RL workbench.", no_args_is_help=True
)
datasets_app = typer.Typer(help="Inspect the datasets in a Parquet store.", no_args_is_help=True)
app.add_typer(datasets_app, name="datasets")
console = Console()
errors = Console(stderr=True)

StoreOption = Annotated[Path, typer.Option("--store", help="Parquet store folder.")]
RunnerOption = Annotated[
    str, typer.Option(help="sequential (this process) or dask (prefect-dask).")
]
WorkersOption = Annotated[int, typer.Option(help="Workers of the local Dask cluster.")]


def _check_runner(runner: str) -> None:
    if runner not in ("sequential", "dask"):
        raise typer.BadParameter(f"unknown runner '{runner}' (known: sequential, dask)")


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help="Show tracebacks and Prefect's run logs.")
    ] = False,
    verbose: Annotated[
        bool, typer.Option("--verbose", help="Show MLflow's registration messages.")
    ] = False,
) -> None:
    if debug:
        os.environ["DEFT_DEBUG"] = "1"
    if verbose:
        os.environ["DEFT_VERBOSE"] = "1"


def _fail(error: Exception) -> None:
    errors.print(f"[bold red]error:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


def _use_prefect() -> None:
    """Prefect's defaults, and an API to run flows against (the local server if needed)."""
    apply_prefect_defaults()
    from pipelines.prefect_server import PrefectServerError, ensure_prefect_api

    try:
        ensure_prefect_api(lambda line: console.print(line, highlight=False))
    except PrefectServerError as error:
        _fail(error)


def _split_list(text: str | None) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()] if text else []


def _history(text: str) -> tuple[int, int]:
    """``"L"`` or ``"L_u,L_y"``."""
    try:
        values = [int(v) for v in _split_list(text)]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or min(values) < 1:
        raise typer.BadParameter(
            f"'{text}' is not L or L_u,L_y (positive integers)", param_hint="--history"
        )
    return (values[0], values[-1])


def _csv_entry(
    path: Path,
    inputs: list[str],
    outputs: list[str],
    dt: float,
    units: list[str],
    time: str | None,
    test_fraction: float,
    history: tuple[int, int],
) -> dict[str, Any]:
    if not dt > 0:
        raise typer.BadParameter(f"must be positive seconds, got {dt}", param_hint="--dt")
    if not 0 <= test_fraction < 1:
        raise typer.BadParameter(
            f"must be in [0, 1), got {test_fraction}", param_hint="--test-fraction"
        )
    unit_of = {}
    for item in units:
        column, sep, unit = item.partition("=")
        if not sep:
            raise typer.BadParameter(f"'{item}' is not COLUMN=UNIT", param_hint="--units")
        unit_of[column] = unit
    if unknown := set(unit_of) - set(inputs) - set(outputs):
        raise typer.BadParameter(
            f"units for unknown columns {sorted(unknown)}", param_hint="--units"
        )
    channels = {f"u.{c}": {"column": c, "unit": unit_of.get(c, "a.u.")} for c in inputs}
    channels |= {f"y.{c}": {"column": c, "unit": unit_of.get(c, "a.u.")} for c in outputs}
    if time is None:  # a column named t or time that is no channel is the time, checked
        columns = header(path)
        found = [c for c in ("t", "time") if c in columns and c not in inputs + outputs]
        if len(found) > 1:
            raise typer.BadParameter(
                f"{path} has columns 't' and 'time': name the time column", param_hint="--time"
            )
        time = found[0] if found else None
    entry: dict[str, Any] = {
        "file": str(path),
        "channels": channels,
        "dt": dt,
        "split": {"test_fraction": test_fraction},
        "history": {"u": history[0], "y": history[1]},
        "description": f"{path.name} (deft ingest --csv)",
    }
    if time:
        entry["time"] = time
    return entry


def run_ingest(entries: dict[str, dict[str, Any]], store: Path, raw_root: Path = RAW_DATA) -> None:
    """Run the ingest flow and print its manifest; exit 1 when any dataset failed."""
    _use_prefect()
    from pipelines.ingest import IngestFailed, ingest  # imports Prefect: keep `--help` fast
    from pipelines.tables import manifest_table

    try:
        with console.status(f"Ingesting {len(entries)} dataset(s) into {store}"):
            manifest = ingest(entries, str(store), str(raw_root))
    except IngestFailed as error:
        failed = [row["error"] for row in error.manifest if row["status"] == "failed"]
        if len(error.manifest) == 1:  # its error names the file and the problem
            _fail(RuntimeError(failed[0]))
        console.print(manifest_table(error.manifest))
        _fail(error)
    except DataError as error:
        _fail(error)
    console.print(manifest_table(manifest))


@app.command("ingest")
def ingest_command(
    names: Annotated[list[str] | None, typer.Argument(help="Catalog datasets to ingest.")] = None,
    all_: Annotated[bool, typer.Option("--all", help="Ingest every catalog entry.")] = False,
    store: StoreOption = DEFAULT_STORE,
    catalog: Annotated[Path, typer.Option(help="Catalog file.")] = CATALOG,
    bag: Annotated[
        Path | None, typer.Option(help="ROS1 .bag, ROS2 .mcap or ROS2 bag folder.")
    ] = None,
    mapping: Annotated[
        Path | None, typer.Option(help="Topic/field mapping YAML for --bag.")
    ] = None,
    csv: Annotated[
        Path | None, typer.Option(help="CSV (or .parquet, .dat) file, one column per channel.")
    ] = None,
    inputs: Annotated[
        str | None, typer.Option(help="--csv input columns, comma-separated.")
    ] = None,
    outputs: Annotated[
        str | None, typer.Option(help="--csv output columns, comma-separated.")
    ] = None,
    dt: Annotated[float | None, typer.Option(help="--csv sampling period in seconds.")] = None,
    period_unknown: Annotated[
        bool,
        typer.Option(help="--csv: the source gives no period; t counts samples (dt = 1)."),
    ] = False,
    units: Annotated[str | None, typer.Option(help="--csv units, e.g. 'volt=V,temp=degC'.")] = None,
    time: Annotated[
        str | None,
        typer.Option(
            help="--csv time column (s), checked against --dt. Default: a column named 't' "
            "or 'time' that is no channel (none for headerless .dat tables)."
        ),
    ] = None,
    test_fraction: Annotated[
        float, typer.Option(help="--csv: the last fraction becomes test data (0: none).")
    ] = 0.3,
    history: Annotated[
        str, typer.Option(help="--csv NARX history: 'L' (L_u = L_y) or 'L_u,L_y'.")
    ] = "2",
    name: Annotated[str | None, typer.Option(help="Dataset name for --bag or --csv.")] = None,
) -> None:
    """Ingest catalog datasets, a ROS bag or a CSV file into the Parquet store."""
    modes = [bool(names), all_, bag is not None, csv is not None]
    if sum(modes) != 1:
        raise typer.BadParameter("give exactly one of NAME..., --all, --bag or --csv")
    if (bag is not None or csv is not None) and not name:
        raise typer.BadParameter("--bag and --csv need --name")
    if bag is not None and name:
        if mapping is None:
            raise typer.BadParameter("--bag needs --mapping")
        entries = {name: {"bag": str(bag.absolute()), "mapping": str(mapping.absolute())}}
    elif csv is not None and name:
        if (dt is None) == (not period_unknown) or not outputs:
            raise typer.BadParameter(
                "--csv needs --outputs and one of --dt or --period-unknown (and usually --inputs)"
            )
        entry = _csv_entry(
            csv.absolute(), _split_list(inputs), _split_list(outputs), dt or 1.0,
            _split_list(units), time, test_fraction, _history(history),
        )  # fmt: skip
        entries = {name: entry | ({"period_known": False} if period_unknown else {})}
    else:
        try:
            known = load_catalog(catalog)
        except DataError as error:
            _fail(error)
        if unknown := [n for n in names or [] if n not in known]:
            _fail(DataError(catalog, f"no catalog entries {unknown} (known: {', '.join(known)})"))
        entries = known if all_ else {n: known[n] for n in names or []}
    run_ingest(entries, store, catalog.parent / "raw")


@datasets_app.command("list")
def datasets_list(store: StoreOption = DEFAULT_STORE) -> None:
    """Table of the datasets in the store."""
    from pipelines.tables import datasets_table

    names = list_datasets(store)
    if not names:
        console.print(f"no datasets in {store}; run `deft ingest --all`")
        return
    try:
        console.print(datasets_table([read_description(store, n) for n in names]))
    except DataError as error:
        _fail(error)


@datasets_app.command("show")
def datasets_show(name: str, store: StoreOption = DEFAULT_STORE) -> None:
    """Channels with units, samples per split, period, experiments, source and sha256."""
    from pipelines.tables import dataset_detail, dataset_summary, sources

    try:
        description = read_description(store, name)
    except DataError as error:
        _fail(error)
    for line in dataset_summary(description):
        console.print(line, soft_wrap=True, highlight=False, markup=False)
    for table in dataset_detail(description):
        console.print(table)
    for line in sources(description):
        console.print(line, soft_wrap=True, highlight=False, markup=False)


bag_app = typer.Typer(help="Inspect ROS bags before writing a mapping.", no_args_is_help=True)
app.add_typer(bag_app, name="bag")


@bag_app.command("info")
def bag_info(
    bag: Annotated[Path, typer.Argument(help="ROS1 .bag, ROS2 .mcap or ROS2 bag folder.")],
    scan: Annotated[int, typer.Option(help="Messages per topic read for fields.")] = 1000,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the listing as JSON.")
    ] = None,
) -> None:
    """Topics, message types, counts and rates, and every numeric field path a mapping can
    name (with the first values and their spread over the messages read)."""
    import dataclasses
    import json

    from pipelines.files import write_text
    from pipelines.tables import bag_topic_table
    from sysid.data.bag_info import bag_info as read_info

    if scan < 1:
        raise typer.BadParameter("--scan must be at least 1")
    try:
        topics = read_info(bag, scan=scan)
    except DataError as error:
        _fail(error)
    for topic in topics:
        console.print(bag_topic_table(topic))
    if json_out is not None:
        write_text(json_out, json.dumps([dataclasses.asdict(t) for t in topics], indent=2))
        console.print(f"wrote {json_out}", highlight=False)


bench_app = typer.Typer(help="Benchmarks that print and write JSON.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")

DATASET_GROUPS = {
    "real": ["actuator", "ballbeam", "drive", "furnace", "dryer"],
    "synthetic": [f"synthetic{k}" for k in range(1, 6)],
}
DATASET_GROUPS["all"] = DATASET_GROUPS["real"] + DATASET_GROUPS["synthetic"]


def parse_seeds(text: str) -> list[int]:
    """``5`` means seeds 1..5; ``1,2,3`` lists them."""
    try:
        if "," not in text:
            return list(range(1, int(text) + 1))
        return [int(s) for s in _split_list(text)]
    except ValueError as error:
        raise typer.BadParameter(f"'{text}' is not a count or a comma-separated list") from error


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


def _check_tracking() -> None:
    from pipelines.tracking import TrackingError, check_tracking_store, tracking_uri

    try:
        check_tracking_store(tracking_uri())
    except TrackingError as error:
        _fail(error)


ResumeOption = Annotated[
    bool,
    typer.Option(
        help="Skip the jobs an interrupted run of the same configuration finished "
        "(their rows are in <json stem>.partial.jsonl)."
    ),
]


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
    names = [n for part in _split_list(datasets) for n in DATASET_GROUPS.get(part, [part])]
    model_names = _split_list(models)
    _check_models(model_names)
    _check_runner(runner)
    seed_list = parse_seeds(seeds)
    _check_tracking()
    from pipelines.preflight import require_test_data

    try:
        _ensure_datasets(names, store)
        require_test_data(store, names)
    except DataError as error:
        _fail(error)
    _use_prefect()
    from pipelines.bench_sysid import benchmark_markdown, run_benchmark

    try:
        result = run_benchmark(
            names, model_names, seed_list, json_path, store,
            runner=runner,  # type: ignore[arg-type]
            workers=workers, dask_address=dask_address, resume=resume,
        )  # fmt: skip
    except DataError as error:  # a partial file of another configuration to resume
        _fail(error)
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
    from pipelines.bench_speed import DATASET, NAMES, NEEDS_DATASET, bench_speed, speed_table

    names = _split_list(only) or list(NAMES)
    if unknown := [n for n in names if n not in NAMES]:
        raise typer.BadParameter(f"unknown cases {unknown} (known: {', '.join(NAMES)})")
    if repeats < 1:
        raise typer.BadParameter(f"--repeats must be positive, got {repeats}")
    if device == "cuda":
        import torch

        seen = "" if torch.cuda.is_available() else "; torch sees no CUDA device either"
        _fail(RuntimeError(f"--device cuda: the models do not run on a device yet{seen}"))
    if device != "cpu":
        raise typer.BadParameter(f"unknown device '{device}' (known: cpu)")
    _check_tracking()
    if set(names) & set(NEEDS_DATASET):
        try:
            _ensure_datasets([DATASET], store)
        except DataError as error:
            _fail(error)
    result = bench_speed(names, repeats, store, json_path)
    console.print(speed_table(result["rows"]))
    console.print(
        f"wrote {json_path} and {json_path.with_suffix('.html')}; MLflow run {result['run_id']}",
        soft_wrap=True, highlight=False,
    )  # fmt: skip


def _check_pilco_plant(plant: str) -> None:
    """Refuse a plant that is unknown or has no PILCO-PID problem."""
    from policies.pilco_pid import default_config
    from policies.plants import PLANTS

    if plant not in PLANTS:
        raise typer.BadParameter(f"unknown plant '{plant}' (known: {', '.join(PLANTS)})")
    try:
        default_config(plant)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None


@bench_app.command("plant-model")
def bench_plant_model_command(
    plants: Annotated[str, typer.Option(help="Comma-separated PILCO-PID plants.")] = (
        "cartpole-lag,cartpole-latent"
    ),
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/plant-model.json"
    ),
) -> None:
    """PILCO-PID's GP-NARX, fitted on a plant's white-noise rollouts: its one-step against
    its free-simulation error on held-out ones; JSON, HTML figure, an MLflow run."""
    from pipelines.bench_plant_model import bench_plant_model, errors_table

    plant_list = _split_list(plants)
    for plant in plant_list:
        _check_pilco_plant(plant)
    _check_tracking()
    result = bench_plant_model(plant_list, parse_seeds(seeds), json_path)
    console.print(errors_table(result["summary"]))
    console.print(
        f"wrote {json_path} and {json_path.with_suffix('.html')}; MLflow run {result['run_id']}",
        soft_wrap=True, highlight=False,
    )  # fmt: skip


@bench_app.command("pilco-pid")
def bench_pilco_pid_command(
    plant: Annotated[
        str,
        typer.Option(help="cartpole-lag, cartpole-latent, inverted-pendulum, double-integrator."),
    ] = ("cartpole-lag"),
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    methods: Annotated[str, typer.Option(help="Comma-separated: pilco-pid, bayes-opt.")] = (
        "pilco-pid,bayes-opt"
    ),
    iterations: Annotated[
        int, typer.Option(help="Policy iterations after the random rollouts.")
    ] = 8,
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/pilco-pid.json"
    ),
    runner: RunnerOption = "sequential",
    workers: WorkersOption = 2,
    store: StoreOption = DEFAULT_STORE,
    resume: ResumeOption = False,
) -> None:
    """PILCO-PID and Bayesian optimization from zero gains per seed: rollouts and interaction
    time to success, final cost and gains; JSON, figures, MLflow runs."""
    _check_pilco_plant(plant)
    method_list = _split_list(methods)
    if unknown := [m for m in method_list if m not in ("pilco-pid", "bayes-opt")]:
        raise typer.BadParameter(f"unknown methods {unknown} (known: pilco-pid, bayes-opt)")
    _check_runner(runner)
    _check_tracking()
    _use_prefect()
    from pipelines.bench_pilco_pid import run_benchmark

    try:
        result = run_benchmark(
            plant, parse_seeds(seeds), str(json_path), str(store), method_list, iterations,
            runner=runner, workers=workers, resume=resume,  # type: ignore[arg-type]
        )  # fmt: skip
    except DataError as error:  # a partial file of another configuration to resume
        _fail(error)
    for entry in result["summary"]:
        console.print(
            f"{entry['method']}: {entry['successes']}/{entry['seeds']} seeds succeeded; over all "
            f"seeds (a failure with its budget) rollouts {entry['rollouts_mean']:.1f} "
            f"({entry['rollouts_std']:.1f}), interaction s {entry['interaction_seconds_mean']:.1f} "
            f"({entry['interaction_seconds_std']:.1f})",
            highlight=False, soft_wrap=True,
        )  # fmt: skip
    console.print(f"wrote {json_path} and figures; runs in MLflow", soft_wrap=True)


@app.command("tune-pid")
def tune_pid_command(
    model_uri: Annotated[
        str,
        typer.Option(
            help="A registered dynamics model, e.g. models:/cartpole-lag-gp-narx@champion, or "
            "a gp-narx or msgp that 'deft bench sysid' trained on the plant's rollouts, e.g. "
            "models:/cartpole-lag-pilco-pid-seed1-msgp@champion."
        ),
    ],
    plant: Annotated[
        str, typer.Option(help="The plant the model was trained on.")
    ] = "cartpole-lag",
    iterations: Annotated[int, typer.Option(help="Policy iterations.")] = 8,
    seed: Annotated[int, typer.Option(help="Seeds the plant and the GP.")] = 0,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """PILCO-PID from a registered dynamics model and the rollouts it was trained on (no
    random rollouts); registers each iteration's models."""
    from policies.plants import PLANTS

    if plant not in PLANTS:
        raise typer.BadParameter(f"unknown plant '{plant}' (known: {', '.join(PLANTS)})")
    _check_tracking()
    _use_prefect()
    from pipelines.tune_pid import tune_pid

    try:
        outcome = tune_pid(plant, model_uri, str(store), iterations, seed)
    except (ValueError, DataError) as error:
        _fail(error)
    console.print(
        f"{'balanced' if outcome['success'] else 'not balanced'} after {outcome['iterations']} "
        f"iteration(s), {outcome['interaction_seconds']:.1f} s on the plant; gains "
        f"{ {k: round(v, 4) for k, v in outcome['final_gains'].items()} }",
        highlight=False,
    )


def _ddopg_seeds(text: str) -> list[int]:
    """A count N means the first N of the thesis' seeds; a list names them."""
    from pipelines.ddopg_variants import THESIS_SEEDS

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
        str, typer.Option(help="Comma-separated: ddopg, reinforce, ppo, ddopg\\[key=value,...].")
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
    resume: ResumeOption = False,
) -> None:
    """DD-OPG against REINFORCE and SB3 PPO on the same step budget: steps to a return of 95
    on cartpole, final returns, learning curves; JSON, markdown, figures, MLflow runs."""
    from pipelines.ddopg_variants import ABLATIONS, check_algorithms, split_algorithms
    from policies.environments import make_env

    if ablation is not None:
        if ablation not in ABLATIONS:
            raise typer.BadParameter(
                f"unknown ablation '{ablation}' (known: {', '.join(ABLATIONS)})"
            )
        env_list, algo_list = ["cartpole"], ABLATIONS[ablation]
    else:
        env_list, algo_list = _split_list(envs), split_algorithms(algos)
    try:
        for name in env_list:
            make_env(name)
        check_algorithms(algo_list)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from error
    if steps < 1:
        raise typer.BadParameter(f"--steps must be positive, got {steps}")
    _check_tracking()
    _use_prefect()
    from pipelines.bench_ddopg import bench_ddopg  # Prefect after its API is known

    try:
        result = bench_ddopg(
            env_list, algo_list, _ddopg_seeds(seeds), steps, str(json_path), resume
        )
    except DataError as error:  # a partial file of another configuration to resume
        _fail(error)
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
    console.print(f"wrote {json_path}, its .md and figures; runs in MLflow", soft_wrap=True)


@app.command("ddopg")
def ddopg_command(
    env: Annotated[
        str, typer.Option(help="cartpole, mountaincar, swimmer or cartpole-lag.")
    ] = "cartpole",
    steps: Annotated[int, typer.Option(help="Environment steps to collect.")] = 5_000,
    seed: Annotated[int, typer.Option(help="Seeds the policy and the environment.")] = 0,
    resume: Annotated[
        str | None,
        typer.Option(help="Continue a registered policy, e.g. models:/cartpole-ddopg@latest."),
    ] = None,
) -> None:
    """Train a DD-OPG policy (or resume a registered one with all its stored trajectories);
    registers it as <env>-ddopg (models:/<env>-ddopg@latest is the newest version)."""
    _check_tracking()
    _use_prefect()
    from pipelines.train_ddopg import train_ddopg

    try:
        outcome = train_ddopg(env, steps, seed, resume)
    except ValueError as error:
        _fail(error)
    console.print(
        f"{env}: first return {outcome['first_return']:.1f}, final return "
        f"{outcome['final_return']:.1f} after {outcome['env_steps']} steps "
        f"({outcome['total_env_steps']} in all, {outcome['trajectories']} trajectories); "
        f"registered {outcome['registered']}{' (champion)' if outcome['champion'] else ''}",
        highlight=False,
        soft_wrap=True,
    )


models_app = typer.Typer(help="Dynamics models in the MLflow registry.", no_args_is_help=True)
app.add_typer(models_app, name="models")

DEMO_DATASETS = ["actuator", "dryer"]
# a small budget: the demo shows every model family, the benchmark measures them
DEMO_OPTIONS: dict[str, dict[str, Any]] = {"msgp": {"num_steps": 10}, "prssm": {"num_steps": 50}}


@models_app.command("list")
def models_list() -> None:
    """Registered models with their champion version and its test RMSE."""
    _check_tracking()
    from pipelines.registry import champions
    from pipelines.tracking import use_tracking_store

    use_tracking_store()
    found = champions()
    if not found:
        console.print("no champions registered yet; run `deft demo` or `deft bench sysid`")
    for name, version, rmse in found:
        console.print(f"{name}: champion v{version}, test RMSE {rmse:.6g}", highlight=False)


@models_app.command("verify")
def models_verify(
    names: Annotated[list[str] | None, typer.Argument(help="Registered models (all).")] = None,
    store: StoreOption = DEFAULT_STORE,
    rtol: Annotated[float, typer.Option(help="Allowed relative RMSE difference.")] = 1e-6,
) -> None:
    """Load champions through MLflow, predict their test data, compare with the logged RMSE."""
    _check_tracking()
    from pipelines.liveness import mark_stale_runs
    from pipelines.registry import champions, verify_champion
    from pipelines.tracking import use_tracking_store

    use_tracking_store()
    mark_stale_runs()
    failed = False
    for name in names or [n for n, _, _ in champions()]:
        check = verify_champion(name, store)
        ok = check.relative_error <= rtol
        failed |= not ok
        console.print(
            f"{'ok' if ok else 'MISMATCH'} {name} v{check.version}: logged RMSE "
            f"{check.logged_rmse:.10g}, reloaded {check.reproduced_rmse:.10g} "
            f"(relative difference {check.relative_error:.1e})",
            highlight=False, soft_wrap=True,  # one line each: the demo's report lists them
        )  # fmt: skip
    if failed:
        raise typer.Exit(1)


@app.command("ui")
def ui(
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 5000,
) -> None:
    """The MLflow UI on the configured tracking store (embedded SQLite by default)."""
    import subprocess

    from pipelines.tracking import artifact_root, redacted, tracking_uri

    _check_tracking()
    uri = tracking_uri()
    # The store URI (a database's holds its password) goes in the environment, where `ps`
    # does not show it; mlflow hands it to its uvicorn workers the same way.
    env = os.environ | {"MLFLOW_BACKEND_STORE_URI": uri}
    # its job runner (GenAI scorers, a Huey consumer per core) serves nothing of Deft's
    env.setdefault("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")
    if (root := artifact_root(uri)) is not None:
        env["MLFLOW_DEFAULT_ARTIFACT_ROOT"] = root
    # One worker: uvicorn's supervisor kills workers still importing after 5 s on a busy
    # machine, and restarts them forever; one user needs no more.
    command = [
        sys.executable, "-m", "mlflow", "ui", "--host", "127.0.0.1", "--port", str(port),
        "--workers", "1",
    ]  # fmt: skip
    console.print(f"MLflow UI on http://127.0.0.1:{port} ({redacted(uri)}); Ctrl-C stops it")
    server = subprocess.Popen(command, env=env)
    try:
        raise typer.Exit(server.wait())
    except KeyboardInterrupt:  # `main` stops the server and its workers, tree intact
        raise typer.Exit(0) from None


@app.command("serve")
def serve(
    watch: Annotated[Path, typer.Option(help="Folder of catalog *.yaml files to ingest.")] = Path(
        "datasets/incoming"
    ),
    store: StoreOption = DEFAULT_STORE,
    out: Annotated[Path, typer.Option(help="Folder of the benchmark files.")] = Path("bench"),
    ingest_cron: Annotated[str, typer.Option(help="Cron of the watched-folder ingest (UTC).")] = (
        "0 2 * * *"
    ),
    retrain_cron: Annotated[str, typer.Option(help="Cron of champion retraining (UTC).")] = (
        "0 3 * * 0"
    ),
) -> None:
    """Serve the scheduled deployments (nightly ingest, weekly retraining, the benchmark on
    demand) until Ctrl-C; runs show in the Prefect UI of the server at PREFECT_API_URL."""
    _check_tracking()
    if not watch.is_dir():
        _fail(DataError(watch, "watched folder does not exist (create it or pass --watch)"))
    if not os.environ.get("PREFECT_API_URL"):
        # the local server Deft starts runs no scheduler: schedules would never fire
        _fail(
            RuntimeError(
                "deft serve needs a Prefect server with its scheduler: run "
                "`prefect server start` and set PREFECT_API_URL to its /api"
            )
        )
    _use_prefect()
    from pipelines.deployments import serve_deployments

    benchmark = {
        "datasets": DATASET_GROUPS["real"], "models": ["arx", "gp-narx", "msgp"],
        "seeds": parse_seeds("5"),
    }  # fmt: skip
    serve_deployments(
        watch.absolute(), store.absolute(), out.absolute(),
        ingest_cron=ingest_cron, retrain_cron=retrain_cron, benchmark=benchmark,
    )  # fmt: skip


@app.command("demo")
def demo(
    store: StoreOption = DEFAULT_STORE,
    out: Annotated[Path, typer.Option(help="Folder of the report and benchmark files.")] = Path(
        "build/demo"
    ),
) -> None:
    """The main job on embedded defaults: ingest the catalog, train every model family on
    two datasets with a small budget, hand a registered cart-pole model to PILCO-PID, train
    a DD-OPG policy, register everything in MLflow and write a report."""
    import subprocess

    from sysid.models import MODEL_FAMILIES

    _check_tracking()
    try:
        entries = load_catalog(CATALOG)
    except DataError as error:
        _fail(error)
    run_ingest(entries, store)
    datasets_list(store)
    _use_prefect()
    from pipelines.bench_sysid import benchmark_markdown, run_benchmark
    from pipelines.registry import champions
    from pipelines.report import write_report

    out_json = out / "demo.json"
    console.print(f"training {', '.join(MODEL_FAMILIES)} on {', '.join(DEMO_DATASETS)} (seed 1)")
    result = run_benchmark(
        DEMO_DATASETS, list(MODEL_FAMILIES), [1], out_json, store, options=DEMO_OPTIONS
    )
    console.print(benchmark_markdown(result["summary"]), soft_wrap=True, markup=False)
    # a fresh process proves the registered models load without this process' state
    verify = subprocess.run(
        [sys.executable, "-m", "pipelines.cli", "models", "verify", "--store", str(store)],
        capture_output=True,
        text=True,
    )
    checks = verify.stdout.strip().splitlines()
    for line in checks:
        console.print(line, highlight=False, markup=False)
    if verify.returncode != 0:
        errors.print(verify.stderr, markup=False)
        _fail(RuntimeError("a registered champion did not reproduce its logged RMSE"))
    from pipelines.demo import DDOPG_ENV, PLANT, run_policy_stage

    console.print(
        f"policies: PILCO-PID on {PLANT} from a registered GP-NARX, then DD-OPG on {DDOPG_ENV}"
    )
    policy = run_policy_stage(store, out / "demo-policy-figures")
    tuned, ddopg = policy["tuned"], policy["ddopg"]
    console.print(
        f"PILCO-PID from {policy['identified']['model_uri']}: "
        f"{'balanced' if tuned['success'] else 'not balanced'} after {tuned['iterations']} "
        f"iteration(s), registered {tuned['controller']}; balances pushes up to "
        f"{policy['trials']['largest_push']} rad/s",
        highlight=False, soft_wrap=True,
    )  # fmt: skip
    console.print(
        f"DD-OPG on {ddopg['env']}: final return {ddopg['final_return']:.1f} after "
        f"{ddopg['env_steps']} steps, registered {ddopg['registered']}",
        highlight=False, soft_wrap=True,
    )  # fmt: skip
    from datetime import UTC, datetime

    from pipelines.tracking import git_commit, redacted, tracking_uri
    from sysid.data import stored_sha256

    lineage = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "git_commit": git_commit(),
        "tracking_uri": redacted(tracking_uri()), "store": store.absolute(),
        "datasets": {name: stored_sha256(store, name) for name in DEMO_DATASETS},
    }  # fmt: skip
    report = write_report(
        out / "report.html", result, out / "demo-figures", champions(), checks, lineage,
        policy, out / "demo-policy-figures",
    )  # fmt: skip
    console.print(f"report: {report.absolute()}", soft_wrap=True, highlight=False)


def main() -> None:
    """Entry point of the ``deft`` script: Ctrl-C and SIGTERM stop it within seconds, no
    process it started outlives it (:mod:`pipelines.processes`), and an unexpected error is
    one line unless debugging (``--debug``, ``DEFT_DEBUG=1``)."""
    from pipelines import processes

    processes.install_signal_handlers()
    processes.start_watcher()
    code: int | str | None = 0
    try:
        app(prog_name="deft")  # exits with the command's status
    except SystemExit as done:
        code = done.code
    except Exception as error:
        if debugging():  # `--debug` has set it
            raise
        errors.print(
            f"[bold red]error:[/] {escape(type(error).__name__)}: {escape(str(error))} "
            "(`deft --debug ...` shows the traceback)",
            highlight=False, soft_wrap=True,
        )  # fmt: skip
        code = 1
    if (signum := processes.interrupted()) is not None:
        # a training job in a worker thread cannot be interrupted: do not wait for it
        processes.hard_exit(128 + signum)
    processes.finish(code)


if __name__ == "__main__":
    main()
