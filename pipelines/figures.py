"""Plotly figures for people who would rather look than read."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from sysid.evaluate import ExperimentPrediction


def prediction_figure(
    title: str, predictions: list[ExperimentPrediction], outputs: list[str]
) -> go.Figure:
    """Measured test outputs with the free-simulation mean +/- 2 std, one row per output."""
    figure = make_subplots(rows=len(outputs), cols=1, shared_xaxes=True, subplot_titles=outputs)
    for p in predictions:
        for k in range(len(outputs)):
            row = k + 1
            upper = p.mean[:, k] + 2 * p.std[:, k]
            lower = p.mean[:, k] - 2 * p.std[:, k]
            band = dict(mode="lines", line={"width": 0}, showlegend=False, hoverinfo="skip")
            figure.add_trace(go.Scatter(x=p.t, y=upper, **band), row=row, col=1)
            figure.add_trace(
                go.Scatter(
                    x=p.t, y=lower, fill="tonexty", fillcolor="rgba(31,119,180,0.2)", **band
                ),
                row=row,
                col=1,
            )
            figure.add_trace(
                go.Scatter(
                    x=p.t, y=p.mean[:, k], name=f"{p.experiment} mean", line={"color": "#1f77b4"}
                ),
                row=row,
                col=1,
            )
            figure.add_trace(
                go.Scatter(
                    x=p.t, y=p.y[:, k], name=f"{p.experiment} measured", line={"color": "black"}
                ),
                row=row,
                col=1,
            )
    figure.update_layout(title=title, height=300 * len(outputs), template="plotly_white")
    return figure


def write_html(figure: go.Figure, path: Path, *, embed: bool = False) -> Path:
    """Write an HTML file that loads plotly.min.js from its own folder (no network needed),
    or with ``embed`` holds it (one self-contained file of ~5 MB, for an MLflow artifact)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".html.tmp")
    figure.write_html(tmp, include_plotlyjs=True if embed else "directory", full_html=True)
    tmp.replace(path)
    return path


def learning_curve_figure(title: str, curve: pd.DataFrame) -> go.Figure:
    """Each metric a model reported against the optimizer step, one row per metric."""
    names = [c for c in curve.columns if c != "step"] or ["loss"]
    figure = make_subplots(rows=len(names), cols=1, shared_xaxes=True, subplot_titles=names)
    for row, name in enumerate(names, start=1):
        if name in curve:
            points = curve[["step", name]].dropna()
            mode = "lines" if len(points) > 1 else "markers"
            figure.add_trace(
                go.Scatter(x=points["step"], y=points[name], mode=mode, name=name), row=row, col=1
            )
    figure.update_layout(title=title, height=250 * len(names), template="plotly_white")
    figure.update_xaxes(title_text="step", row=len(names), col=1)
    return figure
