"""The analyst notebook runs headless and reproduces the logged RMSE of every champion."""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from nbclient import NotebookClient

from pipelines.flows.bench_sysid import run_benchmark
from tests.conftest import REPO, store_with

NOTEBOOK = REPO / "notebooks" / "compare_models.ipynb"
LINE = re.compile(r"^(\S+): logged RMSE (\S+) reproduced (\S+)$", re.MULTILINE)


def _outputs(nb: nbformat.NotebookNode) -> tuple[str, set[str]]:
    """All stream text of the executed notebook and the MIME types it displayed."""
    text, mimes = [], set()
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            if output.output_type == "stream":
                text.append(output.text)
            mimes |= set(output.get("data", {}))
    return "".join(text), mimes


def test_python3_kernel_is_this_venv() -> None:
    argv = KernelSpecManager().get_kernel_spec("python3").argv
    # jupyter_client replaces a bare "python" with sys.executable: this venv's python
    version = sys.version_info
    assert argv[0] in ("python", f"python{version[0]}", f"python{version[0]}.{version[1]}")
    assert argv[1:3] == ["-m", "ipykernel_launcher"]


def test_notebook_reproduces_champion_rmse(
    tmp_path: Path, own_tracking_store: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = store_with(tmp_path / "store", "synthetic3")
    options = {"gp-narx": {"num_inducing": 20, "num_steps": 20}}
    result = run_benchmark(
        ["synthetic3"], ["arx", "gp-narx"], [1], tmp_path / "b.json", store, options=options
    )
    logged = {f"synthetic3-{row['model']}": row["rmse"] for row in result["rows"]}

    monkeypatch.setenv("DEFT_STORE", str(store))
    monkeypatch.setenv("DEFT_DATASET", "synthetic3")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not cell.get("outputs") for cell in nb.cells), "commit the notebook without outputs"
    client = NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": tmp_path}}
    )
    client.execute()  # raises CellExecutionError on any failing cell

    text, mimes = _outputs(nb)
    reproduced = {name: (float(a), float(b)) for name, a, b in LINE.findall(text)}
    assert set(reproduced) == set(logged)
    for name, (logged_here, recomputed) in reproduced.items():
        # printed with 12 significant digits
        assert math.isclose(logged_here, logged[name], rel_tol=1e-9)
        assert math.isclose(recomputed, logged[name], rel_tol=1e-6)
    assert "application/vnd.plotly.v1+json" in mimes
    # section 5 fits GP-NARX with the Python API on the benchmark's options and seed
    own = re.search(r"own GP-NARX, seed 1: RMSE (\S+)", text)
    assert own and math.isclose(float(own.group(1)), logged["synthetic3-gp-narx"], rel_tol=1e-9)
