"""``deft demo``: the main job on embedded defaults."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from pipelines.cli.common import (
    StoreOption,
    app,
    check_tracking,
    console,
    errors,
    fail,
    use_prefect,
)
from pipelines.cli.data import datasets_list, run_ingest
from pipelines.runtime.config import CATALOG, DEFAULT_STORE
from sysid.data import DataError, load_catalog

DEMO_DATASETS = ["actuator", "dryer"]


# a small budget: the demo shows every model family, the benchmark measures them
DEMO_OPTIONS: dict[str, dict[str, Any]] = {"msgp": {"num_steps": 10}, "prssm": {"num_steps": 50}}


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

    check_tracking()
    try:
        entries = load_catalog(CATALOG)
    except DataError as error:
        fail(error)
    run_ingest(entries, store)
    datasets_list(store)
    use_prefect()
    from pipelines.flows.bench_sysid import benchmark_markdown, run_benchmark
    from pipelines.reports.report import write_report
    from pipelines.tracking.registry import champions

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
        fail(RuntimeError("a registered champion did not reproduce its logged RMSE"))
    from pipelines.flows.demo import DDOPG_ENV, PLANT, run_policy_stage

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

    from pipelines.tracking.store import git_commit, redacted, tracking_uri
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
