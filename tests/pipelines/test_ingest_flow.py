"""The ingest flow on the whole catalog: counts, idempotence, failures, retries."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest
from rich.console import Console

from pipelines.ingest import IngestFailed, ingest
from pipelines.tables import manifest_table
from sysid.data import load_catalog, store
from tests.conftest import CATALOG, RAW, snapshot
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
    before = snapshot(tmp_path)
    broken = {**entries["dryer"], "split": {"train": 10, "test": 10}}
    with pytest.raises(IngestFailed) as info:
        ingest({"dryer": broken, "furnace": entries["furnace"]}, str(tmp_path), str(RAW))
    rows = {row["dataset"]: row for row in info.value.manifest}
    assert rows["dryer"]["status"] == "failed" and "dryer.dat" in rows["dryer"]["error"]
    assert rows["furnace"]["status"] == "written"
    assert {k: v for k, v in snapshot(tmp_path).items() if k.startswith("dataset=dryer")} == before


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
