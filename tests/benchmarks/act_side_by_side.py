"""One side of the ACT side-by-side benchmark (run by ``test_bench_act.py``; not a test module).

``python act_side_by_side.py {ours,lerobot} DATASET --batch 8 --chunk 100 --steps N --threads 1``
times one implementation on one LeRobot v3.0 export and prints one JSON line:
training s/step (median and best wall, CPU), inference ms per chunk at batch 1 (median,
best, CPU), parameters and peak resident memory. Each side runs in its own process, so the
peak memory of one does not include the other's:

- ``ours``: this repository's ACT (``dexvitac_lib``), default CPU sizes, with the frozen
  visual encoder's features cached once beforehand (the encoder runs outside the step);
- ``lerobot``: LeRobot's ``ACTPolicy`` (run with the python of a separate environment
  where ``lerobot`` is installed: it pins a torch of its own), default sizes (ResNet-18
  backbone, no pretrained weights: nothing is downloaded), reading ``observation.state``,
  ``observation.environment_state`` (the export's flat tactile + hand state, so it sees
  touch) and the fisheye images, decoded with PyAV.

Both sides: the same frames and chunks (batches drawn with the same seed), the step is
forward + backward + gradient clipping + AdamW step on batches already in memory (data
loading is timed apart: LeRobot decodes video per item, ours gathers in-memory rows).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _time_steps(step, batches, warmup: int = 2) -> dict[str, float]:
    for b in batches[:warmup]:
        step(b)
    walls, cpu = [], time.process_time()
    for b in batches[warmup:]:
        t = time.perf_counter()
        step(b)
        walls.append(time.perf_counter() - t)
    return {"s_step_median": float(np.median(walls)), "s_step_best": float(min(walls)),
            "s_step_cpu": (time.process_time() - cpu) / len(walls)}


def _time_inference(infer, n: int) -> dict[str, float]:
    for _ in range(5):
        infer()
    walls, cpu = [], time.process_time()
    for _ in range(n):
        t = time.perf_counter()
        infer()
        walls.append((time.perf_counter() - t) * 1e3)
    return {"ms_chunk_median": float(np.median(walls)), "ms_chunk_best": float(min(walls)),
            "ms_chunk_cpu": (time.process_time() - cpu) / n * 1e3}


def _frame_indices(n_frames: int, batch: int, steps: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, n_frames, batch) for _ in range(steps)]


def run_ours(args) -> dict:
    from dexvitac_lib.models.act import ACTConfig, paper_config
    from dexvitac_lib.models.act.modeling import ACTPolicy, count_parameters
    from dexvitac_lib.models.encoders import TouchEncoder
    from dexvitac_lib.models.feature_cache import cached_visual_features
    from dexvitac_lib.models.vision import build_visual_encoder
    from dexvitac_lib.train.train import FrameTable, config_for_dataset, make_optimizer, train_step

    table = FrameTable(args.dataset)
    encoder = build_visual_encoder(args.visual_encoder)
    visual = cached_visual_features(args.dataset, encoder, progress=False, cache_dir=args.cache_dir)
    preset = {"default": ACTConfig, "paper": paper_config}[args.preset]
    cfg = config_for_dataset(table, preset(variant=args.variant, chunk_size=args.chunk), visual.shape[1], 1)
    torch.manual_seed(0)
    # b3 / full: a TouchEncoder of the configured sizes stands in for the pretrained one (its
    # weights do not change the cost)
    policy = ACTPolicy(cfg, TouchEncoder(cfg.touch) if cfg.needs_pretrained else None).train()
    opt = make_optimizer(policy)
    idx = _frame_indices(table.info["total_frames"], args.batch, args.steps + 2)
    t = time.perf_counter()
    batches = [table.batch(i, cfg.chunk_size, visual) for i in idx]
    load_s = (time.perf_counter() - t) / len(batches)
    rss0 = _rss_mb()
    res = _time_steps(lambda b: train_step(policy, opt, b, cfg.grad_clip), batches)
    policy.eval()
    obs = {k: v[:1] for k, v in batches[0].items() if k.startswith("observation")}
    res.update(_time_inference(lambda: policy.predict_action_chunk(obs), args.infer))
    return {"impl": f"ours ({args.variant}, {args.preset} sizes, cached {args.visual_encoder} features D={visual.shape[1]})",
            "params": count_parameters(policy), "s_load_batch": load_s, "peak_rss_mb": _rss_mb(),
            "rss_before_training_mb": rss0, **res}


def run_lerobot(args) -> dict:
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/dexvitac", root=args.dataset)
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION and k == "action"}
    inputs = {k: f for k, f in features.items() if k in ("observation.state", "observation.environment_state")
              or f.type is FeatureType.VISUAL}
    if "observation.environment_state" not in inputs:
        raise SystemExit(f"{args.dataset}: no observation.environment_state (export with --environment-state)")
    cfg = ACTConfig(input_features=inputs, output_features=outputs, chunk_size=args.chunk, n_action_steps=args.chunk,
                    pretrained_backbone_weights=None, device="cpu")
    torch.manual_seed(0)
    policy = ACTPolicy(cfg).train()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/dexvitac", root=args.dataset, video_backend="pyav",
                        delta_timestamps={"action": [k / meta.fps for k in range(args.chunk)]})
    optim_cfg = cfg.get_optimizer_preset()  # what lerobot-train builds: AdamW, grad-norm clip 10
    opt = optim_cfg.build(policy.get_optim_params())
    idx = _frame_indices(meta.total_frames, args.batch, args.steps + 2)
    t = time.perf_counter()
    raw = [torch.utils.data.default_collate([ds[int(i)] for i in b]) for b in idx]
    load_s = (time.perf_counter() - t) / len(raw)
    batches = [pre(b) for b in raw]
    rss0 = _rss_mb()

    def step(b):
        loss, _ = policy.forward(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), optim_cfg.grad_clip_norm)
        opt.step()

    res = _time_steps(step, batches)
    policy.eval()
    one = {k: v[:1] for k, v in batches[0].items() if k.startswith("observation")}
    res.update(_time_inference(lambda: policy.predict_action_chunk(one), args.infer))
    import lerobot

    return {"impl": f"LeRobot {lerobot.__version__} ACT (default sizes, ResNet-18 on {tuple(ds[0][meta.camera_keys[0]].shape)} images)",
            "params": sum(p.numel() for p in policy.parameters()), "s_load_batch": load_s,
            "peak_rss_mb": _rss_mb(), "rss_before_training_mb": rss0, "torch": torch.__version__, **res}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("impl", choices=("ours", "lerobot"))
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--steps", type=int, default=10, help="timed training steps (after 2 warm-up steps)")
    ap.add_argument("--infer", type=int, default=30, help="timed inferences at batch 1")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variant", default="full", help="ours: b1, b2, b3 or full")
    ap.add_argument("--preset", choices=("default", "paper"), default="default", help="ours: the sizes")
    ap.add_argument("--visual-encoder", default="fisheye_cnn", help="ours: the frozen encoder whose features are cached")
    ap.add_argument("--cache-dir", type=Path, default=None, help="ours: where the feature cache lives")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = run_ours(args) if args.impl == "ours" else run_lerobot(args)
    res.update(threads=args.threads, batch=args.batch, chunk=args.chunk, steps=args.steps)
    print("RESULT " + json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
