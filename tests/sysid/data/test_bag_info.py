"""`deft bag info`: what a bag holds, checked against its messages read directly; every
listed path is one a mapping can name."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from sysid.data import DataError
from sysid.data.bag_info import bag_info
from sysid.data.bags import read_bag, resolve_field
from tests.conftest import RAW, REPO

JACKAL = RAW / "bags" / "jackal_test2.bag"
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
START = 1_700_000_000 * 10**9


def test_jackal_topics_counts_rates_and_fields_match_its_messages() -> None:
    topics = {t.topic: t for t in bag_info(JACKAL, scan=200)}
    with AnyReader([JACKAL], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        expected = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        times: dict[str, list[int]] = {topic: [] for topic in expected}
        first: dict[str, list[Any]] = {topic: [] for topic in expected}
        for connection, log_time, raw in reader.messages():
            times[connection.topic].append(log_time)
            if len(first[connection.topic]) < 200:
                first[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    assert {name: (t.msgtype, t.count) for name, t in topics.items()} == expected
    for name, topic in topics.items():
        t = np.asarray(times[name]) / 1e9
        assert topic.rate_hz == pytest.approx((len(t) - 1) / (t[-1] - t[0]), rel=1e-12)
        assert topic.scanned == 200 and topic.stamps == ("header.stamp",)
    imu = {f.path: f for f in topics["/imu/data"].fields}
    # the fields the vendored mapping names are listed, with the messages' own values
    for path, read in (("angular_velocity.z", lambda m: m.angular_velocity.z),
                       ("linear_acceleration.x", lambda m: m.linear_acceleration.x)):  # fmt: skip
        values = [read(m) for m in first["/imu/data"]]
        assert imu[path].values == tuple(values[:3])
        assert imu[path].std == pytest.approx(np.std(values), rel=1e-12)
    assert imu["orientation_covariance[i]"].length == 9
    odom = {f.path for f in topics["/jackal_velocity_controller/odom"].fields}
    assert {"twist.twist.linear.x", "twist.twist.angular.z", "pose.covariance[i]"} <= odom
    assert "header.frame_id" not in odom  # text is not a channel
    for name, topic in topics.items():  # every listed path resolves as a mapping's would
        for field in topic.fields:
            value = resolve_field(first[name][0], field.path.replace("[i]", "[0]"))
            assert value == field.values[0], field.path


def _transform(child: str, x: float, t_ns: int) -> Any:
    types = ROS2.types
    stamp = types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="map")
    vector = types["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0)
    rotation = types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    transform = types["geometry_msgs/msg/Transform"](translation=vector, rotation=rotation)
    return types["geometry_msgs/msg/TransformStamped"](
        header=header, child_frame_id=child, transform=transform
    )


def test_arrays_of_messages_are_listed_by_key_and_the_listed_path_ingests(
    tmp_path: Path,
) -> None:
    bag = tmp_path / "tf"  # a ROS2 bag folder (ROS1 Noetic's store lacks tf2_msgs)
    msgtype = "tf2_msgs/msg/TFMessage"
    with Writer(bag, version=9) as writer:
        connection = writer.add_connection("/tf", msgtype, typestore=ROS2)
        for k in range(50):
            t = START + k * 20_000_000
            transforms = [_transform("base_link", 0.1 * k, t), _transform("odom", -1.0, t)]
            message = ROS2.types[msgtype](transforms=transforms)
            writer.write(connection, t, ROS2.serialize_cdr(message, msgtype))
    (topic,) = bag_info(bag)
    assert topic.rate_hz == pytest.approx(50.0)
    fields = {f.path: f for f in topic.fields}
    path = "transforms[child_frame_id=base_link].transform.translation.x"
    assert fields[path].values == pytest.approx((0.0, 0.1, 0.2))
    assert fields["transforms[child_frame_id=odom].transform.translation.x"].std == 0.0
    assert "transforms[child_frame_id=odom].header.stamp" in topic.stamps
    mapping = tmp_path / "tf.yaml"
    mapping.write_text(yaml.safe_dump({
        "period": 0.02, "history": {"u": 1, "y": 1},
        "channels": {"u.x": {"topic": "/tf", "field": path, "unit": "m"},
                     "y.x": {"topic": "/tf", "field": path, "unit": "m"}},
    }))  # fmt: skip
    dataset = read_bag(bag, mapping, "tf")
    assert dataset.experiments[0].y[:3, 0] == pytest.approx([0.0, 0.1, 0.2])


def test_missing_or_truncated_bags_are_named(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"nope\.bag: bag not found"):
        bag_info(tmp_path / "nope.bag")
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(JACKAL.read_bytes()[:1000])
    with pytest.raises(DataError, match=r"truncated\.bag: cannot open bag"):
        bag_info(truncated)


def _deft(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pipelines.cli", *args], capture_output=True, text=True,
        timeout=120, cwd=REPO, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"},
    )  # fmt: skip


def test_the_command_prints_topics_fields_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "info.json"
    done = _deft("bag", "info", str(JACKAL), "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "/imu/data (sensor_msgs/msg/Imu): 3061 messages, 50.0 Hz" in done.stdout
    assert (
        "angular_velocity.z" in done.stdout and "orientation_covariance[i] (i < 9)" in done.stdout
    )
    listed = json.loads(out.read_text())
    assert [t["topic"] for t in listed] == ["/imu/data", "/jackal_velocity_controller/odom"]
    missing = _deft("bag", "info", str(tmp_path / "nope.bag"))
    assert missing.returncode == 1 and "Traceback" not in missing.stderr
    assert "nope.bag: bag not found" in missing.stderr
