"""Rich tables of the store's datasets and of an ingest manifest."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rich.markup import escape
from rich.table import Table

if TYPE_CHECKING:  # the ingest flow imports Prefect: keep `deft datasets list` fast
    from pipelines.flows.ingest import ManifestRow
    from sysid.data.bag_info import TopicInfo


def _samples(description: dict[str, Any], split: str) -> int:
    return sum(e["samples"] for e in description["experiments"] if e["split"] == split)


def _period(description: dict[str, Any]) -> str:
    if description["info"].get("period_known") == "false":
        return f"{description['dt']:g} sample"
    return f"{description['dt']:g} s"


def datasets_table(descriptions: Sequence[dict[str, Any]]) -> Table:
    """One row per dataset: experiments, samples per split, channels, period."""
    table = Table(title="Datasets")
    table.add_column("dataset", no_wrap=True)
    for header in ("experiments", "train", "test", "Du", "Dy"):
        table.add_column(header, justify="right")
    table.add_column("period", no_wrap=True)
    for d in descriptions:
        roles = [c["role"] for c in d["channels"]]
        table.add_row(
            d["dataset"],
            str(len(d["experiments"])),
            str(_samples(d, "train")),
            str(_samples(d, "test")),
            str(roles.count("input")),
            str(roles.count("output")),
            _period(d),
        )
    return table


def dataset_summary(description: dict[str, Any]) -> list[str]:
    """Header lines of ``deft datasets show``: what, period, protocol, samples per split."""
    d = description
    protocol = d["protocol"]
    return [
        f"{d['dataset']}: {d['description']}",
        f"period {_period(d)}; NARX history "
        f"L_u={protocol['history_u']}, L_y={protocol['history_y']}",
        f"{len(d['experiments'])} experiments: {_samples(d, 'train')} train, "
        f"{_samples(d, 'test')} test samples",
    ]


def dataset_detail(description: dict[str, Any]) -> list[Table]:
    """Channels with units and training statistics, experiments, free-form info."""
    d = description
    channels = Table(title="channels")
    for header in ("column", "role", "unit", "train mean", "train std"):
        channels.add_column(header)
    for c in d["channels"]:
        stats = d["normalization"][c["column"]]
        channels.add_row(
            c["column"], c["role"], c["unit"], f"{stats['mean']:.6g}", f"{stats['std']:.6g}"
        )
    experiments = Table(title="experiments")
    for header in ("experiment", "split", "samples"):
        experiments.add_column(header)
    for e in d["experiments"]:
        experiments.add_row(e["name"], e["split"], str(e["samples"]))
    info = Table(title="info")
    info.add_column("key")
    info.add_column("value")
    for key, value in sorted(d["info"].items()):
        info.add_row(key, value)
    return [channels, experiments, info]


def sources(description: dict[str, Any]) -> list[str]:
    """One line per distinct source: file (or generator), sha256, number of experiments."""
    counts: dict[tuple[str, str], int] = {}
    for e in description["experiments"]:
        key = (e["source"], e["sha256"])
        counts[key] = counts.get(key, 0) + 1
    return [f"source {src}  sha256 {sha}  ({n} experiments)" for (src, sha), n in counts.items()]


def manifest_table(manifest: Sequence[ManifestRow]) -> Table:
    """The ingest flow's outcome per dataset."""
    table = Table(title="Ingest manifest")
    for header in ("dataset", "status", "rows", "sha256"):
        table.add_column(header, justify="right" if header == "rows" else "left")
    for row in manifest:
        detail = row["sha256"][:16] if row["status"] != "failed" else row["error"]
        if row["status"] == "replaced":
            detail += f" (was {row['previous_sha256'][:16] or 'incomplete'})"
        table.add_row(row["dataset"], row["status"], str(row["rows"]), detail)
    return table


def bag_topic_table(topic: TopicInfo) -> Table:
    """One topic of :func:`sysid.data.bag_info.bag_info`: its numeric fields."""
    rate = f"{topic.rate_hz:.1f} Hz" if topic.rate_hz is not None else "one message"
    stamps = f"; stamps: {', '.join(topic.stamps)}" if topic.stamps else ""
    title = f"{topic.topic} ({topic.msgtype}): {topic.count} messages, {rate}{stamps}"
    table = Table(title=escape(title), title_justify="left")
    table.add_column("field", no_wrap=True)
    table.add_column("first values")
    table.add_column(f"std (first {topic.scanned})" if topic.scanned < topic.count else "std")
    for field in topic.fields:
        path = f"{field.path} (i < {field.length})" if field.length else field.path
        values = ", ".join(f"{v:.4g}" for v in field.values)
        table.add_row(escape(path), values, f"{field.std:.3g}")
    return table
