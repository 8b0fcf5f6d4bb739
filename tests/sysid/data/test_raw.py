"""Raw-file column references: headerless tables by position, MATLAB arrays either way."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from sysid.data import DataError
from sysid.data.raw import read_columns


def test_a_headerless_table_takes_positions_given_as_text(tmp_path: Path) -> None:
    path = tmp_path / "rig.dat"
    path.write_text("0.1 1.0\n0.2 2.0\n0.3 2.5\n")
    columns = read_columns(path, ["0", 1])  # what `deft ingest --csv --inputs 0` passes
    assert columns["0"].tolist() == [0.1, 0.2, 0.3] and columns[1].tolist() == [1.0, 2.0, 2.5]
    with pytest.raises(DataError, match="column index 2 out of range"):
        read_columns(path, ["2"])


def test_matlab_arrays_by_time_or_by_channel(tmp_path: Path) -> None:
    by_time = np.arange(12.0).reshape(6, 2)  # 6 samples of 2 channels
    path = tmp_path / "rig.mat"
    scipy.io.savemat(path, {"y_cols": by_time, "y_rows": by_time.T})
    columns = read_columns(path, ["y_cols[1]", "y_rows[1]", "y_cols[:,0]", "y_rows[0,:]"])
    assert np.array_equal(columns["y_cols[1]"], by_time[:, 1])
    assert np.array_equal(columns["y_rows[1]"], by_time[:, 1])  # the longer axis is time
    assert np.array_equal(columns["y_cols[:,0]"], by_time[:, 0])
    assert np.array_equal(columns["y_rows[0,:]"], by_time[:, 0])
    # explicit: column 0 of the channels-by-time array is the first sample of both channels
    with pytest.raises(DataError, match="different lengths"):
        read_columns(path, ["y_rows[:,0]", "y_cols[0]"])
    with pytest.raises(DataError, match=r"shape \(2, 6\); no row 2"):
        read_columns(path, ["y_rows[2,:]"])
