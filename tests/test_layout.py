"""The repository layout keeps its promises (STYLE.md section 1)."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO


def test_data_and_tracking_folders_are_not_packages() -> None:
    for folder in ("datasets", "mlflow"):
        assert (REPO / folder).is_dir()
        assert not list((REPO / folder).rglob("__init__.py")), folder


def test_mlflow_imported_from_the_repository_root_is_the_installed_library() -> None:
    code = "import mlflow, os; print(mlflow.__file__); print(mlflow.__version__)"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    path, version = done.stdout.split()
    assert "site-packages" in path and not path.startswith(str(REPO / "mlflow"))
    assert version == "3.18.0"


def test_library_code_never_imports_prefect_or_mlflow() -> None:
    for package in ("sysid", "policies"):
        for path in (REPO / package).rglob("*.py"):
            for line in path.read_text().splitlines():
                words = line.split()
                if words[:1] in (["import"], ["from"]) and len(words) > 1:
                    assert words[1].split(".")[0] not in ("prefect", "mlflow"), f"{path}: {line}"
