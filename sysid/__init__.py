"""Deft system identification: dynamics models and the data they learn from.

Shape notation, used in every docstring of this package:
``S`` samples, ``B`` batch, ``T`` time steps, ``Dx`` latent state,
``Du`` input and ``Dy`` output dimension.

Subpackages:
    data: experiments and datasets, raw-file readers, ROS bag ingest and the
        Parquet store (``sysid.data``).
"""

import pyro

# Parameters of every PyroModule live in the module, not in Pyro's global param
# store: two models of the same class (one per dataset, seed or output) would
# otherwise silently share values through the store.
pyro.settings.set(module_local_params=True)
