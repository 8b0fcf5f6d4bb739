"""Figures render with no network: plotly.js inside every page, checked in a real browser."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
import plotly.offline
import pytest

from pipelines.reports.figures import BASIC_BUNDLE, figure_html, prediction_figure, write_html
from sysid.evaluate import ExperimentPrediction
from tests.conftest import REPO
from tests.pages import assert_self_contained

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PLOTLY_WRITERS = re.compile(r"include_plotlyjs|\.write_html\(|fig\w*\.to_html\(")


def test_the_vendored_bundle_is_the_plotly_js_that_plotly_was_built_for() -> None:
    header = BASIC_BUNDLE.read_text(encoding="utf-8")[:200]
    assert f"v{plotly.offline.get_plotlyjs_version()}\n" in header


def test_pages_hold_the_smallest_bundle_that_draws_them() -> None:
    basic = figure_html(go.Figure([go.Scatter(y=[1, 2]), go.Bar(y=[3, 1])]))
    assert_self_contained(basic, "basic")
    assert "(basic - minified)" in basic and len(basic) < 1.3e6
    full = figure_html(go.Figure(go.Heatmap(z=[[1, 2], [3, 4]])))  # not in the basic bundle
    assert_self_contained(full, "full")
    assert "(basic - minified)" not in full and len(full) > 4e6


def test_every_plotly_page_goes_through_figure_html() -> None:
    """plotly's own writers default to a CDN script (a blank panel offline)."""
    own = REPO / "pipelines" / "reports" / "figures.py"
    sources = [p for d in ("pipelines", "sysid", "policies") for p in (REPO / d).rglob("*.py")]
    offenders = [
        str(p.relative_to(REPO))
        for p in sources
        if p != own
        and re.search(r"include_plotlyjs|\.write_html\(|fig\w*\.to_html\(", p.read_text())
    ]
    assert offenders == []


def _rendered(page: Path) -> str:
    """The DOM of ``page`` after headless Chromium ran its scripts, with every network
    request refused."""
    assert CHROMIUM is not None
    command = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
        "--proxy-server=127.0.0.1:9", "--host-resolver-rules=MAP * ~NOTFOUND",
        "--virtual-time-budget=10000", "--dump-dom", page.as_uri(),
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


@pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("DEFT_REQUIRE_CHROMIUM"),
    reason="no Chromium (apt-get install chromium); CI requires it",
)
def test_a_prediction_figure_renders_in_headless_chromium_offline(tmp_path: Path) -> None:
    t = np.arange(50) * 0.1
    prediction = ExperimentPrediction(
        "test", t, np.sin(t)[:, None], np.sin(t)[:, None], np.full((50, 1), 0.1), lag=3
    )
    page = write_html(prediction_figure("rig", [prediction], ["y.angle"]), tmp_path / "p.html")
    dom = _rendered(page)
    assert 'class="main-svg"' in dom  # plotly drew the figure
    assert dom.count('class="trace scatter') == 4  # band (2), mean, measured
    assert "y.angle" in dom
