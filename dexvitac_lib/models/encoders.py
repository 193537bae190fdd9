"""Tactile and kinematic encoders (paper Eq. 5): z_x = phi(f_x(X_t) ⊕ f_h(h_t)).

- f_x: a three-layer CNN over the five 8×16 fingertip pads. The pads are the same sensor, so
  the CNN's weights are shared across fingers (five times the training signal per weight) and a
  learned finger embedding is added to each pad's feature, so the encoder still knows which finger
  touched; the five pad features are concatenated (per-finger tokens are kept for policies that
  want them, ``TouchEncoder.finger_tokens``).
- f_h: an MLP on the hand state h_t. h_t must exist both in human data and on the robot, so it is
  the retargeted hand part of ``observation.state`` (robot actuator space, rad; 6 values for the
  Inspire hand, 16 for Allegro). The 19-DOF glove vector can be used instead for human-only
  studies: ``hand_dim=19`` with ``observation.glove``.
- phi: an MLP on [f_x ⊕ f_h] (or on f_x alone when ``use_kinematics`` is False: the paper's B3).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import TACTILE_SHAPE

N_PADS, PAD_ROWS, PAD_COLS = TACTILE_SHAPE
NATIVE_CONV_MAX_PADS = 10  # PadCNN batches of at most this many pads skip oneDNN (see PadCNN.forward)


@dataclass(frozen=True)
class TouchEncoderConfig:
    """Sizes of the touch encoder. Shapes: tactile (B, 5, 8, 16) N; hand (B, hand_dim) rad."""

    hand_dim: int = 6
    use_kinematics: bool = True
    channels: tuple[int, int, int] = (16, 32, 64)
    pad_dim: int = 32          # f_x output per pad
    kin_dim: int = 32          # f_h output
    hidden_dim: int = 128      # phi hidden width
    embed_dim: int = 128       # z_x
    force_scale_n: float = 5.0  # tactile forces are divided by this (N) before the CNN

    def __post_init__(self) -> None:
        if len(self.channels) != 3 or min(self.channels) < 1:
            raise ConfigError(f"TouchEncoderConfig.channels must be three positive ints, got {self.channels}")
        for name in ("hand_dim", "pad_dim", "kin_dim", "hidden_dim", "embed_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"TouchEncoderConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.force_scale_n <= 0:
            raise ConfigError(f"TouchEncoderConfig.force_scale_n must be > 0, got {self.force_scale_n}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TouchEncoderConfig":
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return cls(**d)


class PadCNN(nn.Module):
    """f_x for one pad, weights shared by all five: (B*5, 1, 8, 16) -> (B*5, pad_dim)."""

    def __init__(self, channels: tuple[int, int, int], out_dim: int) -> None:
        super().__init__()
        c1, c2, c3 = channels
        self.net = nn.Sequential(
            nn.Conv2d(1, c1, 3, padding=1), nn.GELU(),
            nn.Conv2d(c1, c2, 3, padding=1, stride=2), nn.GELU(),   # 4 x 8
            nn.Conv2d(c2, c3, 3, padding=1, stride=2), nn.GELU(),   # 2 x 4
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c3, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] > NATIVE_CONV_MAX_PADS or x.device.type != "cpu":
            return self.net(x)
        # a few pads (inference at batch 1-2): oneDNN's per-call set-up costs more than these
        # 8x16 convolutions (measured 0.6 vs 0.3 ms for 5 pads, but 1.0 vs 2.5 ms for 40), so the
        # native kernel computes the same convolution here
        mkldnn = torch.backends.mkldnn
        was = mkldnn.set_flags(False, None, None, None)[0]  # only the enabled flag (the others warn)
        try:
            return self.net(x)
        finally:
            mkldnn.set_flags(was, None, None, None)


def mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    """Two-layer MLP with a GELU."""
    return nn.Sequential(nn.Linear(inp, hidden), nn.GELU(), nn.Linear(hidden, out))


class TouchEncoder(nn.Module):
    """z_x = phi(f_x(X_t) ⊕ f_h(h_t)) (Eq. 5).

    forward(tactile (B, 5, 8, 16) N, hand (B, hand_dim) or None) -> z_x (B, embed_dim).
    """

    def __init__(self, cfg: TouchEncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.f_x = PadCNN(cfg.channels, cfg.pad_dim)
        self.finger_embed = nn.Parameter(torch.zeros(N_PADS, cfg.pad_dim))
        nn.init.normal_(self.finger_embed, std=0.02)
        self.f_h = mlp(cfg.hand_dim, cfg.kin_dim, cfg.kin_dim) if cfg.use_kinematics else None
        phi_in = N_PADS * cfg.pad_dim + (cfg.kin_dim if cfg.use_kinematics else 0)
        self.phi = mlp(phi_in, cfg.hidden_dim, cfg.embed_dim)

    def finger_tokens(self, tactile: torch.Tensor) -> torch.Tensor:
        """Per-pad features with the finger embedding: (B, 5, 8, 16) N -> (B, 5, pad_dim)."""
        if tactile.shape[1:] != TACTILE_SHAPE:
            raise ConfigError(f"observation.tactile must have shape (B, {N_PADS}, {PAD_ROWS}, {PAD_COLS}), "
                              f"got {tuple(tactile.shape)}")
        b = tactile.shape[0]
        pads = (tactile / self.cfg.force_scale_n).reshape(b * N_PADS, 1, PAD_ROWS, PAD_COLS)
        return self.f_x(pads).reshape(b, N_PADS, -1) + self.finger_embed

    def forward(self, tactile: torch.Tensor, hand: torch.Tensor | None = None) -> torch.Tensor:
        feats = [self.finger_tokens(tactile).flatten(1)]
        if self.f_h is not None:
            if hand is None or hand.shape[-1] != self.cfg.hand_dim:
                got = None if hand is None else tuple(hand.shape)
                raise ConfigError(f"the touch encoder needs the hand state h_t of shape (B, {self.cfg.hand_dim}), "
                                  f"got {got}")
            feats.append(self.f_h(hand))
        return self.phi(torch.cat(feats, dim=-1))


# =========================================================================== checkpoints
TOUCH_CKPT = "touch_encoder"


def save_touch_encoder(encoder: TouchEncoder, folder, metadata: dict | None = None):
    """Save ``folder/touch_encoder.safetensors`` + ``touch_encoder.json`` (config + metadata)."""
    from dexvitac_lib.models.checkpoint import save_checkpoint

    return save_checkpoint(encoder.state_dict(), folder, TOUCH_CKPT,
                           {"touch_encoder": encoder.cfg.to_dict(), "metadata": metadata or {}})


def load_touch_encoder(folder) -> TouchEncoder:
    """Rebuild a :class:`TouchEncoder` from :func:`save_touch_encoder`'s folder."""
    from dexvitac_lib.models.checkpoint import load_checkpoint, load_into

    tensors, config = load_checkpoint(folder, TOUCH_CKPT)
    if "touch_encoder" not in config:
        raise ConfigError(f"{folder}: {TOUCH_CKPT}.json has no 'touch_encoder' config")
    enc = TouchEncoder(TouchEncoderConfig.from_dict(config["touch_encoder"]))
    load_into(enc, tensors, f"{folder}/{TOUCH_CKPT}.safetensors")
    return enc
