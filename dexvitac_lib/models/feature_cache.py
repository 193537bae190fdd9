"""Frozen visual features of every frame of an export, computed once and kept beside the dataset.

:func:`cached_visual_features` returns a (total_frames, dim) float32 tensor whose row i is the
feature of the dataset's frame with global ``index`` i. The first call encodes the video and
writes ``<cache_dir>/visual-<encoder fingerprint>-<dataset fingerprint>.safetensors`` (default
``cache_dir``: ``<dataset>/cache``); later calls read it. The file also records both
fingerprints, the encoder name and the shape; a file whose record does not match the encoder
and dataset asked for (another encoder, a re-exported dataset, a truncated write) is refused
with its name, never silently reused.

The dataset fingerprint hashes meta/info.json, the episode table (lengths, data and video
offsets) and the sizes of the data and video files, so a re-export with other frames changes it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from dexvitac_lib.dataset.export import IMAGE_KEY, INFO_PATH
from dexvitac_lib.dataset.loader import read_episodes, read_info, read_video_frames
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.vision import VisualEncoder

CACHE_DIR = "cache"
EPISODE_FIELDS = ("episode_index", "length", "dataset_from_index", "dataset_to_index")


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 (16 hex digits) of an export's info.json, episode table and data/video file sizes."""
    root = Path(root)
    read_info(root)  # refuses an incomplete export
    h = hashlib.sha256((root / INFO_PATH).read_bytes())
    for ep in read_episodes(root):
        h.update(json.dumps({k: v for k, v in ep.items() if k in EPISODE_FIELDS or k.startswith("videos/")},
                            sort_keys=True, default=str).encode())
    for sub in ("data", "videos"):
        for f in sorted((root / sub).rglob("*")):
            if f.is_file():
                h.update(f"{f.relative_to(root)}:{f.stat().st_size}".encode())
    return h.hexdigest()[:16]


def cache_path(dataset_root: str | Path, encoder: VisualEncoder, cache_dir: str | Path | None = None, *,
               fingerprints: tuple[str, str] | None = None) -> Path:
    """Where :func:`cached_visual_features` keeps this encoder's features of this dataset.

    fingerprints: (encoder, dataset) when already computed (hashing CLIP's weights takes ~1 s).
    """
    folder = Path(cache_dir) if cache_dir is not None else Path(dataset_root) / CACHE_DIR
    enc_fp, data_fp = fingerprints or (encoder.fingerprint, dataset_fingerprint(dataset_root))
    return folder / f"visual-{encoder.name}-{enc_fp}-{data_fp}.safetensors"


def _read_cache(path: Path, expect: dict[str, str]) -> torch.Tensor:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            feats = f.get_tensor("features")
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable visual feature cache ({exc}); delete it to recompute") from None
    wrong = {k: (meta.get(k), v) for k, v in expect.items() if meta.get(k) != v}
    if wrong:
        k, (got, want) = next(iter(wrong.items()))
        raise ConfigError(f"{path}: stale visual feature cache ({k} is {got!r}, expected {want!r}); delete it to recompute")
    if tuple(feats.shape) != (int(expect["total_frames"]), int(expect["dim"])):
        raise ConfigError(f"{path}: visual feature cache holds {tuple(feats.shape)}, expected "
                          f"({expect['total_frames']}, {expect['dim']}); delete it to recompute")
    return feats


def cached_visual_features(dataset_root: str | Path, encoder: VisualEncoder, *, batch_size: int = 64,
                           progress: bool = True, cache_dir: str | Path | None = None) -> torch.Tensor:
    """(total_frames, encoder.dim) float32 features, row = global frame ``index``; cached on disk.

    Args:
        dataset_root: a LeRobot v3.0 export with ``observation.images.fisheye``.
        encoder: a frozen :class:`~dexvitac_lib.models.vision.VisualEncoder`.
        batch_size: frames per encoder call. progress: a tqdm bar while encoding.
        cache_dir: where the cache file lives (default ``<dataset_root>/cache``; pass another
            folder for a read-only dataset).
    Raises:
        ConfigError: no fisheye feature; a stale or corrupt cache file (named).
    """
    from safetensors.torch import save_file
    from tqdm.auto import tqdm

    root = Path(dataset_root)
    info = read_info(root)
    if IMAGE_KEY not in info["features"]:
        raise ConfigError(f"{root / INFO_PATH}: the dataset has no '{IMAGE_KEY}' feature to encode")
    fps = (encoder.fingerprint, dataset_fingerprint(root))
    path = cache_path(root, encoder, cache_dir, fingerprints=fps)
    expect = {"encoder": encoder.name, "encoder_fingerprint": fps[0], "dataset_fingerprint": fps[1],
              "total_frames": str(info["total_frames"]), "dim": str(encoder.dim)}
    if path.exists():
        return _read_cache(path, expect)
    images = read_video_frames(root, info, read_episodes(root))
    device = next(encoder.parameters()).device
    out = torch.zeros(len(images), encoder.dim)
    for s in tqdm(range(0, len(images), batch_size), desc=f"encode {encoder.name}", unit="batch", disable=not progress):
        out[s:s + batch_size] = encoder.encode(torch.from_numpy(images[s:s + batch_size]).to(device), batch_size)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({"features": out.contiguous()}, str(tmp), metadata=expect)
    tmp.replace(path)
    return out
