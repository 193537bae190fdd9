"""The ACT policy's one validated config (sizes, chunk, loss, variant, inference mode).

Variants (the paper's Table I), all over the same model code:

- ``b1``: vision (+ robot state) only - no tactile token.
- ``b2``: the touch encoder of Eq. 5 (``TouchEncoder``), randomly initialised, trained end to end.
- ``b3``: a touch encoder pretrained without h_t and with lambda = 0 (``--pretrained DIR``), fine-tuned.
- ``full``: the touch encoder pretrained with h_t and the temporal term, fine-tuned
  (``freeze_touch=True``: kept frozen instead).

The visual encoder is frozen in every variant: the policy reads its cached features
(``observation.images.fisheye.features``, (D,) per frame).

The ``default`` sizes train on two CPU cores (about 1.7 M parameters): a step's cost is the
H decoder queries and the H action tokens of the CVAE encoder (d 128, one CVAE layer), while
the observation encoder sees a handful of tokens, so its 4 layers are nearly free; :func:`paper_config`
follows the original ACT (Zhao et al. 2023: d 512, 8 heads, FFN 3200, 4 encoder layers,
7 decoder layers - all 7 used here - latent 32, KL weight 10, chunk 100).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.encoders import TouchEncoderConfig

VARIANTS = ("b1", "b2", "b3", "full")
PRETRAINED_VARIANTS = ("b3", "full")
LOSSES = ("mse", "l1")
TACTILE_TOKENS = ("one", "fingers")
VISUAL_FEATURES_KEY = "observation.images.fisheye.features"


@dataclass(frozen=True)
class ACTConfig:
    """Everything that shapes an ACT policy (saved as JSON beside its weights).

    Data layout (filled from the dataset's meta/info.json by ``train.config_for_dataset``):
        state_dim: length of ``observation.state`` (arm joints + hand actuators, rad).
        action_keys: the dataset features concatenated into one action vector, e.g.
            ("action",) (pose + hand, the paper's position-only layout) or
            ("action", "action.force_target") (+ per-finger force targets, N).
        action_dim: total length of those features.
        hand_key / hand_indices: where h_t (the touch encoder's kinematic input) is read:
            the hand-actuator entries of ``observation.state`` (default) or ``observation.glove``.
        visual_dim: D of the cached visual features. n_tasks: > 1 adds a learned task token
            (one multi-task policy); 0 or 1: no task token (a per-task policy).
    Model:
        dim_model, n_heads, dim_feedforward, n_encoder_layers, n_decoder_layers,
        n_vae_encoder_layers, dropout; latent_dim (the CVAE's z); use_vae (False: a plain
        transformer regressor, no KL); tactile_tokens: "one" (z_x of Eq. 5) or "fingers"
        (the five per-pad tokens as well).
    Loss: loss "mse" (paper) or "l1" (ACT), over non-padded chunk steps only; kl_weight.
    Inference: chunk_size H; temporal_ensemble_coeff m (weights exp(-m i), i = 0 the oldest
        prediction; None: plain chunk execution of n_action_steps actions per inference).
    Optimisation: lr, lr_touch (the touch encoder's rate when fine-tuned), weight_decay, grad_clip.
    """

    variant: str = "full"
    state_dim: int = 12
    action_keys: tuple[str, ...] = ("action",)
    action_dim: int = 13
    hand_key: str = "observation.state"
    hand_indices: tuple[int, ...] = (6, 7, 8, 9, 10, 11)
    visual_dim: int = 64
    n_tasks: int = 0
    touch: TouchEncoderConfig = field(default_factory=TouchEncoderConfig)
    freeze_touch: bool = False
    tactile_tokens: str = "one"

    chunk_size: int = 50
    n_action_steps: int = 1
    temporal_ensemble_coeff: float | None = 0.01

    dim_model: int = 128
    n_heads: int = 4
    dim_feedforward: int = 512
    n_encoder_layers: int = 4
    n_decoder_layers: int = 2
    n_vae_encoder_layers: int = 1
    dropout: float = 0.1
    latent_dim: int = 32
    use_vae: bool = True

    loss: str = "mse"
    kl_weight: float = 10.0
    lr: float = 1e-4
    lr_touch: float = 1e-5
    weight_decay: float = 1e-4
    grad_clip: float = 10.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"ACTConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.loss not in LOSSES:
            raise ConfigError(f"ACTConfig.loss must be one of {LOSSES}, got {self.loss!r}")
        if self.tactile_tokens not in TACTILE_TOKENS:
            raise ConfigError(f"ACTConfig.tactile_tokens must be one of {TACTILE_TOKENS}, got {self.tactile_tokens!r}")
        for name in ("state_dim", "action_dim", "visual_dim", "chunk_size", "n_action_steps", "dim_model", "n_heads",
                     "dim_feedforward", "n_encoder_layers", "n_decoder_layers", "latent_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ACTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.use_vae and self.n_vae_encoder_layers < 1:
            raise ConfigError("ACTConfig.n_vae_encoder_layers must be >= 1 when use_vae")
        if self.dim_model % self.n_heads:
            raise ConfigError(f"ACTConfig.dim_model ({self.dim_model}) must be divisible by n_heads ({self.n_heads})")
        if not self.action_keys or self.action_keys[0] != "action":
            raise ConfigError(f"ACTConfig.action_keys must start with 'action', got {self.action_keys}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"ACTConfig.dropout must lie in [0, 1), got {self.dropout}")
        if self.kl_weight < 0 or self.lr <= 0 or self.lr_touch < 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ConfigError("ACTConfig: kl_weight, lr_touch, weight_decay must be >= 0 and lr, grad_clip > 0")
        if self.temporal_ensemble_coeff is not None:
            if self.temporal_ensemble_coeff < 0:
                raise ConfigError(f"ACTConfig.temporal_ensemble_coeff must be >= 0, got {self.temporal_ensemble_coeff}")
            if self.n_action_steps != 1:
                raise ConfigError("ACTConfig: temporal ensembling queries the policy every step: n_action_steps must be 1")
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(f"ACTConfig.n_action_steps ({self.n_action_steps}) exceeds chunk_size ({self.chunk_size})")
        if self.uses_touch:
            if len(self.hand_indices) != self.touch.hand_dim:
                raise ConfigError(f"ACTConfig: {len(self.hand_indices)} hand_indices but the touch encoder's "
                                  f"hand_dim is {self.touch.hand_dim}")
            if self.variant == "b3" and self.touch.use_kinematics:
                raise ConfigError("ACTConfig: variant b3 is the encoder pretrained without h_t (use_kinematics=False)")
            if self.variant in ("b2", "full") and not self.touch.use_kinematics:
                raise ConfigError(f"ACTConfig: variant {self.variant} needs a touch encoder with use_kinematics=True")
        if self.freeze_touch and self.variant not in PRETRAINED_VARIANTS:
            raise ConfigError(f"ACTConfig.freeze_touch: variant {self.variant} has no pretrained encoder to freeze")

    @property
    def uses_touch(self) -> bool:
        """Whether the policy has a tactile (+ kinematic) encoder."""
        return self.variant != "b1"

    @property
    def needs_pretrained(self) -> bool:
        return self.variant in PRETRAINED_VARIANTS

    def required_features(self) -> tuple[str, ...]:
        """The dataset features this config reads (besides the cached visual features)."""
        keys = ["observation.state", *self.action_keys]
        if self.uses_touch:
            keys += ["observation.tactile", self.hand_key]
        return tuple(dict.fromkeys(keys))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ACTConfig":
        d = dict(d)
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"ACTConfig: unknown fields {unknown}")
        if "touch" in d:
            d["touch"] = TouchEncoderConfig.from_dict(d["touch"])
        for k in ("action_keys", "hand_indices"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def replace(self, **changes: Any) -> "ACTConfig":
        return replace(self, **changes)


def paper_config(**changes: Any) -> ACTConfig:
    """The original ACT sizes (every one of the 7 decoder layers used)."""
    base = dict(chunk_size=100, dim_model=512, n_heads=8, dim_feedforward=3200, n_encoder_layers=4,
                n_decoder_layers=7, n_vae_encoder_layers=4, latent_dim=32, kl_weight=10.0, lr=1e-5, lr_touch=1e-5)
    return ACTConfig(**{**base, **changes})


def tiny_config(**changes: Any) -> ACTConfig:
    """A configuration that runs every code path in seconds (tests, notebooks)."""
    base = dict(dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=2,
                n_vae_encoder_layers=1, latent_dim=8, chunk_size=10, dropout=0.0,
                touch=TouchEncoderConfig(channels=(4, 8, 8), pad_dim=8, kin_dim=8, hidden_dim=16, embed_dim=16))
    return ACTConfig(**{**base, **changes})


def config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable differences between two config dicts ('key: a -> b')."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, tuple) else va) != (list(vb) if isinstance(vb, tuple) else vb):
            out.append(f"{prefix}{k}: {va!r} -> {vb!r}")
    return out
