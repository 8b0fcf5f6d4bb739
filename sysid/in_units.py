r"""A GP-NARX-family model trained on normalized data, as a GP-NARX in the data's own units.

The benchmark trains on ``r_n = (r - \mu_r) / \sigma_r`` and ``y_n = (y - \mu_y) / \sigma_y``
(the training split's statistics, repeated over the lags of the regressor ``r``). Its
one-step model ``y_n = L_n r_n + b_n + f_n(r_n)`` is, in the original units,

.. math::
    y = \underbrace{\sigma_y L_n \sigma_r^{-1}}_{L}\, r
        + \underbrace{\mu_y + \sigma_y (b_n - L_n \sigma_r^{-1} \mu_r)}_{b}
        + \sigma_y f_n\big((r - \mu_r) / \sigma_r\big)

and the last term is again an SE-kernel GP, with inducing inputs ``\sigma_r \zeta + \mu_r``
and lengthscales ``\sigma_r l`` (:meth:`sysid.gp.GPPosterior.rescaled`, exact): so a model
from ``deft bench sysid`` can drive the closed loop of a plant, which runs in physical units.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from sysid.gp import GPPosterior
from sysid.msgp import MSGP
from sysid.narx import GPNARX
from sysid.persistence import TrainedModel

F64 = torch.float64


def regressor_statistics(
    mean_y: Tensor, std_y: Tensor, mean_u: Tensor, std_u: Tensor, history_u: int, history_y: int
) -> tuple[Tensor, Tensor]:
    """``mu_r``, ``sigma_r`` ``(Dy L_y + Du L_u,)`` in :func:`sysid.simulate.regressors`'
    order: the output lags, then the input lags."""
    mean = torch.cat([mean_y.repeat(history_y), mean_u.repeat(history_u)])
    std = torch.cat([std_y.repeat(history_y), std_u.repeat(history_u)])
    return mean, std


def _normalized_parts(
    trained: TrainedModel,
) -> tuple[GPPosterior, Tensor | None, Tensor | None]:
    """The GP (its noise: what is fed back) and the linear part of the normalized model."""
    model, spec = trained.model, trained.spec
    if isinstance(model, MSGP):
        model = model.as_narx()
    if not isinstance(model, GPNARX):
        raise ValueError(
            f"the model of dataset '{spec.dataset}' is {spec.model}; a closed loop takes "
            "gp-narx or msgp"
        )
    if model.posterior is None:
        raise ValueError(f"the {spec.model} model of dataset '{spec.dataset}' is not trained")
    return model.posterior, *model.output_map()


def narx_in_units(trained: TrainedModel) -> GPNARX:
    """The one-step model of a trained GP-NARX or MSGP, in the units of its dataset.

    An MSGP's GP is taken with its process noise as the noise fed back; its observation
    noise, which a closed loop on a measured plant does not add again, is left out. An MSGP
    whose validation kept its GP-NARX initialization is that GP-NARX.

    Raises:
        ValueError: for any other model family, or a model before training.
    """
    spec = trained.spec
    posterior, linear, bias = _normalized_parts(trained)
    norm = spec.normalization
    mean_y, std_y, mean_u, std_u = (
        torch.as_tensor(v, dtype=F64) for v in (norm.y_mean, norm.y_std, norm.u_mean, norm.u_std)
    )
    mean_r, std_r = regressor_statistics(
        mean_y, std_y, mean_u, std_u, spec.history_u, spec.history_y
    )
    gp = posterior.rescaled(std_r, std_y)
    gp = dataclasses.replace(gp, inducing=gp.inducing + mean_r)
    dy, dim = mean_y.shape[0], mean_r.shape[0]
    linear = torch.zeros(dy, dim, dtype=F64) if linear is None else linear
    bias = torch.zeros(dy, dtype=F64) if bias is None else bias
    scaled = linear / std_r  # L_n sigma_r^-1
    result = GPNARX(spec.history_u, spec.history_y, target="output", linear=True)
    result.posterior = gp
    result.linear_part = (std_y[:, None] * scaled).contiguous()
    result.bias = mean_y + std_y * (bias - scaled @ mean_r)
    return result
