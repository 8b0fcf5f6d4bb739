"""The ingest flow on the whole catalog: counts, idempotence, failures, retries."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from click.testing import Result
from rich.console import Console
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.flows.ingest import IngestFailed, ingest
from pipelines.reports.tables import manifest_table
from sysid.data import load_catalog, read_dataset, store
from tests.conftest import CATALOG, RAW, snapshot, store_with
from tests.sysid.data.test_catalog import EXPECTED


def test_whole_catalog_ingests_then_reruns_unchanged(tmp_path: Path) -> None:
    entries = load_catalog(CATALOG)
    manifest = ingest(entries, str(tmp_path), str(RAW))
    assert [row["dataset"] for row in manifest] == list(entries)
    assert {row["status"] for row in manifest} == {"written"}
    for name, train, test, experiments, *_ in EXPECTED:
        frame = pd.read_parquet(tmp_path, filters=[("dataset", "=", name)])
        assert len(frame) == train + test, name
        assert (frame["split"] == "train").sum() == train
        assert frame["experiment"].nunique() == experiments, name
    before = snapshot(tmp_path)
    again = ingest(entries, str(tmp_path), str(RAW))
    assert {row["status"] for row in again} == {"unchanged"}
    assert [r["sha256"] for r in again] == [r["sha256"] for r in manifest]
    assert snapshot(tmp_path) == before


def test_one_bad_entry_fails_the_flow_and_leaves_its_data(tmp_path: Path) -> None:
    entries = load_catalog(CATALOG)
    ingest({"dryer": entries["dryer"]}, str(tmp_path), str(RAW))
    before = snapshot(tmp_path)  # dryer's files and its lock file
    broken = {**entries["dryer"], "split": {"train": 10, "test": 10}}
    with pytest.raises(IngestFailed) as info:
        ingest({"dryer": broken, "furnace": entries["furnace"]}, str(tmp_path), str(RAW))
    rows = {row["dataset"]: row for row in info.value.manifest}
    assert rows["dryer"]["status"] == "failed" and "dryer.dat" in rows["dryer"]["error"]
    assert rows["furnace"]["status"] == "written"
    assert {k: v for k, v in snapshot(tmp_path).items() if "furnace" not in k} == before


def test_io_errors_are_retried(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real_rename = os.rename

    def flaky_rename(src: str, dst: str) -> None:
        calls["n"] += 1
        if calls["n"] == 1:
            raise OSError("transient I/O error")
        real_rename(src, dst)

    monkeypatch.setattr(store.os, "rename", flaky_rename)
    manifest = ingest({"furnace": load_catalog(CATALOG)["furnace"]}, str(tmp_path), str(RAW))
    assert manifest[0]["status"] == "written" and calls["n"] == 2


def test_reingest_under_an_existing_name_reports_replaced(tmp_path: Path) -> None:
    furnace = load_catalog(CATALOG)["furnace"]
    first = ingest({"furnace": furnace}, str(tmp_path), str(RAW))[0]
    other = {**furnace, "split": {"train": 200, "test": 96}}
    row = ingest({"furnace": other}, str(tmp_path), str(RAW))[0]
    assert row["status"] == "replaced" and row["rows"] == 296
    assert row["previous_sha256"] == first["sha256"] != row["sha256"]
    assert row["sha256"] == store.stored_sha256(tmp_path, "furnace")
    console = Console(width=200, record=True)
    console.print(manifest_table([first, row]))
    text = console.export_text()
    assert f"replaced │  296 │ {row['sha256'][:16]} (was {first['sha256'][:16]})" in text
    assert first["status"] == "written" and first["previous_sha256"] == ""


# --- `deft ingest` refuses what no model can use, and leaves the store as it was ----------

runner = CliRunner()


@pytest.fixture
def furnace_store(tmp_path: Path) -> Path:
    return store_with(tmp_path / "store", "furnace")


def rows(count: int, start: float = 0.0) -> str:
    """A CSV with a time column t at 0.5 s and two signals."""
    return "t,volt,temp\n" + "".join(f"{start + 0.5 * k},{k % 3},{20 + k}\n" for k in range(count))


def csv_ingest(tmp_path: Path, store: Path, text: str, *options: str) -> Result:
    path = tmp_path / "rig.csv"
    path.write_text(text)
    args = ["ingest", "--csv", str(path), "--inputs", "volt", "--outputs", "temp", "--dt", "0.5",
            "--test-fraction", "0"]  # fmt: skip  # (the options may give another)
    return runner.invoke(app, [*args, *options, "--name", "rig", "--store", str(store)])


@pytest.mark.parametrize(
    ("text", "options", "problem"),
    [
        (rows(20), ["--outputs", "volt"], "column 'volt' is both input 'u.volt' and output"),
        (rows(1), [], "train experiment 'train' has 1 sample(s), too few for the NARX history"),
        (rows(200), ["--history", "500"], "'train' has 200 sample(s), too few for the NARX hist"),
        (rows(10), ["--test-fraction", "0.2"], "test experiment 'test' has 2 sample(s)"),
        (rows(4) + "2.0,1,1\n1.5,1,1\n", [], "non-monotonic timestamps at samples 4 and 5"),
        (rows(4) + "1.5,1,1\n", [], "duplicate timestamps at samples 3 and 4"),
        (rows(4).replace("t,volt", "time,volt") + "2.5,1,1\n", [], "not uniform with period 0.5"),
    ],
)
def test_csv_that_no_model_can_use_is_refused(
    tmp_path: Path, furnace_store: Path, text: str, options: list[str], problem: str
) -> None:
    before = snapshot(furnace_store)
    result = csv_ingest(tmp_path, furnace_store, text, *options)
    assert result.exit_code == 1, result.output
    assert "rig.csv" in result.output and problem in result.output, result.output
    assert snapshot(furnace_store) == before


def test_csv_time_column_is_recognized_unless_it_is_a_channel(
    tmp_path: Path, furnace_store: Path
) -> None:
    assert csv_ingest(tmp_path, furnace_store, rows(20, start=10.0)).exit_code == 0
    stored = read_dataset(furnace_store, "rig").experiments[0].t
    np.testing.assert_array_equal(stored, 10.0 + 0.5 * np.arange(20))  # the column, not k * dt
    as_channel = csv_ingest(tmp_path, furnace_store, rows(20, start=10.0), "--inputs", "t")
    assert as_channel.exit_code == 0, as_channel.output
    assert read_dataset(furnace_store, "rig").experiments[0].t[0] == 0.0
    both = csv_ingest(tmp_path, furnace_store, rows(20).replace("volt", "time"), "--inputs", "")
    assert both.exit_code == 2 and "'t' and 'time'" in both.output


def test_catalog_value_errors_name_the_file_the_entry_and_the_key(
    tmp_path: Path, furnace_store: Path
) -> None:
    catalog = tmp_path / "catalog.yaml"
    entry = {**load_catalog(CATALOG)["furnace"], "dt": "0.1s"}
    catalog.write_text(yaml.safe_dump({"datasets": {"rig": entry}}))
    before = snapshot(furnace_store)
    result = runner.invoke(
        app, ["ingest", "rig", "--catalog", str(catalog), "--store", str(furnace_store)]
    )
    assert result.exit_code == 1
    assert (
        f"{catalog}: entry 'rig': 'dt' must be a positive number of seconds, got '0.1s'"
        in result.output
    ), result.output
    assert snapshot(furnace_store) == before
