"""Deep evidential regression: the Normal-Inverse-Gamma (NIG) head, its loss and its variances.

A NIG(gamma, nu, alpha, beta) over (mu, sigma^2) makes the target's marginal a Student-t with
2 alpha degrees of freedom, location gamma and scale^2 = beta (1 + nu) / (nu alpha) (Amini et al.,
NeurIPS 2020). The policy of Liu, Amini et al. (ICRA 2021) pairs it with a deterministic control
x_k per lookahead k ("hybrid"): x_k drives the car, the NIG gives the confidence used in fusion.

Every function here is elementwise and refuses operands whose shapes differ: an (N, 1) prediction
against an (N,) label would otherwise broadcast to (N, N) and silently train the wrong thing.
The variance helpers are plain arithmetic, so they also take numpy arrays (the runtime's fusion
works on numpy).
"""

from __future__ import annotations

import math
from typing import NamedTuple, TypeVar

import torch
import torch.nn.functional as F

ArrayT = TypeVar("ArrayT")

# The paper's loss weights. The paper writes the evidence regularizer with no weight of its own,
# i.e. 1. Public evidential-regression code uses anything from 0 to 1 (Amini et al. 0.01 on
# unit-scale toy targets); the term is |y - gamma| (2 alpha + nu) in the target's units, and
# curvature errors are ~1e-3 1/m, so at weight 1 it is already a gentle pull. We keep 1.
PAPER_L1_WEIGHT = 1000.0
PAPER_SIGMA = 1.0 / 15.0
DEFAULT_REG_WEIGHT = 1.0
DEFAULT_EPS = 1e-6

_LOG_PI = math.log(math.pi)


class NIG(NamedTuple):
    """Normal-Inverse-Gamma parameters, each of the same shape."""

    gamma: torch.Tensor
    nu: torch.Tensor
    alpha: torch.Tensor
    beta: torch.Tensor


def _same_shape(**tensors: torch.Tensor) -> None:
    shapes = {name: tuple(t.shape) for name, t in tensors.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"operands must have identical shapes (no broadcasting): {shapes}")


def nig_from_raw(raw: torch.Tensor, eps: float = DEFAULT_EPS) -> NIG:
    """Map a head's raw output (..., 4) to NIG parameters with floors.

    gamma is the raw value; nu, beta = softplus + eps and alpha = softplus + 1 + eps, so that
    log(pi / nu) and 1 / (alpha - 1) stay finite whatever the network emits.
    """
    if raw.shape[-1:] != (4,):
        raise ValueError(f"raw NIG output must end in a dimension of 4, got shape {tuple(raw.shape)}")
    gamma, nu, alpha, beta = raw.unbind(-1)
    return NIG(gamma, F.softplus(nu) + eps, F.softplus(alpha) + 1.0 + eps, F.softplus(beta) + eps)


def nig_nll(y: torch.Tensor, gamma: torch.Tensor, nu: torch.Tensor, alpha: torch.Tensor,
            beta: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of y under the NIG's Student-t marginal, per element.

    Written as 0.5 log(pi / nu) + 0.5 log(Omega) + (alpha + 0.5) log1p(nu (y - gamma)^2 / Omega)
    + lgamma(alpha) - lgamma(alpha + 0.5) with Omega = 2 beta (1 + nu): the usual form with
    log(Omega) split off so that no large term is formed and then subtracted. The ratio
    nu / Omega is computed as (nu / (1 + nu)) / (2 beta), which cannot overflow in nu.
    """
    _same_shape(y=y, gamma=gamma, nu=nu, alpha=alpha, beta=beta)
    log_omega = math.log(2.0) + torch.log(beta) + torch.log1p(nu)
    z = (y - gamma) ** 2 * (nu / (1.0 + nu)) / (2.0 * beta)
    return (0.5 * (_LOG_PI - torch.log(nu)) + 0.5 * log_omega
            + (alpha + 0.5) * torch.log1p(z)
            + torch.lgamma(alpha) - torch.lgamma(alpha + 0.5))


def nig_regularizer(y: torch.Tensor, gamma: torch.Tensor, nu: torch.Tensor,
                    alpha: torch.Tensor) -> torch.Tensor:
    """Evidence regularizer |y - gamma| (2 alpha + nu), per element: evidence costs where wrong."""
    _same_shape(y=y, gamma=gamma, nu=nu, alpha=alpha)
    return (y - gamma).abs() * (2.0 * alpha + nu)


def epistemic_var(nu: ArrayT, alpha: ArrayT, beta: ArrayT) -> ArrayT:
    """Var[mu] = beta / (nu (alpha - 1)): the model's uncertainty, the paper's fusion weight."""
    return beta / (nu * (alpha - 1.0))


def predictive_var(nu: ArrayT, alpha: ArrayT, beta: ArrayT) -> ArrayT:
    """Variance of the Student-t marginal, beta (1 + nu) / (nu (alpha - 1)) (aleatoric + epistemic)."""
    return beta * (1.0 + nu) / (nu * (alpha - 1.0))


def hybrid_loss(x: torch.Tensor, nig: NIG, y: torch.Tensor, *,
                l1_weight: float = PAPER_L1_WEIGHT, nll_weight: float = 1.0,
                reg_weight: float = DEFAULT_REG_WEIGHT, sigma: float = PAPER_SIGMA) -> torch.Tensor:
    """The paper's training loss for the hybrid head, averaged over the batch.

    For x, y and the NIG parameters of shape (N, K) (K lookaheads):
        sum over k of [l1_weight |x_k - y_k| + nll_weight NLL_k + reg_weight R_k]
                      * (1 + exp(-y_k^2 / (2 sigma^2)))
    The paper's values are l1_weight 1000, nll_weight 1, reg_weight 1, sigma 1/15; the factor
    doubles the weight of near-straight frames. Labels must be finite.
    """
    _same_shape(x=x, y=y, gamma=nig.gamma, nu=nig.nu, alpha=nig.alpha, beta=nig.beta)
    if x.dim() < 1 or x.numel() == 0:
        raise ValueError(f"hybrid_loss needs a non-empty (N, K) batch, got shape {tuple(x.shape)}")
    if not torch.isfinite(y).all():
        raise ValueError("labels contain NaN or inf")
    per_term = (l1_weight * (x - y).abs()
                + nll_weight * nig_nll(y, *nig)
                + reg_weight * nig_regularizer(y, nig.gamma, nig.nu, nig.alpha))
    weight = 1.0 + torch.exp(-y ** 2 / (2.0 * sigma ** 2))
    per_sample = (per_term * weight).reshape(x.shape[0], -1).sum(dim=1)
    return per_sample.mean()
