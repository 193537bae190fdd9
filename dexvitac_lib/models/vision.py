"""The frozen visual anchor z_v (paper Sec. III-D): one interface, two encoders.

Every visual encoder is a :class:`VisualEncoder`: an ``nn.Module`` with ``dim`` (the feature
size), ``fingerprint`` (a hash of its architecture and weights: it keys the feature cache)
and ``encode(images)`` mapping (N, H, W, 3) uint8 RGB frames to (N, dim) float32 features.
``encode`` resizes and normalises itself, runs in eval mode without gradients, in batches.

- ``clip_vit_b16``: the CLIP ViT-B/16 image tower the paper uses, written here (timm and
  open_clip need torchvision, which breaks beside this torch) with the official
  OpenAI / open_clip state-dict names (``visual.conv1.weight``, ``visual.class_embedding``,
  ``visual.positional_embedding``, ``visual.ln_pre.*``,
  ``visual.transformer.resblocks.{i}.attn.in_proj_weight`` ..., ``visual.ln_post.*``,
  ``visual.proj``). Weights come from a local safetensors file (no download at run time):
  either the image tower alone or a whole CLIP state dict, whose ``visual.`` part is taken.
- ``fisheye_cnn`` (the offline default): a small CNN trained self-supervised on our own
  fisheye frames (:mod:`dexvitac_lib.train.pretrain_vision`), then frozen. This is a
  documented deviation from the paper: it works on a fresh machine without CLIP weights and
  is ~1000x cheaper, but it has seen only our frames, not 400 M image-text pairs.

Weights for both are safetensors files with a JSON config beside them
(:mod:`dexvitac_lib.models.checkpoint`); ``weights`` may name the ``.safetensors`` file or
its folder.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dexvitac_lib.errors import ConfigError

VISUAL_ENCODERS = ("fisheye_cnn", "clip_vit_b16")
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # OpenAI CLIP preprocessing (RGB, [0, 1] scale)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class VisualEncoder(nn.Module):
    """Base class: subclasses set ``name``, ``dim``, ``image_size``, ``mean``, ``std`` and ``forward``.

    ``forward`` takes (N, 3, image_size, image_size) normalised float32 and returns (N, dim).
    """

    name: str = "visual"
    dim: int
    image_size: int
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def config_dict(self) -> dict:
        """The architecture (enough to rebuild the module); part of the fingerprint."""
        raise NotImplementedError

    @property
    def fingerprint(self) -> str:
        """sha256 (16 hex digits) of the name, the architecture and every weight."""
        h = hashlib.sha256(json.dumps({"name": self.name, "config": self.config_dict()}, sort_keys=True).encode())
        for k, v in sorted(self.state_dict().items()):
            h.update(k.encode())
            h.update(str(tuple(v.shape)).encode())
            h.update(v.detach().cpu().contiguous().float().numpy().tobytes())
        return h.hexdigest()[:16]

    def to_unit(self, images: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, 3, S, S) float32 in [0, 1], resized (bilinear, antialiased)."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ConfigError(f"{self.name}: images must be (N, H, W, 3) uint8 RGB, got {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False, antialias=True)
        return x

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, S, S) in [0, 1] -> per-channel ``(x - mean) / std``."""
        mean = torch.tensor(self.mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
        return (x - mean) / std

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> the network's normalised (N, 3, S, S) float32 input."""
        return self.normalize(self.to_unit(images))

    @torch.no_grad()
    def encode(self, images, batch_size: int = 64) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames (numpy or torch) -> (N, dim) float32 on the CPU."""
        images = torch.as_tensor(np.asarray(images)) if not torch.is_tensor(images) else images
        if images.dtype != torch.uint8:
            raise ConfigError(f"{self.name}: images must be uint8, got {images.dtype}")
        was_training = self.training
        self.eval()
        device = next(self.parameters()).device
        out = [self.forward(self.preprocess(images[s:s + batch_size].to(device))).float().cpu()
               for s in range(0, len(images), batch_size)]
        self.train(was_training)
        return torch.cat(out) if out else torch.zeros(0, self.dim)


# =========================================================================== fisheye CNN
@dataclass(frozen=True)
class FisheyeCNNConfig:
    """Small conv net over fisheye frames resized to ``image_size`` px: four stride-2 conv blocks."""

    image_size: int = 32       # the sample's frames are 80 px; 32 keeps CPU training to minutes
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    dim: int = 128

    def __post_init__(self) -> None:
        if self.image_size < 16 or self.image_size % 16:
            raise ConfigError(f"FisheyeCNNConfig.image_size must be a multiple of 16 >= 16, got {self.image_size}")
        if len(self.channels) != 4 or min(self.channels) < 1 or self.dim < 1:
            raise ConfigError(f"FisheyeCNNConfig: four positive channels and dim >= 1, got {self.channels}, {self.dim}")


class FisheyeCNN(VisualEncoder):
    """conv(3x3, stride 2) + GELU, four times, global average pool, linear -> dim.

    No normalisation layers: frozen features must not depend on the batch they are computed in.
    """

    name = "fisheye_cnn"

    def __init__(self, cfg: FisheyeCNNConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or FisheyeCNNConfig()
        self.dim, self.image_size = cfg.dim, cfg.image_size
        layers: list[nn.Module] = []
        c_in = 3
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c_in, cfg.dim))

    def config_dict(self) -> dict:
        return asdict(self.cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


# =========================================================================== CLIP ViT
@dataclass(frozen=True)
class ClipVisionConfig:
    """CLIP image tower sizes; the defaults are ViT-B/16 (224 px, 16 px patches, 12 x 768, 512 out).

    quick_gelu: OpenAI's weights use x * sigmoid(1.702 x); open_clip's own trainings use GELU.
    """

    image_size: int = 224
    patch_size: int = 16
    width: int = 768
    layers: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    output_dim: int = 512
    quick_gelu: bool = True

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size or self.width % self.heads:
            raise ConfigError(f"ClipVisionConfig: image_size must divide by patch_size and width by heads, got "
                              f"{self.image_size}/{self.patch_size}, {self.width}/{self.heads}")


class QuickGELU(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    """Pre-norm transformer block; submodule names as CLIP's (ln_1, attn, ln_2, mlp.c_fc, mlp.c_proj)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, quick_gelu: bool) -> None:
        super().__init__()
        hidden = int(width * mlp_ratio)
        self.ln_1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ln_2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential()
        self.mlp.add_module("c_fc", nn.Linear(width, hidden))
        self.mlp.add_module("gelu", QuickGELU() if quick_gelu else nn.GELU())
        self.mlp.add_module("c_proj", nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.ln_1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.ln_2(x))


class _Transformer(nn.Module):
    def __init__(self, cfg: ClipVisionConfig) -> None:
        super().__init__()
        self.resblocks = nn.Sequential(*[ResidualAttentionBlock(cfg.width, cfg.heads, cfg.mlp_ratio, cfg.quick_gelu)
                                         for _ in range(cfg.layers)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.resblocks(x)


class _VisionTransformer(nn.Module):
    """CLIP's ``VisionTransformer``: patch conv, class token, positions, ln_pre, blocks, ln_post, proj."""

    def __init__(self, cfg: ClipVisionConfig) -> None:
        super().__init__()
        scale = cfg.width ** -0.5
        n_tokens = (cfg.image_size // cfg.patch_size) ** 2 + 1
        self.conv1 = nn.Conv2d(3, cfg.width, cfg.patch_size, stride=cfg.patch_size, bias=False)
        self.class_embedding = nn.Parameter(scale * torch.randn(cfg.width))
        self.positional_embedding = nn.Parameter(scale * torch.randn(n_tokens, cfg.width))
        self.ln_pre = nn.LayerNorm(cfg.width)
        self.transformer = _Transformer(cfg)
        self.ln_post = nn.LayerNorm(cfg.width)
        self.proj = nn.Parameter(scale * torch.randn(cfg.width, cfg.output_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x).flatten(2).transpose(1, 2)                       # (N, tokens-1, width)
        cls = self.class_embedding.to(x.dtype).expand(x.shape[0], 1, -1)
        x = torch.cat([cls, x], dim=1) + self.positional_embedding.to(x.dtype)
        x = self.transformer(self.ln_pre(x))
        return self.ln_post(x[:, 0]) @ self.proj


class ClipViT(VisualEncoder):
    """The CLIP image tower; ``state_dict()`` keys are the official ``visual.*`` names."""

    name = "clip_vit_b16"
    mean, std = CLIP_MEAN, CLIP_STD

    def __init__(self, cfg: ClipVisionConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ClipVisionConfig()
        self.dim, self.image_size = cfg.output_dim, cfg.image_size
        self.visual = _VisionTransformer(cfg)

    def config_dict(self) -> dict:
        return asdict(self.cfg)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.visual(x)


# =========================================================================== build / save / load
def _weights_file(weights: str | Path, name: str) -> Path:
    p = Path(weights)
    if p.is_dir():
        p = p / f"{name}.safetensors"
    if not p.is_file():
        raise ConfigError(f"visual encoder weights not found: {p}")
    if p.suffix != ".safetensors":
        raise ConfigError(f"{p}: visual encoder weights must be a .safetensors file (pickled .pt/.bin are refused; "
                          f"convert with safetensors.torch.save_file)")
    return p


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable safetensors file ({exc})") from None


def clip_visual_state(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The image-tower part of a CLIP state dict, under the ``visual.`` prefix.

    Accepts a whole CLIP state dict (text tower keys are dropped) or the tower alone with or
    without the prefix.
    """
    vis = {k: v for k, v in tensors.items() if k.startswith("visual.")}
    if vis:
        return vis
    return {f"visual.{k}": v for k, v in tensors.items()}


def build_visual_encoder(name: str = "fisheye_cnn", weights: str | Path | None = None, *,
                         seed: int = 0) -> VisualEncoder:
    """A frozen (eval, ``requires_grad=False``) visual encoder.

    Args:
        name: ``fisheye_cnn`` or ``clip_vit_b16``.
        weights: a ``.safetensors`` file or a folder holding ``<name>.safetensors``. A JSON
            config beside it (as :func:`save_visual_encoder` writes) sets the sizes; without
            one the defaults (ViT-B/16 for CLIP) are used.
            None: a seeded random initialisation (tests, benchmarks, a random-anchor baseline).
        seed: for the random initialisation.
    Raises:
        ConfigError: unknown name, missing or unreadable weights, weights that do not fit.
    """
    from dexvitac_lib.models.checkpoint import load_into

    if name not in VISUAL_ENCODERS:
        raise ConfigError(f"unknown visual encoder {name!r}: choose one of {', '.join(VISUAL_ENCODERS)}")
    path = _weights_file(weights, name) if weights is not None else None
    cfg_cls = ClipVisionConfig if name == "clip_vit_b16" else FisheyeCNNConfig
    cfg = cfg_cls()
    side = path.with_suffix(".json") if path is not None else None
    if side is not None and side.is_file():  # our own saves carry the architecture; official files do not
        try:
            d = dict(json.loads(side.read_text())["visual_encoder"])
            if "channels" in d:
                d["channels"] = tuple(d["channels"])
            cfg = cfg_cls(**d)
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{side}: not a {name} config ({exc})") from None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        enc: VisualEncoder = ClipViT(cfg) if name == "clip_vit_b16" else FisheyeCNN(cfg)
    if path is not None:
        tensors = _read_tensors(path)
        if name == "clip_vit_b16":
            tensors = clip_visual_state(tensors)
        load_into(enc, tensors, path)
    enc.eval()
    enc.requires_grad_(False)
    return enc


def save_visual_encoder(encoder: VisualEncoder, folder: str | Path, metadata: dict | None = None) -> Path:
    """``folder/<name>.safetensors`` (official key names for CLIP) + ``<name>.json``; returns the file."""
    from dexvitac_lib.models.checkpoint import save_checkpoint

    save_checkpoint(encoder.state_dict(), folder, encoder.name,
                    {"visual_encoder": encoder.config_dict(), "name": encoder.name,
                     "fingerprint": encoder.fingerprint, "metadata": metadata or {}})
    return Path(folder) / f"{encoder.name}.safetensors"
