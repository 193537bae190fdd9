"""A torch Dataset over a LeRobotDataset v3.0 export: observation at t, action chunk t..t+H-1.

:class:`ChunkDataset` reads an export written by :mod:`dexvitac_lib.dataset.export` (or any
v3.0 dataset with the same features) with pyarrow and PyAV - no lerobot needed - and gives
per item (LeRobot's naming), raw values in physical units::

    observation.images.fisheye   (3, H, W) float32 in [0, 1] (absent with a feature cache)
    observation.images.fisheye.features  (D,) float32, from the frozen encoder (with a cache)
    observation.tactile          (5, 8, 16) float32 N
    observation.glove            (19,) float32 deg
    observation.state            (S,) float32 rad
    action                       (H, A) float32; frames past the episode's end repeat its
                                 last action and are flagged in
    action_is_pad                (H,) bool
    episode_index, frame_index, index, task_index (int64), timestamp (float32 s)

It streams: the non-video features are memory-mapped arrays decoded once from the
parquet files (:func:`frame_arrays`), the video is decoded on request a few frames at a
time with a bounded cache (:class:`VideoFrames`), so memory stays flat in the number of
episodes. Normalisation belongs to the policy: :class:`~dexvitac_lib.dataset.normalize.Normalizer`
built from ``meta/stats.json`` (``LoaderConfig(normalize=True)`` applies the same one here).
:func:`split_episodes` draws a seeded, episode-level train/validation split, so no
validation frame shares an episode with a training frame. :class:`FeatureCache` runs a
frozen visual encoder once per (episode, frame) and keeps the result (in memory, and on
disk if asked), not once per epoch.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pyarrow.parquet as pq
import torch
import torch.utils.data

from dexvitac_lib.dataset.export import INFO_PATH, STATS_PATH, VIDEO_PATH, check_complete
from dexvitac_lib.io.features import IMAGE_KEY
from dexvitac_lib.dataset.normalize import NORM_EPS, Normalizer  # noqa: F401 - NORM_EPS re-exported
from dexvitac_lib.errors import ConfigError, RecordingError

FRAME_KEYS = ("episode_index", "frame_index", "index", "task_index", "timestamp")


# =========================================================================== reading
def read_info(root: str | Path) -> dict[str, Any]:
    """meta/info.json of a complete export (RecordingError for an interrupted one)."""
    root = check_complete(root)
    return json.loads((root / INFO_PATH).read_text())


def read_stats(root: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """meta/stats.json as numpy arrays."""
    path = Path(root) / STATS_PATH
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"stats unreadable ({exc})") from None
    return {k: {s: np.asarray(v, np.float64) for s, v in d.items()} for k, d in doc.items()}


def read_episodes(root: str | Path) -> list[dict[str, Any]]:
    """The per-episode rows of meta/episodes (every file), sorted by episode_index."""
    files = sorted((Path(root) / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise RecordingError(Path(root) / "meta" / "episodes", "no episode metadata")
    cols = None
    rows: list[dict[str, Any]] = []
    for f in files:
        t = pq.read_table(f)
        cols = [c for c in t.column_names if not c.startswith("stats/")]
        rows.extend(t.select(cols).to_pylist())
    return sorted(rows, key=lambda r: r["episode_index"])


def _column_array(col, shape: Sequence[int]) -> np.ndarray:
    """An arrow column of (nested) lists or scalars -> (N, *shape) numpy array."""
    import pyarrow as pa

    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    n = len(arr)
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    out = arr.to_numpy(zero_copy_only=False)
    return out.reshape(n) if list(shape) == [1] else out.reshape(n, *shape)


def read_frames(root: str | Path, info: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Every non-video feature of every frame, in ``index`` order: key -> (N, *shape)."""
    root = Path(root)
    info = info or read_info(root)
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise RecordingError(root / "data", "no data files")
    keys = [k for k, f in info["features"].items() if f["dtype"] not in ("video", "image")]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for f in files:
        t = pq.read_table(f, columns=keys)
        for k in keys:
            parts[k].append(_column_array(t.column(k), info["features"][k]["shape"]))
    out = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.argsort(out["index"], kind="stable")
    if not np.array_equal(out["index"][order], np.arange(len(order))):
        raise RecordingError(root / "data", "frame 'index' column is not 0..N-1")
    return {k: v[order] for k, v in out.items()}


# =========================================================================== streaming
def default_cache_dir(root: str | Path) -> Path:
    """Where the decoded-arrays file of the dataset ``root`` goes: ``DEXVITAC_CACHE_DIR``
    if set, else ``.dexvitac_cache/`` beside the dataset folder."""
    env = os.environ.get("DEXVITAC_CACHE_DIR")
    return Path(env).expanduser() if env else Path(root).resolve().parent / ".dexvitac_cache"


def _cache_key(root: Path) -> str:
    """Changes when the dataset changes: its info.json and the name, size and mtime of its data files."""
    h = hashlib.sha256(str(root.resolve()).encode() + (root / INFO_PATH).read_bytes())
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        st = f.stat()
        h.update(f"{f.relative_to(root).as_posix()}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def frame_arrays(root: str | Path, info: dict[str, Any] | None = None, cache_dir: str | Path | None = None,
                 progress: bool = True) -> dict[str, np.ndarray]:
    """Every non-video feature as a read-only memory-mapped (N, *shape) array, in ``index`` order.

    Built once per dataset version into ``cache_dir`` (default :func:`default_cache_dir`),
    one data file at a time (so memory stays that of one file), and reused: a process
    only holds the pages it reads, whatever the number of episodes.
    """
    root = Path(root)
    info = info or read_info(root)
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir(root)
    key = _cache_key(root)
    folder = base / f"{root.name}-{key}"
    keys = [k for k, f in info["features"].items() if f["dtype"] not in ("video", "image")]
    if not (folder / "_COMPLETE").exists():
        _build_frame_arrays(root, info, keys, folder, progress)
        for old in base.glob(f"{root.name}-*"):  # earlier versions of this dataset
            if old != folder and len(old.name) == len(folder.name) and old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
    return {k: np.load(folder / f"{k}.npy", mmap_mode="r") for k in keys}


def _build_frame_arrays(root: Path, info: dict[str, Any], keys: list[str], folder: Path, progress: bool) -> None:
    from tqdm.auto import tqdm

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise RecordingError(root / "data", "no data files")
    n = int(info["total_frames"])
    tmp = folder.with_name(folder.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        out = {}
        for k in keys:
            shape = info["features"][k]["shape"]
            shape = () if list(shape) == [1] else tuple(shape)
            sample = pq.read_table(files[0], columns=[k]).slice(0, 1)
            dtype = _column_array(sample.column(k), info["features"][k]["shape"]).dtype
            out[k] = np.lib.format.open_memmap(tmp / f"{k}.npy", "w+", dtype, (n, *shape))
        seen = np.zeros(n, bool)
        with tqdm(total=n, desc="loader: decode frame arrays (once)", unit="frame", disable=not progress) as bar:
            for f in files:
                t = pq.read_table(f, columns=keys)
                index = _column_array(t.column("index"), [1]).astype(np.int64)
                if index.size and (index.min() < 0 or index.max() >= n or seen[index].any()):
                    raise RecordingError(f, f"frame 'index' values outside 0..{n - 1} or repeated")
                seen[index] = True
                for k in keys:
                    out[k][index] = _column_array(t.column(k), info["features"][k]["shape"])
                bar.update(len(index))
        if not seen.all():
            raise RecordingError(root / "data", f"frame 'index' column is not 0..{n - 1} ({int((~seen).sum())} missing)")
        for arr in out.values():
            arr.flush()
        del out
        (tmp / "_COMPLETE").write_text("ok\n")
        shutil.rmtree(folder, ignore_errors=True)
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class VideoFrames:
    """The frames of one MP4, decoded a chunk of ``chunk_frames`` at a time on request and
    kept in an LRU cache of at most ``max_chunks`` chunks (memory bounded by
    ``chunk_frames * max_chunks`` frames, whatever the video's length).

    Frame k is the one at pts-time k / fps. A container is opened per process, so the
    object can be handed to DataLoader workers.
    """

    def __init__(self, path: str | Path, chunk_frames: int = 8, max_chunks: int = 16) -> None:
        if chunk_frames < 1 or max_chunks < 1:
            raise ConfigError(f"VideoFrames: chunk_frames and max_chunks must be >= 1, got {chunk_frames}, {max_chunks}")
        self.path = Path(path)
        self.chunk_frames = int(chunk_frames)
        self.max_chunks = int(max_chunks)
        self._chunks: OrderedDict[int, np.ndarray] = OrderedDict()
        self._container = None
        self._pid = None
        self.decoded = 0  # frames decoded so far (for accounting)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_container": None, "_pid": None, "_chunks": OrderedDict()}

    def _open(self):
        import av

        if self._container is None or self._pid != os.getpid():
            try:
                self._container = av.open(str(self.path))
            except (OSError, av.error.FFmpegError) as exc:
                raise RecordingError(self.path, f"video unreadable ({exc})", stream="camera") from None
            self._pid = os.getpid()
            s = self._container.streams.video[0]
            self._fps = float(s.average_rate or s.guessed_rate)
        return self._container

    def close(self) -> None:
        if self._container is not None and self._pid == os.getpid():
            self._container.close()
        self._container = None
        self._chunks.clear()

    def _decode_chunk(self, c: int) -> np.ndarray:
        import av

        container = self._open()
        s = container.streams.video[0]
        first, last = c * self.chunk_frames, (c + 1) * self.chunk_frames
        frames: dict[int, np.ndarray] = {}
        try:
            container.seek(int(first / self._fps / s.time_base), stream=s, backward=True, any_frame=False)
            for fr in container.decode(s):
                k = int(round(float(fr.pts * s.time_base) * self._fps))
                if k >= last:
                    break
                if k >= first:
                    frames[k] = fr.to_ndarray(format="rgb24")
                    self.decoded += 1
        except av.error.FFmpegError as exc:
            raise RecordingError(self.path, f"video undecodable near frame {first} ({exc})", stream="camera") from None
        if first not in frames:
            raise RecordingError(self.path, f"video frame {first} missing", stream="camera")
        n = max(frames) - first + 1
        missing = [k for k in range(first, first + n) if k not in frames]
        if missing:
            raise RecordingError(self.path, f"video frames missing (first: {missing[0]})", stream="camera")
        return np.stack([frames[k] for k in range(first, first + n)])

    def frame(self, k: int) -> np.ndarray:
        """Frame ``k`` as (H, W, 3) uint8 RGB (a view into the cached chunk: do not modify)."""
        c, j = divmod(int(k), self.chunk_frames)
        chunk = self._chunks.get(c)
        if chunk is None:
            chunk = self._decode_chunk(c)
            self._chunks[c] = chunk
            while len(self._chunks) > self.max_chunks:
                self._chunks.popitem(last=False)
        else:
            self._chunks.move_to_end(c)
        if j >= len(chunk):
            raise RecordingError(self.path, f"video frame {k} missing (the video ends at {c * self.chunk_frames + len(chunk)})",
                                 stream="camera")
        return chunk[j]


def read_video_frames(root: str | Path, info: dict[str, Any], episodes: list[dict[str, Any]],
                      key: str = IMAGE_KEY) -> np.ndarray:
    """(total_frames, H, W, 3) uint8: every dataset frame's image in ``index`` order, decoded
    sequentially through :class:`VideoFrames`. All in memory: for one-off passes over a whole
    dataset (the visual feature cache, the visual anchor's self-supervision); training reads
    frames through :class:`ChunkDataset`, whose memory stays bounded."""
    root = Path(root)
    fps = info["fps"]
    h, w, _ = info["features"][key]["shape"]
    out = np.zeros((info["total_frames"], h, w, 3), np.uint8)
    videos: dict[tuple[int, int], VideoFrames] = {}
    for ep in episodes:
        f = (ep[f"videos/{key}/chunk_index"], ep[f"videos/{key}/file_index"])
        if f not in videos:
            videos[f] = VideoFrames(root / VIDEO_PATH.format(video_key=key, chunk_index=f[0], file_index=f[1]),
                                    chunk_frames=256, max_chunks=1)
        first = int(round(ep[f"videos/{key}/from_timestamp"] * fps))
        for j in range(ep["length"]):
            out[ep["dataset_from_index"] + j] = videos[f].frame(first + j)
    for v in videos.values():
        v.close()
    return out


# =========================================================================== split
def split_episodes(episode_indices: Sequence[int], val_fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """A seeded episode-level (train, validation) split.

    At least one validation episode when there are two or more episodes and
    ``val_fraction > 0``; at least one training episode always.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    eps = np.array(sorted(episode_indices), np.int64)
    n_val = 0 if len(eps) < 2 or val_fraction == 0 else min(max(1, int(round(val_fraction * len(eps)))), len(eps) - 1)
    perm = np.random.default_rng(seed).permutation(eps)
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


# =========================================================================== cache
class FeatureCache:
    """Frozen visual-encoder features keyed by (episode_index, frame_index).

    ``encoder`` maps a (B, 3, H, W) float32 batch (the images as the loader gives them) to (B, D); it runs
    in ``torch.no_grad`` on ``device`` (default :func:`dexvitac_lib.device.torch_device`).
    Each frame is encoded once: later requests read the cache. ``path`` (optional) is a
    ``.pt`` file the cache is loaded from and saved to, tagged with ``name`` (change the
    name when the encoder changes).
    """

    def __init__(self, encoder: Callable, *, name: str = "encoder", batch_size: int = 64, device=None,
                 path: str | Path | None = None) -> None:
        from dexvitac_lib.device import torch_device

        if batch_size < 1:
            raise ConfigError(f"FeatureCache: batch_size must be >= 1, got {batch_size}")
        self.encoder = encoder
        self.name = name
        self.batch_size = int(batch_size)
        self.device = torch.device(device) if device is not None else torch_device()
        self.path = Path(path) if path is not None else None
        self._store: dict[tuple[int, int], Any] = {}
        self.encoded = 0  # frames run through the encoder by this cache (for accounting)
        if self.path is not None and self.path.exists():
            doc = torch.load(self.path, map_location="cpu", weights_only=True)
            if doc.get("name") != name:
                raise ConfigError(f"feature cache {self.path} belongs to encoder {doc.get('name')!r}, not {name!r}")
            self._store = {(int(e), int(f)): v for (e, f), v in zip(doc["keys"].tolist(), doc["features"])}

    def __len__(self) -> int:
        return len(self._store)

    def __contains__(self, key: tuple[int, int]) -> bool:
        return key in self._store

    def encode(self, keys: Sequence[tuple[int, int]], images) -> None:
        """Encode the (B,3,H,W) ``images`` of ``keys`` not cached yet, in batches."""
        todo = [i for i, k in enumerate(keys) if k not in self._store]
        for s in range(0, len(todo), self.batch_size):
            sel = todo[s:s + self.batch_size]
            batch = torch.as_tensor(np.asarray(images[sel]) if not torch.is_tensor(images) else images[sel])
            with torch.no_grad():
                feats = self.encoder(batch.to(self.device)).detach().to("cpu", torch.float32)
            for i, f in zip(sel, feats):
                self._store[tuple(keys[i])] = f
            self.encoded += len(sel)

    def get(self, key: tuple[int, int], image=None):
        """The feature of one frame; ``image`` (3,H,W) is encoded if it is not cached."""
        if key not in self._store:
            if image is None:
                raise KeyError(f"frame {key} not in the feature cache")
            self.encode([key], image[None])
        return self._store[key]

    def save(self) -> Path:
        if self.path is None:
            raise ConfigError("FeatureCache has no path to save to")
        keys = sorted(self._store)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        torch.save({"name": self.name, "keys": torch.tensor(keys, dtype=torch.int64).reshape(-1, 2),
                    "features": torch.stack([self._store[k] for k in keys]) if keys else torch.zeros(0)}, tmp)
        tmp.replace(self.path)
        return self.path


# =========================================================================== dataset
@dataclass(frozen=True)
class LoaderConfig:
    """ChunkDataset settings.

    horizon: action chunk length H (frames). split: "train", "val" or "all".
    val_fraction / seed: the episode-level split. normalize: apply meta/stats.json
    through :class:`~dexvitac_lib.dataset.normalize.Normalizer` (default off: the policy
    normalises, see that module). images: load the fisheye frames (False: no decoding).
    cache_dir: where the memory-mapped frame arrays are built (default
    :func:`default_cache_dir`). video_chunk_frames / video_cache_chunks: frames decoded
    per video seek, and how many such chunks each video keeps (the memory bound of the
    images). progress: a tqdm bar while the frame arrays are built (first use only).
    """

    horizon: int = 50
    split: str = "train"
    val_fraction: float = 0.2
    seed: int = 0
    normalize: bool = False
    images: bool = True
    cache_dir: str | None = None
    video_chunk_frames: int = 8
    video_cache_chunks: int = 16
    progress: bool = True

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ConfigError(f"LoaderConfig: horizon must be >= 1, got {self.horizon}")
        if self.split not in ("train", "val", "all"):
            raise ConfigError(f"LoaderConfig: split must be train, val or all, got {self.split!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"LoaderConfig: val_fraction must lie in [0, 1), got {self.val_fraction}")
        if self.video_chunk_frames < 1 or self.video_cache_chunks < 1:
            raise ConfigError("LoaderConfig: video_chunk_frames and video_cache_chunks must be >= 1")


class ChunkDataset(torch.utils.data.Dataset):
    """torch Dataset of (observation at t, action chunk t..t+H-1, padding mask), streamed.

    Non-video features are read from memory-mapped arrays (:func:`frame_arrays`, built
    once); video frames are decoded on request a chunk at a time (:class:`VideoFrames`).
    Nothing is loaded per episode up front, so memory does not grow with the dataset.

    Args:
        root: the export folder. config: :class:`LoaderConfig`. feature_cache: a
        :class:`FeatureCache`; the item then holds the frame's encoder feature instead of
        the image (call :meth:`warm_cache` once, before a multi-worker DataLoader, so the
        workers share the filled cache).
    """

    def __init__(self, root: str | Path, config: LoaderConfig | None = None, feature_cache: FeatureCache | None = None):
        self.root = Path(root)
        self.config = cfg = config or LoaderConfig()
        self.info = read_info(self.root)
        self.features = self.info["features"]
        self.fps = self.info["fps"]
        self.stats = read_stats(self.root)
        self.normalizer = Normalizer.from_stats({k: {s: v.tolist() for s, v in d.items()} for k, d in self.stats.items()})
        self.episodes = read_episodes(self.root)
        train, val = split_episodes([e["episode_index"] for e in self.episodes], cfg.val_fraction, cfg.seed)
        self.split_episodes = {"train": train, "val": val, "all": sorted(train + val)}[cfg.split]
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.array_keys = [k for k, f in self.features.items() if f["dtype"] not in ("video", "image") and k not in FRAME_KEYS]
        self._arrays = frame_arrays(self.root, self.info, cfg.cache_dir, cfg.progress)
        # per episode, in dataset order: first and end global index, video file and first frame in it
        eps = sorted(self.episodes, key=lambda e: e["dataset_from_index"])
        self._ep_from = np.array([e["dataset_from_index"] for e in eps], np.int64)
        self._ep_to = np.array([e["dataset_to_index"] for e in eps], np.int64)
        self._videos: dict[str, dict[tuple[int, int], VideoFrames]] = {}
        self._video_of: dict[str, list[tuple[tuple[int, int], int]]] = {}
        if cfg.images:
            for key in self.video_keys:
                files = {}
                where = []
                for e in eps:
                    f = (int(e[f"videos/{key}/chunk_index"]), int(e[f"videos/{key}/file_index"]))
                    if f not in files:
                        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=f[0], file_index=f[1])
                        if not path.exists():
                            raise RecordingError(path, f"video of episode {e['episode_index']} missing", stream="camera")
                        files[f] = VideoFrames(path, cfg.video_chunk_frames, cfg.video_cache_chunks)
                    where.append((f, int(round(e[f"videos/{key}/from_timestamp"] * self.fps))))
                self._videos[key], self._video_of[key] = files, where
        self.feature_cache = feature_cache
        bounds = {e["episode_index"]: (e["dataset_from_index"], e["dataset_to_index"]) for e in self.episodes}
        self._split_from = np.array([bounds[e][0] for e in self.split_episodes], np.int64)
        self._split_cum = np.cumsum([0] + [bounds[e][1] - bounds[e][0] for e in self.split_episodes]).astype(np.int64)

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers get the paths, not the data: the memory maps are reopened there
        return {**self.__dict__, "_arrays": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._arrays = frame_arrays(self.root, self.info, self.config.cache_dir, progress=False)

    # ------------------------------------------------------------------ indexing
    @property
    def indices(self) -> np.ndarray:
        """(len(self),) int64: the global frame index of every item (built on request)."""
        parts = [np.arange(a, a + n) for a, n in zip(self._split_from, np.diff(self._split_cum))]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def _global(self, i: int) -> int:
        j = int(np.searchsorted(self._split_cum, i, side="right")) - 1
        return int(self._split_from[j] + (i - self._split_cum[j]))

    def _episode_pos(self, g: int) -> int:
        return int(np.searchsorted(self._ep_from, g, side="right")) - 1

    def _image(self, key: str, g: int) -> np.ndarray:
        """(H, W, 3) uint8 frame of global index ``g``."""
        e = self._episode_pos(g)
        f, first = self._video_of[key][e]
        return self._videos[key][f].frame(first + g - int(self._ep_from[e]))

    # ------------------------------------------------------------------ normalisation
    def _images01(self, key: str, idx) -> torch.Tensor:
        img = torch.from_numpy(np.stack([self._image(key, int(g)) for g in idx])).permute(0, 3, 1, 2)
        return img.to(torch.float32) / 255.0

    def image_tensor(self, key: str, idx) -> torch.Tensor:
        """(B, 3, H, W) float32 images in [0, 1] (normalised if configured) for global indices ``idx``."""
        img = self._images01(key, idx)
        return self.normalizer.normalize_value(key, img) if self.config.normalize else img

    def unnormalize(self, key: str, x):
        """Inverse of the configured normalisation of feature ``key`` (identity when off)."""
        return self.normalizer.unnormalize(key, x) if self.config.normalize else x

    # ------------------------------------------------------------------ cache
    def warm_cache(self, batch_size: int | None = None) -> int:
        """Encode every frame of this split not in the feature cache yet; returns how many."""
        if self.feature_cache is None or not self.video_keys or not self._videos:
            return 0
        key = self.video_keys[0]
        ep, fr = self._arrays["episode_index"], self._arrays["frame_index"]
        todo = [int(g) for g in self.indices if (int(ep[g]), int(fr[g])) not in self.feature_cache]
        step = batch_size or self.feature_cache.batch_size
        for s in range(0, len(todo), step):
            sel = todo[s:s + step]
            self.feature_cache.encode([(int(ep[g]), int(fr[g])) for g in sel], self.image_tensor(key, sel))
        return len(todo)

    # ------------------------------------------------------------------ items
    def _chunk(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        end = int(self._ep_to[self._episode_pos(g)])
        steps = np.arange(g, g + self.config.horizon)
        return np.minimum(steps, end - 1), steps >= end

    def raw(self, i: int) -> dict[str, np.ndarray]:
        """Item ``i`` in physical units, unnormalised (images (H, W, 3) uint8): for plots."""
        g = self._global(i)
        chunk, pad = self._chunk(g)
        out = {k: np.array(self._arrays[k][g]) for k in (*FRAME_KEYS, *self.array_keys)}
        out["action"] = np.array(self._arrays["action"][chunk])
        out["action_is_pad"] = pad
        out.update({k: np.array(self._image(k, g)) for k in self._videos})
        return out

    def __len__(self) -> int:
        return int(self._split_cum[-1])

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        g = self._global(i % len(self))
        chunk, pad = self._chunk(g)
        item: dict[str, Any] = {k: torch.as_tensor(np.array(self._arrays[k][g])) for k in FRAME_KEYS}
        for k in self.array_keys:
            item[k] = torch.from_numpy(np.array(self._arrays[k][chunk] if k == "action" else self._arrays[k][g], np.float32))
        item["action_is_pad"] = torch.from_numpy(pad)
        for key in self._videos:
            if self.feature_cache is not None:
                ek = (int(item["episode_index"]), int(item["frame_index"]))
                image = None if ek in self.feature_cache else self.image_tensor(key, [g])[0]
                item[f"{key}.features"] = self.feature_cache.get(ek, image)
            else:
                item[key] = self._images01(key, [g])[0]
        return self.normalizer.normalize(item) if self.config.normalize else item
