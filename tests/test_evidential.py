import numpy as np
import pytest
import scipy.stats
import torch

from lidarnav.models.evidential import (
    NIG,
    epistemic_var,
    hybrid_loss,
    nig_from_raw,
    nig_nll,
    nig_regularizer,
    predictive_var,
)


def _random_nig(rng, n):
    gamma = rng.normal(0.0, 1.0, n)
    nu = rng.uniform(0.01, 20.0, n)
    alpha = rng.uniform(1.01, 30.0, n)
    beta = rng.uniform(0.001, 5.0, n)
    return gamma, nu, alpha, beta


def test_nll_is_student_t_log_density():
    rng = np.random.default_rng(0)
    gamma, nu, alpha, beta = _random_nig(rng, 500)
    y = gamma + rng.normal(0.0, 3.0, 500)
    ours = nig_nll(*(torch.tensor(a, dtype=torch.float64) for a in (y, gamma, nu, alpha, beta)))
    scale = np.sqrt(beta * (1 + nu) / (nu * alpha))
    ref = -scipy.stats.t.logpdf(y, df=2 * alpha, loc=gamma, scale=scale)
    np.testing.assert_allclose(ours.numpy(), ref, rtol=1e-9, atol=1e-9)


def test_variances_against_student_t_and_definition():
    rng = np.random.default_rng(1)
    _, nu, alpha, beta = _random_nig(rng, 200)
    alpha = alpha + 1.0  # the Student-t variance exists for df = 2 alpha > 2
    scale2 = beta * (1 + nu) / (nu * alpha)
    ref = scipy.stats.t.var(df=2 * alpha, scale=np.sqrt(scale2))
    np.testing.assert_allclose(predictive_var(nu, alpha, beta), ref, rtol=1e-10)
    # Var[mu] of the Inverse-Gamma-scaled Normal: E[sigma^2] / nu = beta / ((alpha - 1) nu)
    ig_mean = scipy.stats.invgamma.mean(alpha, scale=beta)
    np.testing.assert_allclose(epistemic_var(nu, alpha, beta), ig_mean / nu, rtol=1e-10)


def test_regularizer_hand_computed():
    y, g, nu, a = (torch.tensor([v]) for v in (0.3, 0.1, 2.0, 1.5))
    assert nig_regularizer(y, g, nu, a).item() == pytest.approx(0.2 * (3.0 + 2.0))


def test_from_raw_floors():
    raw = torch.tensor([[0.5, -1e4, -1e4, -1e4], [0.0, 1e4, 1e4, 1e4]])
    nig = nig_from_raw(raw, eps=1e-6)
    assert torch.equal(nig.gamma, raw[:, 0])
    assert (nig.nu >= 1e-6).all() and (nig.beta >= 1e-6).all()
    assert (nig.alpha >= 1 + 1e-6).all()
    with pytest.raises(ValueError):
        nig_from_raw(torch.zeros(3, 5))


def test_gradients_finite_near_floors_and_extremes():
    raw = torch.tensor([[0.0, -60.0, -60.0, -60.0],
                        [1e3, -1e4, 1e4, -1e4],
                        [-1e3, 1e4, -1e4, 1e4],
                        [0.0, 60.0, 60.0, 60.0]], requires_grad=True)
    y = torch.tensor([[1e3], [-1e3], [0.0], [1e-8]]).squeeze(1)
    x = raw[:, 0] * 0.5
    nig = nig_from_raw(raw, eps=1e-6)
    loss = hybrid_loss(x, nig, y)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(raw.grad).all()
    assert torch.isfinite(nig_nll(y, *nig)).all()


def test_loss_hand_computed_and_weights():
    x = torch.tensor([[0.01, 0.0]])
    y = torch.tensor([[0.0, 0.2]])
    nig = NIG(*(torch.tensor([[v, v]]) for v in (0.0, 1.0, 2.0, 1.0)))
    nll = nig_nll(y, *nig)
    reg = nig_regularizer(y, nig.gamma, nig.nu, nig.alpha)
    w = 1 + np.exp(-np.array([0.0, 0.2]) ** 2 / (2 * (1 / 15) ** 2))
    expected = (1000 * 0.01 + nll[0, 0] + reg[0, 0]) * w[0] + (1000 * 0.2 + nll[0, 1] + reg[0, 1]) * w[1]
    assert hybrid_loss(x, nig, y).item() == pytest.approx(expected.item(), rel=1e-6)
    only_l1 = hybrid_loss(x, nig, y, nll_weight=0.0, reg_weight=0.0, l1_weight=1.0)
    assert only_l1.item() == pytest.approx(0.01 * w[0] + 0.2 * w[1], rel=1e-6)


def test_shape_mismatch_raises_instead_of_broadcasting():
    nig = NIG(*(torch.ones(8, 1) * v for v in (0.0, 1.0, 2.0, 1.0)))
    with pytest.raises(ValueError, match="identical shapes"):
        nig_nll(torch.zeros(8), *nig)
    with pytest.raises(ValueError, match="identical shapes"):
        hybrid_loss(torch.zeros(8, 1), nig, torch.zeros(8))


def test_nan_labels_raise():
    nig = NIG(*(torch.ones(2, 3) * v for v in (0.0, 1.0, 2.0, 1.0)))
    y = torch.zeros(2, 3)
    y[1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        hybrid_loss(torch.zeros(2, 3), nig, y)
