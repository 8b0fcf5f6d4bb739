"""The ``deft`` command line: every command, and every bad input exits non-zero naming the file."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from pipelines.cli import app
from sysid.data.store import read_description
from tests.conftest import RAW, REPO, snapshot
from tests.sysid.data.test_bags import FLOAT, POINT, signals, write_bag, write_mapping

runner = CliRunner()
DEFT = Path(sys.executable).parent / "deft"


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """A store that already holds one dataset, so 'unchanged' is checked on real content."""
    root = tmp_path / "store"
    result = runner.invoke(app, ["ingest", "furnace", "--store", str(root)])
    assert result.exit_code == 0, result.output
    return root


@pytest.mark.parametrize(
    "command",
    [[], ["ingest"], ["datasets"], ["datasets", "list"], ["datasets", "show"], ["demo"]],
)
def test_every_command_has_help(command: list[str]) -> None:
    result = runner.invoke(app, [*command, "--help"])
    assert result.exit_code == 0 and "Usage" in result.output


def test_list_and_show(store: Path) -> None:
    listing = runner.invoke(app, ["datasets", "list", "--store", str(store)])
    assert listing.exit_code == 0 and "furnace" in listing.output and "148" in listing.output
    shown = runner.invoke(app, ["datasets", "show", "furnace", "--store", str(store)])
    assert shown.exit_code == 0, shown.output
    for text in (
        "y.co2",
        "%",
        "u.gas_rate",
        "148 train, 148 test",
        "sysid_benchmarks/gas_furnace.csv",
        "ce46e11490a11ac254a959d42d5858f66b3c8013a1b667e553b3d890c67e4d43",
        "L_u=3",
    ):
        assert text in shown.output, text
    missing = runner.invoke(app, ["datasets", "show", "nope", "--store", str(store)])
    assert missing.exit_code == 1 and "no dataset 'nope'" in missing.output


def test_csv_ingest_with_units_and_time(tmp_path: Path, store: Path) -> None:
    csv = tmp_path / "rig.csv"
    csv.write_text("time,volt,temp\n" + "".join(f"{0.5 * k},{k % 3},{20 + k}\n" for k in range(10)))
    args = [
        "ingest",
        "--csv",
        str(csv),
        "--inputs",
        "volt",
        "--outputs",
        "temp",
        "--dt",
        "0.5",
        "--units",
        "volt=V,temp=degC",
        "--time",
        "time",
        "--test-fraction",
        "0.3",  # 3 test samples: at least max(L_u, L_y) + 1 = 3, or the ingest refuses them
        "--name",
        "rig",
        "--store",
        str(store),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    frame = pd.read_parquet(store / "dataset=rig")
    assert list(frame.columns) == ["experiment", "t", "u.volt", "y.temp", "split"]
    assert (frame["split"] == "test").sum() == 3
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "unchanged" in again.output


def test_parquet_file_ingests_like_a_csv(tmp_path: Path, store: Path) -> None:
    table = tmp_path / "rig.parquet"
    pd.DataFrame({"volt": [1.0, 2.0, 3.0], "temp": [20.0, 21.0, 22.5]}).to_parquet(table)
    args = ["ingest", "--csv", str(table), "--inputs", "volt", "--outputs", "temp", "--dt", "1",
            "--test-fraction", "0"]  # fmt: skip
    result = runner.invoke(app, [*args, "--name", "pq", "--store", str(store)])
    assert result.exit_code == 0, result.output
    assert pd.read_parquet(store / "dataset=pq")["y.temp"].tolist() == [20.0, 21.0, 22.5]


def test_headerless_table_by_position_unknown_period_and_two_histories(
    tmp_path: Path, store: Path
) -> None:
    table = tmp_path / "rig.dat"
    table.write_text("".join(f"{k % 3} {0.5 * k}\n" for k in range(20)))
    args = ["ingest", "--csv", str(table), "--inputs", "0", "--outputs", "1", "--period-unknown",
            "--history", "1,2", "--name", "dat", "--store", str(store)]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    description = read_description(store, "dat")
    assert description["protocol"] == {"history_u": 1, "history_y": 2}
    assert description["info"]["period_known"] == "false"
    frame = pd.read_parquet(store / "dataset=dat")
    assert (frame["split"] == "test").sum() == 6  # the default test fraction, 0.3
    train = frame[frame["split"] == "train"]
    assert train["y.1"].tolist()[:3] == [0.0, 0.5, 1.0] and train["t"].tolist()[:2] == [0.0, 1.0]
    for bad in (["--history", "0"], ["--history", "a,b"], ["--dt", "0.1"]):
        refused = runner.invoke(app, [*args[:-2], *bad, "--store", str(store)])
        assert refused.exit_code != 0


def test_bag_ingest(tmp_path: Path, store: Path) -> None:
    bag = write_bag(tmp_path / "rig.bag", "ros1", signals())
    result = runner.invoke(
        app,
        [
            "ingest",
            "--bag",
            str(bag),
            "--mapping",
            str(write_mapping(tmp_path / "m.yaml")),
            "--name",
            "rig",
            "--store",
            str(store),
        ],
    )
    assert result.exit_code == 0, result.output
    assert len(pd.read_parquet(store / "dataset=rig")) == 80


def assert_refused(
    args: list[str], file: str, problem: str, store: Path, before: dict[str, bytes]
) -> None:
    """``deft ingest ARGS`` exits 1, names the file and the problem, and leaves the store."""
    result = runner.invoke(app, ["ingest", *args, "--name", "bad", "--store", str(store)])
    assert result.exit_code == 1, (args, result.output)
    assert file in result.output and problem in result.output, result.output
    assert snapshot(store) == before


def bad_csv_cases(tmp: Path) -> list[tuple[list[str], str, str]]:
    """(arguments, file the message names, problem) for each bad CSV input."""

    def csv(name: str, text: str) -> str:
        (tmp / name).write_text(text)
        return str(tmp / name)

    good = "t,a,b\n0,1,2\n0.1,2,3\n0.2,3,4\n"
    (tmp / "sheet.xlsx").write_bytes(b"PK\x03\x04")
    return [
        ([str(tmp / "missing.csv"), "--outputs", "b"], "missing.csv", "file not found"),
        ([str(tmp / "sheet.xlsx"), "--outputs", "b"], "sheet.xlsx", "unknown format"),
        ([csv("cols.csv", good), "--outputs", "c"], "cols.csv", "column 'c' not found"),
        (
            [csv("nan.csv", "t,a,b\n0,1,2\n0.1,2,nan\n0.2,3,4\n"), "--outputs", "b"],
            "nan.csv",
            "NaN/Inf",
        ),
        (
            [csv("order.csv", "t,a,b\n0,1,2\n0.2,2,3\n0.1,3,4\n"), "--outputs", "b", "--time", "t"],
            "order.csv",
            "non-monotonic timestamps",
        ),
        (
            [csv("dup.csv", "t,a,b\n0,1,2\n0.1,2,3\n0.1,3,4\n"), "--outputs", "b", "--time", "t"],
            "dup.csv",
            "duplicate timestamps",
        ),
        (
            [csv("ms.csv", "t,a,b\n0,1,2\n100,2,3\n200,3,4\n"), "--outputs", "b", "--time", "t"],
            "ms.csv",
            "not uniform with period 0.1 s",
        ),
        ([csv("empty.csv", "t,a,b\n"), "--outputs", "b"], "empty.csv", "no samples"),
    ]


def test_bad_csv_exits_nonzero_naming_the_file_and_writes_nothing(
    tmp_path: Path, store: Path
) -> None:
    before = snapshot(store)
    for args, file, problem in bad_csv_cases(tmp_path):
        csv_args = ["--csv", *args, "--inputs", "a", "--dt", "0.1", "--test-fraction", "0"]
        assert_refused(csv_args, file, problem, store, before)


def test_bad_bags_exit_nonzero_naming_the_file_and_write_nothing(
    tmp_path: Path, store: Path
) -> None:
    good = write_bag(tmp_path / "good.bag", "ros1", signals())
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(good.read_bytes()[:2000])
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes(os.urandom(4096))
    empty = write_bag(tmp_path / "empty", "sqlite3", {"/cmd": (FLOAT, []), "/pos": (POINT, [])})
    mapping = write_mapping(tmp_path / "m.yaml")
    no_output = write_mapping(
        tmp_path / "no_output.yaml", channels={"u.cmd": {"topic": "/cmd", "field": "data"}}
    )
    topic = write_mapping(
        tmp_path / "topic.yaml", channels={"y.x": {"topic": "/gps", "field": "x"}}
    )
    field = write_mapping(
        tmp_path / "field.yaml", channels={"y.x": {"topic": "/pos", "field": "point.q"}}
    )
    cases = [
        (empty, mapping, "empty", "no samples"),
        (truncated, mapping, "truncated.bag", "truncated or corrupt"),
        (corrupt, mapping, "corrupt.bag", "truncated or corrupt"),
        (good, topic, "good.bag", "topic '/gps'"),
        (good, field, "good.bag", "field 'point.q'"),
        (good, no_output, "no_output.yaml", "no output channel"),
        (tmp_path / "absent.bag", mapping, "absent.bag", "bag not found"),
    ]
    before = snapshot(store)
    for bag, mapping_file, file, problem in cases:
        bag_args = ["--bag", str(bag), "--mapping", str(mapping_file)]
        assert_refused(bag_args, file, problem, store, before)


def test_usage_errors(store: Path) -> None:
    assert runner.invoke(app, ["ingest", "--store", str(store)]).exit_code == 2
    assert runner.invoke(app, ["ingest", "--bag", "x.bag", "--name", "x"]).exit_code == 2
    unknown = runner.invoke(app, ["ingest", "nope", "--store", str(store)])
    assert unknown.exit_code == 1 and "catalog.yaml" in unknown.output and "nope" in unknown.output


def test_installed_entry_point_runs_the_flow_without_a_server(tmp_path: Path) -> None:
    """The real ``deft`` script in a fresh process with no Prefect API set: it finds (or
    starts) Deft's local Prefect server."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    done = subprocess.run(
        [str(DEFT), "ingest", "actuator", "sarcos", "--store", str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stdout + done.stderr
    frame = pd.read_parquet(tmp_path, filters=[("dataset", "=", "sarcos")])
    assert len(frame) == 4449 and frame["experiment"].nunique() == 66
    assert shutil.which("deft") or DEFT.exists()


def test_mapping_files_in_the_repository_parse() -> None:
    for path in [
        RAW / "bags" / "jackal_test2.mapping.yaml",
        *(REPO / "tests" / "data" / "mappings").glob("*.yaml"),
    ]:
        assert yaml.safe_load(path.read_text())["channels"]
