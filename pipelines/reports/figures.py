"""Plotly figures for people who would rather look than read."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import pandas as pd
import plotly.graph_objects as go
import plotly.offline
from plotly.subplots import make_subplots

from pipelines.runtime.files import write_text
from sysid.data import Dataset
from sysid.evaluate import ExperimentPrediction


def prediction_figure(
    title: str,
    predictions: list[ExperimentPrediction],
    outputs: list[str],
    units: list[str] | None = None,
    time_unit: str = "s",
) -> go.Figure:
    """Measured test outputs with the free-simulation mean and central 95 % interval (of the
    Gaussian or of the sample mixture), one row per output (its axis titled with ``units``),
    time in ``time_unit``."""
    figure = make_subplots(rows=len(outputs), cols=1, shared_xaxes=True, subplot_titles=outputs)
    for p in predictions:
        lowers, uppers = p.marginals().interval()
        for k in range(len(outputs)):
            row = k + 1
            upper, lower = uppers[:, k], lowers[:, k]
            band = dict(mode="lines", line={"width": 0}, hoverinfo="skip")
            figure.add_trace(go.Scatter(x=p.t, y=upper, showlegend=False, **band), row=row, col=1)
            figure.add_trace(
                go.Scatter(
                    x=p.t, y=lower, fill="tonexty", fillcolor="rgba(31,119,180,0.2)",
                    name=f"{p.experiment} 95 % interval", showlegend=k == 0, **band,
                ),
                row=row,
                col=1,
            )  # fmt: skip
            figure.add_trace(
                go.Scatter(
                    x=p.t,
                    y=p.mean[:, k],
                    name=f"{p.experiment} mean",
                    line={"color": "#1f77b4"},
                    showlegend=k == 0,
                ),
                row=row,
                col=1,
            )
            figure.add_trace(
                go.Scatter(
                    x=p.t,
                    y=p.y[:, k],
                    name=f"{p.experiment} measured",
                    line={"color": "black"},
                    showlegend=k == 0,
                ),
                row=row,
                col=1,
            )
    for k, unit in enumerate(units or []):
        figure.update_yaxes(title_text=unit, row=k + 1, col=1)
    figure.update_xaxes(title_text=f"time ({time_unit})", row=len(outputs), col=1)
    figure.update_layout(title=title, height=300 * len(outputs), template="plotly_white")
    return figure


BASIC_BUNDLE = Path(__file__).with_name("assets") / "plotly-basic.min.js"
"""plotly.js's partial bundle of the trace types in :data:`BASIC_TRACES` (assets/README.md)."""
BASIC_TRACES = frozenset({"scatter", "bar", "pie"})


@functools.cache
def _plotly_js(basic: bool) -> str:
    return BASIC_BUNDLE.read_text(encoding="utf-8") if basic else plotly.offline.get_plotlyjs()


def figure_html(figure: go.Figure) -> str:
    """A self-contained HTML page of ``figure``: plotly.js inside it (the 1.2 MB basic
    bundle where it covers the figure's traces, else the full 4.8 MB one), so it renders
    with no network, in the MLflow UI's artifact view as in a browser."""
    basic = {trace.type for trace in figure.data} <= BASIC_TRACES
    page: str = figure.to_html(include_plotlyjs=False, full_html=True)
    if "</head>" not in page:  # plotly changed its template: fail loudly, not blank figures
        raise RuntimeError("plotly's HTML has no </head> to put plotly.js before")
    # (neither bundle contains "</script", which would end the element early)
    script = f'<script type="text/javascript">{_plotly_js(basic)}</script>'
    return page.replace("</head>", script + "</head>", 1)


def dataset_units(dataset: Dataset) -> dict[str, Any]:
    """:func:`prediction_figure`'s ``units`` and ``time_unit`` of a dataset's outputs."""
    known = dataset.info.get("period_known", "true") != "false"
    return {"units": [c.unit for c in dataset.outputs], "time_unit": "s" if known else "samples"}


def write_html(figure: go.Figure, path: Path) -> Path:
    """Write :func:`figure_html` to ``path`` (through a temporary file)."""
    return write_text(path, figure_html(figure))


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
