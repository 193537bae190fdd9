"""Stage 1 of the paper (Sec. III-D): kinematics-grounded visuo-tactile pretraining.

The touch encoder z_x = phi(f_x(X_t) ⊕ f_h(h_t)) (Eq. 5, :mod:`dexvitac_lib.models.encoders`)
is aligned with the frozen visual anchor by Eq. 6-7 (:mod:`dexvitac_lib.models.contrastive`).
The anchor's features z_v are computed once per frame and cached
(:func:`dexvitac_lib.models.feature_cache.cached_visual_features`); a trained projection head
maps z_v into the shared space (the paper leaves this head implicit: a frozen 512-d CLIP
feature and a 128-d touch embedding need one).

Batches: ``episodes_per_batch`` episodes, ``frames_per_episode`` times in each (one drawn
uniformly in each of that many equal segments of the episode, so the times spread over it).
Each query thus has ``frames_per_episode - 1`` same-episode negatives (other moments of the
same scene: the hard ones) and ``B - frames_per_episode`` other-episode negatives (other
scenes, often other tasks); :func:`batch_negatives` reports them.

Output folder ``DIR``::

    DIR/config.json          the PretrainConfig, dataset, split, visual encoder fingerprint
    DIR/history.json         per-step training losses, validation losses
    DIR/best/                touch_encoder.{safetensors,json} (load_touch_encoder) + head.* : lowest val loss
    DIR/last/                the same + train_state.* (optimizer, sampler RNG, step): resume from here
    DIR/vision/              fisheye_cnn.* when the anchor was trained here

Resume continues bit-exactly (same parameters as an uninterrupted run). A non-finite loss stops
training naming the step and the batch; ``DIR/last`` keeps the last good checkpoint.
"""
from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dexvitac_lib.errors import ConfigError, DexViTacError
from dexvitac_lib.models.checkpoint import load_checkpoint, load_into, save_checkpoint
from dexvitac_lib.models.contrastive import Temperature, pretraining_loss
from dexvitac_lib.models.encoders import TouchEncoder, TouchEncoderConfig, mlp, save_touch_encoder
from dexvitac_lib.train.pretrain_data import PretrainData

PRESETS: dict[str, dict[str, Any]] = {
    "full": {"use_kinematics": True, "lam": 0.5},        # the paper's method
    "b3": {"use_kinematics": False, "lam": 0.0},         # Table I's B3: no h_t, no temporal term
    "no_kin": {"use_kinematics": False, "lam": 0.5},     # one half of B3 at a time
    "no_temporal": {"use_kinematics": True, "lam": 0.0},
}
HAND_SCALE = {"state": 1.0, "glove": 1.0 / 90.0}  # rad are O(1); glove degrees -> O(1) for f_h


class TrainingError(DexViTacError):
    """Training cannot go on (a non-finite loss): names the step and the batch."""


@dataclass(frozen=True)
class PretrainConfig:
    """Pretraining settings.

    lam: lambda of Eq. 6 (the paper gives no value; 0.5 weighs the temporal term below the
    alignment term). offset_k: the temporal positive is the touch at t + k frames (60 Hz).
    temperature / learn_temperature: tau of Eq. 7, learnable through log(tau) or fixed.
    symmetric: both InfoNCE directions (see contrastive.py). hand_source: "state" (robot hand
    actuators, rad) or "glove" (19-DOF, deg). visual / visual_weights: the frozen anchor
    (fisheye_cnn without weights is trained first, ``visual_steps`` steps).
    """

    preset: str = "full"
    use_kinematics: bool = True
    lam: float = 0.5
    offset_k: int = 1
    steps: int = 1500
    episodes_per_batch: int = 8
    frames_per_episode: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    temperature: float = 0.07
    learn_temperature: bool = True
    symmetric: bool = True
    embed_dim: int = 128
    head_hidden: int = 256
    hand_source: str = "state"
    val_fraction: float = 0.2
    seed: int = 0
    eval_every: int = 100
    val_batches: int = 8
    checkpoint_every: int = 100
    visual: str = "fisheye_cnn"
    visual_weights: str | None = None
    visual_steps: int = 200

    def __post_init__(self) -> None:
        if self.preset not in PRESETS and self.preset != "custom":
            raise ConfigError(f"PretrainConfig.preset must be one of {', '.join(PRESETS)} or custom, got {self.preset!r}")
        for name in ("steps", "episodes_per_batch", "eval_every", "val_batches", "checkpoint_every", "offset_k",
                     "embed_dim", "head_hidden"):
            if getattr(self, name) < 1:
                raise ConfigError(f"PretrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.frames_per_episode < 1 or self.episodes_per_batch * self.frames_per_episode < 2:
            raise ConfigError("PretrainConfig: a batch needs at least two frames (episodes_per_batch x frames_per_episode)")
        if self.lam < 0 or self.lr <= 0 or self.weight_decay < 0:
            raise ConfigError(f"PretrainConfig: lam >= 0, lr > 0, weight_decay >= 0; got {self.lam}, {self.lr}, {self.weight_decay}")
        if not 0 < self.temperature <= 1:
            raise ConfigError(f"PretrainConfig.temperature must lie in (0, 1], got {self.temperature}")
        if self.hand_source not in HAND_SCALE:
            raise ConfigError(f"PretrainConfig.hand_source must be one of {tuple(HAND_SCALE)}, got {self.hand_source!r}")

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> "PretrainConfig":
        """A preset (full, b3, no_kin, no_temporal) with other fields overridden."""
        if name not in PRESETS:
            raise ConfigError(f"unknown pretraining config {name!r}: choose one of {', '.join(PRESETS)}")
        return cls(preset=name, **{**PRESETS[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PretrainConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def touch_config(self, hand_dim: int) -> TouchEncoderConfig:
        return TouchEncoderConfig(hand_dim=hand_dim, use_kinematics=self.use_kinematics, embed_dim=self.embed_dim)


# =========================================================================== sampling
def batch_rows(bounds: np.ndarray, cfg: PretrainConfig, gen: torch.Generator) -> np.ndarray:
    """(B,) global rows t of one batch: episodes_per_batch episodes x frames_per_episode times, t + k in the episode.

    bounds: (E, 2) [first, end) rows of the candidate episodes (those with more than k frames).
    """
    e_n = min(cfg.episodes_per_batch, len(bounds))
    eps = torch.randperm(len(bounds), generator=gen)[:e_n].numpy()
    t_n = cfg.frames_per_episode
    u = torch.rand(e_n, t_n, generator=gen).numpy()
    rows = []
    for j, e in enumerate(eps):
        first, end = bounds[e]
        span = end - cfg.offset_k - first              # valid t: first .. end - k - 1
        seg = (np.arange(t_n) + u[j]) * span / t_n     # one uniform draw per equal segment
        rows.append(first + np.minimum(seg.astype(np.int64), span - 1))
    return np.concatenate(rows)


def batch_negatives(rows: np.ndarray, episode_of_row: np.ndarray) -> dict[str, float]:
    """What the in-batch negatives of one batch are: counts per query, closest same-episode gap (frames)."""
    ep = episode_of_row[rows]
    same = ep[:, None] == ep[None, :]
    np.fill_diagonal(same, False)
    gaps = np.abs(rows[:, None] - rows[None, :])[same]
    return {"batch": int(len(rows)), "episodes": int(len(np.unique(ep))),
            "same_episode_negatives": float(same.sum(1).mean()),
            "other_episode_negatives": float((~same).sum(1).mean() - 1),
            "min_same_episode_gap_frames": int(gaps.min()) if gaps.size else None}


# =========================================================================== model
class PretrainModel(nn.Module):
    """The trained parts: touch encoder, visual projection head, temperature."""

    def __init__(self, cfg: PretrainConfig, hand_dim: int, visual_dim: int) -> None:
        super().__init__()
        self.hand_scale = HAND_SCALE[cfg.hand_source]  # h_t is fed as hand * hand_scale
        self.touch = TouchEncoder(cfg.touch_config(hand_dim))
        self.head = mlp(visual_dim, cfg.head_hidden, cfg.embed_dim)
        self.temperature = Temperature(cfg.temperature, cfg.learn_temperature)

    def head_tensors(self) -> dict[str, torch.Tensor]:
        return {**{f"head.{k}": v for k, v in self.head.state_dict().items()},
                **{f"temperature.{k}": v for k, v in self.temperature.state_dict().items()}}


def batch_loss(model: PretrainModel, cfg: PretrainConfig, data: PretrainData, vis: torch.Tensor, hand: torch.Tensor,
               rows: np.ndarray) -> dict[str, torch.Tensor]:
    """Eq. 6 on the batch of global ``rows`` (t); the temporal positives are rows + k."""
    r = torch.from_numpy(rows)
    z_v = model.head(vis[r])
    z_x = model.touch(data.tactile[r], hand[r] if cfg.use_kinematics else None)
    z_next = None
    if cfg.lam > 0:
        rk = r + cfg.offset_k
        z_next = model.touch(data.tactile[rk], hand[rk] if cfg.use_kinematics else None)
    return pretraining_loss(z_v, z_x, z_next, lam=cfg.lam, temperature=model.temperature(), symmetric=cfg.symmetric)


# =========================================================================== checkpoints
def _save_dir(folder: Path, model: PretrainModel, meta: dict[str, Any],
              opt: torch.optim.Optimizer | None = None, gen: torch.Generator | None = None,
              state: dict[str, Any] | None = None) -> None:
    """Write a checkpoint folder atomically (written beside, then renamed)."""
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    save_touch_encoder(model.touch, tmp, metadata=meta)
    save_checkpoint(model.head_tensors(), tmp, "head", {"pretrain": meta.get("config", {}), "metadata": meta})
    if opt is not None:
        sd = opt.state_dict()
        tensors = {f"optim.{i}.{k}": v for i, st in sd["state"].items() for k, v in st.items()}
        tensors["rng.sampler"] = gen.get_state()
        save_checkpoint(tensors, tmp, "train_state", {"param_groups": sd["param_groups"], **(state or {})})
    old = folder.with_name(folder.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        folder.rename(old)
    tmp.rename(folder)
    shutil.rmtree(old, ignore_errors=True)


def _load_head(model: PretrainModel, tensors: dict[str, torch.Tensor], path: Path) -> None:
    load_into(model.head, {k[5:]: v for k, v in tensors.items() if k.startswith("head.")}, path)
    load_into(model.temperature, {k[12:]: v for k, v in tensors.items() if k.startswith("temperature.")}, path)


def _load_dir(folder: Path, model: PretrainModel, opt: torch.optim.Optimizer, gen: torch.Generator) -> dict[str, Any]:
    """Restore model, optimizer and sampler RNG from ``folder``; returns the train state (step, history...)."""
    from dexvitac_lib.models.encoders import TOUCH_CKPT

    touch, _ = load_checkpoint(folder, TOUCH_CKPT)
    load_into(model.touch, touch, folder / f"{TOUCH_CKPT}.safetensors")
    head, _ = load_checkpoint(folder, "head")
    _load_head(model, head, folder / "head.safetensors")
    tensors, state = load_checkpoint(folder, "train_state")
    path = folder / "train_state.safetensors"
    if "rng.sampler" not in tensors or "param_groups" not in state or "step" not in state:
        raise ConfigError(f"{path}: not a pretraining train state (no sampler RNG, optimizer groups or step)")
    per: dict[int, dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, i, name = k.split(".", 2)
            per.setdefault(int(i), {})[name] = v
    try:
        opt.load_state_dict({"state": per, "param_groups": state["param_groups"]})
        gen.set_state(tensors["rng.sampler"])
    except (ValueError, KeyError, RuntimeError) as exc:
        raise ConfigError(f"{path}: optimizer or RNG state does not fit this model ({exc})") from None
    return state


# =========================================================================== training
def train_touch(data: PretrainData, visual: torch.Tensor, out: str | Path, cfg: PretrainConfig, *,
                resume: bool = False, progress: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Pretrain on in-memory arrays: ``visual`` (N, D) frozen features, row = global frame index.

    Args:
        data: tactile / hand / episode arrays (:func:`load_pretrain_data`).
        out: the output folder (module doc). resume: continue from ``out/last``.
        extra: more provenance for config.json (dataset, visual encoder).
    Returns:
        a summary: steps, best step and val loss, final train loss, steps/s, batch negatives.
    Raises:
        TrainingError: a non-finite loss (step and batch named; out/last keeps the last good state).
        ConfigError: resume with another config / a corrupt or mismatched checkpoint (file named).
    """
    from tqdm.auto import tqdm

    from dexvitac_lib.dataset.loader import split_episodes

    out = Path(out)
    if visual.shape[0] != len(data):
        raise ConfigError(f"visual features have {visual.shape[0]} rows, the dataset {len(data)} frames")
    episodes = sorted(data.bounds)
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    usable = lambda eps: np.array([data.bounds[e] for e in eps if data.bounds[e][1] - data.bounds[e][0] > cfg.offset_k],  # noqa: E731
                                  np.int64).reshape(-1, 2)
    train_b, val_b = usable(train_eps), usable(val_eps or train_eps)
    if len(train_b) == 0:
        raise ConfigError(f"no training episode is longer than offset_k={cfg.offset_k} frames")
    hand = data.hand * HAND_SCALE[cfg.hand_source]
    run_config = {"config": cfg.to_dict(), "train_episodes": train_eps, "val_episodes": val_eps,
                  "hand_names": data.hand_names, "hand_source": cfg.hand_source,
                  "hand_scale": HAND_SCALE[cfg.hand_source], **(extra or {})}

    torch.manual_seed(cfg.seed)
    model = PretrainModel(cfg, data.hand.shape[1], visual.shape[1])
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    val_gen = torch.Generator().manual_seed(cfg.seed + 1_000_003)
    val_rows = [batch_rows(val_b, cfg, val_gen) for _ in range(cfg.val_batches)]
    history: dict[str, list] = {"step": [], "loss": [], "align": [], "temporal": [], "tau": [],
                                "val_step": [], "val_loss": [], "val_align": []}
    state: dict[str, Any] = {"step": 0, "best_val": None, "best_step": None}
    cfg_path = out / "config.json"
    if resume and (out / "last").exists():
        if not cfg_path.exists():
            raise ConfigError(f"{cfg_path}: missing: cannot resume {out / 'last'}")
        saved = json.loads(cfg_path.read_text())
        mine = {k: v for k, v in cfg.to_dict().items() if k != "steps"}
        theirs = {k: v for k, v in saved.get("config", {}).items() if k != "steps"}
        if mine != theirs:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ConfigError(f"{cfg_path}: the checkpoint was trained with another config (differs in {diff}): "
                              f"refusing to resume")
        state = _load_dir(out / "last", model, opt, gen)
        history = state.pop("history")
    out.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(json.dumps(run_config, indent=2, default=str))

    negatives = batch_negatives(batch_rows(train_b, cfg, torch.Generator().manual_seed(cfg.seed)), data.episode_index)

    def evaluate() -> tuple[float, float]:
        model.eval()
        with torch.no_grad():
            outs = [batch_loss(model, cfg, data, visual, hand, r) for r in val_rows]
        model.train()
        return float(np.mean([float(o["loss"]) for o in outs])), float(np.mean([float(o["align"]) for o in outs]))

    meta = lambda: {"config": cfg.to_dict(), "step": state["step"], **{k: run_config[k] for k in ("hand_names", "hand_source", "hand_scale")}}  # noqa: E731
    t0 = time.perf_counter()
    first = state["step"]
    model.train()
    bar = tqdm(range(first, cfg.steps), desc=f"pretrain {cfg.preset}", disable=not progress, initial=first, total=cfg.steps)
    for step in bar:
        rows = batch_rows(train_b, cfg, gen)
        o = batch_loss(model, cfg, data, visual, hand, rows)
        if not torch.isfinite(o["loss"]):
            eps = sorted(set(data.episode_index[rows].tolist()))
            raise TrainingError(f"non-finite pretraining loss at step {step}: batch of episodes {eps}, frame indices "
                                f"{rows[:8].tolist()}{'...' if len(rows) > 8 else ''}; the last good checkpoint is "
                                f"{out / 'last'} (step {state['step']})")
        opt.zero_grad(set_to_none=True)
        o["loss"].backward()
        opt.step()
        state["step"] = step + 1
        for k in ("loss", "align", "temporal"):
            history[k].append(float(o[k].detach()))
        history["step"].append(step + 1)
        history["tau"].append(float(model.temperature().detach()))
        done = step + 1 == cfg.steps
        if (step + 1) % cfg.eval_every == 0 or done:
            vl, va = evaluate()
            history["val_step"].append(step + 1)
            history["val_loss"].append(vl)
            history["val_align"].append(va)
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}", val=f"{vl:.3f}")
            if state["best_val"] is None or vl < state["best_val"]:
                state["best_val"], state["best_step"] = vl, step + 1
                _save_dir(out / "best", model, {**meta(), "val_loss": vl})
        if (step + 1) % cfg.checkpoint_every == 0 or done:
            _save_dir(out / "last", model, meta(), opt, gen, {**state, "history": history})
    wall = time.perf_counter() - t0
    (out / "history.json").write_text(json.dumps(history))
    n = cfg.steps - first
    return {"out": str(out), "steps": cfg.steps, "best_step": state["best_step"], "best_val_loss": state["best_val"],
            "final_train_loss": float(np.mean(history["loss"][-20:])) if history["loss"] else None,
            "steps_per_s": n / wall if wall > 0 and n else None,
            "samples_per_s": n * len(val_rows[0]) / wall if wall > 0 and n else None,
            "negatives": negatives, "train_episodes": train_eps, "val_episodes": val_eps}


def build_anchor(dataset: str | Path, out: str | Path, cfg: PretrainConfig, progress: bool = True):
    """The frozen visual encoder of ``cfg``: given weights, or fisheye_cnn trained into ``out/vision``."""
    from dexvitac_lib.models.vision import build_visual_encoder
    from dexvitac_lib.train.pretrain_vision import VisionPretrainConfig, pretrain_vision

    weights = cfg.visual_weights
    if weights is None and cfg.visual == "fisheye_cnn":
        weights = Path(out) / "vision"
        if not (weights / "fisheye_cnn.safetensors").exists():
            pretrain_vision(dataset, weights, VisionPretrainConfig(steps=cfg.visual_steps, seed=cfg.seed), progress=progress)
    elif weights is None:
        raise ConfigError(f"visual encoder {cfg.visual}: give its weights file (--visual-weights FILE)")
    return build_visual_encoder(cfg.visual, weights)


def pretrain(dataset: str | Path, out: str | Path, cfg: PretrainConfig | None = None, *, resume: bool = False,
             progress: bool = True, cache_dir: str | Path | None = None) -> dict[str, Any]:
    """Pretrain the touch encoder on the export at ``dataset`` into ``out`` (see the module doc).

    cache_dir: where the visual features are cached (default ``<dataset>/cache``).
    The pretrained encoder for ACT: ``load_touch_encoder(out / "best")``.
    """
    from dexvitac_lib.models.feature_cache import cached_visual_features, dataset_fingerprint
    from dexvitac_lib.train.pretrain_data import load_pretrain_data

    cfg = cfg or PretrainConfig()
    data = load_pretrain_data(dataset, cfg.hand_source)
    encoder = build_anchor(dataset, out, cfg, progress)
    visual = cached_visual_features(dataset, encoder, progress=progress, cache_dir=cache_dir)
    extra = {"dataset": str(Path(dataset).name), "dataset_fingerprint": dataset_fingerprint(dataset),
             "visual_encoder": encoder.name, "visual_fingerprint": encoder.fingerprint, "visual_dim": encoder.dim}
    return train_touch(data, visual, out, cfg, resume=resume, progress=progress, extra=extra)


def with_overrides(cfg: PretrainConfig, **kw: Any) -> PretrainConfig:
    """``cfg`` with the given (non-None) fields replaced."""
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})


def load_pretrained(folder: str | Path) -> tuple[PretrainModel, dict[str, Any]]:
    """The model of a ``DIR/best`` or ``DIR/last`` folder (eval mode) and its metadata
    (config, hand_names, hand_source, hand_scale)."""
    from dexvitac_lib.models.encoders import load_touch_encoder

    folder = Path(folder)
    touch = load_touch_encoder(folder)
    head, doc = load_checkpoint(folder, "head")
    meta = doc.get("metadata", {})
    if "head.0.weight" not in head or "config" not in meta:
        raise ConfigError(f"{folder / 'head.safetensors'}: not a pretraining head checkpoint")
    cfg = PretrainConfig.from_dict(meta["config"])
    model = PretrainModel(cfg, touch.cfg.hand_dim, int(head["head.0.weight"].shape[1]))
    model.touch = touch
    _load_head(model, head, folder / "head.safetensors")
    return model.eval(), meta
