"""Readers for raw recordings: MATLAB ``.mat``, whitespace tables, CSV and Parquet.

Every reader returns 1-D float64 columns of equal length, looked up by a
column reference: a variable or header name (``"p"``, ``"CO2"``), a column
index of a headerless table (``0``, also given as the text ``"0"``), or one channel of a
2-D MATLAB variable: ``"y[:,2]"`` its column 2, ``"y[2,:]"`` its row 2 (a variable stored
channels by time), and ``"y[2]"`` the channel 2 along the longer axis (a column of a
time-by-channels array, a row of a channels-by-time one, as recordings have more samples
than channels).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sysid.data.errors import DataError

if TYPE_CHECKING:  # pandas and scipy load when a file is read: `deft datasets list` stays fast
    import pandas as pd

ColumnRef = str | int
TABLE_SUFFIXES = (".dat", ".txt")
SUFFIXES = (".mat", ".csv", ".parquet", *TABLE_SUFFIXES)
_INDEXED = re.compile(
    r"^(?P<var>[^\[\]]+)\[(?::,\s*(?P<column>\d+)|(?P<row>\d+)\s*,\s*:|(?P<index>\d+))\]$"
)


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _numeric(values: Any, path: Path, ref: ColumnRef) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise DataError(path, f"column {ref!r} is not numeric: {error}") from error


def _mat_column(variables: dict[str, Any], ref: ColumnRef, path: Path) -> np.ndarray:
    match = _INDEXED.match(str(ref))
    name = match["var"] if match else str(ref)
    if name not in variables:
        known = ", ".join(sorted(k for k in variables if not k.startswith("__")))
        raise DataError(path, f"variable '{name}' not found (variables: {known})")
    array = _numeric(variables[name], path, ref)
    if match:
        if array.ndim != 2:
            raise DataError(path, f"variable '{name}' has shape {array.shape}; not 2-D")
        by_rows = match["row"] is not None or (
            match["index"] is not None and array.shape[0] < array.shape[1]
        )  # channels by time: the channels are rows
        index = int(match["row"] or match["column"] or match["index"])
        axis, what = (0, "row") if by_rows else (1, "column")
        if index >= array.shape[axis]:
            raise DataError(path, f"variable '{name}' has shape {array.shape}; no {what} {index}")
        return array[index] if by_rows else array[:, index]
    if array.ndim == 2 and 1 in array.shape:
        return array.reshape(-1)
    if array.ndim != 1:
        raise DataError(
            path, f"variable '{name}' has shape {array.shape}; expected a vector or name[column]"
        )
    return array


def _table_column(frame: pd.DataFrame, ref: ColumnRef, path: Path) -> np.ndarray:
    if isinstance(ref, str) and ref.isdigit() and ref not in frame.columns:
        ref = int(ref)  # a headerless table's columns are positions (`--inputs 0` on the CLI)
    if isinstance(ref, int):
        if not 0 <= ref < frame.shape[1]:
            raise DataError(
                path, f"column index {ref} out of range (table has {frame.shape[1]} columns)"
            )
        return _numeric(frame.iloc[:, ref].to_numpy(), path, ref)
    if ref not in frame.columns:
        raise DataError(
            path, f"column '{ref}' not found (columns: {', '.join(map(str, frame.columns))})"
        )
    return _numeric(frame[ref].to_numpy(), path, ref)


def _load(path: Path) -> tuple[str, Any]:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise DataError(path, f"unknown format '{suffix}' (known: {', '.join(SUFFIXES)}, ROS bags)")
    import pandas as pd

    try:
        if suffix == ".mat":
            import scipy.io

            return "mat", scipy.io.loadmat(path)
        if suffix == ".csv":
            return "table", pd.read_csv(path, skipinitialspace=True)
        if suffix == ".parquet":
            return "table", pd.read_parquet(path)
        return "table", pd.read_csv(path, sep=r"\s+", header=None, comment="#")
    except DataError:
        raise
    except (OSError, ValueError, NotImplementedError, pa.ArrowException) as error:
        raise DataError(path, f"cannot read {suffix} file: {error}") from error
    except Exception as error:  # scipy raises bare exceptions on corrupt MAT headers
        raise DataError(path, f"corrupt {suffix} file: {error}") from error


def header(path: str | Path) -> list[str]:
    """Column names of a CSV or Parquet table.

    Returns:
        The names; empty for a whitespace table or MAT file (no header) and for a file that
        cannot be read (:func:`read_columns` says why).
    """
    import pandas as pd

    path = Path(path)
    try:
        if path.suffix.lower() == ".csv":
            return [str(c) for c in pd.read_csv(path, nrows=0, skipinitialspace=True).columns]
        if path.suffix.lower() == ".parquet":
            return list(pq.read_schema(path).names)
    except (OSError, ValueError, pa.ArrowException):
        pass
    return []


def read_columns(path: str | Path, refs: list[ColumnRef]) -> dict[ColumnRef, np.ndarray]:
    """Read the referenced columns of a raw file.

    Args:
        path: a ``.mat``, ``.csv``, ``.parquet``, ``.dat`` or ``.txt`` file.
        refs: column references (see module docstring).

    Returns:
        One 1-D float64 array per reference, all of the same length ``T``.

    Raises:
        DataError: missing or unreadable file, unknown format, missing column,
            non-numeric values, or columns of different lengths.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    kind, content = _load(path)
    columns = {
        ref: _mat_column(content, ref, path) if kind == "mat" else _table_column(content, ref, path)
        for ref in refs
    }
    lengths = {ref: col.size for ref, col in columns.items()}
    if len(set(lengths.values())) > 1:
        raise DataError(path, f"columns have different lengths: {lengths}")
    if any(n == 0 for n in lengths.values()):
        raise DataError(path, "no samples")
    return columns
