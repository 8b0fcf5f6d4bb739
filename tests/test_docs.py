"""The README and docs/ stay true: every block marked runnable runs as written (in a scratch
folder, on a scratch store and tracking store), and every relative link leads to a file."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
RUNNABLE = re.compile(r"<!-- runnable: tests/test_docs.py -->\s*```(\w+)\n(.*?)```", re.S)
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def runnable_blocks() -> list[tuple[str, str, str]]:
    """``(page:index, language, code)`` of every marked block."""
    return [
        (f"{page.relative_to(REPO)}:{k}", language, code)
        for page in PAGES
        for k, (language, code) in enumerate(RUNNABLE.findall(page.read_text()))
    ]


def test_the_readme_is_short_and_links_every_docs_page() -> None:
    readme = (REPO / "README.md").read_text()
    assert len(readme) < 12_000
    for page in PAGES[1:]:
        assert f"](docs/{page.name})" in readme, page.name
    assert runnable_blocks(), "no runnable block found: the marker changed?"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_lead_to_files(page: Path) -> None:
    for target in LINK.findall(page.read_text()):
        if "://" not in target:
            assert (page.parent / target).exists(), f"{page.name} links to missing {target}"


@pytest.mark.parametrize(("where", "language", "code"), runnable_blocks(), ids=lambda v: str(v))
def test_runnable_block_runs(
    where: str, language: str, code: str, tmp_path: Path, tracking_store: str
) -> None:
    (tmp_path / "datasets").symlink_to(REPO / "datasets")  # relative paths as in the repo
    env = os.environ | {
        "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
        "DEFT_STORE": str(tmp_path / "store"),
        "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}",
        "DEFT_MLFLOW_ARTIFACTS": str(tmp_path / "artifacts"),
    }
    command = {"bash": ["bash", "-euo", "pipefail", "-c", code],
               "python": [sys.executable, "-c", code]}[language]  # fmt: skip
    done = subprocess.run(
        command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, f"{where}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert "Traceback" not in done.stderr
