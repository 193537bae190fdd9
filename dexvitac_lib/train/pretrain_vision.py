"""Self-supervised training of the offline visual anchor ``fisheye_cnn`` on our own fisheye frames.

A deviation from the paper (which freezes CLIP ViT-B/16): on a fresh machine there are no CLIP
weights and no download, so the anchor is a small CNN trained here, then frozen. Objective: a
SimCLR-style contrastive loss (symmetric InfoNCE, :func:`dexvitac_lib.models.contrastive.info_nce`)
between two augmented views; the second view is a frame up to ``max_shift`` frames away in the
same episode (a time-contrastive positive: what stays the same over ~50 ms of video is the scene
and hand configuration, not pixel noise). Augmentations, all in torch: a random resized crop
with a small roll (the camera is head/wrist mounted), brightness / contrast / saturation jitter,
random greyscale and pixel noise. Validation: top-1 pair retrieval among a batch of held-out
episode frames, against chance 1 / batch.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dexvitac_lib.dataset.loader import read_episodes, read_info, read_video_frames, split_episodes
from dexvitac_lib.dataset.export import IMAGE_KEY
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.contrastive import info_nce
from dexvitac_lib.models.vision import FisheyeCNN, FisheyeCNNConfig, save_visual_encoder


@dataclass(frozen=True)
class VisionPretrainConfig:
    """steps x batch_size pairs; lr (AdamW); temperature tau of the InfoNCE; max_shift frames."""

    steps: int = 300
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    temperature: float = 0.1
    max_shift: int = 3
    val_fraction: float = 0.2
    seed: int = 0
    image_size: int = 32
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    dim: int = 128

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 2:
            raise ConfigError(f"VisionPretrainConfig: steps >= 1 and batch_size >= 2, got {self.steps}, {self.batch_size}")
        if not 0 < self.temperature <= 1 or self.lr <= 0 or self.max_shift < 0:
            raise ConfigError("VisionPretrainConfig: temperature in (0, 1], lr > 0, max_shift >= 0")


def augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random view of (N, 3, S, S) images in [0, 1]: crop (scale 0.5-1) + roll (+-15 deg) + colour + noise."""
    n = x.shape[0]
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(n, generator=gen)  # noqa: E731
    scale, ang = u(0.5, 1.0).sqrt(), u(-math.pi / 12, math.pi / 12)
    tx, ty = (1 - scale) * u(-1, 1), (1 - scale) * u(-1, 1)
    cos, sin = torch.cos(ang) * scale, torch.sin(ang) * scale
    theta = torch.stack([torch.stack([cos, -sin, tx], 1), torch.stack([sin, cos, ty], 1)], 1)
    x = F.grid_sample(x, F.affine_grid(theta, list(x.shape), align_corners=False), align_corners=False,
                      padding_mode="reflection")
    grey = x.mean(1, keepdim=True)
    x = x * u(0.7, 1.3).view(n, 1, 1, 1)                                               # brightness
    x = (x - grey.mean((2, 3), keepdim=True)) * u(0.7, 1.3).view(n, 1, 1, 1) + grey.mean((2, 3), keepdim=True)
    sat = torch.where(torch.rand(n, generator=gen) < 0.2, torch.zeros(n), u(0.6, 1.4)).view(n, 1, 1, 1)
    x = grey + (x - grey) * sat                                                          # saturation / greyscale
    x = x + 0.02 * torch.randn(x.shape, generator=gen)
    return x.clamp(0, 1)


def _pairs(starts: np.ndarray, ends: np.ndarray, n: int, max_shift: int, gen: torch.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n (frame, partner) global rows; partner within max_shift frames in the same episode."""
    ep = torch.randint(len(starts), (n,), generator=gen).numpy()
    lo, hi = starts[ep], ends[ep]
    t = lo + (torch.rand(n, generator=gen).numpy() * (hi - lo)).astype(np.int64)
    d = torch.randint(-max_shift, max_shift + 1, (n,), generator=gen).numpy()
    return t, np.clip(t + d, lo, hi - 1)


def pretrain_vision(dataset: str | Path, out: str | Path, config: VisionPretrainConfig | None = None, *,
                    progress: bool = True) -> dict:
    """Train ``fisheye_cnn`` on the export's video and save it frozen to ``out/fisheye_cnn.safetensors``.

    Returns the report (also in ``fisheye_cnn.json`` metadata): losses, held-out pair top-1
    retrieval vs chance, wall time.
    """
    from tqdm.auto import tqdm

    cfg = config or VisionPretrainConfig()
    root = Path(dataset)
    info = read_info(root)
    if IMAGE_KEY not in info["features"]:
        raise ConfigError(f"{root}: the dataset has no '{IMAGE_KEY}' feature to train the visual anchor on")
    episodes = read_episodes(root)
    images = torch.from_numpy(read_video_frames(root, info, episodes))
    train_eps, val_eps = split_episodes([e["episode_index"] for e in episodes], cfg.val_fraction, cfg.seed)
    rows = {e["episode_index"]: (e["dataset_from_index"], e["dataset_to_index"]) for e in episodes}
    tr = np.array([rows[e] for e in train_eps], np.int64)
    va = np.array([rows[e] for e in (val_eps or train_eps)], np.int64)

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    enc = FisheyeCNN(FisheyeCNNConfig(cfg.image_size, tuple(cfg.channels), cfg.dim))
    opt = torch.optim.AdamW(enc.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    view = lambda idx: enc.normalize(augment(enc.to_unit(images[idx]), gen))  # noqa: E731
    losses: list[float] = []
    t0 = time.perf_counter()
    enc.train()
    for _ in tqdm(range(cfg.steps), desc="pretrain-vision", disable=not progress):
        a, b = _pairs(tr[:, 0], tr[:, 1], cfg.batch_size, cfg.max_shift, gen)
        loss = info_nce(enc(view(a)), enc(view(b)), cfg.temperature)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    wall = time.perf_counter() - t0
    enc.eval()
    with torch.no_grad():
        a, b = _pairs(va[:, 0], va[:, 1], 256, cfg.max_shift, torch.Generator().manual_seed(cfg.seed + 1))
        sim = F.normalize(enc(view(a)), dim=-1) @ F.normalize(enc(view(b)), dim=-1).T
        top1 = float((sim.argmax(1) == torch.arange(len(a))).float().mean())
    enc.requires_grad_(False)
    report = {"config": asdict(cfg), "dataset": str(root.name), "train_episodes": train_eps, "val_episodes": val_eps,
              "loss_first": losses[0], "loss_last_50": float(np.mean(losses[-50:])), "losses_every_10": losses[::10],
              "val_pair_top1": top1, "val_pair_chance": 1 / 256, "wall_s": wall}
    save_visual_encoder(enc, out, metadata=report)
    return report
