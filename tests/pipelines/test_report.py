"""The main job's report: summary, scores with the best in bold, figures, lineage."""

from __future__ import annotations

import re
from pathlib import Path

from pipelines.flows.bench_sysid import run_benchmark
from pipelines.reports.report import write_report
from sysid.data import stored_sha256
from tests.conftest import store_with
from tests.pages import assert_pages_self_contained


def test_the_report_leads_with_a_summary_and_ends_with_the_lineage(
    tmp_path: Path, own_tracking_store: str
) -> None:
    store = store_with(tmp_path / "store", "synthetic3")
    out = tmp_path / "demo" / "demo.json"
    options = {"gp-narx": {"num_inducing": 10, "num_steps": 5}}
    result = run_benchmark(["synthetic3"], ["arx", "gp-narx"], [1], out, store, options=options)
    rows = {r["model"]: r for r in result["rows"]}
    checks = ["ok synthetic3-arx v1: logged RMSE 0.7, reloaded 0.7 (relative difference 0.0e+00)"]
    lineage = {
        "date": "2026-12-17 04:00 UTC", "git_commit": "0123456789abcdef", "store": store,
        "tracking_uri": own_tracking_store,
        "datasets": {"synthetic3": stored_sha256(store, "synthetic3")},
    }  # fmt: skip
    champions = [(r["registered_model"], r["registered_version"], r["rmse"]) for r in rows.values()]
    page_path = write_report(
        tmp_path / "demo" / "report.html", result, tmp_path / "demo" / "demo-figures",
        champions, checks, lineage,
    )  # fmt: skip
    page = page_path.read_text()
    headings = re.findall(r"<h2>(.*?)</h2>", page)
    assert headings[0] == "Summary" and headings[-1] == "Lineage"
    best = min(rows.values(), key=lambda r: r["rmse"])
    assert f"lowest test RMSE {best['rmse']:.4g} by {best['model']}" in page
    assert f"<b>{best['rmse']:.4g}</b>" in page  # the best RMSE of the dataset in bold
    assert "1 of 1 champions reproduce" in page and "NLL" in page and "coverage95" in page
    for row in rows.values():  # every run and version, the data digest, the commit
        assert row["run_id"] in page and f"{row['registered_model']} v" in page
    assert lineage["datasets"]["synthetic3"] in page and "0123456789ab" in page
    assert "gp-narx: num_inducing=10, num_steps=5" in page
    assert page.count("<iframe") == 2 and "<style>" in page
    assert assert_pages_self_contained(tmp_path / "demo") == 4  # report, table, 2 figures
