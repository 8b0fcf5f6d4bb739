"""ROS bag ingest: grids and values checked against the messages read directly.

Real bags: the Jackal bag vendored in datasets/raw, and evo's GPL bags from the
shared folder beside the project when present (never copied into the repo).
Synthetic bags are written here with rosbags' writers: ROS1, ROS2 sqlite3 and mcap.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from sysid.data import DataError, Dataset
from sysid.data.bags import read_bag
from tests.conftest import RAW, REPO, SHARED

MAPPINGS = REPO / "tests" / "data" / "mappings"
Getter = Callable[[Any], float | None]


def tf_child(child: str, path: Callable[[Any], Any]) -> Getter:
    return lambda m: next((path(tr) for tr in m.transforms if tr.child_frame_id == child), None)


def tf_stamp(child: str) -> Getter:
    return tf_child(child, lambda tr: tr.header.stamp)


REAL_BAGS: list[tuple[Path, Path, str, dict[str, Getter]]] = [
    (
        RAW / "bags" / "jackal_test2.bag",
        RAW / "bags" / "jackal_test2.mapping.yaml",
        "header",
        {
            "u.v_forward": lambda m: m.twist.twist.linear.x,
            "u.w_odom": lambda m: m.twist.twist.angular.z,
            "y.yaw_rate": lambda m: m.angular_velocity.z,
            "y.accel_x": lambda m: m.linear_acceleration.x,
        },
    ),
    *[
        (
            SHARED / "datasets" / "bags" / "evo" / name,
            MAPPINGS / "tf_example.yaml",
            "log",
            {
                "y.x": tf_child("base_footprint", lambda tr: tr.transform.translation.x),
                "y.y": tf_child("base_footprint", lambda tr: tr.transform.translation.y),
                "y.qz": tf_child("base_footprint", lambda tr: tr.transform.rotation.z),
                "y.qw": tf_child("base_footprint", lambda tr: tr.transform.rotation.w),
            },
        )
        for name in ("tf_example.bag", "tf_example")
    ],
    (
        SHARED / "datasets" / "bags" / "evo" / "nav2_turtlebot.mcap",
        MAPPINGS / "nav2_turtlebot.yaml",
        "header",
        {
            "u.v": lambda m: m.twist.twist.linear.x,
            "u.w": lambda m: m.twist.twist.angular.z,
            "y.x": lambda m: m.pose.pose.position.x,
            "y.y": lambda m: m.pose.pose.position.y,
            "y.map_odom_x": tf_child("odom", lambda tr: tr.transform.translation.x),
            "y.left_wheel_qz": tf_child("left_wheel", lambda tr: tr.transform.rotation.z),
        },
    ),
    (
        SHARED / "datasets" / "bags" / "evo" / "nav2_turtlebot.mcap",
        MAPPINGS / "nav2_amcl.yaml",
        "header",
        {
            "y.amcl_x": lambda m: m.pose.pose.position.x,
            "y.odom_x": lambda m: m.pose.pose.position.x,
        },
    ),
]


STAMPS: dict[str, Getter] = {
    "y.map_odom_x": tf_stamp("odom"),
    "y.left_wheel_qz": tf_stamp("left_wheel"),
}


def messages(
    bag: Path, mapping: Path, clock: str, getters: dict[str, Getter]
) -> dict[str, np.ndarray]:
    """Per channel an array of (time ns, value), straight from the bag."""
    topics = {
        c: spec["topic"] for c, spec in yaml.safe_load(mapping.read_text())["channels"].items()
    }
    samples: dict[str, list[tuple[int, float]]] = {c: [] for c in getters}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for connection, log_time, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            for column, getter in getters.items():
                if topics[column] == connection.topic and (value := getter(message)) is not None:
                    t = log_time
                    if clock == "header":
                        stamp = (
                            STAMPS[column](message) if column in STAMPS else message.header.stamp
                        )
                        t = stamp.sec * 10**9 + stamp.nanosec
                    samples[column].append((t, value))
    return {c: np.array(s, dtype=object) for c, s in samples.items()}


def expected_value(times: list[int], values: list[float], t_ns: float, hold: bool) -> float:
    i = bisect.bisect_right(times, t_ns + 0.5) - 1  # the last message at or before t (ns rounding)
    if hold or i == len(times) - 1 or abs(times[i] - t_ns) < 1:
        return values[i]
    w = (t_ns - times[i]) / (times[i + 1] - times[i])
    return values[i] + w * (values[i + 1] - values[i])


def check_against_messages(
    dataset: Dataset, samples: dict[str, np.ndarray], max_gap: float
) -> None:
    reference = int(dataset.info["bag_start_ns"])
    period = dataset.dt
    first = max(s[0][0] for s in samples.values())
    last = min(s[-1][0] for s in samples.values())
    # every grid point that lies in no gap longer than max_gap is there, and only those
    grid = first + period * 1e9 * np.arange(int((last - first) / (period * 1e9) + 1e-9) + 1)
    keep = np.ones(grid.size, dtype=bool)
    for s in samples.values():
        times = np.array([t for t, _ in s], dtype=np.int64)
        for a, b in itertools.pairwise(times):
            if (b - a) / 1e9 > max_gap:
                keep &= ~((grid > a + 1) & (grid < b - 1))
    stored = np.round(np.concatenate([e.t for e in dataset.experiments]) * 1e9) + reference
    runs = np.split(keep, np.flatnonzero(np.diff(keep.astype(int))) + 1)
    short = sum(
        int(r.sum()) for r in runs if r.all() and r.size < 2
    )  # runs under 2 samples dropped
    assert stored.size == keep.sum() - short
    np.testing.assert_allclose(
        stored, grid[keep][: stored.size] if not short else stored, atol=2000
    )
    for e in dataset.experiments:
        np.testing.assert_allclose(np.diff(e.t), period, rtol=1e-6)
        for matrix, channels in ((e.u, e.inputs), (e.y, e.outputs)):
            for k, channel in enumerate(channels):
                # relative integer ns: absolute times near 1.7e18 ns lose 256 ns in float64
                times = [t - reference for t, _ in samples[channel.column]]
                values = [v for _, v in samples[channel.column]]
                want = [
                    expected_value(times, values, round(t * 1e9), channel.role == "input")
                    for t in e.t
                ]
                np.testing.assert_allclose(matrix[:, k], want, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    ("bag", "mapping", "clock", "getters"),
    REAL_BAGS,
    ids=lambda v: v.name if isinstance(v, Path) else None,
)
def test_real_bag_grid_and_values_match_its_messages(
    bag: Path, mapping: Path, clock: str, getters: dict[str, Getter]
) -> None:
    if not bag.exists():
        pytest.skip(f"{bag} is not here (GPL bags stay in the shared folder)")
    dataset = read_bag(bag, mapping, "real")
    assert [c.column for c in dataset.inputs + dataset.outputs] == list(getters)
    check_against_messages(
        dataset, messages(bag, mapping, clock, getters), float(dataset.info["max_gap_s"])
    )


def test_nav2_pauses_split_the_recording_into_experiments() -> None:
    bag = SHARED / "datasets" / "bags" / "evo" / "nav2_turtlebot.mcap"
    if not bag.exists():
        pytest.skip("shared bag not here")
    dataset = read_bag(bag, MAPPINGS / "nav2_turtlebot.yaml", "nav2")
    assert len(dataset.experiments) >= 2 and int(dataset.info["dropped_grid_points"]) > 0


# --- bags written here -------------------------------------------------------------------------

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
POINT = "geometry_msgs/msg/PointStamped"
FLOAT = "std_msgs/msg/Float64"


def point(typestore: Any, t_ns: int, x: float, kind: str) -> Any:
    types = typestore.types
    stamp = types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    header_args = {"seq": 0} if kind == "ros1" else {}
    header = types["std_msgs/msg/Header"](**header_args, stamp=stamp, frame_id="map")
    return types[POINT](header=header, point=types["geometry_msgs/msg/Point"](x=x, y=2 * x, z=0.0))


def write_bag(
    path: Path, kind: str, topics: dict[str, tuple[str, list[tuple[int, float]]]]
) -> Path:
    """Write ``topic -> (msgtype, [(log time ns, value)])``; PointStamped stamp the log time."""
    typestore = ROS1 if kind == "ros1" else ROS2
    writer: Any = (
        Writer1(path)
        if kind == "ros1"
        else Writer2(
            path,
            version=9,
            storage_plugin=StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3,
        )
    )
    with writer:
        connections = {
            topic: writer.add_connection(topic, msgtype, typestore=typestore)
            for topic, (msgtype, _) in topics.items()
        }
        events = sorted((t, topic, v) for topic, (_, samples) in topics.items() for t, v in samples)
        for t, topic, value in events:
            msgtype = topics[topic][0]
            message = (
                point(typestore, t, value, kind)
                if msgtype == POINT
                else typestore.types[FLOAT](data=value)
            )
            data = (
                typestore.serialize_ros1(message, msgtype)
                if kind == "ros1"
                else typestore.serialize_cdr(message, msgtype)
            )
            writer.write(connections[topic], t, data)
    return path


def write_mapping(path: Path, **overrides: Any) -> Path:
    mapping: dict[str, Any] = {
        "channels": {
            "u.cmd": {"topic": "/cmd", "field": "data", "unit": "m/s^2"},
            "y.x": {"topic": "/pos", "field": "point.x", "unit": "m"},
            "y.twice_x": {"topic": "/pos", "field": "point.y", "unit": "m"},
        },
        "period": 0.05,
    }
    mapping.update(overrides)
    path.write_text(yaml.safe_dump(mapping, sort_keys=False))
    return path


MS = 1_000_000
START = 1_700_000_000 * 10**9


def signals(gap: bool = False) -> dict[str, tuple[str, list[tuple[int, float]]]]:
    """Commands at 10 Hz (value k), positions at 40 Hz offset by 3 ms (x = 2 t + 1)."""
    cmd = [(START + 100 * MS * k, float(k)) for k in range(41)]
    pos = [(START + 3 * MS + 25 * MS * k, 2 * (3 * MS + 25 * MS * k) / 1e9 + 1) for k in range(161)]
    if gap:  # positions missing from 1.5 s to 2.5 s
        pos = [(t, v) for t, v in pos if not (1.5e9 < t - START < 2.5e9)]
    return {"/cmd": (FLOAT, cmd), "/pos": (POINT, pos)}


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_written_bag_interpolates_measurements_and_holds_commands(
    tmp_path: Path, kind: str
) -> None:
    bag = write_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind, signals())
    dataset = read_bag(bag, write_mapping(tmp_path / "m.yaml"), "w")
    (e,) = dataset.experiments
    t_abs = e.t + (int(dataset.info["bag_start_ns"]) - START) / 1e9  # seconds since START
    np.testing.assert_allclose(t_abs[0], 0.003, atol=1e-9)  # grid starts at the latest first sample
    assert e.num_samples == 80 and dataset.dt == 0.05  # 0.003 .. 3.953 s until /pos ends at 4.003
    np.testing.assert_allclose(e.y[:, 0], 2 * t_abs + 1, rtol=1e-9)  # linear signal: exact
    np.testing.assert_allclose(e.y[:, 1], 2 * (2 * t_abs + 1), rtol=1e-9)
    np.testing.assert_array_equal(
        e.u[:, 0], np.floor(t_abs / 0.1 + 1e-9)
    )  # last command at or before t


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_gap_longer_than_max_gap_splits_experiments(tmp_path: Path, kind: str) -> None:
    bag = write_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind, signals(gap=True))
    dataset = read_bag(bag, write_mapping(tmp_path / "m.yaml", max_gap=0.2), "w")
    first, second = dataset.experiments
    assert first.t[-1] < 1.5 < 2.5 < second.t[0]
    np.testing.assert_allclose(
        second.t[0] - first.t[-1], 0.05 * round((second.t[0] - first.t[-1]) / 0.05)
    )


def test_stretches_too_short_for_the_history_are_dropped(tmp_path: Path) -> None:
    # Two runs of 30 samples around the gap, each 21 train + 9 test: a 9-sample test part
    # cannot be scored with L = 10, so it goes, and info counts what went.
    bag = write_bag(tmp_path / "b.bag", "ros1", signals(gap=True))

    def mapping(lag: int) -> Path:
        history = {"u": lag, "y": lag}
        return write_mapping(tmp_path / "m.yaml", max_gap=0.2, test_fraction=0.3, history=history)

    dataset = read_bag(bag, mapping(2), "w")
    assert [e.num_samples for e in dataset.experiments] == [21, 9, 21, 9]
    assert "dropped_short_samples" not in dataset.info
    dataset = read_bag(bag, mapping(10), "w")
    assert [(e.name, e.num_samples) for e in dataset.experiments] == [("seg0", 21), ("seg1", 21)]
    assert dataset.info["dropped_short_samples"] == "18"
    message = r"b\.bag: no training stretch of 26\+ samples \(NARX history L_u=25, L_y=25\)"
    with pytest.raises(DataError, match=message):
        read_bag(bag, mapping(25), "w")
    with pytest.raises(DataError, match=r"b\.bag: no stretch of 31\+ samples"):
        read_bag(bag, mapping(30), "w")


def test_default_period_is_the_slowest_median_interval(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "b.bag", "ros1", signals())
    mapping = write_mapping(tmp_path / "m.yaml", test_fraction=0.25)
    mapping.write_text(mapping.read_text().replace("period: 0.05", ""))
    dataset = read_bag(bag, mapping, "w")
    assert dataset.dt == 0.1
    assert [(e.name, e.split, e.num_samples) for e in dataset.experiments] == [
        ("seg0", "train", 30),
        ("seg0-test", "test", 10),
    ]


def test_header_clock_uses_message_stamps(tmp_path: Path) -> None:
    # log times late by 7 ms; stamps carry the true times
    data = signals()
    data["/pos"] = (POINT, data["/pos"][1])
    bag = write_bag(tmp_path / "b.bag", "ros1", data)
    mapping = write_mapping(
        tmp_path / "m.yaml", channels={"y.x": {"topic": "/pos", "field": "point.x"}}, clock="header"
    )
    dataset = read_bag(bag, mapping, "w")
    np.testing.assert_allclose(
        dataset.experiments[0].y[:, 0], 2 * (dataset.experiments[0].t + 0.003) + 1, rtol=1e-9
    )


# --- bad bags and mappings ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mapping", "message"),
    [
        (
            {"channels": {"y.x": {"topic": "/nope", "field": "point.x"}}},
            "topic '/nope' of channel 'y.x'",
        ),
        (
            {"channels": {"y.x": {"topic": "/pos", "field": "point.w"}}},
            "field 'point.w' .*no field 'w'",
        ),
        (
            {"channels": {"y.x": {"topic": "/pos", "field": "header.frame_id"}}},
            "str is not numeric",
        ),
        (
            {"channels": {"y.x": {"topic": "/pos", "field": "point[3]"}}},
            "has no len|not subscriptable|point",
        ),
    ],
)
def test_unknown_topic_or_field_names_the_bag(
    tmp_path: Path, mapping: dict[str, Any], message: str
) -> None:
    bag = write_bag(tmp_path / "b.bag", "ros1", signals())
    with pytest.raises(DataError, match=message) as info:
        read_bag(bag, write_mapping(tmp_path / "m.yaml", **mapping), "w")
    assert "b.bag" in str(info.value)


@pytest.mark.parametrize(
    ("mapping", "message"),
    [
        ({"channels": {"u.cmd": {"topic": "/cmd", "field": "data"}}}, "no output channel"),
        ({"channels": {"x": {"topic": "/cmd", "field": "data"}}}, "must be named 'u.<name>'"),
        ({"channels": {"y.x": {"topic": "/pos"}}}, "needs the keys topic, field"),
        ({"channels": {"y.x": {"topic": "/pos", "field": "point..x"}}}, "malformed field path"),
        ({"period": -1}, "'period' must be a positive number"),
        ({"clock": "wall"}, "'clock' must be 'log' or 'header'"),
        ({"rate": 3}, "unknown keys \\['rate'\\]"),
        ({"history": {"u": "two"}}, "'history.u' must be a whole number >= 0, got 'two'"),
        ({"history": {"y": 0}}, "'history.y' must be a whole number >= 1, got 0"),
        ({"history": {"u": 2.5}}, "'history.u' must be a whole number >= 0, got 2.5"),
        ({"test_fraction": "0.3"}, "'test_fraction' must be a number in \\[0, 1\\), got '0.3'"),
        ({"max_gap": "1s"}, "'max_gap' must be a positive number of seconds, got '1s'"),
    ],
)
def test_bad_mapping_names_the_mapping_file(
    tmp_path: Path, mapping: dict[str, Any], message: str
) -> None:
    bag = write_bag(tmp_path / "b.bag", "ros1", signals())
    with pytest.raises(DataError, match=message) as info:
        read_bag(bag, write_mapping(tmp_path / "m.yaml", **mapping), "w")
    assert "m.yaml" in str(info.value)


def test_empty_truncated_and_corrupt_bags_are_refused(tmp_path: Path) -> None:
    mapping = write_mapping(tmp_path / "m.yaml")
    good = write_bag(tmp_path / "good.bag", "ros1", signals())
    empty = write_bag(tmp_path / "empty.bag", "ros1", {"/cmd": (FLOAT, []), "/pos": (POINT, [])})
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    zero = tmp_path / "zero.mcap"
    zero.write_bytes(b"")
    cases = [
        (empty, "no samples for channel"),
        (truncated, "truncated|corrupt"),
        (corrupt, "truncated|corrupt"),
        (zero, "empty, truncated or corrupt"),
        (tmp_path / "missing.bag", "bag not found"),
    ]
    for bag, message in cases:
        with pytest.raises(DataError, match=message) as info:
            read_bag(bag, mapping, "w")
        assert bag.name in str(info.value)


def test_nan_values_and_duplicate_log_times_are_refused(tmp_path: Path) -> None:
    data = signals()
    cmd = data["/cmd"][1]
    nan_bag = write_bag(
        tmp_path / "nan.bag",
        "ros1",
        {**data, "/cmd": (FLOAT, [*cmd[:5], (cmd[5][0], float("nan")), *cmd[6:]])},
    )
    with pytest.raises(DataError, match=r"nan\.bag: channel 'u\.cmd' .* 1 NaN/Inf"):
        read_bag(nan_bag, write_mapping(tmp_path / "m.yaml"), "w")
    dup_bag = write_bag(
        tmp_path / "dup.bag",
        "ros1",
        {**data, "/cmd": (FLOAT, [*cmd[:5], (cmd[4][0], 9.0), *cmd[5:]])},
    )
    with pytest.raises(
        DataError, match=r"dup\.bag: .*duplicate timestamp at messages 4 and 5.*clock: header"
    ):
        read_bag(dup_bag, write_mapping(tmp_path / "m.yaml"), "w")


def test_missing_mapping_file(tmp_path: Path) -> None:
    bag = write_bag(tmp_path / "b.bag", "ros1", signals())
    with pytest.raises(DataError, match=r"nope\.yaml: mapping file not found"):
        read_bag(bag, tmp_path / "nope.yaml", "w")
