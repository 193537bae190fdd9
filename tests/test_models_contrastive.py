"""The pretraining loss (Eq. 6-7)."""
from __future__ import annotations

import math

import pytest
import torch

from dexvitac_lib.models.contrastive import Temperature, info_nce, pretraining_loss


def test_info_nce_equals_a_hand_computation_on_3x3():
    u = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    v = torch.tensor([[3.0, 0.0], [1.0, 1.0], [0.0, -1.0]])
    tau = 0.5
    r2 = 1 / math.sqrt(2)
    # cosine similarities sim[i][j] = cos(u_i, v_j), by hand
    sim = [[1.0, r2, 0.0], [0.0, r2, -1.0], [r2, 1.0, -r2]]
    row = [-math.log(math.exp(sim[i][i] / tau) / sum(math.exp(s / tau) for s in sim[i])) for i in range(3)]
    col = [-math.log(math.exp(sim[j][j] / tau) / sum(math.exp(sim[i][j] / tau) for i in range(3))) for j in range(3)]
    assert float(info_nce(u, v, tau, symmetric=False)) == pytest.approx(sum(row) / 3, rel=1e-6)
    assert float(info_nce(u, v, tau)) == pytest.approx((sum(row) + sum(col)) / 6, rel=1e-6)


def test_identical_embeddings_give_log_n():
    for n in (2, 7, 32):
        z = torch.ones(n, 5)
        assert float(info_nce(z, z, 0.1)) == pytest.approx(math.log(n), rel=1e-6)


def test_temporal_term_scores_t_plus_k_not_t():
    torch.manual_seed(0)
    z_v = torch.randn(16, 8)
    z_x = torch.randn(16, 8)          # unrelated to z_v at t
    z_next = z_v.clone()              # the tactile embedding at t+k matches the view at t
    out = pretraining_loss(z_v, z_x, z_next, lam=1.0, temperature=0.05)
    assert float(out["temporal"]) < 0.05            # positives are the t+k rows
    assert float(out["align"]) > 1.0                 # the t rows are not
    assert float(out["loss"]) == pytest.approx(float(out["align"] + out["temporal"]), rel=1e-6)
    swapped = pretraining_loss(z_v, z_x, z_x, lam=1.0, temperature=0.05)  # shift lost: t used twice
    assert float(swapped["temporal"]) > 1.0
    zero = pretraining_loss(z_v, z_x, None, lam=0.0, temperature=0.05)
    assert float(zero["temporal"]) == 0.0 and float(zero["loss"]) == pytest.approx(float(out["align"]))


def test_temperature_learnable_or_fixed():
    t = Temperature(0.07, learnable=True)
    assert [n for n, _ in t.named_parameters()] == ["log_tau"] and float(t().detach()) == pytest.approx(0.07)
    f = Temperature(0.1, learnable=False)
    assert list(f.parameters()) == [] and float(f()) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        Temperature(0.0)
