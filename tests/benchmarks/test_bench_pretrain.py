"""Benchmark of issue #13 (prints figures; run:
``OMP_NUM_THREADS=1 python -m pytest tests/benchmarks/test_bench_pretrain.py -m benchmarks -s -o addopts=""``).

Stage-1 pretraining steps/s and samples/s on the CPU, side by side in one run:
- cached: the frozen visual features are read from the per-frame cache (what ``pretrain`` does);
- uncached: the frozen visual encoder runs on the batch's frames at every step,
for the offline anchor ``fisheye_cnn`` and for the paper's CLIP ViT-B/16 (random weights:
speed does not depend on them). Same model, batch (8 episodes x 16 times, with the t+1 term)
and data: 20 synthetic episodes of 80x80 frames (the sample's camera size), 5 x 8 x 16 taxels.
The one-off cost of filling the cache is printed too (timed on ``BENCH_FILL_FRAMES`` frames, scaled to all), and the peak resident memory of each
mode (each runs in its own process, so the peaks are separate). ``BENCH_STEPS`` /
``BENCH_CLIP_STEPS`` set the timed steps (CLIP: a few, it is slow on a CPU).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import resource
import time

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.benchmarks
EPISODES, LENGTH, HW = 20, 200, 80
FILL_FRAMES = int(os.environ.get("BENCH_FILL_FRAMES", "256"))


def _data():
    from dexvitac_lib.train.pretrain_data import PretrainData
    from pathlib import Path

    rng = np.random.default_rng(0)
    n = EPISODES * LENGTH
    ep = np.repeat(np.arange(EPISODES), LENGTH)
    data = PretrainData(root=Path("bench"), tactile=torch.from_numpy(rng.gamma(0.3, 1.0, (n, 5, 8, 16)).astype(np.float32)),
                        hand=torch.from_numpy(rng.uniform(0, 1.4, (n, 6)).astype(np.float32)),
                        hand_names=[f"hand_{i}" for i in range(6)], episode_index=ep,
                        frame_index=np.tile(np.arange(LENGTH), EPISODES), task_index=ep % 4,
                        bounds={e: (e * LENGTH, (e + 1) * LENGTH) for e in range(EPISODES)})
    images = torch.from_numpy(rng.integers(0, 256, (n, HW, HW, 3), dtype=np.uint8))
    return data, images


def _run(visual: str, cached: bool, steps: int, q) -> None:
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    from dexvitac_lib.models.vision import build_visual_encoder
    from dexvitac_lib.train.pretrain import PretrainConfig, PretrainModel, batch_loss, batch_rows

    data, images = _data()
    enc = build_visual_encoder(visual)
    cfg = PretrainConfig.from_preset("full")
    model = PretrainModel(cfg, 6, enc.dim)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(0)
    bounds = np.array([data.bounds[e] for e in sorted(data.bounds)])
    fill_s = None
    if cached:
        # what cached_visual_features stores; the fill is timed on FILL_FRAMES frames and scaled
        # (CLIP on every frame would take an hour on one core), the other rows are stand-ins
        fill = min(FILL_FRAMES, len(images))
        t0 = time.perf_counter()
        feats = torch.randn(len(images), enc.dim)
        feats[:fill] = enc.encode(images[:fill], batch_size=64)
        fill_s = (time.perf_counter() - t0) * len(images) / fill
    b = 0
    t0 = None
    for s in range(steps + 1):                           # step 0 warms up, untimed
        if s == 1:
            t0 = time.perf_counter()
        rows = batch_rows(bounds, cfg, gen)
        b = len(rows)
        if not cached:
            feats = torch.zeros(len(data), enc.dim)
            feats[torch.from_numpy(rows)] = enc.encode(images[torch.from_numpy(rows)], batch_size=len(rows))
        out = batch_loss(model, cfg, data, feats, data.hand, rows)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    dt = time.perf_counter() - t0
    q.put({"visual": visual, "cached": cached, "steps_per_s": steps / dt, "samples_per_s": steps * b / dt,
           "fill_s": fill_s, "frames": len(data), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})


def _measure(visual: str, cached: bool, steps: int) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_run, args=(visual, cached, steps, q))
    p.start()
    r = q.get()
    p.join()
    return r


def test_bench_pretrain_cached_vs_uncached():
    steps = int(os.environ.get("BENCH_STEPS", "30"))
    clip_steps = int(os.environ.get("BENCH_CLIP_STEPS", "2"))
    print(f"\nstage-1 pretraining, CPU, {torch.get_num_threads()} thread(s) in this process; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    for visual, n in (("fisheye_cnn", steps), ("clip_vit_b16", clip_steps)):
        c, u = _measure(visual, True, steps), _measure(visual, False, n)
        print(f"{visual:13s} cached:   {c['steps_per_s']:7.2f} steps/s {c['samples_per_s']:8.0f} samples/s  "
              f"peak RSS {c['peak_rss_mb']:.0f} MB  (cache fill: {c['frames']} frames in ~{c['fill_s']:.1f} s)")
        print(f"{visual:13s} uncached: {u['steps_per_s']:7.2f} steps/s {u['samples_per_s']:8.0f} samples/s  "
              f"peak RSS {u['peak_rss_mb']:.0f} MB   -> cached is {c['steps_per_s'] / u['steps_per_s']:.1f}x faster")
        assert c["steps_per_s"] > 0 and u["steps_per_s"] > 0
