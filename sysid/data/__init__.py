"""Experiments, datasets and the Parquet store.

Shapes: time ``t`` ``(T,)``, inputs ``u`` ``(T, Du)``, outputs ``y`` ``(T, Dy)``.
"""

from sysid.data.catalog import build_dataset, load_catalog
from sysid.data.errors import DataError
from sysid.data.experiment import Channel, Dataset, Experiment, Normalization, Protocol, Provenance
from sysid.data.store import (
    WriteResult,
    list_datasets,
    read_dataset,
    stored_sha256,
    write_dataset,
)

__all__ = [
    "Channel",
    "DataError",
    "Dataset",
    "Experiment",
    "Normalization",
    "Protocol",
    "Provenance",
    "WriteResult",
    "build_dataset",
    "list_datasets",
    "load_catalog",
    "read_dataset",
    "stored_sha256",
    "write_dataset",
]
