"""``deft ingest``, ``deft datasets`` and ``deft bag``: data into the Parquet store, and what
it holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pipelines.cli.common import StoreOption, app, console, fail, split_list, use_prefect
from pipelines.runtime.config import CATALOG, DEFAULT_STORE, RAW_DATA
from sysid.data import DataError, list_datasets, load_catalog
from sysid.data.raw import header
from sysid.data.store import read_description

datasets_app = typer.Typer(help="Inspect the datasets in a Parquet store.", no_args_is_help=True)


app.add_typer(datasets_app, name="datasets")


def _history(text: str) -> tuple[int, int]:
    """``"L"`` or ``"L_u,L_y"``."""
    try:
        values = [int(v) for v in split_list(text)]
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
    use_prefect()
    from pipelines.flows.ingest import IngestFailed, ingest  # imports Prefect: keep `--help` fast
    from pipelines.reports.tables import manifest_table

    try:
        with console.status(f"Ingesting {len(entries)} dataset(s) into {store}"):
            manifest = ingest(entries, str(store), str(raw_root))
    except IngestFailed as error:
        failed = [row["error"] for row in error.manifest if row["status"] == "failed"]
        if len(error.manifest) == 1:  # its error names the file and the problem
            fail(RuntimeError(failed[0]))
        console.print(manifest_table(error.manifest))
        fail(error)
    except DataError as error:
        fail(error)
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
            csv.absolute(), split_list(inputs), split_list(outputs), dt or 1.0,
            split_list(units), time, test_fraction, _history(history),
        )  # fmt: skip
        entries = {name: entry | ({"period_known": False} if period_unknown else {})}
    else:
        try:
            known = load_catalog(catalog)
        except DataError as error:
            fail(error)
        if unknown := [n for n in names or [] if n not in known]:
            fail(DataError(catalog, f"no catalog entries {unknown} (known: {', '.join(known)})"))
        entries = known if all_ else {n: known[n] for n in names or []}
    run_ingest(entries, store, catalog.parent / "raw")


@datasets_app.command("list")
def datasets_list(store: StoreOption = DEFAULT_STORE) -> None:
    """Table of the datasets in the store."""
    from pipelines.reports.tables import datasets_table

    names = list_datasets(store)
    if not names:
        console.print(f"no datasets in {store}; run `deft ingest --all`")
        return
    try:
        console.print(datasets_table([read_description(store, n) for n in names]))
    except DataError as error:
        fail(error)


@datasets_app.command("show")
def datasets_show(name: str, store: StoreOption = DEFAULT_STORE) -> None:
    """Channels with units, samples per split, period, experiments, source and sha256."""
    from pipelines.reports.tables import dataset_detail, dataset_summary, sources

    try:
        description = read_description(store, name)
    except DataError as error:
        fail(error)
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

    from pipelines.reports.tables import bag_topic_table
    from pipelines.runtime.files import write_text
    from sysid.data.bag_info import bag_info as read_info

    if scan < 1:
        raise typer.BadParameter("--scan must be at least 1")
    try:
        topics = read_info(bag, scan=scan)
    except DataError as error:
        fail(error)
    for topic in topics:
        console.print(bag_topic_table(topic))
    if json_out is not None:
        write_text(json_out, json.dumps([dataclasses.asdict(t) for t in topics], indent=2))
        console.print(f"wrote {json_out}", highlight=False)
