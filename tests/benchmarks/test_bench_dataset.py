"""Benchmarks of issue #6 (print figures; run: pytest tests/benchmarks/test_bench_dataset.py -m benchmarks -s).

1. Export throughput: processed episodes (224x224 camera) -> LeRobotDataset v3.0, in
   frames per second and recorded seconds per wall second.
2. Loader throughput, samples/s through a torch DataLoader with a frozen CNN encoder:
   the encoder run on every batch (no cache) vs the FeatureCache (encoded once, then
   read), and the loader without images at all for reference.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ helpers
from dataset_fixtures import make_processed  # noqa: E402

from dexvitac_lib.dataset import export as dx, loader as dl  # noqa: E402

pytestmark = pytest.mark.benchmarks
EPISODES, DURATION_S, SIZE = 4, 5.0, (224, 224)


def frozen_encoder() -> torch.nn.Module:
    """A small frozen CNN standing in for a pretrained visual encoder (B,3,224,224) -> (B,128)."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(3, 32, 5, stride=2), torch.nn.ReLU(), torch.nn.Conv2d(32, 64, 3, stride=2), torch.nn.ReLU(),
        torch.nn.Conv2d(64, 128, 3, stride=2), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten())
    return net.eval().requires_grad_(False)


def _epoch(ds, encoder=None) -> float:
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    n = 0
    for batch in loader:
        if encoder is not None:
            with torch.no_grad():
                encoder(batch[dx.IMAGE_KEY])
        n += len(batch["index"])
    return n / (time.perf_counter() - t0)


def test_bench_export_and_loader(tmp_path):
    torch.set_num_threads(1)  # a loaded 2-core machine: intra-op threads only contend
    proc = make_processed(tmp_path, EPISODES, DURATION_S, seed=0, camera_size=SIZE)
    t0 = time.perf_counter()
    info = dx.export_lerobot(proc, tmp_path / "ds")
    dt = time.perf_counter() - t0
    frames = info["total_frames"]
    mb = sum(p.stat().st_size for p in (tmp_path / "ds").rglob("*") if p.is_file()) / 2**20
    print(f"\nexport: {info['total_episodes']} episodes, {frames} frames ({SIZE[0]}x{SIZE[1]}) in {dt:.2f} s = "
          f"{frames / dt:.0f} frames/s = {frames / 60 / dt:.1f} recorded s per wall s; dataset {mb:.1f} MB")

    cfg = dl.LoaderConfig(horizon=50, split="all")
    t0 = time.perf_counter()
    plain = dl.ChunkDataset(tmp_path / "ds", cfg)
    print(f"loader init (decode {frames} video frames): {time.perf_counter() - t0:.2f} s")
    enc = frozen_encoder()
    images_only = _epoch(plain)
    no_cache = _epoch(plain, enc)
    cache = dl.FeatureCache(enc, name="cnn", device="cpu")
    cached = dl.ChunkDataset(tmp_path / "ds", cfg, feature_cache=cache)
    t0 = time.perf_counter()
    cached.warm_cache()
    warm = time.perf_counter() - t0
    with_cache = [_epoch(cached) for _ in range(2)]
    no_img = _epoch(dl.ChunkDataset(tmp_path / "ds", dl.LoaderConfig(horizon=50, split="all", images=False)))
    print(f"loader, images, no encoder: {images_only:.0f} samples/s")
    print(f"loader, frozen CNN run on every batch: {no_cache:.0f} samples/s")
    print(f"loader, feature cache: warm-up {warm:.2f} s ({cache.encoded} frames encoded once = "
          f"{cache.encoded / warm:.0f} frames/s), then {min(with_cache):.0f}-{max(with_cache):.0f} samples/s per epoch")
    print(f"loader, no images: {no_img:.0f} samples/s")
    assert cache.encoded == frames
