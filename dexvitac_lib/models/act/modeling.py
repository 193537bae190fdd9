"""ACT (Zhao et al. 2023) on visuo-tactile-kinematic observations (paper Sec. III-D, stage 2).

A conditional VAE over action chunks:

- CVAE encoder (training only): a transformer over [CLS, state, a_t .. a_{t+H-1}] (padded
  steps masked out; its last layer computed for CLS alone) gives mu, log sigma^2 of a latent z
  (``latent_dim``); z = mu + sigma eps.
  At inference z = 0 (the prior's mean).
- Transformer encoder over the observation tokens [z, z_v, z_x (one, or the five per-pad
  tokens as well), z_h, state (, task)]: z_v the frozen visual features (cached), z_x the
  touch encoder of Eq. 5, z_h = f_h(h_t) its kinematic branch.
- Decoder: H learned queries through *every* decoder layer (the original ACT built 7
  layers and used only the first), then a linear head to the normalised action.
- Loss: MSE (paper) or L1 over the non-padded chunk steps only (each sample's mean over its
  valid steps, then the batch mean - so DDP's gradient average equals one process on the
  global batch), + kl_weight * KL(q(z | a, s) || N(0, I)).

Batches (raw units; the policy's :class:`Normalizer` normalises):
    observation.state (B, S) rad, observation.tactile (B, 5, 8, 16) N,
    observation.images.fisheye.features (B, D), action (B, H, A) (the ``action_keys``
    concatenated), action_is_pad (B, H) bool, task_index (B,) int64 (multi-task only),
    latent_noise (B, latent_dim) optional (else drawn from torch's RNG).
"""
from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.encoders import TouchEncoder, mlp
from dexvitac_lib.models.act.configuration import VISUAL_FEATURES_KEY, ACTConfig, config_diff
from dexvitac_lib.models.act.processor import STATE_KEY, Normalizer

IMAGE_KEY = "observation.images.fisheye"
TACTILE_KEY = "observation.tactile"
POLICY_CKPT = "policy"


def _encoder(cfg: ACTConfig, n_layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.dim_model, cfg.n_heads, cfg.dim_feedforward, cfg.dropout,
                                       activation="gelu", batch_first=True, norm_first=True)
    return nn.TransformerEncoder(layer, n_layers, norm=nn.LayerNorm(cfg.dim_model), enable_nested_tensor=False)


class ClsReadout(nn.Module):
    """The CVAE encoder's last layer, computed for the CLS token only (the only output the
    latent is read from): a pre-norm transformer layer whose query is CLS and whose keys and
    values are every (non-padded) token. Saves the feed-forward pass over the H action tokens."""

    def __init__(self, cfg: ACTConfig) -> None:
        super().__init__()
        d = cfg.dim_model
        self.norm1, self.norm2, self.norm_out = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, cfg.n_heads, dropout=cfg.dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, cfg.dim_feedforward), nn.GELU(), nn.Dropout(cfg.dropout),
                                nn.Linear(cfg.dim_feedforward, d))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor) -> torch.Tensor:
        """x (B, N, d), key_padding_mask (B, N) True = ignore -> CLS feature (B, d)."""
        y = self.norm1(x)
        h = x[:, :1] + self.drop(self.attn(y[:, :1], y, y, key_padding_mask=key_padding_mask, need_weights=False)[0])
        h = h + self.drop(self.ff(self.norm2(h)))
        return self.norm_out(h[:, 0])


class ACTPolicy(nn.Module):
    """The CVAE ACT policy. ``touch_encoder``: a (pretrained) :class:`TouchEncoder` to use
    instead of a freshly initialised one (variants b3 / full)."""

    def __init__(self, cfg: ACTConfig, touch_encoder: TouchEncoder | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        d, h = cfg.dim_model, cfg.chunk_size
        self.normalizer = Normalizer(cfg.state_dim, cfg.action_dim)
        if cfg.use_vae:
            self.vae_cls = nn.Parameter(torch.zeros(1, 1, d))
            self.vae_state_in = nn.Linear(cfg.state_dim, d)
            self.vae_action_in = nn.Linear(cfg.action_dim, d)
            self.vae_pos = nn.Parameter(torch.randn(1, 2 + h, d) * 0.02)
            self.vae_encoder = _encoder(cfg, cfg.n_vae_encoder_layers - 1) if cfg.n_vae_encoder_layers > 1 else None
            self.vae_readout = ClsReadout(cfg)
            self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.visual_norm = nn.LayerNorm(cfg.visual_dim)
        self.visual_in = nn.Linear(cfg.visual_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        n_tokens = 3
        self.touch: TouchEncoder | None = None
        if cfg.uses_touch:
            if touch_encoder is not None and touch_encoder.cfg != cfg.touch:
                diff = config_diff(cfg.touch.to_dict(), touch_encoder.cfg.to_dict())
                raise ConfigError(f"the touch encoder's config differs from the policy's: {'; '.join(diff)}")
            self.touch = touch_encoder if touch_encoder is not None else TouchEncoder(cfg.touch)
            self.touch_in = nn.Linear(cfg.touch.embed_dim, d)
            # z_h = f_h(h_t): the encoder's own branch, or (b3: an encoder without one) the policy's
            self.kin = None if cfg.touch.use_kinematics else mlp(cfg.touch.hand_dim, cfg.touch.kin_dim, cfg.touch.kin_dim)
            self.hand_in = nn.Linear(cfg.touch.kin_dim, d)
            n_tokens += 2
            if cfg.tactile_tokens == "fingers":
                self.finger_in = nn.Linear(cfg.touch.pad_dim, d)
                n_tokens += 5
            if cfg.freeze_touch:
                self.touch.requires_grad_(False)
        self.task_embed = nn.Embedding(cfg.n_tasks, d) if cfg.n_tasks > 1 else None
        n_tokens += self.task_embed is not None
        self.n_tokens = n_tokens
        self.token_pos = nn.Parameter(torch.randn(1, n_tokens, d) * 0.02)
        self.encoder = _encoder(cfg, cfg.n_encoder_layers)
        self.queries = nn.Parameter(torch.randn(1, h, d) * 0.02)
        dec_layer = nn.TransformerDecoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, activation="gelu",
                                               batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.n_decoder_layers, norm=nn.LayerNorm(d))
        self.action_out = nn.Linear(d, cfg.action_dim)
        self._visual_encoder = None
        self._sa_cache: tuple[tuple, torch.Tensor] | None = None
        self.reset()

    # ------------------------------------------------------------------ modes
    def train(self, mode: bool = True) -> "ACTPolicy":
        super().train(mode)
        if self.touch is not None and self.cfg.freeze_touch:
            self.touch.eval()  # a frozen encoder stays in inference mode
        return self

    def set_visual_encoder(self, encoder) -> None:
        """A frozen visual encoder (``.encode(uint8 (N,H,W,3)) -> (N, D)``) so that
        :meth:`select_action` accepts raw fisheye images; not part of the policy's weights."""
        if getattr(encoder, "dim", self.cfg.visual_dim) != self.cfg.visual_dim:
            raise ConfigError(f"visual encoder gives {encoder.dim}-d features, the policy was trained on {self.cfg.visual_dim}")
        object.__setattr__(self, "_visual_encoder", encoder)

    # ------------------------------------------------------------------ tokens
    def hand_state(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """h_t (B, hand_dim), raw: the configured entries of ``hand_key``."""
        idx = self.cfg.hand_indices
        if idx and idx == tuple(range(idx[0], idx[0] + len(idx))):  # contiguous (the usual layout): a view, no gather
            return batch[self.cfg.hand_key][..., idx[0]: idx[0] + len(idx)]
        return batch[self.cfg.hand_key][..., list(idx)]

    def observation_tokens(self, batch: Mapping[str, torch.Tensor], latent: torch.Tensor) -> torch.Tensor:
        """(B, n_tokens, d): [z, z_v, (z_x, (fingers), z_h), state, (task)] + positions."""
        cfg = self.cfg
        state = self.normalizer.state(batch[STATE_KEY])
        tokens = [self.latent_in(latent), self.visual_in(self.visual_norm(batch[VISUAL_FEATURES_KEY]))]
        if self.touch is not None:
            tactile, hand = batch[TACTILE_KEY], self.hand_state(batch)
            with torch.set_grad_enabled(torch.is_grad_enabled() and not cfg.freeze_touch):
                fingers = self.touch.finger_tokens(tactile)                      # (B, 5, pad_dim)
                feats = [fingers.flatten(1)]
                z_h = self.touch.f_h(hand) if self.touch.f_h is not None else None
                if z_h is not None:
                    feats.append(z_h)
                z_x = self.touch.phi(torch.cat(feats, dim=-1))                   # Eq. 5
            if z_h is None:
                z_h = self.kin(hand)
            tokens += [self.touch_in(z_x), self.hand_in(z_h)]
            if cfg.tactile_tokens == "fingers":
                tokens += list(self.finger_in(fingers).unbind(1))
        tokens.append(self.state_in(state))
        if self.task_embed is not None:
            tokens.append(self.task_embed(batch["task_index"].reshape(-1).long()))
        return torch.stack(tokens, dim=1) + self.token_pos

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Observation tokens -> normalised action chunk (B, H, A), through every decoder layer."""
        memory = self.encoder(tokens)
        b = tokens.shape[0]
        if self.training or torch.is_grad_enabled():
            return self.action_out(self.decoder(self.queries.expand(b, -1, -1), memory))
        # inference: the first layer's self-attention sees only the learned queries, so it is
        # the same for every observation; it is computed once (per weight version) and reused
        first = self.decoder.layers[0]
        x = self._query_self_attention().expand(b, -1, -1)
        x = x + first._mha_block(first.norm2(x), memory, None, None)
        x = x + first._ff_block(first.norm3(x))
        for layer in self.decoder.layers[1:]:
            x = layer(x, memory)
        return self.action_out(self.decoder.norm(x))

    def _query_self_attention(self) -> torch.Tensor:
        """queries + SA_0(norm1_0(queries)) (1, H, d), cached; refreshed when any weight it reads
        changes (an optimiser step or a load bumps the tensors' version counters)."""
        first = self.decoder.layers[0]
        params = (self.queries, *first.norm1.parameters(), *first.self_attn.parameters())
        key = tuple((p.data_ptr(), p._version) for p in params)
        if self._sa_cache is None or self._sa_cache[0] != key:
            q = self.queries.detach()
            self._sa_cache = (key, q + first._sa_block(first.norm1(q), None, None))
        return self._sa_cache[1]

    def posterior(self, state_n: torch.Tensor, action_n: torch.Tensor, is_pad: torch.Tensor):
        """CVAE encoder: normalised state (B,S), chunk (B,H,A), pad mask (B,H) -> mu, logvar (B, latent)."""
        b = state_n.shape[0]
        x = torch.cat([self.vae_cls.expand(b, -1, -1), self.vae_state_in(state_n)[:, None],
                       self.vae_action_in(action_n)], dim=1) + self.vae_pos
        mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=x.device), is_pad], dim=1)
        if self.vae_encoder is not None:
            x = self.vae_encoder(x, src_key_padding_mask=mask)
        out = self.vae_out(self.vae_readout(x, mask))
        mu, logvar = out.chunk(2, dim=-1)
        return mu, logvar

    # ------------------------------------------------------------------ training
    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss and its parts ({"recon", "kl"}) on a batch (see the module doc)."""
        cfg = self.cfg
        action = batch["action"]
        if action.shape[1:] != (cfg.chunk_size, cfg.action_dim):
            raise ConfigError(f"action chunk of shape {tuple(action.shape[1:])}, the policy expects "
                              f"({cfg.chunk_size}, {cfg.action_dim})")
        is_pad = batch["action_is_pad"].bool()
        target = self.normalizer.action(action)
        b = action.shape[0]
        if cfg.use_vae:
            mu, logvar = self.posterior(self.normalizer.state(batch[STATE_KEY]), target, is_pad)
            noise = batch.get("latent_noise")
            noise = torch.randn_like(mu) if noise is None else noise.to(mu)
            latent = mu + torch.exp(0.5 * logvar) * noise
            kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        else:
            latent = torch.zeros(b, cfg.latent_dim, device=action.device)
            kl = action.new_zeros(())
        pred = self.decode(self.observation_tokens(batch, latent))
        recon = masked_chunk_loss(pred, target, is_pad, cfg.loss)
        return recon + cfg.kl_weight * kl, {"recon": recon.detach(), "kl": kl.detach()}

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def predict_action_chunk(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Observations (dataset layout, raw units, batched or not) -> chunk (B, H, A), raw units."""
        batch = self._as_batch(obs)
        b = batch[STATE_KEY].shape[0]
        latent = torch.zeros(b, self.cfg.latent_dim, device=batch[STATE_KEY].device)
        return self.normalizer.unaction(self.decode(self.observation_tokens(batch, latent)))

    def reset(self) -> None:
        """Forget the previous chunks (call at the start of every episode)."""
        self._ensembler = (TemporalEnsembler(self.cfg.temporal_ensemble_coeff, self.cfg.chunk_size)
                           if self.cfg.temporal_ensemble_coeff is not None else None)
        self._queue: deque[torch.Tensor] = deque()

    @torch.inference_mode()
    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """The action (B, A) to execute now, raw units.

        With temporal ensembling the policy runs every step and the action is the
        exp(-m i)-weighted mean of every chunk's prediction for this step; without it a chunk
        is predicted every ``n_action_steps`` steps and executed in order.
        """
        was_training = self.training
        self.eval()
        try:
            if self._ensembler is not None:
                return self._ensembler.update(self.predict_action_chunk(obs))
            if not self._queue:
                chunk = self.predict_action_chunk(obs)
                self._queue.extend(chunk[:, : self.cfg.n_action_steps].unbind(1))
            return self._queue.popleft()
        finally:
            self.train(was_training)

    def _as_batch(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Tensors with a batch axis on the policy's device; encodes raw images if needed."""
        dev = self.queries.device
        keys = [STATE_KEY] + ([TACTILE_KEY, self.cfg.hand_key] if self.touch is not None else [])
        out: dict[str, torch.Tensor] = {}
        for k in dict.fromkeys(keys):
            if k not in obs:
                raise ConfigError(f"variant {self.cfg.variant}: observation lacks feature '{k}'")
            out[k] = torch.as_tensor(np.asarray(obs[k]) if not torch.is_tensor(obs[k]) else obs[k],
                                     dtype=torch.float32, device=dev)
        single = out[STATE_KEY].ndim == 1
        if single:
            out = {k: v[None] for k, v in out.items()}
        if VISUAL_FEATURES_KEY in obs:
            v = torch.as_tensor(obs[VISUAL_FEATURES_KEY], dtype=torch.float32, device=dev)
        elif IMAGE_KEY in obs and self._visual_encoder is not None:
            img = np.asarray(obs[IMAGE_KEY], np.uint8)
            v = self._visual_encoder.encode(img[None] if img.ndim == 3 else img).to(dev, torch.float32)
        else:
            raise ConfigError(f"observation lacks '{VISUAL_FEATURES_KEY}' (and '{IMAGE_KEY}' with a visual encoder "
                              "set by set_visual_encoder)")
        out[VISUAL_FEATURES_KEY] = v[None] if v.ndim == 1 else v
        if self.task_embed is not None:
            t = obs.get("task_index")
            if t is None:
                raise ConfigError("a multi-task policy needs 'task_index' in the observation")
            out["task_index"] = torch.as_tensor(t, dtype=torch.long, device=dev).reshape(-1)
        return out


def masked_chunk_loss(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor, kind: str) -> torch.Tensor:
    """Mean over the non-padded steps of each sample, then over samples.

    pred/target (B, H, A), is_pad (B, H) bool. A padded step contributes nothing, whatever
    its value; a sample whose every step is padded contributes zero.
    """
    err = (pred - target).pow(2) if kind == "mse" else (pred - target).abs()
    valid = (~is_pad).to(err.dtype)
    per_sample = (err.mean(-1) * valid).sum(1) / valid.sum(1).clamp(min=1.0)
    return per_sample.mean()


class TemporalEnsembler:
    """ACT's temporal ensembling: a_t = sum_i w_i A_i[t] / sum_i w_i over every chunk A_i
    that covers step t, oldest first, w_i = exp(-m i) (m = 0: plain mean)."""

    def __init__(self, coeff: float, chunk_size: int) -> None:
        self.coeff = float(coeff)
        self.chunk_size = int(chunk_size)
        self.chunks: deque[tuple[int, torch.Tensor]] = deque()
        self.t = 0

    def update(self, chunk: torch.Tensor) -> torch.Tensor:
        """Add the chunk (B, H, A) predicted at this step; return this step's action (B, A)."""
        self.chunks.append((self.t, chunk))
        while self.chunks[0][0] <= self.t - self.chunk_size:
            self.chunks.popleft()
        preds = torch.stack([c[:, self.t - t0] for t0, c in self.chunks])     # (n, B, A), oldest first
        w = torch.exp(-self.coeff * torch.arange(len(preds), dtype=preds.dtype, device=preds.device))
        self.t += 1
        return (w[:, None, None] * preds).sum(0) / w.sum()


def with_inference(policy: ACTPolicy, temporal_ensemble_coeff: float | None, n_action_steps: int = 1) -> ACTPolicy:
    """The same weights under another inference mode (ensembling coefficient / chunk execution)."""
    other = ACTPolicy(policy.cfg.replace(temporal_ensemble_coeff=temporal_ensemble_coeff, n_action_steps=n_action_steps))
    other.load_state_dict(policy.state_dict())
    object.__setattr__(other, "_visual_encoder", policy._visual_encoder)
    return other.to(policy.queries.device).eval()


# =========================================================================== checkpoints
def save_policy(policy: ACTPolicy, folder: str | Path, metadata: dict | None = None) -> Path:
    """``folder/policy.safetensors`` (weights + normalisation stats) + ``policy.json`` (config)."""
    from dexvitac_lib.models.checkpoint import save_checkpoint

    return save_checkpoint(policy.state_dict(), folder, POLICY_CKPT,
                           {"act": policy.cfg.to_dict(), "metadata": metadata or {}})


def load_policy(folder: str | Path, expect: ACTConfig | None = None) -> ACTPolicy:
    """Rebuild a policy from :func:`save_policy`'s folder; with ``expect``, refuse a
    checkpoint of another config, listing the differences."""
    from dexvitac_lib.models.checkpoint import load_checkpoint, load_into

    tensors, config = load_checkpoint(folder, POLICY_CKPT)
    if "act" not in config:
        raise ConfigError(f"{folder}: {POLICY_CKPT}.json has no 'act' config")
    if expect is not None:
        diff = config_diff(config["act"], expect.to_dict())
        if diff:
            raise ConfigError(f"{folder}: checkpoint of another config (checkpoint -> requested): {'; '.join(diff)}")
    policy = ACTPolicy(ACTConfig.from_dict(config["act"]))
    load_into(policy, tensors, Path(folder) / f"{POLICY_CKPT}.safetensors")
    return policy


def count_parameters(module: nn.Module, trainable: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable)
