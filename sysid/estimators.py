"""The models as estimators for notebooks: fit on a :class:`~sysid.data.Dataset` in its own
units, predict a pandas frame, save and load a folder.

>>> from sysid import GPNARX, Dataset
>>> model = GPNARX.for_dataset(train, seed=1, num_steps=50).fit(train)  # doctest: +SKIP
>>> model.predict(test_frame).filter(like="y.temp")  # doctest: +SKIP

Each class wraps the model of the same name (:mod:`sysid.narx`, :mod:`sysid.msgp`,
:mod:`sysid.prssm`, :mod:`sysid.arx`, :mod:`sysid.mean_baseline`), which learns on
normalized recordings: the estimator normalizes with the training split's statistics and
predicts in original units. Options are the model's constructor arguments over the
benchmark configuration (:data:`sysid.models.BENCHMARK_DEFAULTS`), so an estimator and
``deft bench sysid`` with the same seed and options train the same model and score the same
RMSE. A fit runs on one torch thread and seeds torch, numpy and ``random`` for its own
draws, then puts the thread count and the generators' states back
(:mod:`sysid.reproducible`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from sysid.data import DataError, Dataset
from sysid.data.experiment import frame_values
from sysid.evaluate import training_recordings
from sysid.models import model_configuration
from sysid.persistence import ModelSpec, TrainedModel, load_model, save_model
from sysid.reproducible import one_torch_thread, seeded

if TYPE_CHECKING:
    import pandas as pd


class Estimator:
    """A model of :attr:`model_name` with a data-handling front: see the module docstring."""

    model_name: ClassVar[str]

    def __init__(self, seed: int = 0, **options: Any) -> None:
        self.seed = seed
        self.options = options
        self.history: tuple[int, int] | None = None
        """``(L_u, L_y)`` of the dataset this estimator was made for."""
        self.trained: TrainedModel | None = None

    @classmethod
    def for_dataset(cls, dataset: Dataset, seed: int = 0, **options: Any) -> Self:
        """An estimator for ``dataset``'s protocol (its NARX history).

        Raises:
            ValueError: for an option the model does not have.
        """
        estimator = cls(seed, **options)
        protocol = dataset.protocol
        estimator.history = (protocol.history_u, protocol.history_y)
        model_configuration(  # refuses unknown options now, not after a long fit
            cls.model_name, *estimator.history, seed=seed, options=options
        )
        return estimator

    def fit(
        self, dataset: Dataset, callback: Callable[[int, dict[str, float]], None] | None = None
    ) -> Self:
        """Train on ``dataset``'s training split (as ``deft bench sysid`` does).

        Args:
            callback: ``callback(step, metrics)`` per optimizer step, as the model reports.

        Raises:
            ValueError: for an unknown option, or a dataset of another protocol than the one
                :meth:`for_dataset` was given.
        """
        protocol = (dataset.protocol.history_u, dataset.protocol.history_y)
        if self.history is not None and self.history != protocol:
            raise ValueError(
                f"this {self.model_name} estimator was made for the history (L_u, L_y) = "
                f"{self.history}; dataset '{dataset.name}' has {protocol}"
            )
        # the benchmark job's thread count and order of draws: the same numbers
        with one_torch_thread(), seeded(self.seed):
            spec = ModelSpec.for_dataset(dataset, self.model_name, self.seed, self.options)
            model = spec.build()
            recordings = training_recordings(dataset)
            model.fit(recordings, callback=callback)
        self.history, self.trained = protocol, TrainedModel(spec, model)
        return self

    @property
    def spec(self) -> ModelSpec:
        """Channels, normalization and configuration of the fitted model."""
        return self._trained().spec

    @property
    def lag(self) -> int:
        """How many measured outputs at the start of each experiment a prediction is given."""
        return self._trained().lag

    def _trained(self) -> TrainedModel:
        if self.trained is None:
            raise RuntimeError(f"{type(self).__name__} is not fitted: call fit(dataset) first")
        return self.trained

    def predict(self, frame: pd.DataFrame, experiment: str = "experiment") -> pd.DataFrame:
        """Free simulation of each experiment in ``frame`` from its first :attr:`lag`
        measured outputs and all its inputs.

        Args:
            frame: the model's input and output columns (``u.<name>``, ``y.<name>``, or the
                names given to :meth:`Dataset.from_frame`), one row per sample; rows with
                the same ``experiment`` value form one experiment (the whole frame where that
                column is absent). Outputs after the first :attr:`lag` rows are not read.

        Returns:
            A frame on ``frame``'s index: ``mean.<y>``, ``std.<y>`` and the central 90 %
            interval ``q05.<y>``, ``q95.<y>`` per output (the Gaussian's, PR-SSM's sample
            mixture's; :mod:`sysid.predictive_density`), original units. The first
            :attr:`lag` rows of each experiment are what the model makes of them: the given
            outputs with std 0 for the NARX models, PR-SSM's filtered prediction from its
            recognition model.

        Raises:
            DataError: a missing or non-numeric column, NaN/Inf, or an experiment not longer
                than :attr:`lag`.
        """
        import pandas as pd

        trained = self._trained()
        spec = trained.spec
        u_cols = [_column(frame, c) for c in spec.inputs]
        y_cols = [_column(frame, c) for c in spec.outputs]
        groups = (
            [rows.index for _, rows in frame.groupby(experiment, sort=False)]
            if experiment in frame.columns
            else [frame.index]
        )
        parts = []
        for index in groups:
            rows = frame.loc[index]
            if len(rows) <= trained.lag:
                raise DataError(
                    "frame", f"an experiment of {len(rows)} rows; the model needs more than "
                    f"{trained.lag} (its history)",
                )  # fmt: skip
            u = frame_values(rows, u_cols, "frame")
            y_init = frame_values(rows.iloc[: trained.lag], y_cols, "frame")
            marginals = trained.predictive(u, y_init)
            lower, upper = marginals.interval(0.90)
            mean, std = marginals.mean, marginals.std
            columns: dict[str, np.ndarray] = {}
            for k, name in enumerate(spec.outputs):
                columns |= {f"mean.{name}": mean[:, k], f"std.{name}": std[:, k],
                            f"q05.{name}": lower[:, k], f"q95.{name}": upper[:, k]}  # fmt: skip
            parts.append(pd.DataFrame(columns, index=index))
        return pd.concat(parts)

    def save(self, folder: str | Path) -> Path:
        """Write the fitted model to ``folder`` (JSON spec and safetensors, atomically)."""
        return save_model(self._trained(), folder)

    @classmethod
    def load(cls, folder: str | Path) -> Self:
        """A fitted estimator from a folder :meth:`save` (or ``deft``'s registry) wrote.

        Raises:
            ValueError: naming the folder when it is unreadable or holds another model.
        """
        trained = load_model(folder)
        if trained.spec.model != cls.model_name:
            raise ValueError(
                f"{folder}: holds a '{trained.spec.model}' model, not '{cls.model_name}'"
            )
        estimator = cls(trained.spec.seed, **trained.spec.options)
        estimator.history = (trained.spec.history_u, trained.spec.history_y)
        estimator.trained = trained
        return estimator


def _column(frame: pd.DataFrame, column: str) -> str:
    """``column`` (``u.<name>``) or its bare ``<name>``, whichever ``frame`` has."""
    bare = column.partition(".")[2]
    for candidate in (column, bare):
        if candidate in frame.columns:
            return candidate
    raise DataError("frame", f"no column '{column}' or '{bare}' (columns: {list(frame.columns)})")


class ARX(Estimator):
    """Linear ARX by least squares (:class:`sysid.arx.ARX`)."""

    model_name = "arx"


class GPNARX(Estimator):
    """Sparse GP-NARX, free simulation by moment matching (:class:`sysid.narx.GPNARX`)."""

    model_name = "gp-narx"


class MSGP(Estimator):
    """GP-NARX trained on multi-step predictions (:class:`sysid.msgp.MSGP`)."""

    model_name = "msgp"


class PRSSM(Estimator):
    """GP state-space model by doubly stochastic VI (:class:`sysid.prssm.PRSSM`)."""

    model_name = "prssm"


class TrainingMean(Estimator):
    """The baseline that predicts the training mean (:class:`sysid.mean_baseline.TrainingMean`)."""

    model_name = "mean"
