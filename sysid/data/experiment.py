"""Experiments (contiguous recordings) and datasets (experiments plus protocol).

An :class:`Experiment` holds time ``t`` of shape ``(T,)``, inputs ``u`` of
shape ``(T, Du)`` and outputs ``y`` of shape ``(T, Dy)`` on a uniform grid.
A :class:`Dataset` is a named set of experiments sharing channels, with the
benchmark protocol (NARX history lengths) and normalization statistics taken
from its training split.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from sysid.data.errors import DataError

if TYPE_CHECKING:  # pandas is loaded by the two frame methods alone
    import pandas as pd

Role = Literal["input", "output"]
Split = Literal["train", "test"]
SPLITS: tuple[Split, ...] = ("train", "test")
ROLE_PREFIX: dict[Role, str] = {"input": "u", "output": "y"}

# Relative tolerance on the spacing of a uniform time grid.
GRID_RTOL = 1e-6


@dataclass(frozen=True)
class Channel:
    """One measured or commanded signal."""

    name: str
    """Channel name without role prefix, e.g. ``oil_pressure``."""
    role: Role
    """``input`` (u, commanded) or ``output`` (y, measured)."""
    unit: str
    """Physical unit, e.g. ``rad`` or ``m/s``; ``a.u.`` where the source states none."""

    @property
    def column(self) -> str:
        """Parquet column name, ``u.<name>`` or ``y.<name>``."""
        return f"{ROLE_PREFIX[self.role]}.{self.name}"

    @classmethod
    def from_column(cls, column: str, unit: str, source: str = "<channels>") -> Channel:
        """Parse a ``u.<name>``/``y.<name>`` column name into a channel.

        Raises:
            DataError: when the prefix is neither ``u.`` nor ``y.`` or the name is empty.
        """
        prefix, _, name = column.partition(".")
        roles = {v: k for k, v in ROLE_PREFIX.items()}
        if prefix not in roles or not name:
            raise DataError(
                source,
                f"channel '{column}' must be named 'u.<name>' (input) or 'y.<name>' (output)",
            )
        return cls(name=name, role=roles[prefix], unit=unit)


@dataclass(frozen=True)
class Provenance:
    """Where an experiment's numbers came from."""

    source: str
    """Source file (relative to the raw-data folder) or generator description."""
    sha256: str
    """sha256 of the source file, or of the canonical generator specification."""


def _as_matrix(
    values: NDArray[np.float64], width: int, what: str, source: str
) -> NDArray[np.float64]:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != width:
        raise DataError(source, f"{what} has shape {array.shape}, expected (T, {width})")
    return array


@dataclass(frozen=True, eq=False)
class Experiment:
    """One contiguous recording on a uniform time grid.

    Construction validates shapes, finiteness and the time grid, so an
    ``Experiment`` that exists is a valid one.
    """

    name: str
    """Experiment identifier, unique within its dataset."""
    t: NDArray[np.float64]
    """Time in seconds (sample units where the period is unknown), shape ``(T,)``."""
    u: NDArray[np.float64]
    """Inputs, shape ``(T, Du)``."""
    y: NDArray[np.float64]
    """Outputs, shape ``(T, Dy)``."""
    inputs: tuple[Channel, ...]
    """Input channels, length ``Du``."""
    outputs: tuple[Channel, ...]
    """Output channels, length ``Dy``."""
    dt: float
    """Sampling period in seconds."""
    split: Split
    """``train`` or ``test``."""
    provenance: Provenance

    def __post_init__(self) -> None:
        source = f"{self.provenance.source} (experiment '{self.name}')"
        t = np.asarray(self.t, dtype=np.float64)
        if t.ndim != 1 or t.size < 1:
            raise DataError(source, f"time has shape {t.shape}, expected (T,) with T >= 1")
        u = _as_matrix(self.u, len(self.inputs), "inputs u", source)
        y = _as_matrix(self.y, len(self.outputs), "outputs y", source)
        if u.shape[0] != t.size or y.shape[0] != t.size:
            raise DataError(
                source, f"lengths differ: t {t.size}, u {u.shape[0]}, y {y.shape[0]} samples"
            )
        if not self.outputs:
            raise DataError(source, "no output channel")
        if self.split not in SPLITS:
            raise DataError(source, f"split '{self.split}' is not one of {SPLITS}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise DataError(source, f"sampling period {self.dt} must be positive and finite")
        for what, values, channels in (("u", u, self.inputs), ("y", y, self.outputs)):
            bad = ~np.isfinite(values)
            if bad.any():
                row, col = np.argwhere(bad)[0]
                raise DataError(
                    source,
                    f"{int(bad.sum())} NaN/Inf value(s) in {what}; first in channel "
                    f"'{channels[col].column}' at sample {row}",
                )
        if not np.isfinite(t).all():
            raise DataError(source, "NaN/Inf in time")
        steps = np.diff(t)
        if (steps <= 0).any():
            k = int(np.argmax(steps <= 0))
            kind = "duplicate" if steps[k] == 0 else "non-monotonic"
            raise DataError(
                source, f"{kind} timestamps at samples {k} and {k + 1} ({t[k]}, {t[k + 1]})"
            )
        if steps.size and not np.allclose(steps, self.dt, rtol=GRID_RTOL, atol=0):
            k = int(np.argmax(~np.isclose(steps, self.dt, rtol=GRID_RTOL, atol=0)))
            raise DataError(
                source,
                f"time grid is not uniform with period {self.dt} s: step {k} is {steps[k]} s",
            )
        columns = [c.column for c in (*self.inputs, *self.outputs)]
        if len(set(columns)) != len(columns):
            raise DataError(source, f"duplicate channel names in {columns}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "y", y)

    @property
    def num_samples(self) -> int:
        """Number of samples ``T``."""
        return int(self.t.size)

    @property
    def channels(self) -> tuple[Channel, ...]:
        """Inputs then outputs."""
        return (*self.inputs, *self.outputs)


@dataclass(frozen=True)
class Protocol:
    """The benchmark protocol of a dataset."""

    history_u: int
    """NARX input history ``L_u`` (number of past inputs in the regressor)."""
    history_y: int
    """NARX output history ``L_y`` (number of past outputs in the regressor)."""

    @property
    def lag(self) -> int:
        """``max(L_u, L_y)``: samples of history before the first prediction."""
        return max(self.history_u, self.history_y)

    def __post_init__(self) -> None:
        if self.history_u < 0 or self.history_y < 1:
            raise ValueError(
                "history lengths must be L_u >= 0 and L_y >= 1, "
                f"got {self.history_u}, {self.history_y}"
            )


@dataclass(frozen=True)
class Normalization:
    """Per-channel mean and standard deviation of the training split."""

    u_mean: NDArray[np.float64]
    """Input means, shape ``(Du,)``."""
    u_std: NDArray[np.float64]
    """Input standard deviations, shape ``(Du,)`` (1 for constant channels)."""
    y_mean: NDArray[np.float64]
    """Output means, shape ``(Dy,)``."""
    y_std: NDArray[np.float64]
    """Output standard deviations, shape ``(Dy,)`` (1 for constant channels)."""

    @staticmethod
    def _stats(values: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        mean = values.mean(axis=0)
        std = values.std(axis=0)
        # A constant channel carries no scale; dividing by 1 keeps it finite.
        return mean, np.where(std > 0, std, 1.0)

    @classmethod
    def from_experiments(cls, experiments: list[Experiment]) -> Normalization:
        """Statistics over all samples of the given experiments, pooled."""
        u_mean, u_std = cls._stats(np.concatenate([e.u for e in experiments]))
        y_mean, y_std = cls._stats(np.concatenate([e.y for e in experiments]))
        return cls(u_mean=u_mean, u_std=u_std, y_mean=y_mean, y_std=y_std)


@dataclass(frozen=True, eq=False)
class Dataset:
    """A named set of experiments with shared channels and a benchmark protocol."""

    name: str
    """Dataset name, also its partition value in the Parquet store."""
    experiments: tuple[Experiment, ...]
    """Train and test experiments, in recording order."""
    protocol: Protocol
    description: str = ""
    """One line on what the data is."""
    info: dict[str, str] = field(default_factory=dict)
    """Free-form facts worth keeping (period known, generator seed, bag start time)."""

    def __post_init__(self) -> None:
        source = f"dataset '{self.name}'"
        if not self.name or "/" in self.name or "=" in self.name or self.name.startswith("."):
            raise DataError(
                source, "a dataset name must be non-empty without '/', '=' or leading '.'"
            )
        if not self.experiments:
            raise DataError(source, "no experiments")
        first = self.experiments[0]
        names = [e.name for e in self.experiments]
        if len(set(names)) != len(names):
            raise DataError(source, f"duplicate experiment names in {names}")
        for e in self.experiments:
            if e.channels != first.channels or e.dt != first.dt:
                raise DataError(
                    e.provenance.source,
                    f"experiment '{e.name}' has channels/period {[c.column for c in e.channels]}, "
                    f"{e.dt} s; expected {[c.column for c in first.channels]}, {first.dt} s",
                )
        if not self.split("train"):
            raise DataError(source, "no training experiment (normalization needs one)")

    def require_history(self) -> None:
        """Refuse an experiment too short for the NARX history (checked at ingest).

        Training needs ``max(L_u, L_y) + 1`` samples for one regressor; a test experiment
        that short is all initial condition and cannot be scored.

        Raises:
            DataError: naming the source, the dataset, the experiment, its samples and the
                history.
        """
        protocol = self.protocol
        for e in self.experiments:
            if e.num_samples <= protocol.lag:
                raise DataError(
                    e.provenance.source,
                    f"dataset '{self.name}': {e.split} experiment '{e.name}' has "
                    f"{e.num_samples} sample(s), too few for the NARX history "
                    f"L_u={protocol.history_u}, L_y={protocol.history_y} "
                    f"(needs at least {protocol.lag + 1})",
                )

    def split(self, split: Split) -> list[Experiment]:
        """The experiments of one split, in order."""
        return [e for e in self.experiments if e.split == split]

    @property
    def inputs(self) -> tuple[Channel, ...]:
        return self.experiments[0].inputs

    @property
    def outputs(self) -> tuple[Channel, ...]:
        return self.experiments[0].outputs

    @property
    def dt(self) -> float:
        return self.experiments[0].dt

    @property
    def test_measurement_std(self) -> NDArray[np.float64] | None:
        """Per output ``(Dy,)``, where the test outputs are recorded noise-free (a synthetic
        system's): the std of the noise a measurement of them would carry. ``None`` where
        the test outputs are measurements (``info["test_noise_std"]``, comma-separated)."""
        text = self.info.get("test_noise_std")
        if text is None:
            return None
        values = np.array([float(v) for v in text.split(",")])
        if values.shape != (len(self.outputs),) or not (values > 0).all():
            raise DataError(
                f"dataset '{self.name}'",
                f"info test_noise_std '{text}' must be one positive std per output",
            )
        return values

    @property
    def normalization(self) -> Normalization:
        """Statistics of the training split."""
        return Normalization.from_experiments(self.split("train"))

    @classmethod
    def from_frame(
        cls,
        frame: pd.DataFrame,
        inputs: list[str],
        outputs: list[str],
        dt: float,
        history: tuple[int, int],
        *,
        units: dict[str, str] | None = None,
        name: str = "frame",
        split: Split = "train",
        experiment: str | None = "experiment",
    ) -> Dataset:
        """A dataset from the columns of a pandas frame, in their own units.

        Args:
            frame: one row per sample, in time order within each experiment.
            inputs, outputs: the input and output columns; a name ``u.<name>`` /
                ``y.<name>`` (the store's) keeps its name, any other becomes ``u.<column>``
                or ``y.<column>``.
            dt: sampling period in seconds.
            history: ``(L_u, L_y)``, the NARX history of the protocol.
            units: column -> unit (``a.u.`` for the others).
            split: the split of every experiment.
            experiment: the column that names each row's experiment (when the frame has
                it), else one experiment ``name``.

        Raises:
            DataError: naming the frame and the problem: a missing or non-numeric column,
                NaN/Inf (with the row), too few samples for the history.
        """
        source = f"frame '{name}'"
        if missing := [c for c in [*inputs, *outputs] if c not in frame.columns]:
            raise DataError(source, f"no columns {missing} (columns: {list(frame.columns)})")
        frame_values(frame, [*inputs, *outputs], source)  # numeric, finite: checked once

        def channel(column: str, role: Role) -> Channel:
            prefix = f"{ROLE_PREFIX[role]}."
            bare = column.removeprefix(prefix)
            return Channel(bare, role, (units or {}).get(column, "a.u."))

        u_channels = tuple(channel(c, "input") for c in inputs)
        y_channels = tuple(channel(c, "output") for c in outputs)
        groups = (
            list(frame.groupby(experiment, sort=False))
            if experiment is not None and experiment in frame.columns
            else [(name, frame)]
        )
        experiments = []
        for key, rows in groups:
            count = len(rows)
            t: NDArray[np.float64] = np.arange(count, dtype=np.float64) * dt
            experiments.append(
                Experiment(
                    name=str(key), t=t,
                    u=rows[inputs].to_numpy(np.float64).reshape(count, len(inputs)),
                    y=rows[outputs].to_numpy(np.float64), inputs=u_channels, outputs=y_channels,
                    dt=dt, split=split, provenance=Provenance(source, "-"),
                )
            )  # fmt: skip
        dataset = cls(name, tuple(experiments), Protocol(*history), f"from {source}")
        dataset.require_history()
        return dataset

    def to_frame(self) -> pd.DataFrame:
        """One row per sample: ``experiment``, ``split``, ``t``, then the ``u.*`` and ``y.*``
        columns (the store's layout), in original units."""
        import pandas as pd

        frames = [
            pd.DataFrame(
                {"experiment": e.name, "split": e.split, "t": e.t}
                | {c.column: e.u[:, k] for k, c in enumerate(e.inputs)}
                | {c.column: e.y[:, k] for k, c in enumerate(e.outputs)}
            )
            for e in self.experiments
        ]
        return pd.concat(frames, ignore_index=True)


def frame_values(frame: pd.DataFrame, columns: list[str], source: str) -> NDArray[np.float64]:
    """The ``columns`` of a pandas frame as float64, shape ``(rows, len(columns))``.

    Raises:
        DataError: naming ``source``: a non-numeric (or boolean) column, or NaN/Inf with
            the column and the row's index label.
    """
    import pandas as pd

    for c in columns:
        if not pd.api.types.is_numeric_dtype(frame[c]) or frame[c].dtype == bool:
            raise DataError(source, f"column '{c}' is {frame[c].dtype}, not numeric")
    values: NDArray[np.float64] = frame[columns].to_numpy(np.float64)
    if not np.isfinite(values).all():
        row, col = np.argwhere(~np.isfinite(values))[0]
        raise DataError(source, f"NaN/Inf in column '{columns[col]}' at row {frame.index[row]}")
    return values
