"""``deft tune-pid`` and ``deft ddopg``: the policy flows on one plant or environment."""

from __future__ import annotations

from typing import Annotated

import typer

from pipelines.cli.common import (
    StoreOption,
    app,
    check_plant,
    check_tracking,
    console,
    fail,
    use_prefect,
)
from pipelines.runtime.config import DEFAULT_STORE
from sysid.data import DataError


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
    check_plant(plant)
    check_tracking()
    use_prefect()
    from pipelines.flows.tune_pid import tune_pid

    try:
        outcome = tune_pid(plant, model_uri, str(store), iterations, seed)
    except (ValueError, DataError) as error:
        fail(error)
    console.print(
        f"{'balanced' if outcome['success'] else 'not balanced'} after {outcome['iterations']} "
        f"iteration(s), {outcome['interaction_seconds']:.1f} s on the plant; gains "
        f"{ {k: round(v, 4) for k, v in outcome['final_gains'].items()} }",
        highlight=False,
    )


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
    pretrain_model: Annotated[
        str | None,
        typer.Option(
            help="Practise first on a registered PR-SSM of the environment's plant as a "
            "learned simulator, e.g. models:/cartpole-lag-noise-seed1-prssm@champion."
        ),
    ] = None,
    pretrain_steps: Annotated[
        int, typer.Option(help="Simulated steps on the learned simulator.")
    ] = 5_000,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """Train a DD-OPG policy (or resume a registered one with all its stored trajectories);
    registers it as <env>-ddopg (models:/<env>-ddopg@latest is the newest version)."""
    check_tracking()
    use_prefect()
    from pipelines.flows.train_ddopg import Pretraining, train_ddopg

    pretraining = (
        Pretraining(pretrain_model, pretrain_steps, str(store)) if pretrain_model else None
    )
    try:
        outcome = train_ddopg(env, steps, seed, resume, pretraining=pretraining)
    except (ValueError, DataError) as error:
        fail(error)
    if pretraining is not None:
        console.print(
            f"learned simulator: final return {outcome['pretrain_final_return']:.1f} after "
            f"{pretrain_steps} simulated steps; its model's data: "
            f"{outcome['model_data_steps']} real steps",
            highlight=False,
            soft_wrap=True,
        )
    console.print(
        f"{env}: first return {outcome['first_return']:.1f}, final return "
        f"{outcome['final_return']:.1f} after {outcome['env_steps']} steps "
        f"({outcome['total_env_steps']} in all, {outcome['trajectories']} trajectories); "
        f"registered {outcome['registered']}{' (champion)' if outcome['champion'] else ''}",
        highlight=False,
        soft_wrap=True,
    )


@app.command("record-rollouts")
def record_rollouts_command(
    plant: Annotated[str, typer.Option(help="The plant to excite.")] = "cartpole-lag",
    episodes: Annotated[int, typer.Option(help="Episodes (the newest is the test split).")] = 10,
    command_std: Annotated[
        float, typer.Option(help="Std of the white-noise command, in the command's unit.")
    ] = 1.0,
    seed: Annotated[int, typer.Option(help="Seeds the plant and the noise.")] = 0,
    history: Annotated[int, typer.Option(help="Samples of history in the dataset's protocol.")] = 4,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """Record white-noise episodes of a plant at its own period as the dataset
    <plant>-noise-seed<seed>, for 'deft bench sysid' to train on."""
    check_plant(plant)
    use_prefect()
    from pipelines.flows.record_rollouts import record_rollouts

    try:
        outcome = record_rollouts(plant, str(store), episodes, command_std, seed, history)
    except (ValueError, DataError) as error:
        fail(error)
    console.print(
        f"wrote dataset {outcome['dataset']}: {outcome['episodes']} episodes, "
        f"{outcome['steps']} steps ({outcome['seconds']:.1f} s on the plant)",
        highlight=False,
    )
