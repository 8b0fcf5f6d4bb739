"""Deft system identification: dynamics models and the data they learn from.

Shape notation, used in every docstring of this package:
``S`` samples, ``B`` batch, ``T`` time steps, ``Dx`` latent state,
``Du`` input and ``Dy`` output dimension.

Subpackages:
    data: experiments and datasets, raw-file readers, ROS bag ingest and the
        Parquet store (``sysid.data``).

Importing ``sysid`` or ``sysid.data`` loads neither torch nor Pyro, so the data layer and
the command line's data commands start fast.
"""
