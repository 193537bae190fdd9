"""Benchmark of the ACT policy (issue #14; prints figures; run:
``pytest tests/benchmarks/test_bench_act.py -m benchmarks -s``).

Training seconds per step at batch 8, chunk 100, on a 96x96 export with cached visual
features (the frozen encoder runs once per frame, outside the step), inference ms per
chunk at batch 1, parameters and peak memory, for the CPU default sizes (variants b1 and
full) and the ``paper`` preset.

Reference, quoted (LeRobot cannot be installed beside this project's torch in the time
we had): LeRobot 0.4.4's ACT measured on this 2-core machine, same batch / chunk / image
size: 52 M parameters, 0.99 s per training step, 26 ms per chunk. Goals: >= 10x faster
training (<= 0.099 s/step), <= 5 ms per chunk. Each step and each inference is timed alone;
the median and the best (least disturbed by other jobs on a shared machine) are printed.
"""
from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ helpers
from dataset_fixtures import make_processed  # noqa: E402

from dexvitac_lib.dataset import export as dx  # noqa: E402
from dexvitac_lib.models.act import ACTConfig, paper_config  # noqa: E402
from dexvitac_lib.models.act.modeling import count_parameters  # noqa: E402
from dexvitac_lib.models.encoders import TouchEncoder  # noqa: E402
from dexvitac_lib.train.train import FrameTable, config_for_dataset, make_optimizer, train_step  # noqa: E402
from dexvitac_lib.models.act.modeling import ACTPolicy  # noqa: E402

pytestmark = pytest.mark.benchmarks
BATCH, CHUNK, SIZE, VIS_DIM = 8, 100, (96, 96), 512
LEROBOT_S_PER_STEP, LEROBOT_MS_PER_CHUNK = 0.99, 26.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _measure(name, cfg, table, visual, steps, pretrained_touch=False):
    torch.manual_seed(0)
    touch = TouchEncoder(cfg.touch) if pretrained_touch else None
    policy = ACTPolicy(cfg, touch).train()
    opt = make_optimizer(policy)
    rng = np.random.default_rng(0)
    idx_all = np.arange(table.info["total_frames"] - CHUNK)
    batches = [table.batch(idx_all[rng.integers(0, len(idx_all), BATCH)], CHUNK, visual) for _ in range(steps + 2)]
    for b in batches[:2]:  # warm-up
        train_step(policy, opt, b, cfg.grad_clip)
    rss0 = _rss_mb()
    walls, cpu = [], time.process_time()
    for b in batches[2:]:
        t = time.perf_counter()
        train_step(policy, opt, b, cfg.grad_clip)
        walls.append(time.perf_counter() - t)
    s_med, s_min, s_cpu = float(np.median(walls)), min(walls), (time.process_time() - cpu) / steps
    policy.eval()
    obs = {k: v[:1] for k, v in batches[0].items()}
    for _ in range(3):
        policy.predict_action_chunk(obs)
    inf = []
    for _ in range(30):
        t = time.perf_counter()
        policy.predict_action_chunk(obs)
        inf.append((time.perf_counter() - t) * 1e3)
    ms_med, ms_min = float(np.median(inf)), min(inf)
    params = count_parameters(policy)
    print(f"{name:>13}: {params / 1e6:5.2f} M params | train s/step: median {s_med:.3f}, best {s_min:.3f}, CPU {s_cpu:.3f} "
          f"(LeRobot {LEROBOT_S_PER_STEP}: {LEROBOT_S_PER_STEP / s_med:.1f}x / {LEROBOT_S_PER_STEP / s_min:.1f}x) | "
          f"infer ms/chunk: median {ms_med:.2f}, best {ms_min:.2f} (LeRobot {LEROBOT_MS_PER_CHUNK}) | "
          f"peak RSS {_rss_mb():.0f} MB (+{_rss_mb() - rss0:.0f} MB while training)")
    return s_med, s_min, ms_med, ms_min


def test_bench_act(tmp_path):
    torch.set_num_threads(1)  # a loaded 2-core machine: intra-op threads only contend
    proc = make_processed(tmp_path, episodes=2, duration_s=3.0, seed=0, camera_size=SIZE)
    dx.export_lerobot(proc, tmp_path / "ds")
    table = FrameTable(tmp_path / "ds")
    visual = torch.randn(table.info["total_frames"], VIS_DIM)  # the cached frozen-encoder features
    print(f"\nACT benchmark: batch {BATCH}, chunk {CHUNK}, {SIZE[0]}x{SIZE[1]} images as cached {VIS_DIM}-d features, "
          f"1 thread, load average {Path('/proc/loadavg').read_text().split()[0] if Path('/proc/loadavg').exists() else '?'}")
    results = {}
    for name, base, steps in [("default b1", ACTConfig(variant="b1", chunk_size=CHUNK), 15),
                              ("default full", ACTConfig(variant="full", chunk_size=CHUNK), 15),
                              ("paper full", paper_config(variant="full", chunk_size=CHUNK), 2)]:
        cfg = config_for_dataset(table, base, VIS_DIM, 1)
        results[name] = _measure(name, cfg, table, visual, steps, pretrained_touch=cfg.needs_pretrained)
    s, s_min, ms, ms_min = results["default full"]
    print(f"goals (default full, median): training >= 10x faster than LeRobot "
          f"({'met' if s <= LEROBOT_S_PER_STEP / 10 else 'NOT met'}: {LEROBOT_S_PER_STEP / s:.1f}x, best step "
          f"{LEROBOT_S_PER_STEP / s_min:.1f}x); inference <= 5 ms ({'met' if ms <= 5 else 'NOT met'}: {ms:.2f} ms, "
          f"best {ms_min:.2f} ms). Timings on a machine shared by other jobs: see the load average above.")
