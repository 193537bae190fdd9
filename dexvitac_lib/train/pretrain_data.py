"""The arrays pretraining and the representation metrics read from an export, validated.

Touch X_t is ``observation.tactile`` (5, 8, 16) N (denoised). The hand state h_t is the hand
part of ``observation.state`` (the retargeted robot actuators, rad; the state names starting
with ``hand_``), which exists both in human data and on the robot; ``hand_source="glove"``
takes the 19-DOF ``observation.glove`` vector (deg) instead, for human-only studies.
Everything is held in memory: the bundled sample is 19.7 k frames (50 MB of tactile).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dexvitac_lib.dataset.export import INFO_PATH, PROVENANCE_PATH, TASKS_PATH
from dexvitac_lib.dataset.loader import read_episodes, read_frames, read_info
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import TACTILE_SHAPE

TACTILE_KEY = "observation.tactile"
STATE_KEY = "observation.state"
GLOVE_KEY = "observation.glove"
HAND_SOURCES = ("state", "glove")


@dataclass
class PretrainData:
    """One export's per-frame arrays, rows in the dataset's global ``index`` order.

    tactile (N, 5, 8, 16) float32 N; hand (N, hand_dim) float32; episode_index, frame_index,
    task_index (N,) int64; bounds: episode_index -> (first, end) global rows; tasks:
    task_index -> task name; episode_ids: episode_index -> the session's episode id.
    """

    root: Path
    tactile: torch.Tensor
    hand: torch.Tensor
    hand_names: list[str]
    episode_index: np.ndarray
    frame_index: np.ndarray
    task_index: np.ndarray
    bounds: dict[int, tuple[int, int]]
    tasks: dict[int, str] = field(default_factory=dict)
    episode_ids: dict[int, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.tactile.shape[0])


def _task_names(root: Path) -> dict[int, str]:
    import pandas as pd

    path = root / TASKS_PATH
    if not path.exists():
        return {}
    df = pd.read_parquet(path)
    return {int(i): str(t) for t, i in zip(df.index, df["task_index"])}


def read_provenance(root: str | Path) -> dict:
    """meta/dexvitac.json of an export ({} when absent)."""
    path = Path(root) / PROVENANCE_PATH
    return json.loads(path.read_text()) if path.exists() else {}


def load_pretrain_data(root: str | Path, hand_source: str = "state") -> PretrainData:
    """Read and check the tactile and hand features of the export at ``root``.

    Raises:
        ConfigError: no ``observation.tactile`` feature, a tactile shape other than (5, 8, 16),
            no hand part in ``observation.state`` (or no glove feature), an unknown hand_source.
    """
    root = Path(root)
    if hand_source not in HAND_SOURCES:
        raise ConfigError(f"hand_source must be one of {HAND_SOURCES}, got {hand_source!r}")
    info = read_info(root)
    feats = info["features"]
    if TACTILE_KEY not in feats:
        raise ConfigError(f"{root / INFO_PATH}: the dataset has no '{TACTILE_KEY}' feature: pretraining needs touch")
    if tuple(feats[TACTILE_KEY]["shape"]) != TACTILE_SHAPE:
        raise ConfigError(f"{root / INFO_PATH}: feature '{TACTILE_KEY}' has shape {tuple(feats[TACTILE_KEY]['shape'])}, "
                          f"expected {TACTILE_SHAPE} (five 8x16 pads)")
    if hand_source == "state":
        if STATE_KEY not in feats:
            raise ConfigError(f"{root / INFO_PATH}: the dataset has no '{STATE_KEY}' feature (the hand state h_t)")
        names = list(feats[STATE_KEY].get("names") or [])
        cols = [i for i, n in enumerate(names) if str(n).startswith("hand_")]
        if not cols:
            raise ConfigError(f"{root / INFO_PATH}: feature '{STATE_KEY}' names no hand actuator ('hand_*'): got {names}")
        hand_names = [names[i] for i in cols]
    else:
        if GLOVE_KEY not in feats:
            raise ConfigError(f"{root / INFO_PATH}: the dataset has no '{GLOVE_KEY}' feature (hand_source='glove')")
        hand_names = list(feats[GLOVE_KEY].get("names") or [])
        cols = None
    frames = read_frames(root, info)
    tactile = np.asarray(frames[TACTILE_KEY], np.float32)
    if tactile.shape[1:] != TACTILE_SHAPE:
        raise ConfigError(f"{root}: '{TACTILE_KEY}' data has shape {tactile.shape[1:]}, expected {TACTILE_SHAPE}")
    hand = np.asarray(frames[STATE_KEY][:, cols] if cols is not None else frames[GLOVE_KEY], np.float32)
    for key, arr in ((TACTILE_KEY, tactile), ("hand state", hand)):
        if not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(1))[0])
            raise RecordingError(root, f"'{key}' is not finite at frame index {bad}")
    episodes = read_episodes(root)
    bounds = {int(e["episode_index"]): (int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in episodes}
    prov = read_provenance(root)
    ids = {int(e["episode_index"]): str(e["episode_id"]) for e in prov.get("episodes", [])}
    return PretrainData(root=root, tactile=torch.from_numpy(np.ascontiguousarray(tactile)),
                        hand=torch.from_numpy(np.ascontiguousarray(hand)), hand_names=hand_names,
                        episode_index=np.asarray(frames["episode_index"], np.int64),
                        frame_index=np.asarray(frames["frame_index"], np.int64),
                        task_index=np.asarray(frames["task_index"], np.int64),
                        bounds=bounds, tasks=_task_names(root), episode_ids=ids)
