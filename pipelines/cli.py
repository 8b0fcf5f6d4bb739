"""The ``deft`` command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from pipelines.config import CATALOG, DEFAULT_STORE, RAW_DATA, apply_prefect_defaults
from sysid.data import DataError, list_datasets, load_catalog
from sysid.data.store import read_description

app = typer.Typer(
    help="Deft: system identification and data-efficient RL workbench.", no_args_is_help=True
)
datasets_app = typer.Typer(help="Inspect the datasets in a Parquet store.", no_args_is_help=True)
app.add_typer(datasets_app, name="datasets")
console = Console()
errors = Console(stderr=True)

StoreOption = Annotated[Path, typer.Option("--store", help="Parquet store folder.")]


def _fail(error: Exception) -> None:
    errors.print(f"[bold red]error:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


def _split_list(text: str | None) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()] if text else []


def _csv_entry(
    path: Path,
    inputs: list[str],
    outputs: list[str],
    dt: float,
    units: list[str],
    time: str | None,
    test_fraction: float,
    history: int,
) -> dict[str, Any]:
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
    entry: dict[str, Any] = {
        "file": str(path),
        "channels": channels,
        "dt": dt,
        "split": {"test_fraction": test_fraction},
        "history": {"u": history, "y": history},
        "description": f"{path.name} (deft ingest --csv)",
    }
    if time:
        entry["time"] = time
    return entry


def run_ingest(entries: dict[str, dict[str, Any]], store: Path, raw_root: Path = RAW_DATA) -> None:
    """Run the ingest flow and print its manifest; exit 1 when any dataset failed."""
    apply_prefect_defaults()
    from pipelines.ingest import IngestFailed, ingest  # imports Prefect: keep `--help` fast
    from pipelines.tables import manifest_table

    try:
        with console.status(f"Ingesting {len(entries)} dataset(s) into {store}"):
            manifest = ingest(entries, str(store), str(raw_root))
    except IngestFailed as error:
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
    units: Annotated[str | None, typer.Option(help="--csv units, e.g. 'volt=V,temp=degC'.")] = None,
    time: Annotated[
        str | None, typer.Option(help="--csv time column (s), checked against --dt.")
    ] = None,
    test_fraction: Annotated[float, typer.Option(help="--csv: last fraction as test data.")] = 0.0,
    history: Annotated[int, typer.Option(help="--csv NARX history L_u = L_y.")] = 2,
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
        if dt is None or not outputs:
            raise typer.BadParameter("--csv needs --outputs and --dt (and usually --inputs)")
        entries = {
            name: _csv_entry(
                csv.absolute(),
                _split_list(inputs),
                _split_list(outputs),
                dt,
                _split_list(units),
                time,
                test_fraction,
                history,
            )
        }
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


@bench_app.command("sysid")
def bench_sysid(
    datasets: Annotated[
        str, typer.Option(help="Comma-separated names, or a group: real, synthetic, all.")
    ] = "real",
    models: Annotated[
        str, typer.Option(help="Comma-separated: arx, gp-narx, msgp, prssm.")
    ] = "arx,gp-narx,msgp",
    seeds: Annotated[str, typer.Option(help="A count N (seeds 1..N) or a list '1,2,3'.")] = "5",
    json_path: Annotated[Path, typer.Option("--json", help="Output JSON file.")] = Path(
        "bench/sysid.json"
    ),
    workers: Annotated[int, typer.Option(help="Parallel processes (one torch thread each).")] = 1,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """Train and free-simulate models over datasets and seeds; write JSON, markdown and HTML."""
    from pipelines.bench_sysid import markdown_table, run_benchmark
    from sysid.data import read_dataset
    from sysid.models import MODEL_NAMES

    names = [n for part in _split_list(datasets) for n in DATASET_GROUPS.get(part, [part])]
    model_names = _split_list(models)
    if unknown := [m for m in model_names if m not in MODEL_NAMES]:
        raise typer.BadParameter(f"unknown models {unknown} (known: {', '.join(MODEL_NAMES)})")
    seed_list = parse_seeds(seeds)
    try:
        catalog = load_catalog(CATALOG)
        if missing := [n for n in names if n not in list_datasets(store)]:
            if unknown_names := [n for n in missing if n not in catalog]:
                raise DataError(CATALOG, f"no datasets {unknown_names} in the store or catalog")
            run_ingest({n: catalog[n] for n in missing}, store)
        loaded = [read_dataset(store, n) for n in names]
    except DataError as error:
        _fail(error)
    with console.status("benchmark") as status:
        result = run_benchmark(
            loaded,
            model_names,
            seed_list,
            json_path,
            workers=workers,
            progress=lambda text: status.update(f"benchmark: {text}"),
        )
    console.print(markdown_table(result["summary"]), soft_wrap=True, markup=False)
    console.print(f"wrote {json_path}, {json_path.with_suffix('.md')} and figures", soft_wrap=True)


@app.command("demo")
def demo(store: StoreOption = DEFAULT_STORE) -> None:
    """The main job on embedded defaults: ingest the whole catalog, print a summary."""
    try:
        entries = load_catalog(CATALOG)
    except DataError as error:
        _fail(error)
    run_ingest(entries, store)
    datasets_list(store)


def main() -> None:
    """Entry point of the ``deft`` script."""
    app(prog_name="deft")


if __name__ == "__main__":
    main()
