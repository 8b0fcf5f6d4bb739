"""Gaussian-process algebra: SE-ARD kernels, Cholesky with jitter, sparse (FITC) GPs and
exact moment matching of Gaussian inputs.

Shapes: ``B`` batch, ``N`` data, ``P`` inducing inputs, ``D`` input and ``E`` output
dimension (one independent GP per output, all sharing the inducing inputs).
"""

import pyro

from sysid.gp.kernels import SquaredExponential
from sysid.gp.linalg import CholeskyResult, jitter_cholesky
from sysid.gp.moment_matching import MomentMatch, MomentMatcher, moment_match
from sysid.gp.sparse import GPPosterior, SparseGP

# Parameters of every PyroModule live in the module, not in Pyro's global param store: two
# models of the same class (one per dataset, seed or output) would otherwise silently share
# values through the store. Every PyroModule of sysid imports from this package.
pyro.settings.set(module_local_params=True)

__all__ = [
    "CholeskyResult",
    "GPPosterior",
    "MomentMatch",
    "MomentMatcher",
    "SparseGP",
    "SquaredExponential",
    "jitter_cholesky",
    "moment_match",
]
