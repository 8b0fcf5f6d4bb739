"""Checks of the numbers in hand-written YAML (catalog entries, bag mappings).

Each check names the source (file or entry) and the key, and says what was expected,
e.g. ``datasets/catalog.yaml: entry 'rig': 'dt' must be a positive number of seconds,
got '0.1s'``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from sysid.data.errors import DataError
from sysid.data.experiment import Protocol


def number(
    value: Any,
    key: str,
    source: str,
    expected: str = "a number",
    ok: Callable[[float], bool] = lambda _: True,
) -> float:
    """A finite real number for which ``ok`` holds.

    Args:
        value: what the YAML gave.
        key: the key as the message names it, with any entry prefix (``entry 'rig': 'dt'``).
        source: the file (or entry) the error names.
        expected: what the message says it must be.
        ok: the range check.

    Raises:
        DataError: for a string, a boolean, NaN/Inf or a value out of range.
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or not ok(value)
    ):
        raise DataError(source, f"{key} must be {expected}, got {value!r}")
    return float(value)


def whole(value: Any, key: str, source: str, minimum: int = 0, what: str = "number") -> int:
    """A whole number ``>= minimum`` (YAML int; ``2.0`` or ``"2"`` are refused).

    Raises:
        DataError: naming the source and the key.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise DataError(source, f"{key} must be a whole {what} >= {minimum}, got {value!r}")
    return value


def history(value: Any, default_u: int, default_y: int, prefix: str, source: str) -> Protocol:
    """The NARX protocol from a ``history: {u: L_u, y: L_y}`` table (missing keys: defaults).

    Args:
        value: the table as the YAML gave it.
        default_u: ``L_u`` when ``u`` is missing.
        default_y: ``L_y`` when ``y`` is missing.
        prefix: put before the key in messages, e.g. ``"entry 'rig': "``.
        source: the file (or entry) the error names.

    Raises:
        DataError: for a non-table, unknown keys, or lengths that are not L_u >= 0, L_y >= 1.
    """
    if not isinstance(value, dict) or set(value) - {"u", "y"}:
        raise DataError(source, f"{prefix}'history' must be a table {{u: L_u, y: L_y}}")
    return Protocol(
        history_u=whole(value.get("u", default_u), f"{prefix}'history.u'", source, 0),
        history_y=whole(value.get("y", default_y), f"{prefix}'history.y'", source, 1),
    )
