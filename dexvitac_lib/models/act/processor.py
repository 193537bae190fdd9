"""Pre/post processing of the ACT policy: normalisation from the dataset's meta/stats.json.

The loader gives raw values (rad, m, N); the policy normalises what it regresses and
what it reads as plain vectors, and un-normalises its predicted actions, so training,
dataset replay and closed-loop rollouts all normalise the same way. The statistics are
buffers of the policy, saved with its weights.

- ``observation.state`` and the action features: ``(x - mean) / (std + eps)`` per element.
- ``observation.tactile`` (N) and h_t stay raw: the touch encoder scales forces itself
  (``TouchEncoderConfig.force_scale_n``) and a pretrained encoder expects the units it was
  pretrained on.
- visual features: a LayerNorm inside the model (there are no dataset stats for them).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from dexvitac_lib.errors import ConfigError

NORM_EPS = 1e-8
STATE_KEY = "observation.state"


def _vector(stats: Mapping[str, Mapping[str, np.ndarray]], key: str, stat: str) -> torch.Tensor:
    if key not in stats or stat not in stats[key]:
        raise ConfigError(f"meta/stats.json has no '{stat}' for feature '{key}'")
    return torch.as_tensor(np.asarray(stats[key][stat], np.float64).reshape(-1), dtype=torch.float32)


class Normalizer(nn.Module):
    """Mean/std normalisation of the state and of the concatenated action features.

    Buffers: state_mean/state_std (S,), action_mean/action_std (A,). Built from the stats
    dict of :func:`dexvitac_lib.dataset.loader.read_stats` (or zeros/ones, to be filled by a
    checkpoint load).
    """

    def __init__(self, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.register_buffer("state_mean", torch.zeros(state_dim))
        self.register_buffer("state_std", torch.ones(state_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    @classmethod
    def from_stats(cls, stats: Mapping[str, Mapping[str, np.ndarray]], action_keys: Sequence[str]) -> "Normalizer":
        state_mean, state_std = _vector(stats, STATE_KEY, "mean"), _vector(stats, STATE_KEY, "std")
        a_mean = torch.cat([_vector(stats, k, "mean") for k in action_keys])
        a_std = torch.cat([_vector(stats, k, "std") for k in action_keys])
        norm = cls(len(state_mean), len(a_mean))
        norm.set_stats(state_mean, state_std, a_mean, a_std)
        return norm

    def set_stats(self, state_mean, state_std, action_mean, action_std) -> None:
        for name, v in (("state_mean", state_mean), ("state_std", state_std),
                        ("action_mean", action_mean), ("action_std", action_std)):
            buf = getattr(self, name)
            if tuple(v.shape) != tuple(buf.shape):
                raise ConfigError(f"Normalizer.{name}: stats of shape {tuple(v.shape)}, the policy expects {tuple(buf.shape)}")
            buf.copy_(v)

    def state(self, x: torch.Tensor) -> torch.Tensor:
        """(..., S) rad -> normalised."""
        return (x - self.state_mean) / (self.state_std + NORM_EPS)

    def action(self, x: torch.Tensor) -> torch.Tensor:
        """(..., A) raw -> normalised."""
        return (x - self.action_mean) / (self.action_std + NORM_EPS)

    def unaction(self, x: torch.Tensor) -> torch.Tensor:
        """(..., A) normalised -> raw units."""
        return x * (self.action_std + NORM_EPS) + self.action_mean
