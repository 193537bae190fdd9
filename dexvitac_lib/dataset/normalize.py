"""Feature normalisation from a dataset's ``meta/stats.json``: the policy's pre/post-processing.

The loader (:mod:`dexvitac_lib.dataset.loader`) gives raw values in physical units
(images as float32 in [0, 1]); a policy normalises its inputs and unnormalises its
predicted actions with one :class:`Normalizer` built from the training dataset's
statistics, so training and closed-loop rollouts apply the same transform (as LeRobot's
pre- and post-processors do)::

    norm = Normalizer.from_stats("out/sample/lerobot")        # or meta/stats.json, or a dict
    batch = norm.normalize(batch)                              # inputs for the policy
    action = norm.unnormalize("action", policy(batch))         # back to physical units

Transform per element: ``(x - mean) / (std + eps)``, with the feature's ``mean`` / ``std``
of stats.json, broadcast over leading (batch, time) axes. Shapes of the stats (and so
of the trailing axes of ``x``), as the export writes them:

    observation.images.fisheye   (3, 1, 1)   per channel, images in [0, 1], x (..., 3, H, W)
    observation.tactile          (5, 8, 16)  per taxel, N
    observation.glove            (19,)       deg
    observation.state            (S,)        rad
    action                       (A,)        m / quaternion / rad; chunks (..., H, A)
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dexvitac_lib.errors import ConfigError, RecordingError

NORM_EPS = 1e-8
"""Added to std, so a constant feature (std 0) maps to 0 instead of dividing by zero."""
NORMALIZED_KEYS = ("observation.images.fisheye", "observation.tactile", "observation.glove", "observation.state",
                   "action")
"""The features normalised by default (frame indices and timestamps are left alone)."""


@dataclass(frozen=True)
class Normalizer:
    """Mean/std normalisation of named features (see the module doc).

    mean / std: feature key -> float32 tensor of the feature's stats shape. eps: see
    :data:`NORM_EPS`.
    """

    mean: Mapping[str, torch.Tensor]
    std: Mapping[str, torch.Tensor]
    eps: float = NORM_EPS

    def __post_init__(self) -> None:
        if set(self.mean) != set(self.std):
            raise ConfigError(f"Normalizer: mean and std cover different features ({sorted(self.mean)} vs {sorted(self.std)})")
        for key in self.mean:
            if self.mean[key].shape != self.std[key].shape:
                raise ConfigError(f"Normalizer: feature {key!r} has mean {tuple(self.mean[key].shape)} "
                                  f"but std {tuple(self.std[key].shape)}")

    @classmethod
    def from_stats(cls, stats: str | Path | Mapping[str, Any], keys: tuple[str, ...] | None = None,
                   eps: float = NORM_EPS) -> "Normalizer":
        """From a dataset folder, its ``meta/stats.json``, or the parsed stats dict.

        keys: the features to normalise (default: those of :data:`NORMALIZED_KEYS` that
        the stats hold). RecordingError when the file is unreadable or lacks a key.
        """
        where: Path | None = None
        if not isinstance(stats, Mapping):
            where = Path(stats)
            if where.is_dir():
                where = where / "meta" / "stats.json"
            try:
                stats = json.loads(where.read_text())
            except (OSError, ValueError) as exc:
                raise RecordingError(where, f"stats unreadable ({exc})") from None
        keys = tuple(keys) if keys is not None else tuple(k for k in NORMALIZED_KEYS if k in stats)
        mean, std = {}, {}
        for key in keys:
            st = stats.get(key)
            if st is None or "mean" not in st or "std" not in st:
                raise RecordingError(where or Path("stats"), f"no mean/std for feature {key!r}")
            mean[key] = torch.as_tensor(np.asarray(st["mean"], np.float32))
            std[key] = torch.as_tensor(np.asarray(st["std"], np.float32))
        return cls(mean, std, eps)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.mean)

    def _check(self, key: str, x: torch.Tensor) -> None:
        shape = tuple(self.mean[key].shape)
        if tuple(x.shape[x.dim() - len(shape):]) != shape and not all(s == 1 for s in shape[1:]):
            raise ConfigError(f"Normalizer: feature {key!r} of shape {tuple(x.shape)} does not end in the stats' {shape}")

    def normalize_value(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / (std + eps)`` of feature ``key``."""
        x = torch.as_tensor(x)
        self._check(key, x)
        return (x - self.mean[key].to(x.device, x.dtype)) / (self.std[key].to(x.device, x.dtype) + self.eps)

    def normalize(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A new dict: the normalised features of :attr:`keys` that ``batch`` holds, the
        other entries (masks, indices, cached encoder features) unchanged."""
        return {k: self.normalize_value(k, v) if k in self.mean else v for k, v in batch.items()}

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """The inverse for feature ``key`` (e.g. a predicted action chunk (..., H, A))."""
        if key not in self.mean:
            raise ConfigError(f"Normalizer: no stats for feature {key!r} (has {list(self.mean)})")
        x = torch.as_tensor(x)
        self._check(key, x)
        return x * (self.std[key].to(x.device, x.dtype) + self.eps) + self.mean[key].to(x.device, x.dtype)
