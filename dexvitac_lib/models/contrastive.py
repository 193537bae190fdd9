"""The pretraining objective (paper Eq. 6-7): visuo-tactile InfoNCE plus a temporal term.

    L_pre = E_t[ l(z_v_t, z_x_t) + lambda * l(z_v_t, z_x_{t+k}) ]                  (6)
    l(u, v) = -log( exp(sim(u, v) / tau) / sum_{v' in N} exp(sim(u, v') / tau) )   (7)

sim is the cosine similarity; the negatives N are the other rows of the batch (in-batch
negatives, as CLIP). We use the symmetric form (mean of the u->v and v->u directions, as CLIP
does) by default: Eq. 7 writes one direction (a visual query scored against the batch's
tactile keys); the x->v direction adds, for each tactile query, the batch's visual frames as
negatives, which is what touch-to-vision retrieval and the later use of z_x on its own (ACT)
need. ``symmetric=False`` gives Eq. 7 verbatim.
k is the offset of the "next" aligned frame (1 = the next 60 Hz frame).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from dexvitac_lib.errors import ConfigError


def info_nce(u: torch.Tensor, v: torch.Tensor, temperature: torch.Tensor | float, *,
             symmetric: bool = True) -> torch.Tensor:
    """Mean InfoNCE of (B, D) queries ``u`` against (B, D) keys ``v``: row i of v is u_i's positive.

    Cosine similarity over ``temperature`` (> 0). symmetric: also the v->u direction, averaged.
    Returns a scalar; all-identical rows give log(B).
    """
    if u.ndim != 2 or u.shape != v.shape:
        raise ConfigError(f"info_nce: u and v must both be (B, D), got {tuple(u.shape)} and {tuple(v.shape)}")
    logits = F.normalize(u, dim=-1) @ F.normalize(v, dim=-1).T / temperature
    target = torch.arange(u.shape[0], device=u.device)
    loss = F.cross_entropy(logits, target)
    if symmetric:
        loss = 0.5 * (loss + F.cross_entropy(logits.T, target))
    return loss


def pretraining_loss(z_v: torch.Tensor, z_x: torch.Tensor, z_x_next: torch.Tensor | None, *, lam: float,
                     temperature: torch.Tensor | float, symmetric: bool = True) -> dict[str, torch.Tensor]:
    """Eq. 6 for one batch: ``{"loss", "align", "temporal"}``.

    z_v: (B, D) projected visual features at t; z_x: (B, D) touch embeddings at t;
    z_x_next: (B, D) touch embeddings at t+k of the same episodes (None when lam == 0).
    """
    align = info_nce(z_v, z_x, temperature, symmetric=symmetric)
    if lam == 0:
        temporal = torch.zeros((), dtype=align.dtype, device=align.device)
    else:
        if z_x_next is None:
            raise ConfigError("pretraining_loss: lambda > 0 needs z_x at t+k")
        temporal = info_nce(z_v, z_x_next, temperature, symmetric=symmetric)
    return {"loss": align + lam * temporal, "align": align, "temporal": temporal}


class Temperature(nn.Module):
    """tau, learnable through log(tau) (as CLIP's logit scale) or fixed; clamped to [min_tau, 1]."""

    def __init__(self, init: float = 0.07, learnable: bool = True, min_tau: float = 0.01) -> None:
        super().__init__()
        if not 0 < min_tau <= init <= 1:
            raise ConfigError(f"temperature must satisfy 0 < min_tau <= tau <= 1, got tau={init}, min_tau={min_tau}")
        self.min_tau = min_tau
        log_tau = torch.tensor(math.log(init))
        if learnable:
            self.log_tau = nn.Parameter(log_tau)
        else:
            self.register_buffer("log_tau", log_tau)

    def forward(self) -> torch.Tensor:
        return self.log_tau.exp().clamp(self.min_tau, 1.0)
