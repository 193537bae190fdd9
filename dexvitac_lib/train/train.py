"""Stage 2 training: the ACT policy on an exported dataset (CLI ``python -m dexvitac_lib train``).

- Data: every non-video feature of the export in memory (raw units; the policy normalises
  with meta/stats.json), the visual features a precomputed (total_frames, D) tensor (the
  visual encoder is frozen in every variant), batches gathered by index - no per-item
  Python work, so a step costs what the model costs.
- Split: episode-level (``dataset_loader.split_episodes``), seeded.
- Determinism: the batch of step s and its CVAE noise come from ``default_rng([seed, s])``
  and torch is re-seeded per step (dropout), so a resumed run is bit-exact and every DDP
  rank sees its slice of the same global batch.
- Distributed: under ``torchrun --nproc_per_node N`` the global batch is split evenly over
  the ranks and DistributedDataParallel averages the gradients (gloo on CPU, nccl on GPU),
  which equals one process on the global batch (the loss is a per-sample mean).
- Output folder::

      OUT/last/policy.{safetensors,json}        weights + stats, ACTConfig (+ metadata)
      OUT/last/train_state.{safetensors,json}   AdamW state, step, TrainConfig, best val
      OUT/best/policy.{safetensors,json}        the lowest validation loss so far
      OUT/history.json                          train / val losses per step
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from dexvitac_lib.dataset.loader import read_episodes, read_frames, read_info, read_stats, split_episodes
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.act.configuration import VISUAL_FEATURES_KEY, ACTConfig, config_diff
from dexvitac_lib.models.act.modeling import ACTPolicy, load_policy, masked_chunk_loss, save_policy
from dexvitac_lib.models.act.processor import Normalizer
from dexvitac_lib.models.checkpoint import load_checkpoint, save_checkpoint

TRAIN_STATE = "train_state"
HISTORY_FILE = "history.json"


@dataclass(frozen=True)
class TrainConfig:
    """steps; batch_size (global, split over DDP ranks); seed; val_fraction (episode-level);
    eval_every (steps between validation + checkpoint); val_max_frames (validation frames,
    evenly spaced); task (train on one task's episodes only: a per-task policy)."""

    steps: int = 2000
    batch_size: int = 8
    seed: int = 0
    val_fraction: float = 0.2
    eval_every: int = 200
    val_max_frames: int = 512
    task: str | None = None

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1 or self.val_max_frames < 1:
            raise ConfigError("TrainConfig: steps, batch_size, eval_every and val_max_frames must be >= 1")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"TrainConfig.val_fraction must lie in [0, 1), got {self.val_fraction}")

    def resume_key(self) -> dict[str, Any]:
        """What must match to continue a run (steps and eval_every may change)."""
        d = asdict(self)
        d.pop("steps")
        d.pop("eval_every")
        return d


# =========================================================================== data
class FrameTable:
    """A dataset export's frames in memory, raw units, gathered into ACT batches.

    Arrays (all frames, ``index`` order): observation.state, observation.tactile,
    observation.glove (if present), the concatenated action features, task_index,
    episode_index, and ``end`` (each frame's episode end, for chunk padding).
    """

    def __init__(self, root: str | Path, action_keys: Sequence[str] = ("action",)) -> None:
        self.root = Path(root)
        self.info = read_info(self.root)
        self.features = self.info["features"]
        self.stats = read_stats(self.root)
        self.episodes = read_episodes(self.root)
        missing = [k for k in action_keys if k not in self.features]
        if missing:
            raise ConfigError(f"{self.root}: dataset lacks the action feature '{missing[0]}' (action_keys {tuple(action_keys)})")
        self.action_keys = tuple(action_keys)
        frames = read_frames(self.root, self.info)
        n = self.info["total_frames"]
        self.arrays: dict[str, torch.Tensor] = {}
        for k in ("observation.state", "observation.tactile", "observation.glove", "observation.environment_state"):
            if k in frames:
                self.arrays[k] = torch.from_numpy(np.ascontiguousarray(frames[k], np.float32)).reshape(n, -1) \
                    if k != "observation.tactile" else torch.from_numpy(np.ascontiguousarray(frames[k], np.float32))
        self.action = torch.from_numpy(np.concatenate(
            [np.asarray(frames[k], np.float32).reshape(n, -1) for k in self.action_keys], axis=1))
        self.task_index = torch.from_numpy(np.asarray(frames["task_index"], np.int64).reshape(n))
        self.episode_index = np.asarray(frames["episode_index"], np.int64).reshape(n)
        self.end = np.zeros(n, np.int64)
        self.bounds = {int(e["episode_index"]): (int(e["dataset_from_index"]), int(e["dataset_to_index"]))
                       for e in self.episodes}
        for a, b in self.bounds.values():
            self.end[a:b] = b
        self.tasks = {int(e["episode_index"]): e["tasks"][0] for e in self.episodes}

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def episodes_of_task(self, task: str | None) -> list[int]:
        eps = sorted(self.bounds)
        if task is None:
            return eps
        keep = [e for e in eps if self.tasks[e] == task]
        if not keep:
            raise ConfigError(f"{self.root}: no episode of task {task!r} (tasks: {sorted(set(self.tasks.values()))})")
        return keep

    def frames_of(self, episodes: Sequence[int]) -> np.ndarray:
        parts = [np.arange(*self.bounds[e]) for e in episodes]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def check_features(self, cfg: ACTConfig) -> None:
        """A clear error when the dataset lacks a feature the variant reads."""
        for k in cfg.required_features():
            if k not in self.features:
                raise ConfigError(f"{self.root}: dataset lacks feature '{k}', which variant {cfg.variant} needs")

    def batch(self, idx: np.ndarray, chunk_size: int, visual: torch.Tensor) -> dict[str, torch.Tensor]:
        """The ACT batch of frames ``idx`` (global indices): observation at t, chunk t..t+H-1
        (steps past the episode's end repeat its last action and are flagged in action_is_pad)."""
        idx = np.asarray(idx, np.int64)
        steps = idx[:, None] + np.arange(chunk_size)[None]
        pad = steps >= self.end[idx][:, None]
        steps = np.minimum(steps, self.end[idx][:, None] - 1)
        t = torch.from_numpy(idx)
        out = {k: v[t] for k, v in self.arrays.items()}
        out["action"] = self.action[torch.from_numpy(steps)]
        out["action_is_pad"] = torch.from_numpy(pad)
        out["task_index"] = self.task_index[t]
        out[VISUAL_FEATURES_KEY] = visual[t]
        return out


def config_for_dataset(table: FrameTable, base: ACTConfig, visual_dim: int, n_tasks: int) -> ACTConfig:
    """``base`` with the data layout (state/action sizes, h_t indices, visual D, tasks) of the dataset."""
    names = table.features.get("observation.state", {}).get("names") or []
    if base.hand_key == "observation.state":
        hand = tuple(i for i, n in enumerate(names) if str(n).startswith("hand_"))
    else:
        hand = tuple(range(int(np.prod(table.features.get(base.hand_key, {}).get("shape", [0])))))
    touch = base.touch
    if base.uses_touch and hand and touch.hand_dim != len(hand):
        touch = type(touch).from_dict({**touch.to_dict(), "hand_dim": len(hand)})
    state_dim = int(np.prod(table.features["observation.state"]["shape"])) if "observation.state" in table.features else 0
    return base.replace(state_dim=state_dim or base.state_dim, action_dim=table.action_dim,
                        hand_indices=hand if base.uses_touch else base.hand_indices, touch=touch,
                        visual_dim=int(visual_dim), n_tasks=n_tasks if n_tasks > 1 else 0)


# =========================================================================== distributed
@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """Join the torchrun process group when launched by it (WORLD_SIZE > 1)."""
    from dexvitac_lib.device import torch_device

    world = int(os.environ.get("WORLD_SIZE", "1"))
    device = torch_device()
    if world <= 1:
        return Dist(0, 1, device)
    import torch.distributed as dist

    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(rank, world, device)


# =========================================================================== checkpoints
def _save_train_state(folder: Path, opt: torch.optim.Optimizer, step: int, tcfg: TrainConfig, best_val: float | None) -> None:
    sd = opt.state_dict()
    tensors = {f"state.{i}.{k}": v for i, st in sd["state"].items() for k, v in st.items() if torch.is_tensor(v)}
    save_checkpoint(tensors, folder, TRAIN_STATE, {"step": step, "train": asdict(tcfg), "best_val": best_val,
                                                   "param_groups": sd["param_groups"]})


def _load_train_state(folder: Path, opt: torch.optim.Optimizer) -> dict[str, Any]:
    tensors, meta = load_checkpoint(folder, TRAIN_STATE)
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        _, i, k = key.split(".", 2)
        state.setdefault(int(i), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return meta


def build_policy(cfg: ACTConfig, pretrained: str | Path | None, seed: int) -> ACTPolicy:
    """A fresh policy (seeded init); variants b3 / full take the touch encoder saved in ``pretrained``."""
    from dexvitac_lib.models.encoders import load_touch_encoder

    torch.manual_seed(seed)
    if cfg.needs_pretrained and pretrained is None:
        raise ConfigError(f"variant {cfg.variant} needs --pretrained DIR (a touch encoder saved by save_touch_encoder)")
    if pretrained is not None and not cfg.needs_pretrained:
        raise ConfigError(f"variant {cfg.variant} takes no pretrained encoder (b2: random init; b1: no touch)")
    touch = load_touch_encoder(pretrained) if pretrained is not None else None
    return ACTPolicy(cfg, touch)


def touch_config_of(pretrained: str | Path):
    """The TouchEncoderConfig stored beside a pretrained encoder."""
    from dexvitac_lib.models.encoders import TOUCH_CKPT, TouchEncoderConfig

    _, config = load_checkpoint(pretrained, TOUCH_CKPT)
    return TouchEncoderConfig.from_dict(config["touch_encoder"])


def make_optimizer(policy: ACTPolicy) -> torch.optim.Optimizer:
    """AdamW; a pretrained, fine-tuned touch encoder learns at lr_touch (ACT's backbone rate)."""
    cfg = policy.cfg
    touch_ids = {id(p) for p in policy.touch.parameters()} if policy.touch is not None and cfg.needs_pretrained else set()
    main = [p for p in policy.parameters() if p.requires_grad and id(p) not in touch_ids]
    groups = [{"params": main, "lr": cfg.lr}]
    touch = [p for p in policy.parameters() if p.requires_grad and id(p) in touch_ids]
    if touch:
        groups.append({"params": touch, "lr": cfg.lr_touch})
    # fused: one kernel over every tensor instead of ~10 small ops per parameter tensor (the
    # per-tensor loop was ~15 % of a CPU step of the default config); same AdamW update
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay, fused=True)


# =========================================================================== validation
@torch.no_grad()
def validation_loss(policy: ACTPolicy, table: FrameTable, idx: np.ndarray, visual: torch.Tensor,
                    batch_size: int = 64) -> float:
    """Action loss of the inference path (latent 0) over frames ``idx`` (normalised units)."""
    was = policy.training
    policy.eval()
    dev = policy.queries.device
    total, count = 0.0, 0
    for s in range(0, len(idx), batch_size):
        b = {k: v.to(dev) for k, v in table.batch(idx[s:s + batch_size], policy.cfg.chunk_size, visual).items()}
        latent = torch.zeros(len(b["action"]), policy.cfg.latent_dim, device=dev)
        pred = policy.decode(policy.observation_tokens(b, latent))
        loss = masked_chunk_loss(pred, policy.normalizer.action(b["action"]), b["action_is_pad"], policy.cfg.loss)
        total += float(loss) * len(b["action"])
        count += len(b["action"])
    policy.train(was)
    return total / max(count, 1)


# =========================================================================== training
def train_step(model: torch.nn.Module, opt: torch.optim.Optimizer, batch: Mapping[str, torch.Tensor],
               grad_clip: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One optimisation step (``model``: the policy or its DDP wrapper); returns the loss and its parts."""
    loss, parts = model(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip, foreach=True)
    opt.step()
    return loss, parts


def train(dataset: str | Path, out: str | Path, visual_features: torch.Tensor, policy_config: ACTConfig, *,
          train_config: TrainConfig | None = None, pretrained: str | Path | None = None, resume: bool = False,
          progress: bool = True, metadata: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Train an ACT policy; returns the history ({"train": [...], "val": [...], "best_val", "out"}).

    Args:
        dataset: a LeRobot v3.0 export. out: the run folder (see the module doc).
        visual_features: (total_frames, D) float32, row = the dataset's frame ``index``.
        policy_config: sizes / variant / loss (the data layout is filled from the dataset).
        train_config: steps, batch, seed, split. pretrained: the touch encoder folder (b3, full).
        resume: continue OUT/last (refused when its config differs). metadata: kept in policy.json.
    Raises:
        ConfigError: a missing feature, a chunk longer than every episode, a mismatched
        checkpoint, a batch not divisible by the DDP world size.
    """
    from tqdm.auto import tqdm

    tcfg = train_config or TrainConfig()
    dist = init_distributed()
    out = Path(out)
    table = FrameTable(dataset, policy_config.action_keys)
    if visual_features.ndim != 2 or visual_features.shape[0] != table.info["total_frames"]:
        raise ConfigError(f"visual features of shape {tuple(visual_features.shape)}: expected "
                          f"({table.info['total_frames']}, D), one row per frame of {table.root}")
    visual = visual_features.to(torch.float32)
    eps = table.episodes_of_task(tcfg.task)
    tasks = sorted({table.tasks[e] for e in eps})
    cfg = config_for_dataset(table, policy_config, visual.shape[1], len(tasks) if tcfg.task is None else 1)
    table.check_features(cfg)
    longest = max(table.bounds[e][1] - table.bounds[e][0] for e in eps)
    if cfg.chunk_size > longest:
        raise ConfigError(f"{table.root}: chunk_size {cfg.chunk_size} is longer than every episode (longest: {longest} frames)")
    if tcfg.batch_size % dist.world:
        raise ConfigError(f"batch_size {tcfg.batch_size} is not divisible by the {dist.world} DDP processes")
    train_eps, val_eps = split_episodes(eps, tcfg.val_fraction, tcfg.seed)
    train_idx, val_idx = table.frames_of(train_eps), table.frames_of(val_eps)
    if len(val_idx) > tcfg.val_max_frames:
        val_idx = val_idx[np.linspace(0, len(val_idx) - 1, tcfg.val_max_frames).round().astype(np.int64)]

    last, best_dir = out / "last", out / "best"
    history: dict[str, Any] = {"train": [], "val": [], "best_val": None, "train_episodes": train_eps,
                               "val_episodes": val_eps, "tasks": tasks}
    if (last / "policy.json").exists() and not resume:
        raise ConfigError(f"{out} holds a run already: pass resume=True (--resume) to continue it, or choose another --out")
    if resume and (last / "policy.json").exists():
        policy = load_policy(last, expect=cfg)
        opt = make_optimizer(policy)
        meta = _load_train_state(last, opt)
        diff = config_diff(TrainConfig(**meta["train"]).resume_key(), tcfg.resume_key())
        if diff:
            raise ConfigError(f"{last}: run of another training config (checkpoint -> requested): {'; '.join(diff)}")
        start, best_val = int(meta["step"]), meta["best_val"]
        if (out / HISTORY_FILE).exists():
            history = json.loads((out / HISTORY_FILE).read_text())
            history["train"] = [h for h in history["train"] if h["step"] < start]
            history["val"] = [h for h in history["val"] if h["step"] <= start]
    else:
        policy = build_policy(cfg, pretrained, tcfg.seed)
        policy.normalizer.set_stats(*_stats_vectors(table))
        opt = make_optimizer(policy)
        start, best_val = 0, None
    policy.to(dist.device).train()
    model = policy
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(policy, device_ids=[dist.device.index] if dist.device.type == "cuda" else None)
    meta_out = {**(metadata or {}), "dataset": table.root.name, "train": asdict(tcfg), "tasks": tasks}

    per_rank = tcfg.batch_size // dist.world
    bar = tqdm(range(start, tcfg.steps), desc=f"train {cfg.variant}", unit="step", disable=not (progress and dist.main),
               initial=start, total=tcfg.steps)
    for step in bar:
        rng = np.random.default_rng([tcfg.seed, step])
        idx = train_idx[rng.integers(0, len(train_idx), tcfg.batch_size)]
        noise = torch.from_numpy(rng.standard_normal((tcfg.batch_size, cfg.latent_dim)).astype(np.float32))
        sl = slice(dist.rank * per_rank, (dist.rank + 1) * per_rank)
        batch = table.batch(idx[sl], cfg.chunk_size, visual)
        batch["latent_noise"] = noise[sl]
        batch = {k: v.to(dist.device) for k, v in batch.items()}
        torch.manual_seed(tcfg.seed * 1_000_003 + step)  # dropout: a function of (seed, step)
        loss, parts = train_step(model, opt, batch, cfg.grad_clip)
        logged = torch.stack([loss.detach(), parts["recon"], parts["kl"]]).cpu()
        if dist.world > 1:
            import torch.distributed as tdist

            tdist.all_reduce(logged)
            logged /= dist.world
        history["train"].append({"step": step, "loss": float(logged[0]), "recon": float(logged[1]), "kl": float(logged[2])})
        bar.set_postfix(loss=f"{float(logged[0]):.4f}")
        done = step + 1
        if done % tcfg.eval_every == 0 or done == tcfg.steps:
            if dist.main:
                val = validation_loss(policy, table, val_idx, visual) if len(val_idx) else None
                history["val"].append({"step": done, "loss": val})
                if val is not None and (best_val is None or val < best_val):
                    best_val = val
                    save_policy(policy, best_dir, {**meta_out, "step": done, "val_loss": val})
                save_policy(policy, last, {**meta_out, "step": done, "val_loss": val})
                _save_train_state(last, opt, done, tcfg, best_val)
                history["best_val"] = best_val
                (out / HISTORY_FILE).write_text(json.dumps(history))
            if dist.world > 1:
                import torch.distributed as tdist

                tdist.barrier()
    history["out"] = str(out)
    return history


def _stats_vectors(table: FrameTable):
    norm = Normalizer.from_stats(table.stats, table.action_keys)
    return norm.state_mean, norm.state_std, norm.action_mean, norm.action_std


# =========================================================================== evaluation on the dataset
@torch.no_grad()
def predict_chunks(policy: ACTPolicy, table: FrameTable, idx: np.ndarray, visual: torch.Tensor) -> dict[str, np.ndarray]:
    """Predicted (latent 0) and demonstrated chunks of frames ``idx``, raw units:
    {"pred", "true"} (N, H, A), "is_pad" (N, H)."""
    b = table.batch(np.asarray(idx), policy.cfg.chunk_size, visual)
    pred = policy.eval().predict_action_chunk(b)
    return {"pred": pred.cpu().numpy(), "true": b["action"].numpy(), "is_pad": b["action_is_pad"].numpy()}


@torch.no_grad()
def open_loop_actions(policy: ACTPolicy, table: FrameTable, episode: int, visual: torch.Tensor,
                      max_steps: int | None = None) -> np.ndarray:
    """The actions (T, A) ``select_action`` executes along a recorded episode's observations
    (after ``reset``; its first ``max_steps`` frames), in the policy's inference mode."""
    policy.eval().reset()
    a, b = table.bounds[episode]
    b = b if max_steps is None else min(b, a + max_steps)
    out = []
    for t in range(a, b):
        obs = {k: v[0] for k, v in table.batch(np.array([t]), 1, visual).items() if k.startswith("observation")}
        obs["task_index"] = table.task_index[t]
        out.append(policy.select_action(obs)[0].cpu().numpy())
    return np.stack(out)


def smoothness(actions: np.ndarray) -> np.ndarray:
    """Mean |second difference| per action element, (T, A) -> (A,): lower is smoother."""
    return np.abs(np.diff(actions, n=2, axis=0)).mean(0)


# =========================================================================== CLI glue
def load_visual_features(path: str | Path) -> torch.Tensor:
    """A (total_frames, D) tensor saved as safetensors (key ``features``)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: visual features file not found")
    try:
        t = load_file(str(path))
    except Exception as exc:  # safetensors raises several types
        raise ConfigError(f"{path}: not a readable safetensors file ({exc})") from None
    if "features" not in t:
        raise ConfigError(f"{path}: no tensor named 'features'")
    return t["features"]


def dataset_visual_features(dataset: str | Path, encoder: str = "fisheye_cnn") -> tuple[torch.Tensor, str]:
    """The frozen visual encoder's cached features of every frame, and its fingerprint."""
    try:
        from dexvitac_lib.models.feature_cache import cached_visual_features
        from dexvitac_lib.models.vision import build_visual_encoder
    except ImportError:
        raise ConfigError("the visual encoder (dexvitac_lib/models/vision.py) is not in this checkout: "
                          "pass --visual-features FILE (a (total_frames, D) safetensors tensor 'features')") from None
    enc = build_visual_encoder(encoder)
    return cached_visual_features(dataset, enc), enc.fingerprint


def policy_config_from_args(args) -> ACTConfig:
    """The ACTConfig the CLI arguments describe."""
    from dexvitac_lib.models.act.configuration import paper_config, tiny_config

    preset = {"default": ACTConfig, "paper": paper_config, "tiny": tiny_config}[args.size]
    kw: dict[str, Any] = {"variant": args.policy, "loss": args.loss, "freeze_touch": args.freeze_touch,
                          "tactile_tokens": args.tactile_tokens, "action_keys": tuple(args.action_keys)}
    if args.chunk is not None:
        kw["chunk_size"] = args.chunk
    if args.no_ensemble:
        kw.update(temporal_ensemble_coeff=None, n_action_steps=args.n_action_steps)
    # the preset's sizes first (as b2, whose touch encoder is unconstrained), then the variant
    # with its touch encoder: the pretrained one's config, or for b3 one without kinematics
    probe = preset(**{**kw, "variant": "b2"})
    if args.pretrained is not None:
        touch = touch_config_of(args.pretrained)
    elif args.policy == "b3":
        touch = type(probe.touch).from_dict({**probe.touch.to_dict(), "use_kinematics": False})
    else:
        touch = probe.touch
    return probe.replace(variant=args.policy, touch=touch)


def run_cli(args) -> int:
    """``python -m dexvitac_lib train`` (arguments: see ``__main__``).

    On the CPU the step runs ``--threads`` intra-op threads (default 1, as torchrun's
    OMP_NUM_THREADS=1): the default sizes make a step many small ops, where OpenMP threads
    spin more than they compute (2 threads on the shared 2-core machine: 2.6x the wall time
    and 5x the CPU time of 1 thread per step)."""
    if int(getattr(args, "threads", 1)) < 1:
        raise ConfigError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(int(getattr(args, "threads", 1)))
    cfg = policy_config_from_args(args)
    if args.visual_features is not None:
        visual, fingerprint = load_visual_features(args.visual_features), Path(args.visual_features).name
    else:
        visual, fingerprint = dataset_visual_features(args.dataset)
    tcfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, seed=args.seed, eval_every=args.eval_every,
                       task=args.task)
    hist = train(args.dataset, args.out, visual, cfg, train_config=tcfg, pretrained=args.pretrained,
                 resume=args.resume, progress=True, metadata={"visual_features": fingerprint})
    if int(os.environ.get("RANK", "0")) == 0:
        last = hist["train"][-1] if hist["train"] else None
        print(json.dumps({"out": hist["out"], "final_loss": last and last["loss"], "best_val": hist["best_val"]}))
    return 0
