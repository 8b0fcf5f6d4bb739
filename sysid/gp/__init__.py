"""Gaussian-process algebra: SE-ARD kernels, Cholesky with jitter, sparse (FITC) GPs and
exact moment matching of Gaussian inputs.

Shapes: ``B`` batch, ``N`` data, ``P`` inducing inputs, ``D`` input and ``E`` output
dimension (one independent GP per output, all sharing the inducing inputs).
"""

from sysid.gp.kernels import SquaredExponential
from sysid.gp.linalg import CholeskyResult, jitter_cholesky
from sysid.gp.local_params import LocalParamModule, local_params
from sysid.gp.moment_matching import MomentMatch, MomentMatcher, moment_match
from sysid.gp.sparse import GPPosterior, SparseGP

__all__ = [
    "CholeskyResult",
    "GPPosterior",
    "LocalParamModule",
    "MomentMatch",
    "MomentMatcher",
    "SparseGP",
    "SquaredExponential",
    "jitter_cholesky",
    "local_params",
    "moment_match",
]
