"""ROS bag ingest: named message fields onto one uniform time grid.

A mapping file (YAML) names, for each channel, the topic and the field path
inside the message, and the unit::

    period: 0.02          # s; default: the largest per-channel median message interval
    max_gap: 0.1          # s; default: 5 periods. Longer gaps split experiments
    clock: log            # log (bag receive time) or header (each channel's stamp field)
    test_fraction: 0.0    # the last fraction of each experiment becomes test data
    history: {u: 2, y: 2} # NARX protocol L_u, L_y
    channels:
      u.v_cmd: {topic: /cmd_vel, field: linear.x, unit: m/s}
      y.elbow_angle: {topic: /joint_states, field: "position[2]", unit: rad}
      y.base_x: {topic: /tf, field: "transforms[child_frame_id=base_link].transform.translation.x",
                 stamp: "transforms[child_frame_id=base_link].header.stamp", unit: m}

Field paths are attribute names joined by dots; ``name[i]`` indexes an array
and ``name[key=value]`` picks the element whose ``key`` equals ``value``
(messages without such an element give no sample for that channel). With
``clock: header`` a channel's time is its ``stamp`` field (default
``header.stamp``); messages without a header need an explicit ``stamp``.

Resampling: grid points ``t_k = t_start + k * period`` from the latest first
sample to the earliest last sample over all channels. Outputs (measurements)
are interpolated linearly between the bracketing messages; inputs (commands)
are held from the last message at or before ``t_k`` (zero-order hold). A grid
point that falls inside a gap longer than ``max_gap`` of any channel is
dropped, and the runs of remaining points become separate experiments. A run
(or its train or test part) of at most ``max(L_u, L_y)`` samples is dropped
too, as no model can train on it or be scored on it; ``info`` counts the
samples so dropped (``dropped_short_samples``).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from sysid.data.errors import DataError
from sysid.data.experiment import Channel, Dataset, Experiment, Protocol, Provenance, Split
from sysid.data.values import history, number

_SEGMENT = re.compile(r"^(?P<name>[A-Za-z_]\w*)(?:\[(?P<selector>[^\]]+)\])?$")
_MAPPING_KEYS = {
    "period",
    "max_gap",
    "clock",
    "test_fraction",
    "history",
    "channels",
    "description",
}
_CHANNEL_KEYS = {"topic", "field", "unit", "stamp"}


@dataclass(frozen=True)
class ChannelSource:
    """Where one channel's samples come from."""

    channel: Channel
    topic: str
    field: str
    stamp: str = "header.stamp"
    """Field path of the message time used with ``clock: header``."""


@dataclass(frozen=True)
class BagMapping:
    """A parsed mapping file."""

    channels: tuple[ChannelSource, ...]
    period: float | None = None
    max_gap: float | None = None
    clock: str = "log"
    test_fraction: float = 0.0
    history_u: int = 2
    history_y: int = 2
    description: str = ""


def _seconds(raw: dict[str, Any], key: str, source: Path) -> float | None:
    if raw.get(key) is None:
        return None
    return number(
        raw[key], f"'{key}'", str(source), "a positive number of seconds", lambda v: v > 0
    )


def load_mapping(path: str | Path) -> BagMapping:
    """Parse and check a mapping file.

    Raises:
        DataError: missing file, invalid YAML, unknown keys, bad values, or no output channel.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "mapping file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        where = " ".join(str(error).split())  # yaml's multi-line report, on one line
        raise DataError(path, f"invalid YAML: {where}") from error
    if (
        not isinstance(raw, dict)
        or not isinstance(raw.get("channels"), dict)
        or not raw["channels"]
    ):
        raise DataError(
            path, "a mapping needs a 'channels' table: {u.NAME|y.NAME: {topic, field, unit}}"
        )
    if unknown := set(raw) - _MAPPING_KEYS:
        raise DataError(path, f"unknown keys {sorted(unknown)} (known: {sorted(_MAPPING_KEYS)})")
    sources = []
    for column, spec in raw["channels"].items():
        if (
            not isinstance(spec, dict)
            or {"topic", "field"} - set(spec)
            or set(spec) - _CHANNEL_KEYS
        ):
            raise DataError(
                path, f"channel '{column}' needs the keys topic, field (and unit, stamp: optional)"
            )
        channel = Channel.from_column(str(column), str(spec.get("unit", "a.u.")), str(path))
        field_path, stamp_path = str(spec["field"]), str(spec.get("stamp", "header.stamp"))
        for segment in (*field_path.split("."), *stamp_path.split(".")):
            if not _SEGMENT.match(segment):
                raise DataError(path, f"channel '{column}': malformed field path '{field_path}'")
        sources.append(ChannelSource(channel, str(spec["topic"]), field_path, stamp_path))
    if not any(s.channel.role == "output" for s in sources):
        raise DataError(path, "no output channel: name at least one channel 'y.<name>'")
    clock = raw.get("clock", "log")
    if clock not in ("log", "header"):
        raise DataError(path, f"'clock' must be 'log' or 'header', got {clock!r}")
    fraction = number(
        raw.get("test_fraction", 0.0),
        "'test_fraction'",
        str(path),
        "a number in [0, 1)",
        lambda v: 0 <= v < 1,
    )
    protocol = history(raw.get("history", {}), 2, 2, "", str(path))
    return BagMapping(
        channels=tuple(sources),
        period=_seconds(raw, "period", path),
        max_gap=_seconds(raw, "max_gap", path),
        clock=clock,
        test_fraction=fraction,
        history_u=protocol.history_u,
        history_y=protocol.history_y,
        description=str(raw.get("description", "")),
    )


class _FieldError(Exception):
    pass


def _resolve(message: Any, field_path: str) -> Any:
    """The value at ``field_path``, or ``None`` when a ``[key=value]`` selector matches nothing.

    Raises:
        _FieldError: unknown attribute, index out of range, or a malformed selector.
    """
    value = message
    for segment in field_path.split("."):
        match = _SEGMENT.match(segment)
        if match is None:
            raise _FieldError(f"malformed segment '{segment}'")
        if not hasattr(value, match["name"]):
            fields = [f for f in getattr(value, "__dataclass_fields__", {}) if f != "__msgtype__"]
            raise _FieldError(f"no field '{match['name']}' (fields: {', '.join(fields)})")
        value = getattr(value, match["name"])
        selector = match["selector"]
        if selector is None:
            continue
        if not hasattr(value, "__len__"):
            raise _FieldError(f"'{match['name']}' is not an array; '[{selector}]' cannot apply")
        if "=" in selector:
            key, _, wanted = selector.partition("=")
            chosen = [e for e in value if str(getattr(e, key, None)) == wanted]
            if not chosen:
                return None
            value = chosen[0]
        elif selector.isdigit():
            if int(selector) >= len(value):
                raise _FieldError(
                    f"index {selector} out of range in '{segment}' (length {len(value)})"
                )
            value = value[int(selector)]
        else:
            raise _FieldError(f"selector '[{selector}]' must be an index or key=value")
    return value


def resolve_field(message: Any, field_path: str) -> float | None:
    """The numeric value at ``field_path`` in a deserialized message (``None``: no element).

    Raises:
        _FieldError: as :func:`_resolve`, or for a non-numeric value.
    """
    value = _resolve(message, field_path)
    if value is None or isinstance(value, bool | int | float | np.number):
        return None if value is None else float(value)
    raise _FieldError(f"value of type {type(value).__name__} is not numeric")


def resolve_stamp(message: Any, stamp_path: str) -> int | None:
    """A ``builtin_interfaces/Time`` at ``stamp_path`` in ns (``None``: no element).

    Raises:
        _FieldError: as :func:`_resolve`, or when the value is not a time stamp.
    """
    stamp = _resolve(message, stamp_path)
    if stamp is None:
        return None
    if not (hasattr(stamp, "sec") and hasattr(stamp, "nanosec")):
        raise _FieldError(f"'{stamp_path}' is not a time stamp (sec, nanosec)")
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def bag_sha256(path: Path) -> str:
    """sha256 of a bag file, or of a ROS2 bag folder's files (names and bytes, sorted)."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        if path.is_dir():
            h.update(str(file.relative_to(path)).encode())
        h.update(file.read_bytes())
    return h.hexdigest()


def open_bag(bag: Path) -> Any:
    """An open ``rosbags`` reader of a ROS1 ``.bag``, ROS2 ``.mcap`` or ROS2 bag folder
    (message types the bag does not define come from ROS2 Humble); the caller closes it.

    Raises:
        DataError: the bag is missing, empty, truncated or corrupt.
    """
    from rosbags.highlevel import AnyReader  # loaded when a bag is read
    from rosbags.typesys import Stores, get_typestore

    if not bag.exists():
        raise DataError(bag, "bag not found")
    try:
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as error:  # rosbags raises several types for corrupt headers
        raise DataError(bag, f"cannot open bag (empty, truncated or corrupt?): {error}") from error
    return reader


@contextmanager
def opened_bag(bag: Path) -> Iterator[Any]:
    """:func:`open_bag` for a ``with`` block that reads it: an error while reading becomes a
    :class:`DataError` naming the bag, and the bag is closed.

    Raises:
        DataError: the bag is missing, empty, truncated or corrupt.
    """
    reader = open_bag(bag)
    try:
        yield reader
    except DataError:
        raise
    except Exception as error:  # rosbags raises many types for damaged chunks
        raise DataError(
            bag, f"cannot read messages (truncated or corrupt bag?): {error}"
        ) from error
    finally:
        reader.close()


def read_channels(
    bag: Path, mapping: BagMapping, mapping_path: Path
) -> tuple[list[NDArray[np.int64]], list[NDArray[np.float64]], int]:
    """Samples of every mapped channel.

    Returns:
        Per channel the times in ns relative to the reference, shape ``(N_c,)``,
        the values, shape ``(N_c,)``, and the reference time in ns.
    """
    times: list[list[int]] = [[] for _ in mapping.channels]
    values: list[list[float]] = [[] for _ in mapping.channels]
    with opened_bag(bag) as reader:
        available = {c.topic: c.msgtype for c in reader.connections}
        for source in mapping.channels:
            if source.topic not in available:
                topics = ", ".join(sorted(available)) or "none"
                raise DataError(
                    bag,
                    f"topic '{source.topic}' of channel '{source.channel.column}' "
                    f"(mapping {mapping_path}) not in the bag; topics: {topics}",
                )
        wanted = {s.topic for s in mapping.channels}
        connections = [c for c in reader.connections if c.topic in wanted]
        for connection, log_time, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            for k, source in enumerate(mapping.channels):
                if source.topic != connection.topic:
                    continue
                try:
                    value = resolve_field(message, source.field)
                    stamp = (
                        resolve_stamp(message, source.stamp)
                        if mapping.clock == "header"
                        else log_time
                    )
                except _FieldError as error:
                    raise DataError(
                        bag,
                        f"field '{source.field}' (stamp '{source.stamp}') of channel "
                        f"'{source.channel.column}' on topic '{source.topic}' "
                        f"({connection.msgtype}): {error}",
                    ) from error
                if value is None or stamp is None:
                    continue
                times[k].append(int(stamp))
                values[k].append(value)
    for k, source in enumerate(mapping.channels):
        if not times[k]:
            raise DataError(
                bag, f"no samples for channel '{source.channel.column}' on '{source.topic}'"
            )
    reference = min(t[0] for t in times)
    return (
        [np.asarray(t, np.int64) - reference for t in times],
        [np.asarray(v) for v in values],
        reference,
    )


def _check_channel(
    bag: Path, source: ChannelSource, t: NDArray[np.int64], v: NDArray[np.float64], clock: str
) -> None:
    where = f"channel '{source.channel.column}' (topic '{source.topic}', clock '{clock}')"
    steps = np.diff(t)
    if (steps < 0).any():
        k = int(np.argmax(steps < 0))
        raise DataError(bag, f"{where}: non-monotonic timestamps at messages {k} and {k + 1}")
    if (steps == 0).any():
        k = int(np.argmax(steps == 0))
        hint = "; messages logged in one batch? try 'clock: header'" if clock == "log" else ""
        raise DataError(bag, f"{where}: duplicate timestamp at messages {k} and {k + 1}{hint}")
    if not np.isfinite(v).all():
        raise DataError(bag, f"{where}: {int((~np.isfinite(v)).sum())} NaN/Inf value(s)")


def resample(
    times: list[NDArray[np.int64]],
    values: list[NDArray[np.float64]],
    hold: list[bool],
    period: int,
    max_gap: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    """Put asynchronous channels on one uniform grid, in integer nanoseconds.

    Integer time makes "the last message at or before a grid point" exact when
    the two coincide, as they do for topics published at the grid rate.

    Args:
        times: per channel, message times in ns, increasing, shape ``(N_c,)``.
        values: per channel, values, shape ``(N_c,)``.
        hold: per channel, ``True`` for zero-order hold (commands), ``False`` for
            linear interpolation (measurements).
        period: grid period in ns.
        max_gap: grid points inside a longer gap (ns) between messages are invalid.

    Returns:
        Grid ``(K,)`` in ns, resampled values ``(K, C)`` and the valid-point mask ``(K,)``.
    """
    start = max(int(t[0]) for t in times)
    end = min(int(t[-1]) for t in times)
    count = (end - start) // period + 1 if end >= start else 0
    grid = start + period * np.arange(count, dtype=np.int64)
    columns = np.empty((count, len(times)))
    valid = np.ones(count, dtype=bool)
    for c, (t, v) in enumerate(zip(times, values, strict=True)):
        last = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)
        nxt = np.minimum(last + 1, t.size - 1)
        valid &= (t[last] == grid) | (t[nxt] - t[last] <= max_gap)
        columns[:, c] = v[last] if hold[c] else np.interp(grid.astype(float), t.astype(float), v)
    return grid, columns, valid


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def read_bag(
    bag: str | Path, mapping_path: str | Path, name: str, source: str | None = None
) -> Dataset:
    """Read a ROS1 or ROS2 (sqlite3, mcap) bag into a dataset through a mapping file.

    Args:
        bag: a ``.bag`` or ``.mcap`` file, or a ROS2 bag folder.
        mapping_path: the mapping YAML (module docstring).
        name: dataset name.
        source: provenance name of the bag (defaults to the path as given).

    Raises:
        DataError: naming the bag or mapping file and the problem.
    """
    bag, mapping_path = Path(bag), Path(mapping_path)
    mapping = load_mapping(mapping_path)
    times_ns, values, reference = read_channels(bag, mapping, mapping_path)
    for src, t, v in zip(mapping.channels, times_ns, values, strict=True):
        _check_channel(bag, src, t, v, mapping.clock)
    medians = [round(float(np.median(np.diff(t)))) for t in times_ns if t.size > 1]
    if mapping.period is None and not medians:
        raise DataError(bag, "one message per channel: give 'period' in the mapping")
    period = round(mapping.period * 1e9) if mapping.period else max(medians)
    max_gap = round(mapping.max_gap * 1e9) if mapping.max_gap else 5 * period
    hold = [s.channel.role == "input" for s in mapping.channels]
    grid_ns, columns, valid = resample(times_ns, values, hold, period, max_gap)
    grid = grid_ns / 1e9
    protocol = Protocol(history_u=mapping.history_u, history_y=mapping.history_y)
    # A stretch of at most max(L_u, L_y) samples can be neither trained on nor scored.
    need = protocol.lag + 1
    runs = [(a, b) for a, b in _runs(valid) if b - a >= need]
    short = int(valid.sum()) - sum(b - a for a, b in runs)
    where = f"{need}+ samples (NARX history L_u={protocol.history_u}, L_y={protocol.history_y})"
    if not runs:
        raise DataError(bag, f"no stretch of {where} where all channels have data")
    inputs = tuple(s.channel for s in mapping.channels if s.channel.role == "input")
    outputs = tuple(s.channel for s in mapping.channels if s.channel.role == "output")
    order = [s.channel for s in mapping.channels]
    u_cols = [order.index(c) for c in inputs]
    y_cols = [order.index(c) for c in outputs]
    provenance = Provenance(source or str(bag), bag_sha256(bag))
    experiments = []
    for k, (a, b) in enumerate(runs):
        n_test = round(mapping.test_fraction * (b - a))
        parts: tuple[tuple[Split, int, int, str], ...] = (
            ("train", a, b - n_test, ""),
            ("test", b - n_test, b, "-test"),
        )
        for split, lo, hi, suffix in parts:
            if hi - lo < need:
                short += hi - lo
                continue
            experiments.append(
                Experiment(
                    name=f"seg{k}{suffix}",
                    t=grid[lo:hi],
                    u=columns[lo:hi, u_cols],
                    y=columns[lo:hi, y_cols],
                    inputs=inputs,
                    outputs=outputs,
                    dt=period / 1e9,
                    split=split,
                    provenance=provenance,
                )
            )
    info = {
        "bag_start_ns": str(reference),
        "clock": mapping.clock,
        "max_gap_s": repr(max_gap / 1e9),
        "mapping": mapping_path.name,
        "dropped_grid_points": str(int((~valid).sum())),
    }
    if short:
        info["dropped_short_samples"] = str(short)
    if not any(e.split == "train" for e in experiments):
        raise DataError(bag, f"no training stretch of {where} where all channels have data")
    return Dataset(
        name=name,
        experiments=tuple(experiments),
        protocol=protocol,
        description=mapping.description or f"ROS bag {bag.name}",
        info=info,
    )
