"""Shared by every command group: the app, its consoles, options and checks."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from pipelines.runtime.config import apply_prefect_defaults

app = typer.Typer(
    help="Deft: system identification and data-efficient RL workbench.", no_args_is_help=True
)
console = Console()
errors = Console(stderr=True)

StoreOption = Annotated[Path, typer.Option("--store", help="Parquet store folder.")]
RunnerOption = Annotated[
    str, typer.Option(help="sequential (this process) or dask (prefect-dask).")
]
WorkersOption = Annotated[int, typer.Option(help="Workers of the local Dask cluster.")]
ResumeOption = Annotated[
    bool,
    typer.Option(
        help="Skip the jobs an interrupted run of the same configuration finished "
        "(their rows are in <json stem>.partial.jsonl)."
    ),
]


def check_plant(plant: str, variants: bool = False) -> None:
    """Refuse an unknown plant, or a variant (:func:`policies.plants.plant_variant`) where
    ``variants`` is off or the plant refuses its parameters, as a usage error."""
    from policies.plants import make_plant

    if not variants and "[" in plant:
        raise typer.BadParameter(
            f"plant '{plant}': variants are for measurements (deft bench plant-model); here "
            "only a plant's name (its datasets and models are named after it)"
        )
    try:
        make_plant(plant)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None


def check_runner(runner: str) -> None:
    """Refuse a runner other than ``sequential`` or ``dask``."""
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


def fail(error: Exception) -> None:
    """Print ``error`` as one red line and exit with status 1."""
    errors.print(f"[bold red]error:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


def use_prefect() -> None:
    """Prefect's defaults, and an API to run flows against (the local server if needed);
    a SIGTERM during a flow run starts the grace period at once
    (:func:`pipelines.runtime.processes.bridge_prefect_sigterm`)."""
    apply_prefect_defaults()
    from pipelines.runtime.prefect_server import PrefectServerError, ensure_prefect_api

    try:
        ensure_prefect_api(lambda line: console.print(line, highlight=False))
    except PrefectServerError as error:
        fail(error)
    from pipelines.runtime.processes import bridge_prefect_sigterm

    bridge_prefect_sigterm()  # Prefect reads the API URL on import: only now


def split_list(text: str | None) -> list[str]:
    """``"a, b[x=1,y=2],"`` -> ``["a", "b[x=1,y=2]"]``: split at the commas outside
    ``[...]`` (a variant's settings)."""
    names, depth, current = [], 0, ""
    for char in text or "":
        depth += {"[": 1, "]": -1}.get(char, 0)
        if char == "," and depth == 0:
            names.append(current.strip())
            current = ""
        else:
            current += char
    names.append(current.strip())
    return [n for n in names if n]


def parse_seeds(text: str) -> list[int]:
    """``5`` means seeds 1..5; ``1,2,3`` lists them."""
    try:
        if "," not in text:
            return list(range(1, int(text) + 1))
        return [int(s) for s in split_list(text)]
    except ValueError as error:
        raise typer.BadParameter(f"'{text}' is not a count or a comma-separated list") from error


def check_tracking() -> None:
    """Fail before any work when the tracking store is unreachable or misconfigured."""
    from pipelines.tracking.store import TrackingError, check_tracking_store, tracking_uri

    try:
        check_tracking_store(tracking_uri())
    except TrackingError as error:
        fail(error)
