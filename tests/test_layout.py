"""The repository layout keeps its promises (STYLE.md section 1)."""

from __future__ import annotations

import ast
import graphlib
import subprocess
import sys
from pathlib import Path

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


PACKAGES = ("sysid", "policies", "pipelines", "tests")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports() -> dict[str, set[str]]:
    """Every project module -> the project modules it imports, at the top or inside a
    function alike (a lazy import is still a dependency)."""
    paths = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}

    def owner(name: str) -> str | None:  # the module itself, or the package it names
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets: list[str] = []
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets += [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: up from this module's package
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets += [base] + [f"{base}.{alias.name}" for alias in node.names]
        graph[name] = {m for t in targets if (m := owner(t)) is not None and m != name}
    return graph


def test_no_module_imports_itself_through_others() -> None:
    graph = project_imports()
    assert (
        "pipelines.tracking.predictors" in graph["pipelines.tracking.registry"]
    )  # the walk sees imports
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as error:
        raise AssertionError(f"import circle: {' -> '.join(error.args[1])}") from None


def test_the_registry_imports_no_flow() -> None:
    flows = {
        _module_name(p) for p in (REPO / "pipelines").rglob("*.py") if "@flow" in p.read_text()
    }
    assert "pipelines.flows.train_ddopg" in flows
    assert not project_imports()["pipelines.tracking.registry"] & flows
