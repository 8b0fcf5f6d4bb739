"""The speed benchmark: seconds per 1000 training steps or calls of Deft's own hot paths, on
one torch thread and on all of them, as JSON, an HTML bar chart and one MLflow run.

Every case calls the library itself (nothing is re-implemented here) on the ``actuator``
training recordings, normalized as the benchmarks do, or on PILCO-PID's default problem:

- ``prssm-reference``, ``prssm-default``: a PR-SSM Adam step (:meth:`sysid.prssm.PRSSM.fit`)
  at the thesis authors' benchmark configuration (``T_sub = 50``) and at Deft's (100);
- ``msgp-step``: an MSGP Adam step at the benchmark's configuration;
- ``gp-narx-fit``: a whole GP-NARX fit at the benchmark's configuration;
- ``moment-matching``: :func:`sysid.gp.moment_match` of 100 Gaussian inputs through a GP of
  GP-NARX's size on actuator (100 inducing inputs, 20 regressors, one output), no gradient;
- ``pilco-pid-gradient``: PILCO-PID's expected cost over its horizon and its gradient in the
  gains, at zero gains (where every policy search starts) on the model fitted to the random
  rollouts.

A training step is the time between consecutive calls of the fit's per-step callback, so
the set-up (building the model, MSGP's GP-NARX initialization) is never timed; the last step
is dropped too (PR-SSM free-simulates the training data after it). Each figure is the median
of ``repeats`` repeats after one warm-up repeat of the same size; a repeat is the mean of
``per_repeat`` consecutive steps or calls. The machine's load average is recorded: timings
from a busy machine are not comparable.
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import os
import platform
import socket
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

import plotly.graph_objects as go
import torch
from rich.progress import Progress
from rich.table import Table

from pipelines.flows.benchmark import publish
from pipelines.reports.figures import figure_html
from pipelines.tracking.liveness import mark_stale_runs, tracked_run
from pipelines.tracking.store import git_commit, use_tracking_store
from sysid.data import read_dataset
from sysid.evaluate import training_recordings
from sysid.gp import moment_match
from sysid.models import make_model, model_configuration
from sysid.narx import GPNARX, stack_regressors
from sysid.prssm import PRSSM
from sysid.simulate import Recording

DATASET, SEED, PLANT = "actuator", 1, "cartpole-lag"
EXPERIMENT = "deft-speed"
BATCH = 100
"""Gaussian inputs per moment-matching call."""
REFERENCE = {"latent_dim": 4, "num_inducing": 20, "num_samples": 50, "batch_size": 10}
"""PR-SSM as the thesis authors' implementation was benchmarked (with ``T_sub = 50``)."""

StepCallback = Callable[[int, dict[str, float]], None]


@dataclasses.dataclass(frozen=True)
class Case:
    """A prepared measurement."""

    unit: str
    """``step`` or ``call``."""
    per_repeat: int
    configuration: dict[str, Any]
    time: Callable[[int], list[float]]
    """``time(count)``: the seconds per unit of each of ``count`` consecutive repeats."""


def time_calls(call: Callable[[], object], per_repeat: int) -> Callable[[int], list[float]]:
    """Repeats of ``per_repeat`` calls each."""

    def run(count: int) -> list[float]:
        seconds = []
        for _ in range(count):
            start = time.perf_counter()
            for _ in range(per_repeat):
                call()
            seconds.append((time.perf_counter() - start) / per_repeat)
        return seconds

    return run


def time_steps(
    train: Callable[[int, StepCallback], object], per_repeat: int
) -> Callable[[int], list[float]]:
    """Repeats of ``per_repeat`` steps each from one ``train(num_steps, callback)`` that calls
    back after every step: the intervals between callbacks, without the first step (the
    set-up precedes it) and the last."""

    def run(count: int) -> list[float]:
        stamps: list[float] = []
        train(count * per_repeat + 2, lambda step, metrics: stamps.append(time.perf_counter()))
        if len(stamps) != count * per_repeat + 2:
            raise RuntimeError(f"{len(stamps)} callbacks for {count * per_repeat + 2} steps")
        steps = [b - a for a, b in itertools.pairwise(stamps[:-1])]
        blocks = range(0, len(steps), per_repeat)
        return [sum(steps[k : k + per_repeat]) / per_repeat for k in blocks]

    return run


def _actuator(store: Path) -> tuple[list[Recording], int, int]:
    """The training recordings, normalized, and the protocol's ``L_u``, ``L_y``."""
    dataset = read_dataset(store, DATASET)
    return training_recordings(dataset), dataset.protocol.history_u, dataset.protocol.history_y


def _prssm(store: Path, options: dict[str, Any]) -> Case:
    recordings, hu, hy = _actuator(store)

    def train(steps: int, callback: StepCallback) -> object:
        # the free-simulation RMSE a callback gets comes after the first and the last step
        more = {"num_steps": steps, "monitor_every": steps}
        model = make_model("prssm", hu, hy, seed=SEED, options=options | more)
        return model.fit(recordings, callback=callback)

    model = cast(PRSSM, make_model("prssm", hu, hy, seed=SEED, options=options))
    _, y = model.subtrajectories(recordings)
    model.build(recordings[0][0].shape[-1], y.shape[-1])
    configuration = model_configuration("prssm", hu, hy, seed=SEED, options=options) | {
        "latent_dim": model.latent_dim, "subtrajectory_length": y.shape[1],
        "windows": y.shape[0], "dataset": DATASET,
    }  # fmt: skip
    return Case("step", 10, configuration, time_steps(train, 10))


def _msgp(store: Path) -> Case:
    recordings, hu, hy = _actuator(store)

    def train(steps: int, callback: StepCallback) -> object:
        # the final run's steps on all of the data: no selection run before them
        options = {"num_steps": steps, "validation_fraction": 0.0}
        model = make_model("msgp", hu, hy, seed=SEED, options=options)
        return model.fit(recordings, callback=callback)

    configuration = model_configuration(
        "msgp", hu, hy, seed=SEED, options={"validation_fraction": 0.0}
    ) | {"dataset": DATASET}
    return Case("step", 1, configuration, time_steps(train, 1))


def _gp_narx(store: Path) -> Case:
    recordings, hu, hy = _actuator(store)
    configuration = model_configuration("gp-narx", hu, hy, seed=SEED) | {"dataset": DATASET}

    def fit() -> None:
        losses = make_model("gp-narx", hu, hy, seed=SEED).fit(recordings)
        configuration["evaluations"] = len(losses)  # L-BFGS' count of the last fit

    return Case("call", 1, configuration, time_calls(fit, 1))


def _moment_matching(store: Path) -> Case:
    recordings, hu, hy = _actuator(store)
    # GP-NARX's GP on actuator after one L-BFGS iteration: the sizes are what matter
    narx = cast(GPNARX, make_model("gp-narx", hu, hy, seed=SEED, options={"num_steps": 1}))
    narx.fit(recordings)
    posterior = narx.posterior
    if posterior is None:
        raise RuntimeError("GP-NARX fit left no posterior")
    x, _ = stack_regressors(recordings, hu, hy)
    mean = x[:BATCH]
    cov = 0.01 * torch.eye(x.shape[1], dtype=x.dtype).expand(BATCH, -1, -1)

    def call() -> None:
        with torch.no_grad():
            moment_match(posterior, mean, cov)

    inducing, dim = posterior.inducing.shape
    configuration = {
        "batch": BATCH, "inducing": inducing, "input_dim": dim,
        "outputs": posterior.beta.shape[0], "gradient": False, "dataset": DATASET,
    }  # fmt: skip
    return Case("call", 10, configuration, time_calls(call, 10))


def _pilco_pid(store: Path) -> Case:
    from policies.pilco_pid import (
        HeldPlant,
        _start,
        closed_loop_setup,
        default_config,
        run_pilco_pid,
    )
    from policies.plants import make_plant
    from policies.propagation import predict

    config = default_config(PLANT, seed=SEED)
    # the loop's first iteration: its random rollouts and the model fitted to them
    once = dataclasses.replace(config, max_iterations=1, policy_steps=1)
    first = run_pilco_pid(make_plant(PLANT, seed=SEED), once)
    held = HeldPlant(make_plant(PLANT, seed=SEED), config.hold)
    setup = closed_loop_setup(first.iterations[0].model, held, config)
    y_window, u_window, var = _start(first.rollouts[: config.random_rollouts], config)
    horizon = round(config.horizon_seconds / held.dt)
    goal = torch.zeros(horizon, len(config.error_index), dtype=torch.float64)
    theta = torch.zeros(config.structure.num_parameters, dtype=torch.float64, requires_grad=True)

    def call() -> None:
        cost = predict(setup, theta, y_window, u_window, goal, var).cost.mean()
        torch.autograd.grad(cost, theta)

    with torch.no_grad():
        lost = predict(setup, theta, y_window, u_window, goal, var).y_mean[1:, 0].isinf()
    configuration = {
        "plant": PLANT, "horizon_steps": horizon, "gains": "zero",
        # a lost prediction costs 1 from there on without being propagated further
        "propagated_steps": int((~lost).sum()), "parameters": theta.numel(),
        "inducing": config.num_inducing, "random_rollouts": config.random_rollouts,
        "seed": SEED,
    }  # fmt: skip
    return Case("call", 2, configuration, time_calls(call, 2))


CASES: dict[str, Callable[[Path], Case]] = {
    "prssm-reference": lambda store: _prssm(store, REFERENCE | {"subtrajectory_length": 50}),
    "prssm-default": lambda store: _prssm(store, {}),
    "msgp-step": _msgp,
    "gp-narx-fit": _gp_narx,
    "moment-matching": _moment_matching,
    "pilco-pid-gradient": _pilco_pid,
}
NAMES = tuple(CASES)
NEEDS_DATASET = tuple(n for n in NAMES if n != "pilco-pid-gradient")
"""The cases that read :data:`DATASET` from the store."""


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run on ``count`` torch threads, then restore the count."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def machine_facts() -> dict[str, Any]:
    """When, where and with what the timings ran."""
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "hostname": socket.gethostname(), "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(), "torch_version": torch.__version__,
        "python": platform.python_version(), "git_commit": git_commit(),
    }  # fmt: skip


def _row(name: str, threads: int, case: Case, seconds: list[float]) -> dict[str, Any]:
    median = statistics.median(seconds)
    return {
        "name": name, "threads": threads, "device": "cpu",
        "dtype": case.configuration.get("rollout_dtype", "float64"),
        "seconds_per_1000": 1000 * median, "median_seconds": median,
        "min_seconds": min(seconds), "max_seconds": max(seconds), "repeats": len(seconds),
        "warmup_repeats": 1, "unit": case.unit, "per_repeat": case.per_repeat,
        "configuration": dict(case.configuration),
    }  # fmt: skip


def measure(names: list[str], repeats: int, store: Path) -> dict[str, Any]:
    """Time the named cases on one torch thread and on all (``torch.get_num_threads()``).

    Returns:
        ``machine`` facts (with the load average at the start and the end) and ``rows``.
    """
    threads = sorted({1, torch.get_num_threads()})
    machine = machine_facts() | {"load_average_start": list(os.getloadavg())}
    rows = []
    with Progress(transient=True) as progress:
        bar = progress.add_task("preparing", total=len(names) * len(threads))
        for name in names:
            progress.update(bar, description=f"{name}: preparing")
            with torch_threads(1):  # the same prepared inputs whatever the machine
                case = CASES[name](store)
            for count in threads:
                progress.update(bar, description=f"{name} on {count} thread(s)")
                with torch_threads(count):
                    seconds = case.time(repeats + 1)[1:]  # the first repeat warms up
                rows.append(_row(name, count, case, seconds))
                progress.update(bar, advance=1)
    machine["load_average_end"] = list(os.getloadavg())
    return {"machine": machine, "rows": rows}


def speed_figure(rows: list[dict[str, Any]]) -> go.Figure:
    """Seconds per 1000 steps or calls per case, a bar per thread count (min to max)."""
    figure = go.Figure()
    for count in sorted({r["threads"] for r in rows}):
        mine = [r for r in rows if r["threads"] == count]
        error = {
            "type": "data", "symmetric": False,
            "array": [1000 * (r["max_seconds"] - r["median_seconds"]) for r in mine],
            "arrayminus": [1000 * (r["median_seconds"] - r["min_seconds"]) for r in mine],
        }  # fmt: skip
        figure.add_trace(
            go.Bar(
                x=[r["name"] for r in mine],
                y=[r["seconds_per_1000"] for r in mine],
                name=f"{count} torch thread(s)",
                error_y=error,
            )
        )
    figure.update_layout(
        title="Deft speed: median seconds per 1000 steps or calls (bars: min to max)",
        barmode="group", template="plotly_white",
        yaxis={"type": "log", "title": "seconds per 1000"},
    )  # fmt: skip
    return figure


def speed_table(rows: list[dict[str, Any]]) -> Table:
    """One row per case and thread count."""
    table = Table(title="Speed (seconds per 1000 steps or calls)")
    table.add_column("name", no_wrap=True)
    for header in ("threads", "unit", "s / 1000", "min", "max", "repeats"):
        table.add_column(header, justify="right")
    for r in rows:
        table.add_row(
            r["name"], str(r["threads"]), r["unit"], f"{r['seconds_per_1000']:.4g}",
            f"{1000 * r['min_seconds']:.4g}", f"{1000 * r['max_seconds']:.4g}",
            f"{r['repeats']} x {r['per_repeat']}",
        )  # fmt: skip
    return table


def bench_speed(names: list[str], repeats: int, store: Path, out_json: Path) -> dict[str, Any]:
    """:func:`measure`, then one MLflow run (experiment :data:`EXPERIMENT`) with the JSON
    (``out_json``, its run id inside) and the HTML figure beside it as artifacts. Nothing is
    tracked while the timings run.

    Returns:
        The JSON's content.
    """
    import mlflow

    result = measure(names, repeats, store)
    experiment = use_tracking_store(EXPERIMENT)
    mark_stale_runs()
    with tracked_run(experiment_id=experiment, run_name=f"bench-{out_json.stem}") as run:
        result["run_id"] = run.info.run_id
        mlflow.log_params({
            "names": ",".join(names), "repeats": repeats,
            "git_commit": result["machine"]["git_commit"],
            "hostname": result["machine"]["hostname"],
        })  # fmt: skip
        mlflow.log_metrics(
            {f"{r['name']}/threads{r['threads']}/seconds_per_1000": r["seconds_per_1000"]
             for r in result["rows"]}
        )  # fmt: skip
        publish(out_json, result, {".html": figure_html(speed_figure(result["rows"]))})
    return result
