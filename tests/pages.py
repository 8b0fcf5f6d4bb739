"""Checks on the HTML pages Deft writes and logs."""

from __future__ import annotations

import re
from pathlib import Path

REMOTE = re.compile(r"<script[^>]*\bsrc\s*=|<link[^>]*\bhref\s*=\s*[\"']?(https?:)?//", re.I)
PLOTLY = re.compile(r"\* plotly\.js (\(basic - minified\) )?v\d")


def assert_self_contained(page: str, name: str) -> None:
    """``page`` loads no script or stylesheet from outside itself and holds plotly.js if it
    draws a plotly figure."""
    found = REMOTE.search(page)
    assert found is None, f"{name} loads {found.group(0)!r}"
    if "Plotly.newPlot" in page:
        assert PLOTLY.search(page), f"{name} draws with plotly but does not hold plotly.js"


def assert_pages_self_contained(root: Path) -> int:
    """:func:`assert_self_contained` on every ``*.html`` below ``root``; returns how many."""
    pages = sorted(root.rglob("*.html"))
    for path in pages:
        assert_self_contained(path.read_text(encoding="utf-8"), str(path))
    return len(pages)
