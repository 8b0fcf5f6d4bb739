"""``deft models``: dynamics models in the MLflow registry."""

from __future__ import annotations

from typing import Annotated

import typer

from pipelines.cli.common import StoreOption, app, check_tracking, console
from pipelines.runtime.config import DEFAULT_STORE

models_app = typer.Typer(help="Dynamics models in the MLflow registry.", no_args_is_help=True)


app.add_typer(models_app, name="models")


@models_app.command("list")
def models_list() -> None:
    """Registered models with their champion version and its test RMSE."""
    check_tracking()
    from pipelines.tracking.registry import champions
    from pipelines.tracking.store import use_tracking_store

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
    check_tracking()
    from pipelines.tracking.liveness import mark_stale_runs
    from pipelines.tracking.registry import champions, verify_champion
    from pipelines.tracking.store import use_tracking_store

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
