"""The training dataset: LeRobotDataset v3.0 export and the PyTorch chunk loader.

Two modules, one concern each; this one gathers their public API:

* :mod:`dexvitac_lib.dataset.export` - processed episodes -> a LeRobotDataset v3.0 folder
  (:func:`export_lerobot`, :func:`check_complete`, :class:`VideoConfig`);
* :mod:`dexvitac_lib.dataset.loader` - a torch Dataset over that folder giving the
  observation at t, the action chunk t..t+H-1 and its padding mask
  (:class:`ChunkDataset`, :class:`LoaderConfig`, :func:`split_episodes`,
  :class:`FeatureCache`);
* :mod:`dexvitac_lib.dataset.normalize` - the policy's pre/post-processing from
  ``meta/stats.json`` (:class:`Normalizer`).
"""
from __future__ import annotations

import importlib
from typing import Any

from dexvitac_lib.dataset.export import VideoConfig, check_complete, export_lerobot
from dexvitac_lib.process.layout import processed_layout

# the loader's and the normalizer's names are imported on first use: they need torch, which the
# export (and each of its spawned workers, which import this package) would load for nothing (about 3 s)
_LAZY = {**dict.fromkeys(("ChunkDataset", "FeatureCache", "LoaderConfig", "read_episodes", "read_frames", "read_info",
                          "read_stats", "split_episodes"), "loader"), "Normalizer": "normalize"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"dexvitac_lib.dataset.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ChunkDataset", "FeatureCache", "LoaderConfig", "Normalizer", "VideoConfig", "check_complete", "export_lerobot",
           "processed_layout", "read_episodes", "read_frames", "read_info", "read_stats", "split_episodes"]
