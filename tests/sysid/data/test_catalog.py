"""The catalog builds every benchmark with the thesis' splits; bad raw files are refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from sysid.data import DataError, build_dataset, load_catalog
from tests.conftest import CATALOG, RAW

# (dataset, train samples, test samples, experiments, Du, Dy, L_u, L_y)
EXPECTED = [
    ("actuator", 512, 512, 2, 1, 1, 10, 10),
    ("ballbeam", 500, 500, 2, 1, 1, 10, 10),
    ("drive", 250, 250, 2, 1, 1, 10, 10),
    ("furnace", 148, 148, 2, 1, 1, 3, 3),
    ("dryer", 500, 500, 2, 1, 1, 2, 2),
    ("sarcos", 4044, 405, 66, 7, 7, 2, 2),
    ("synthetic1", 300, 100, 2, 1, 1, 1, 2),
    ("synthetic2", 300, 100, 2, 1, 1, 1, 1),
    ("synthetic3", 300, 100, 2, 1, 1, 1, 1),
    ("synthetic4", 500, 500, 2, 1, 1, 1, 2),
    ("synthetic5", 150, 100, 2, 1, 1, 1, 1),
    ("synthetic1-published", 300, 100, 2, 1, 1, 1, 2),
    ("synthetic2-published", 300, 100, 2, 1, 1, 1, 1),
    ("synthetic3-published", 300, 100, 2, 1, 1, 1, 1),
    ("synthetic4-published", 500, 500, 2, 1, 1, 1, 2),
    ("jackal", 2142, 918, 2, 2, 2, 2, 2),
]


@pytest.fixture(scope="module")
def catalog() -> dict[str, dict[str, object]]:
    return load_catalog(CATALOG)


def test_catalog_lists_exactly_the_expected_datasets(catalog: dict[str, dict[str, object]]) -> None:
    assert sorted(catalog) == sorted(row[0] for row in EXPECTED)


@pytest.mark.parametrize(("name", "train", "test", "experiments", "du", "dy", "lu", "ly"), EXPECTED)
def test_entry_builds_with_thesis_split(
    catalog: dict[str, dict[str, object]],
    name: str,
    train: int,
    test: int,
    experiments: int,
    du: int,
    dy: int,
    lu: int,
    ly: int,
) -> None:
    dataset = build_dataset(name, catalog[name], RAW)
    assert sum(e.num_samples for e in dataset.split("train")) == train
    assert sum(e.num_samples for e in dataset.split("test")) == test
    assert len(dataset.experiments) == experiments
    assert (len(dataset.inputs), len(dataset.outputs)) == (du, dy)
    assert (dataset.protocol.history_u, dataset.protocol.history_y) == (lu, ly)
    assert all(len(e.provenance.sha256) == 64 for e in dataset.experiments)


def test_contiguous_split_is_first_and_last_samples_of_the_file(
    catalog: dict[str, dict[str, object]],
) -> None:
    dataset = build_dataset("ballbeam", catalog["ballbeam"], RAW)
    raw = np.loadtxt(RAW / "sysid_benchmarks" / "ballbeam.dat")
    train, test = dataset.experiments
    np.testing.assert_array_equal(train.u[:, 0], raw[:500, 0])
    np.testing.assert_array_equal(test.y[:, 0], raw[500:, 1])
    np.testing.assert_allclose(test.t[0], 50.0)  # one recording: test time continues at 0.1 s


def test_sarcos_experiments_follow_the_ceil_rule(catalog: dict[str, dict[str, object]]) -> None:
    import scipy.io

    dataset = build_dataset("sarcos", catalog["sarcos"], RAW)
    raw = scipy.io.loadmat(RAW / "sarcos" / "sarcos_inv_test.mat")["sarcos_inv_test"]
    starts = [int(np.ceil(67.4 * k - 1e-9)) for k in range(67)]
    for k, e in enumerate(dataset.experiments):
        assert e.num_samples == starts[k + 1] - starts[k] if k < 65 else 4449 - starts[65]
        np.testing.assert_array_equal(e.y, raw[starts[k] : starts[k] + e.num_samples, :7])
        np.testing.assert_array_equal(e.u, raw[starts[k] : starts[k] + e.num_samples, 21:])
        assert e.split == ("train" if k < 60 else "test")
    # joint positions jump at the boundaries: median jump there 0.30 rad, inside 0.13 rad
    jumps = np.abs(np.diff(raw[:, :7], axis=0)).max(axis=1)
    at_boundary = np.zeros(jumps.size, dtype=bool)
    at_boundary[np.array(starts[1:66]) - 1] = True
    assert np.median(jumps[at_boundary]) > 2 * np.median(jumps[~at_boundary])


def copy_raw(tmp_path: Path, relative: str) -> Path:
    target = tmp_path / relative
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(RAW / relative, target)
    shutil.copy(RAW / "provenance.yaml", tmp_path / "provenance.yaml")
    return target


def test_corrupted_vendored_file_is_refused_by_its_sha256(
    tmp_path: Path, catalog: dict[str, dict[str, object]]
) -> None:
    target = copy_raw(tmp_path, "sysid_benchmarks/dryer.dat")
    target.write_text(target.read_text().replace("6.41", "6.42", 1))
    with pytest.raises(DataError, match=r"dryer\.dat: sha256 .* differs from provenance"):
        build_dataset("dryer", catalog["dryer"], tmp_path)


def entry(file: Path, **changes: object) -> dict[str, object]:
    base: dict[str, object] = {
        "file": str(file),
        "dt": 0.5,
        "split": {"train": 2, "test": 2},
        "history": {"u": 1, "y": 1},  # every experiment needs max(L_u, L_y) + 1 = 2 samples
        "channels": {"u.a": {"column": "a", "unit": "V"}, "y.b": {"column": "b", "unit": "m"}},
    }
    return base | changes


def write_csv(tmp_path: Path, text: str, name: str = "data.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD = "t,a,b\n0,1,2\n0.5,2,3\n1.0,3,4\n1.5,4,5\n"


@pytest.mark.parametrize(
    ("text", "changes", "message"),
    [
        (
            GOOD,
            {"channels": {"u.a": {"column": "a"}, "y.c": {"column": "c"}}},
            "column 'c' not found",
        ),
        (GOOD, {"channels": {"u.a": {"column": "a"}}}, "no output channel"),
        (
            GOOD,
            {"split": {"train": 3, "test": 3}},
            "split 3 train \\+ 3 test samples, but the file has 4",
        ),
        (
            "t,a,b\n0,1,2\n0.5,nan,3\n1.0,3,4\n1.5,4,5\n",
            {},
            "NaN/Inf value.* in u; first in channel 'u.a'",
        ),
        ("t,a,b\n0,1,2\n0.5,x,3\n1.0,3,4\n1.5,4,5\n", {}, "column 'a' is not numeric"),
        ("t,a,b\n0.5,1,2\n0,2,3\n1.0,3,4\n1.5,4,5\n", {"time": "t"}, "non-monotonic timestamps"),
        ("t,a,b\n0,1,2\n0,2,3\n1.0,3,4\n1.5,4,5\n", {"time": "t"}, "duplicate timestamps"),
        (
            "t,a,b\n0,1,2\n500,2,3\n1000,3,4\n1500,4,5\n",
            {"time": "t"},
            "not uniform with period 0.5 s",
        ),
        ("t,a,b\n", {}, "no samples"),
        (
            GOOD,
            {"channels": {"a": {"column": "a"}, "y.b": {"column": "b"}}},
            "must be named 'u.<name>'",
        ),
    ],
)
def test_bad_csv_is_refused_naming_the_file(
    tmp_path: Path, text: str, changes: dict[str, object], message: str
) -> None:
    path = write_csv(tmp_path, text)
    with pytest.raises(DataError, match=message) as info:
        build_dataset("x", entry(path, **changes), tmp_path)
    assert "data.csv" in str(info.value)


def test_csv_with_time_column_builds(tmp_path: Path) -> None:
    dataset = build_dataset("x", entry(write_csv(tmp_path, GOOD), time="t"), tmp_path)
    np.testing.assert_array_equal(dataset.experiments[1].t, [1.0, 1.5])
    np.testing.assert_array_equal(dataset.experiments[0].y[:, 0], [2, 3])


@pytest.mark.parametrize(
    ("name", "expected"),
    [("synthetic1", [0.29]), ("synthetic5", [0.0025]), ("synthetic4-published", [0.18]),
     ("dryer", None)],
)  # fmt: skip
def test_noise_free_test_outputs_carry_the_noise_of_a_measurement(
    catalog: dict[str, dict[str, object]], name: str, expected: list[float] | None
) -> None:
    std = build_dataset(name, catalog[name], RAW).test_measurement_std
    assert (std is None) if expected is None else std.tolist() == expected  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("given", "message"),
    [([0.1, 0.2], "'test_noise_std' has 2 values for 1 outputs"),
     (0.0, "'test_noise_std' must be a positive number, got 0.0"),
     ("loud", "'test_noise_std' must be a positive number, got 'loud'")],
)  # fmt: skip
def test_a_bad_test_noise_std_is_refused(tmp_path: Path, given: object, message: str) -> None:
    with pytest.raises(DataError, match=message):
        build_dataset("x", entry(write_csv(tmp_path, GOOD), test_noise_std=given), tmp_path)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("missing.csv", None, "file not found"),
        ("data.xlsx", b"PK\x03\x04", "unknown format '.xlsx'"),
        ("broken.mat", b"MATLAB 5.0 MAT-file" + b"\x00" * 20, "(cannot read|corrupt) .mat file"),
        ("broken.parquet", b"PAR1garbage", "cannot read .parquet file"),
    ],
)
def test_missing_unknown_and_corrupt_files_are_refused(
    tmp_path: Path, name: str, content: bytes | None, message: str
) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError, match=message) as info:
        build_dataset("x", entry(path), tmp_path)
    assert name in str(info.value)


def test_truncated_mat_file_is_refused(
    tmp_path: Path, catalog: dict[str, dict[str, object]]
) -> None:
    target = tmp_path / "actuator.mat"
    target.write_bytes((RAW / "sysid_benchmarks" / "actuator.mat").read_bytes()[:5000])
    with pytest.raises(DataError, match=r"actuator\.mat"):
        build_dataset("actuator", {**catalog["actuator"], "file": str(target)}, tmp_path)


def test_mat_variable_of_wrong_shape_is_refused(
    tmp_path: Path, catalog: dict[str, dict[str, object]]
) -> None:
    spec = {
        **catalog["sarcos"],
        "channels": {"u.all": {"column": "sarcos_inv_test"}, "y.q": {"column": "x"}},
    }
    with pytest.raises(DataError, match=r"variable 'sarcos_inv_test' has shape \(4449, 28\)"):
        build_dataset("sarcos", spec, RAW)


def test_malformed_catalog_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "catalog.yaml"
    path.write_text("datasets:\n  a: {file: x.csv, bag: y.bag}\n")
    with pytest.raises(DataError, match="exactly one of file, bag, synthetic"):
        load_catalog(path)
    path.write_text("datasets: [1, 2")
    with pytest.raises(DataError, match="invalid YAML"):
        load_catalog(path)


RIG = {
    "file": "rig.csv",
    "dt": 0.5,
    "split": {"train": 2, "test": 2},
    "channels": {"u.a": {"column": "a"}, "y.b": {"column": "b"}},
}
SYNTHETIC = {"synthetic": {"system": 1, "seed": 1}}


@pytest.mark.parametrize(
    ("base", "changes", "problem"),
    [
        (RIG, {"dt": "0.1s"}, "'dt' must be a positive number of seconds, got '0.1s'"),
        (RIG, {"dt": -1}, "'dt' must be a positive number of seconds, got -1"),
        (RIG, {"split": {"train": "2", "test": 2}}, "'split.train' must be a whole number"),
        (RIG, {"split": {"train": 2, "test": 2.5}}, "'split.test' must be a whole number"),
        (RIG, {"split": {"test_fraction": "0.3"}}, "'split.test_fraction' must be a number"),
        (RIG, {"split": {"test_fraction": 1.5}}, "'split.test_fraction' must be a number in"),
        (
            RIG,
            {"split": {"experiment_rows": "67", "train": 1, "test": 1}},
            "'split.experiment_rows' must be a number of rows >= 1, got '67'",
        ),
        (RIG, {"split": {"train": 2, "tset": 2}}, "'split' must be {train: N, test: M}"),
        (RIG, {"history": {"u": "two"}}, "'history.u' must be a whole number >= 0, got 'two'"),
        (RIG, {"history": {"y": 0}}, "'history.y' must be a whole number >= 1, got 0"),
        (RIG, {"history": [2, 2]}, "'history' must be a table {u: L_u, y: L_y}"),
        (RIG, {"period_known": "false"}, "'period_known' must be true or false, got 'false'"),
        (SYNTHETIC, {"synthetic": {"system": "one", "seed": 1}}, "'synthetic.system' must be"),
        (SYNTHETIC, {"synthetic": {"system": 9, "seed": 1}}, "synthetic system 9 not in"),
        (SYNTHETIC, {"synthetic": {"system": 1, "seed": "x"}}, "'synthetic.seed' must be a whole"),
        (SYNTHETIC, {"history": {"u": 1.5}}, "'history.u' must be a whole number >= 0, got 1.5"),
        (
            {"bag": "b.bag", "mapping": "m.yaml"},
            {"history": {"u": 1}},
            "unknown keys ['history'] for a bag entry",
        ),
    ],
)
def test_bad_entry_values_name_the_file_the_entry_and_the_key(
    tmp_path: Path, base: dict[str, object], changes: dict[str, object], problem: str
) -> None:
    path = tmp_path / "catalog.yaml"
    path.write_text(yaml.safe_dump({"datasets": {"rig": base | changes}}))
    with pytest.raises(DataError) as info:
        load_catalog(path)
    assert str(info.value).startswith(f"{path}: entry 'rig': {problem}")
    with pytest.raises(DataError) as built:  # an entry from no file names the entry alone
        build_dataset("rig", base | changes, tmp_path)
    assert str(built.value).startswith(f"catalog entry 'rig': {problem}")


def test_one_column_as_input_and_output_is_refused(tmp_path: Path) -> None:
    path = write_csv(tmp_path, GOOD)
    channels = {"u.a": {"column": "a"}, "y.a": {"column": "a"}, "y.b": {"column": "b"}}
    with pytest.raises(
        DataError, match=r"column 'a' is both input 'u\.a' and output 'y\.a'"
    ) as info:
        build_dataset("x", entry(path, channels=channels), tmp_path)
    assert "data.csv" in str(info.value)
    by_column = {
        "u.a": {"column": "a", "test_column": "b"},
        "y.b": {"column": "b", "test_column": "b"},
    }
    with pytest.raises(DataError, match=r"column 'b' is both input 'u\.a' and output 'y\.b'"):
        build_dataset("x", entry(path, channels=by_column, split="by_column"), tmp_path)


@pytest.mark.parametrize(
    ("changes", "problem"),
    [
        ({"history": {"u": 3, "y": 3}}, "train experiment 'train' has 2 sample(s)"),
        ({"split": {"train": 3, "test": 1}}, "test experiment 'test' has 1 sample(s)"),
    ],
)
def test_experiment_shorter_than_the_history_is_refused(
    tmp_path: Path, changes: dict[str, object], problem: str
) -> None:
    path = write_csv(tmp_path, GOOD)
    with pytest.raises(DataError) as info:
        build_dataset("x", entry(path, **changes), tmp_path)
    message = str(info.value)
    assert message.startswith(f"{path}: dataset 'x': {problem}"), message
    assert "needs at least" in message
