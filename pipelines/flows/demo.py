"""The main job's policy stage: a registered dynamics model handed to PILCO-PID, the tuned
controller tried on the plant, and a short DD-OPG run; every result registered in MLflow.

The model stage (``deft demo`` before this) trains and registers the sysid models; here
``identify-plant`` registers the cart-pole's GP-NARX from white-noise rollouts, ``tune-pid``
consumes that registered version, and ``ddopg`` trains and registers a policy.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from pipelines.reports.figures import write_html
from policies.learning_curve import LearningCurve
from policies.pilco_pid import default_config
from policies.trials import TrialResult, largest_push, tracking_trial

PLANT = "cartpole-lag"
PLANT_SEED = 1
TUNE_ITERATIONS = 3
"""Policy iterations on top of the random rollouts; on the benchmark seed 1 balanced after 3."""
DDOPG_ENV, DDOPG_SEED, DDOPG_STEPS = "cartpole", 404, 5000
"""The first of the thesis' seeds; it reached 95 % of the best return after 5,232 steps in
the DD-OPG benchmark, so 5,000 steps show most of the learning curve."""
TRACKING_AMPLITUDE, TRACKING_PERIOD = 0.1, 10.0


def run_policy_stage(store: Path, figure_dir: Path) -> dict[str, Any]:
    """Identify, tune, try and train; writes the stage's figures into ``figure_dir``.

    Returns:
        ``identified`` and ``tuned`` (the two flows' outcomes), ``trials`` (largest push,
        tracking RMS of the final controller) and ``ddopg`` (the DD-OPG flow's outcome).
    """
    from pipelines.flows.train_ddopg import train_ddopg
    from pipelines.flows.tune_pid import identify_plant, tune_pid

    identified = identify_plant(PLANT, str(store), PLANT_SEED)
    tuned = tune_pid(PLANT, identified["model_uri"], str(store), TUNE_ITERATIONS, PLANT_SEED)
    config = default_config(PLANT, PLANT_SEED)
    theta = np.array([tuned["final_gains"][n] for n in config.structure.names])
    tracking = tracking_trial(
        config.structure, theta, hold=config.hold, amplitude=TRACKING_AMPLITUDE,
        period=TRACKING_PERIOD,
    )  # fmt: skip
    trials = {
        "largest_push": largest_push(config.structure, theta, hold=config.hold),
        "tracking_survived": tracking.survived,
        "tracking_rms": tracking.error_rms.tolist(),
    }
    ddopg = train_ddopg(DDOPG_ENV, DDOPG_STEPS, DDOPG_SEED)
    figures = {
        "pilco-pid-cost.html": cost_figure(tuned["curve"]),
        "pilco-pid-tracking.html": tracking_figure(tracking),
        "ddopg-returns.html": returns_figure(ddopg["curve"]),
    }
    for name, figure in figures.items():
        write_html(figure, figure_dir / name)
    return {"identified": identified, "tuned": tuned, "trials": trials, "ddopg": ddopg}


def cost_figure(curve: list[dict[str, Any]]) -> go.Figure:
    """Predicted and experienced cost per step of each PILCO-PID iteration."""
    k = [c["iteration"] for c in curve]
    figure = go.Figure(
        [
            go.Scatter(
                x=k, y=[c["predicted_cost"] for c in curve], name="predicted", line={"dash": "dash"}
            ),
            go.Scatter(x=k, y=[c["experienced_cost"] for c in curve], name="experienced"),
        ]
    )
    figure.update_layout(
        title=f"PILCO-PID on {PLANT}: expected cost per step", xaxis_title="iteration",
        yaxis_title="cost per step", template="plotly_white", xaxis={"dtick": 1},
    )  # fmt: skip
    return figure


def tracking_figure(trial: TrialResult) -> go.Figure:
    """The final controller following a sine on the cart with the pole upright."""
    t, y = trial.rollout.t, trial.rollout.y
    target = TRACKING_AMPLITUDE * np.sin(2 * math.pi * t / TRACKING_PERIOD)
    figure = make_subplots(
        rows=2, cols=1, shared_xaxes=True, subplot_titles=["cart x (m)", "pole theta (rad)"]
    )
    figure.add_trace(go.Scatter(x=t, y=target, name="target", line={"dash": "dash"}), 1, 1)
    figure.add_trace(go.Scatter(x=t, y=y[:, 0], name="cart"), 1, 1)
    figure.add_trace(go.Scatter(x=t, y=y[:, 1], name="pole"), 2, 1)
    verdict = "balanced" if trial.survived else "fell"
    figure.update_layout(
        title=f"The tuned PID tracking a {TRACKING_AMPLITUDE} m sine ({verdict})",
        template="plotly_white", height=500,
    )  # fmt: skip
    figure.update_xaxes(title_text="t (s)", row=2, col=1)
    return figure


def returns_figure(curve: dict[str, list[float]]) -> go.Figure:
    """Every DD-OPG episode's return and the mean of the last 5 against environment steps."""
    smooth = LearningCurve(list(map(int, curve["steps"])), list(curve["returns"])).smoothed()
    figure = go.Figure(
        [
            go.Scatter(x=curve["steps"], y=curve["returns"], mode="markers", name="episode"),
            go.Scatter(x=curve["steps"], y=smooth, name="mean of the last 5"),
        ]
    )
    figure.update_layout(
        title=f"DD-OPG on {DDOPG_ENV} (seed {DDOPG_SEED})", xaxis_title="environment steps",
        yaxis_title="return", template="plotly_white",
    )  # fmt: skip
    return figure
