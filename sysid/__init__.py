"""Deft system identification: dynamics models and the data they learn from.

Shape notation, used in every docstring of this package:
``S`` samples, ``B`` batch, ``T`` time steps, ``Dx`` latent state,
``Du`` input and ``Dy`` output dimension.

Subpackages:
    data: experiments and datasets, raw-file readers, ROS bag ingest and the
        Parquet store (``sysid.data``).

The notebook API (:mod:`sysid.estimators`): ``Dataset``, ``read_dataset`` and the
estimators ``ARX``, ``GPNARX``, ``MSGP``, ``PRSSM``, ``TrainingMean``::

    from sysid import Dataset, PRSSM, read_dataset
    train = Dataset.from_frame(df, inputs=["u.volt"], outputs=["y.temp"], dt=0.01,
                               history=(5, 5))
    model = PRSSM.for_dataset(train, seed=1).fit(train)
    pred = model.predict(test_frame)  # mean.y.temp, std.y.temp, q05.y.temp, q95.y.temp
    model.save("models/rig"); PRSSM.load("models/rig")

Importing ``sysid`` or ``sysid.data`` loads neither torch nor Pyro (the estimators load
them when first named), so the data layer and the command line's data commands start fast.
"""

from typing import Any

from sysid.data import Dataset, read_dataset

ESTIMATORS = ("ARX", "GPNARX", "MSGP", "PRSSM", "TrainingMean")
__all__ = ["Dataset", "read_dataset", *ESTIMATORS]


def __getattr__(name: str) -> Any:
    if name in ESTIMATORS:
        from sysid import estimators

        return getattr(estimators, name)
    raise AttributeError(f"module 'sysid' has no attribute '{name}'")
