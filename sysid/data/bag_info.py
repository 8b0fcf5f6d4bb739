"""What a ROS bag holds, for writing its mapping file (:mod:`sysid.data.bags`): per topic
the message type, count and rate, and every numeric field path a mapping can name, with a
few values and their spread over the first messages.

A listed path resolves with the mapping's own resolver (:func:`sysid.data.bags.resolve_field`),
so it can be copied into a mapping as it is. Arrays of numbers are listed once, as
``name[i]`` with their length; arrays of messages element by element, by ``[key=value]``
where a text field tells the elements apart (``transforms[child_frame_id=base_link]``) and
by index otherwise. Time stamps (``sec``, ``nanosec``) are listed apart: they are what
``stamp`` names with ``clock: header``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sysid.data.bags import _FieldError, opened_bag, resolve_field

_PLAIN_KEY = re.compile(r"^[\w/-]+$")  # a value that a [key=value] selector can hold


@dataclass(frozen=True)
class FieldInfo:
    """One numeric field path of a topic's messages."""

    path: str
    """As a mapping names it; an array of numbers ends in ``[i]``."""
    length: int | None
    """The array's length (``path`` with ``i`` from 0 to ``length - 1``), or ``None``."""
    values: tuple[float, ...]
    """The first messages' values (an array's first element)."""
    std: float
    """Standard deviation over the messages read (0: constant there)."""


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    scanned: int
    """Messages read for the fields (the first ones)."""
    rate_hz: float | None
    """Messages per second of log time (``None`` for a single message)."""
    fields: tuple[FieldInfo, ...]
    stamps: tuple[str, ...]
    """Paths of time stamps (``header.stamp``)."""


def _is_message(value: Any) -> bool:
    return hasattr(value, "__msgtype__")


def _is_stamp(value: Any) -> bool:
    return _is_message(value) and hasattr(value, "sec") and hasattr(value, "nanosec")


def _element_selectors(elements: list[Any]) -> list[str]:
    """``key=value`` by the first text field whose values tell the elements apart, else
    the indices."""
    if elements and _is_message(elements[0]):
        for key in elements[0].__dataclass_fields__:
            keys = [getattr(e, key, None) for e in elements]
            plain = all(isinstance(k, str) and _PLAIN_KEY.match(k) for k in keys)
            if plain and len(set(keys)) == len(keys):
                return [f"{key}={k}" for k in keys]
    return [str(k) for k in range(len(elements))]


def field_paths(message: Any, prefix: str = "") -> tuple[list[tuple[str, int | None]], list[str]]:
    """The numeric paths ``(path, array length or None)`` and the stamp paths of one
    deserialized message."""
    numeric: list[tuple[str, int | None]] = []
    stamps: list[str] = []
    for name in message.__dataclass_fields__:
        if name == "__msgtype__":
            continue
        value, path = getattr(message, name), f"{prefix}{name}"
        if _is_stamp(value):
            stamps.append(path)
        elif isinstance(value, bool | int | float | np.number):
            numeric.append((path, None))
        elif _is_message(value):
            inner, inner_stamps = field_paths(value, f"{path}.")
            numeric += inner
            stamps += inner_stamps
        elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf" and value.ndim == 1:
            if len(value):
                numeric.append((f"{path}[i]", len(value)))
        elif isinstance(value, list | tuple) and value and _is_message(value[0]):
            for selector, element in zip(_element_selectors(list(value)), value, strict=True):
                inner, inner_stamps = field_paths(element, f"{path}[{selector}].")
                numeric += inner
                stamps += inner_stamps
        elif isinstance(value, list | tuple) and value and isinstance(value[0], int | float):
            numeric.append((f"{path}[i]", len(value)))
    return numeric, stamps


def _value(message: Any, path: str, length: int | None) -> float | None:
    try:
        return resolve_field(message, path.replace("[i]", "[0]") if length else path)
    except _FieldError:  # the field is not in this message (another element set)
        return None


def bag_info(bag: str | Path, scan: int = 1000, samples: int = 3) -> list[TopicInfo]:
    """Every topic of ``bag``, its numeric fields read from its first ``scan`` messages
    (``samples`` values shown of each).

    Raises:
        DataError: the bag is missing, empty, truncated or corrupt.
    """
    bag = Path(bag)
    with opened_bag(bag) as reader:
        connections = sorted(reader.connections, key=lambda c: c.topic)
        log_times: dict[str, list[int]] = {c.topic: [] for c in connections}
        messages: dict[str, list[Any]] = {c.topic: [] for c in connections}
        for connection, log_time, raw in reader.messages(connections=connections):
            log_times[connection.topic].append(log_time)
            if len(messages[connection.topic]) < scan:
                messages[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    topics = []
    for connection in connections:
        times, read = log_times[connection.topic], messages[connection.topic]
        paths: dict[str, int | None] = {}  # in order of first appearance
        stamps: dict[str, None] = {}
        for message in read:
            numeric, found = field_paths(message)
            paths |= {p: n for p, n in numeric if p not in paths}
            stamps |= dict.fromkeys(found)
        fields = []
        for path, length in paths.items():
            values = [v for m in read if (v := _value(m, path, length)) is not None]
            fields.append(FieldInfo(path, length, tuple(values[:samples]), float(np.std(values))))
        span = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
        rate = (len(times) - 1) / span if span > 0 else None
        name, msgtype = connection.topic, connection.msgtype
        topics.append(
            TopicInfo(name, msgtype, len(times), len(read), rate, tuple(fields), tuple(stamps))
        )
    return topics
