"""Synthetic pretraining arrays where touch, hand and vision share one latent (not a test module)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dexvitac_lib.train.pretrain_data import PretrainData


def shared_latent_data(episodes: int = 6, length: int = 80, visual_dim: int = 16, seed: int = 0,
                       latent_dim: int = 4) -> tuple[PretrainData, torch.Tensor]:
    """Per frame a smooth latent s_t (random walk): each pad's force blob is placed and scaled by it,
    the hand state is a linear map of it, the visual feature another linear map plus noise."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    steps = rng.normal(0, 0.25, (n, latent_dim))
    s = np.concatenate([np.cumsum(steps[e * length:(e + 1) * length], 0) + rng.normal(0, 1, latent_dim)
                        for e in range(episodes)])
    s = np.tanh(s)
    rows, cols = np.mgrid[0:8, 0:16]
    tactile = np.zeros((n, 5, 8, 16), np.float32)
    for f in range(5):
        r0 = 3.5 + 3 * s[:, f % latent_dim]
        c0 = 7.5 + 6 * s[:, (f + 1) % latent_dim]
        amp = 1.5 * (1 + s[:, (f + 2) % latent_dim])
        tactile[:, f] = amp[:, None, None] * np.exp(-((rows - r0[:, None, None]) ** 2 + (cols - c0[:, None, None]) ** 2) / 4)
    hand = (s @ rng.normal(0, 1, (latent_dim, 6)) + rng.normal(0, 0.02, (n, 6))).astype(np.float32)
    visual = (s @ rng.normal(0, 1, (latent_dim, visual_dim)) + rng.normal(0, 0.05, (n, visual_dim))).astype(np.float32)
    ep = np.repeat(np.arange(episodes), length)
    data = PretrainData(root=Path("synthetic"), tactile=torch.from_numpy(tactile), hand=torch.from_numpy(hand),
                        hand_names=[f"hand_{i}" for i in range(6)], episode_index=ep,
                        frame_index=np.tile(np.arange(length), episodes), task_index=ep % 2,
                        bounds={e: (e * length, (e + 1) * length) for e in range(episodes)},
                        tasks={0: "a", 1: "b"})
    return data, torch.from_numpy(visual)
