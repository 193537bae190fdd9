"""Export processed episodes as a LeRobotDataset v3.0 (no runtime dependency on lerobot).

Input: a *processed* folder, as :mod:`dexvitac_lib.pipeline` writes it::

    PROCESSED/process.json            {"session_dir": ..., "robot": ...} (the pointer to the session)
    PROCESSED/aligned/<episode_id>/   aligned.parquet, sync_report.json (+ session_report.json: the gate)
    PROCESSED/denoised/<episode_id>/  denoised.npz (force (N,5,8,16) N, in anchor order)
    PROCESSED/retargeted/<episode_id>/retargeted.parquet (t_anchor_ns, hand_*, ee_*, arm_j*)

Only the episodes in the alignment report's ``done`` (aligned *and* passing the
quality gate) are exported. One dataset frame per tactile anchor (60 Hz).

Output (the v3.0 layout; keys as LeRobot's ``datasets/utils.py`` and ``lerobot_dataset.py``
write them)::

    meta/info.json                   codebase_version "v3.0", fps, features, totals, paths
    meta/stats.json                  per feature min / max / mean / std / count (images: per
                                     channel, shape (3,1,1), in [0, 1])
    meta/tasks.parquet               index: task string, column task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode (lengths, data and video
                                     offsets, per-episode stats as stats/<feature>/<stat>)
    meta/dexvitac.json               provenance: session, episode ids and outcomes, frames filled
    data/chunk-000/file-000.parquet  every frame of every episode
    videos/observation.images.fisheye/chunk-000/file-000.mp4   all episodes, concatenated

Features (per frame):
    observation.images.fisheye  video (H, W, 3) uint8, the fisheye camera frame matched to the anchor
    observation.tactile         float32 (5, 8, 16) N, denoised taxel forces
    observation.glove           float32 (19,) deg, ``streams.STRETCH_SPREAD``
    observation.state           float32 (N_arm + N_hand,) rad: robot arm joints + hand actuators
    action                      float32 (7 + N_hand,): end-effector pose (x, y, z m; qx, qy, qz, qw,
                                base frame) + the hand actuators (rad), the retargeted target at t
                                (N_hand from the robot's definition: Inspire 6, Allegro 16; the
                                names are in info.json's ``features``)
    action.force_target         float32 (5,): a target normal force per pad
                                (N, thumb..little): the human's denoised tactile summed per pad
                                (the force-target layout of ``sim.env``; info.json lists both)
    timestamp (frame_index / fps, s), frame_index, episode_index, index, task_index.
    observation.environment_state  float32 (5*8*16 + 6,), only with ``environment_state=True``:
                                the denoised taxel forces (N, finger-row-col order) then the hand
                                actuators (rad), flat - the one vector LeRobot's own policies
                                (ACT, Diffusion) read besides the state and the images, so they see touch.

An anchor without a camera or glove match (``<NA>`` in aligned.parquet) takes the nearest
earlier matched message (the first matched one at the start of an episode); the counts
go into ``meta/dexvitac.json``.

Where the work runs: each episode is prepared by one job on the executor
(:mod:`dexvitac_lib.parallel`, :func:`prepare_episode`): it loads and validates the episode,
decodes its camera frames, computes its stats and stages its decoded frames and table in
the temporary folder (on the target's file system, which every node must see); only a small
report comes back. This process then writes the one video and the tables in session order,
so the dataset is the same byte for byte whatever the executor. A local pool's workers are
spawned, not forked, so they share no state with this process (see :func:`export_lerobot`).

Safety: the target may not lie inside the session or a stage folder, nor contain the
processed folder; task names and episode ids with ``..`` or path separators are refused; a
NaN in any feature is refused naming the episode and the frame; the dataset is written in
a temporary folder beside the target, marked in progress, and renamed at the very end,
so an interrupted export is never mistaken for a dataset (:func:`check_complete`).
"""
from __future__ import annotations

import json
import os
import shutil
from fractions import Fraction
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, TypedDict

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from dexvitac_lib.errors import ConfigError, DexViTacError, RecordingError
from dexvitac_lib.io.features import (ACTION_LAYOUTS, EE_COLUMNS, ENV_STATE_KEY, FORCE_TARGET_COLUMNS, FORCE_TARGET_KEY, IMAGE_KEY)
from dexvitac_lib.parallel import Executor, WorkerLost, iter_episodes
from dexvitac_lib.reports import StageReport
from dexvitac_lib.safety import check_owned
from dexvitac_lib.io.streams import STRETCH_SPREAD, TACTILE_FRAME_HZ, TACTILE_SHAPE, stretch_spread
from dexvitac_lib.process.layout import POINTER_FILE, ProcessedLayout, _read_json, processed_layout
from dexvitac_lib.process import aligned

CODEBASE_VERSION = "v3.0"
FPS = int(round(TACTILE_FRAME_HZ))
CHUNKS_SIZE = 1000  # files per chunk (LeRobot's default)
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
PROVENANCE_PATH = "meta/dexvitac.json"
IN_PROGRESS_FILE = "EXPORT_IN_PROGRESS"
"""Present only while an export is being written; :func:`check_complete` refuses it."""
PARTIAL_SUFFIX = ".partial"

RETARGETED_FILE = "retargeted.parquet"
STATS_KEYS = ("min", "max", "mean", "std", "count")


@dataclass(frozen=True)
class VideoConfig:
    """How the fisheye frames are encoded (PyAV / FFmpeg).

    codec: an FFmpeg encoder; ``libx264`` (H.264) decodes with LeRobot's torchcodec and
    PyAV back ends alike. crf: constant rate factor (lower = better, 0 = lossless for
    x264). gop: keyframe interval in frames (LeRobot uses 2, for fast random access).
    pix_fmt: ``yuv420p`` (every decoder has it). preset: x264 speed preset.
    """

    codec: str = "libx264"
    crf: int = 18
    gop: int = 2
    pix_fmt: str = "yuv420p"
    preset: str = "veryfast"

    def __post_init__(self) -> None:
        if not 0 <= self.crf <= 63 or self.gop < 1:
            raise ConfigError(f"VideoConfig: crf must lie in 0..63 and gop >= 1, got crf={self.crf}, gop={self.gop}")
        try:
            import av

            av.codec.Codec(self.codec, "w")
        except Exception as exc:  # ImportError or an FFmpeg without this encoder
            raise ConfigError(f"VideoConfig: video encoder '{self.codec}' unavailable ({exc})") from None

    @property
    def codec_name(self) -> str:
        """The codec as info.json names it (the decoder's name: h264, av1, hevc...)."""
        return {"libx264": "h264", "libsvtav1": "av1", "libx265": "hevc", "libaom-av1": "av1"}.get(self.codec, self.codec)


def robot_hand_columns(layout: ProcessedLayout) -> tuple[str, ...]:
    """The ``hand_*`` columns of the processed folder's robot, from the robot's definition
    (``retarget.stage.hand_columns``); RecordingError when process.json names no robot."""
    if not layout.robot:
        raise RecordingError(layout.root / POINTER_FILE, "names no robot: which embodiment was retargeted?")
    from dexvitac_lib.retarget.stage import hand_columns

    return hand_columns(layout.robot)


def check_name(name: str, what: str) -> str:
    """Refuse a name that could escape a folder (``..``, path separators, NUL, empty)."""
    bad = not name or name in (".", "..") or ".." in name or "/" in name or "\\" in name or "\0" in name
    if bad or (os.altsep and os.altsep in name):
        raise ConfigError(f"{what} {name!r} is not a safe name (no '..', path separators or NUL allowed)")
    return name


@dataclass
class EpisodeFrames:
    """One episode ready for export (N frames).

    Attributes: episode_id, task; outcome (the demonstration's, from session.json); tactile (N,5,8,16) float32 N; glove (N,19) float32 deg;
    state (N,S) float32 rad; action (N,A) float32; jpeg (N,) object array of bytes;
    filled: stream -> anchors whose message was borrowed from a neighbour;
    state_names: the S names of ``state`` (arm_j1..arm_jN, then the hand actuators);
    action_names: the A names of ``action`` (EE_COLUMNS, then the hand actuators).
    """

    episode_id: str
    task: str
    tactile: np.ndarray
    glove: np.ndarray
    state: np.ndarray
    action: np.ndarray
    jpeg: np.ndarray
    filled: dict[str, int] = field(default_factory=dict)
    state_names: list[str] = field(default_factory=list)
    outcome: str | None = None
    action_names: list[str] = field(default_factory=list)
    force_target: np.ndarray | None = None  # (N, 5) float32: per-pad target normal force, N
    environment_state: np.ndarray | None = None

    @property
    def hand_names(self) -> list[str]:
        """The hand actuators' column names (the action after the end-effector pose)."""
        return list(self.action_names[len(EE_COLUMNS):])

    def add_environment_state(self) -> None:
        """Fill ``environment_state`` (N, 5*8*16 + N_hand): flat tactile (N) + hand actuators (rad)."""
        hand = [self.state_names.index(c) for c in self.hand_names]
        self.environment_state = np.concatenate([self.tactile.reshape(len(self), -1), self.state[:, hand]],
                                                axis=1).astype(np.float32)

    def __len__(self) -> int:
        return int(self.tactile.shape[0])

    def features(self) -> dict[str, np.ndarray]:
        out = {"observation.tactile": self.tactile, "observation.glove": self.glove,
               "observation.state": self.state, "action": self.action}
        if self.force_target is not None:
            out[FORCE_TARGET_KEY] = self.force_target
        if self.environment_state is not None:
            out[ENV_STATE_KEY] = self.environment_state
        return out


def _fill_index(col: pd.Series, path: Path, stream: str) -> tuple[np.ndarray, int]:
    """Message positions with <NA> replaced by the previous match (the next one at the start)."""
    missing = int(col.isna().sum())
    if missing == len(col):
        raise RecordingError(path, "no anchor has a matched message", stream=stream)
    filled = col.astype("Float64").ffill().bfill()
    return filled.to_numpy(np.int64), missing


def load_episode_frames(layout: ProcessedLayout, episode_id: str, task: str, bag_dir: Path,
                        hand_cols: tuple[str, ...] | None = None) -> EpisodeFrames:
    """Gather one episode's frames from the stage outputs and its bag.

    ``hand_cols``: the robot's hand columns (default: :func:`robot_hand_columns`).

    Raises RecordingError naming the file when a stage output is missing, mismatched, or
    holds NaN (with the frame).
    """
    from dexvitac_lib.io import bag
    from dexvitac_lib.process import denoise

    check_name(episode_id, "episode id")
    check_name(task, "task name")
    aligned_dir = layout.aligned / episode_id
    table, _ = aligned.read_aligned(aligned_dir)
    n = len(table)
    anchors = table["t_anchor_ns"].to_numpy(np.int64)
    den = denoise.read_denoised(layout.denoised / episode_id)
    tactile = np.asarray(den["force"], np.float32)
    if tactile.shape != (n, *TACTILE_SHAPE) or not np.array_equal(np.asarray(den["t_anchor_ns"], np.int64), anchors):
        raise RecordingError(layout.denoised / episode_id / denoise.DENOISED_FILE,
                             f"denoised frames {tactile.shape} do not match the {n} aligned anchors", stream="tactile")
    rt_path = layout.retargeted / episode_id / RETARGETED_FILE
    try:
        rt = pd.read_parquet(rt_path)
    except FileNotFoundError:
        raise RecordingError(rt_path, "retargeted episode missing") from None
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise RecordingError(rt_path, f"unreadable ({exc.__class__.__name__}: {exc})") from None
    arm_cols = sorted((c for c in rt.columns if c.startswith("arm_j")), key=lambda c: int(c[5:]) if c[5:].isdigit() else 0)
    hand_cols = list(hand_cols or robot_hand_columns(layout))
    missing = [c for c in ("t_anchor_ns", *hand_cols, *EE_COLUMNS) if c not in rt.columns]
    if missing or not arm_cols:
        raise RecordingError(rt_path, f"lacks columns {missing or ['arm_j1..arm_jN']} of robot {layout.robot!r}")
    if len(rt) != n or not np.array_equal(rt["t_anchor_ns"].to_numpy(np.int64), anchors):
        raise RecordingError(rt_path, f"{len(rt)} retargeted rows do not match the {n} aligned anchors")
    state = rt[[*arm_cols, *hand_cols]].to_numpy(np.float32)
    action = rt[[*EE_COLUMNS, *hand_cols]].to_numpy(np.float32)

    ep = bag.read_episode(bag_dir, streams=["camera", "glove"])
    filled = {}
    cam_idx, filled["camera"] = _fill_index(table["camera_index"], aligned_dir / aligned.ALIGNED_FILE, "camera")
    glove_idx, filled["glove"] = _fill_index(table["glove_index"], aligned_dir / aligned.ALIGNED_FILE, "glove")
    jpeg = ep["camera"].fields["jpeg"][cam_idx]
    glove = stretch_spread(np.asarray(ep["glove"].fields["ergonomics"], np.float32)[glove_idx]).astype(np.float32)
    frames = EpisodeFrames(episode_id, task, tactile, glove, state, action, jpeg, filled, [*arm_cols, *hand_cols],
                           action_names=[*EE_COLUMNS, *hand_cols])
    frames.force_target = tactile.sum(axis=(2, 3)).astype(np.float32)
    check_finite(frames)
    return frames


def check_finite(frames: EpisodeFrames) -> None:
    """Refuse a feature holding NaN or inf, naming the episode, the feature and the frame."""
    for key, arr in frames.features().items():
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise RecordingError(frames.episode_id, f"feature '{key}' is NaN/inf at frame {i} "
                                 f"({int(bad.sum())} frames affected): refusing to export it")


def passing_episodes(layout: ProcessedLayout) -> list[str]:
    """Episode ids that passed the quality gate (the alignment's session report)."""
    from dexvitac_lib.process import sync

    return sync.read_session_report(layout.aligned).done


def iter_export_episodes(layout: ProcessedLayout, exclude: Iterable[str] = ()) -> Iterator[EpisodeFrames]:
    """The passing episodes of the session (minus ``exclude``), in session order, loaded here."""
    for job in prepare_jobs(layout, Path(), exclude):
        yield job.load()


# =========================================================================== stats
def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """min / max / mean / std / count over the frame axis (LeRobot's convention: a (N,)
    feature keeps shape (1,), a (N, *shape) feature gets stats of ``shape``)."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    return {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}


class ImageStats:
    """Per-channel image stats in [0, 1] (shape (3,1,1)), accumulated frame by frame as
    exact per-channel histograms of the uint8 values (far cheaper than float sums)."""

    _OFFSET = np.array([0, 256, 512])

    def __init__(self) -> None:
        self.hist = np.zeros(3 * 256, np.int64)
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        """One (H, W, 3) uint8 frame."""
        self.hist += np.bincount((rgb.reshape(-1, 3) + self._OFFSET).ravel(), minlength=3 * 256)
        self.frames += 1

    def result(self) -> dict[str, np.ndarray]:
        h = self.hist.reshape(3, 256).astype(np.float64)
        v = np.arange(256) / 255.0
        n = h.sum(1)
        mean = (h * v).sum(1) / n
        std = np.sqrt(np.maximum((h * v**2).sum(1) / n - mean**2, 0.0))
        present = h > 0
        lo = np.array([v[p].min() for p in present])
        hi = np.array([v[p].max() for p in present])
        c = lambda x: x.reshape(3, 1, 1)  # noqa: E731
        return {"min": c(lo), "max": c(hi), "mean": c(mean), "std": c(std), "count": np.array([self.frames])}


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine per-episode stats (counts as weights; the parallel variance formula)."""
    counts = np.array([s["count"][0] for s in per_episode], np.float64)
    means = np.stack([s["mean"] for s in per_episode])
    var = np.stack([s["std"] ** 2 for s in per_episode])
    w = counts.reshape(-1, *([1] * (means.ndim - 1)))
    total = counts.sum()
    mean = (means * w).sum(0) / total
    v = ((var + (means - mean) ** 2) * w).sum(0) / total
    return {"min": np.min([s["min"] for s in per_episode], axis=0), "max": np.max([s["max"] for s in per_episode], axis=0),
            "mean": mean, "std": np.sqrt(v), "count": np.array([int(total)])}


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# =========================================================================== writing
def _nested(arr: np.ndarray) -> pa.Array:
    """(N, *shape) array -> an arrow column of nested lists (fixed size in the last axis)."""
    arr = np.ascontiguousarray(arr)
    out: pa.Array = pa.array(arr.reshape(-1))
    for size in arr.shape[:0:-1]:
        out = pa.FixedSizeListArray.from_arrays(out, size)
    if arr.ndim > 2:  # HF datasets' Array3D storage: variable lists of lists
        out = out.cast(_list_type(arr.dtype, arr.ndim - 1))
    return out


def _list_type(dtype: np.dtype, depth: int) -> pa.DataType:
    t = pa.from_numpy_dtype(dtype)
    for _ in range(depth):
        t = pa.list_(t)
    return t


def _feature(dtype: str, shape: tuple[int, ...], names: Any) -> dict[str, Any]:
    return {"dtype": dtype, "shape": list(shape), "names": names}


def environment_state_names(hand_names: list[str]) -> list[str]:
    """Names of ``observation.environment_state``: tactile_f<finger>_r<row>_c<col>, then the hand actuators."""
    n, r, c = TACTILE_SHAPE
    return [f"tactile_f{i}_r{j}_c{k}" for i in range(n) for j in range(r) for k in range(c)] + list(hand_names)


def build_features(state_names: list[str], action_names: list[str], image_hw: tuple[int, int],
                   video: VideoConfig, environment_state: bool = False) -> dict[str, Any]:
    """The info.json ``features`` dict of a DexViTac export (state and action widths from their names)."""
    h, w = image_hw
    features = {
        IMAGE_KEY: {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": video.codec_name,
                     "video.pix_fmt": video.pix_fmt, "video.is_depth_map": False, "video.fps": FPS,
                     "video.channels": 3, "has_audio": False},
        },
        "observation.tactile": _feature("float32", TACTILE_SHAPE, ["finger", "row", "col"]),
        "observation.glove": _feature("float32", (len(STRETCH_SPREAD),), list(STRETCH_SPREAD)),
        "observation.state": _feature("float32", (len(state_names),), list(state_names)),
        "action": _feature("float32", (len(action_names),), list(action_names)),
        FORCE_TARGET_KEY: _feature("float32", (len(FORCE_TARGET_COLUMNS),), list(FORCE_TARGET_COLUMNS)),
        "timestamp": _feature("float32", (1,), None),
        "frame_index": _feature("int64", (1,), None),
        "episode_index": _feature("int64", (1,), None),
        "index": _feature("int64", (1,), None),
        "task_index": _feature("int64", (1,), None),
    }
    if environment_state:
        names = environment_state_names(action_names[len(EE_COLUMNS):])
        features[ENV_STATE_KEY] = _feature("float32", (len(names),), names)
    return features


class _VideoWriter:
    """All episodes' frames into one MP4, frame k at pts k (time base 1/fps)."""

    def __init__(self, path: Path, size_hw: tuple[int, int], cfg: VideoConfig) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self._c = av.open(str(path), "w")
        s = self._c.add_stream(cfg.codec, rate=FPS)
        s.height, s.width = size_hw
        s.pix_fmt = cfg.pix_fmt
        opts = {"g": str(cfg.gop), "crf": str(cfg.crf)}
        if cfg.codec == "libx264":
            opts.update(preset=cfg.preset, bframes="0")
        s.options = opts
        s.codec_context.time_base = Fraction(1, FPS)
        self._s = s
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        import av

        f = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        f.pts = self.frames
        for pkt in self._s.encode(f):
            self._c.mux(pkt)
        self.frames += 1

    def close(self) -> None:
        for pkt in self._s.encode():
            self._c.mux(pkt)
        self._c.close()


def _episode_columns(frames: EpisodeFrames) -> dict[str, pa.Array]:
    """One episode's data columns up to ``frame_index`` (v3.0 columns): everything but the
    dataset-wide ``episode_index``, ``index`` and ``task_index``, which :func:`_global_columns` adds."""
    frame_index = np.arange(len(frames), dtype=np.int64)
    return {
        "observation.tactile": _nested(frames.tactile),
        "observation.glove": _nested(frames.glove),
        "observation.state": _nested(frames.state),
        "action": _nested(frames.action),
        **({FORCE_TARGET_KEY: _nested(frames.force_target)} if frames.force_target is not None else {}),
        **({ENV_STATE_KEY: _nested(frames.environment_state)} if frames.environment_state is not None else {}),
        "timestamp": pa.array((frame_index / FPS).astype(np.float32)),
        "frame_index": pa.array(frame_index),
    }


def _global_columns(table: pa.Table, stats: dict[str, dict[str, np.ndarray]], e: int, start: int,
                    task_index: int) -> pa.Table:
    """Append ``episode_index`` (``e``), ``index`` (from ``start``, the global index of the
    episode's first frame) and ``task_index`` to an episode's table, and their stats to ``stats``."""
    n = table.num_rows
    for key, v in (("episode_index", np.full(n, e, np.int64)), ("index", start + np.arange(n, dtype=np.int64)),
                   ("task_index", np.full(n, task_index, np.int64))):
        table = table.append_column(key, pa.array(v))
        stats[key] = feature_stats(v)
    return table


def _episode_row(e: int, task: str, n: int, start: int, stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """One episode's meta/episodes row (v3.0 columns, per-episode stats as stats/<feature>/<stat>)."""
    row: dict[str, Any] = {
        "episode_index": e, "tasks": [task], "length": n,
        "data/chunk_index": 0, "data/file_index": 0,
        "dataset_from_index": start, "dataset_to_index": start + n,
        f"videos/{IMAGE_KEY}/chunk_index": 0, f"videos/{IMAGE_KEY}/file_index": 0,
        f"videos/{IMAGE_KEY}/from_timestamp": start / FPS, f"videos/{IMAGE_KEY}/to_timestamp": (start + n) / FPS,
        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
    }
    for key, st in stats.items():
        for name, v in st.items():
            row[f"stats/{key}/{name}"] = np.asarray(v).tolist()
    return row


# =========================================================================== per-episode preparation (on the executor)
STAGING_DIR = ".staging"
"""Inside the export's temporary folder: each episode's decoded frames and table, written by
its job and read by the driver; removed before the dataset is renamed into place."""
FRAMES_FILE = "frames.npy"  # (N, H, W, 3) uint8 RGB, the decoded camera frames
TABLE_FILE = "table.arrow"  # Arrow IPC file: the columns of :func:`_episode_columns`


@dataclass(frozen=True)
class PrepareJob:
    """One episode's preparation (small and picklable: paths and names; every path absolute,
    as every node must see it at the same place).

    Attributes: layout (absolute paths); episode_id, task, outcome (from session.json);
    bag_dir: the episode's bag; hand_cols: the robot's hand columns; environment_state: add
    the flat environment state; staging: the folder this job writes its files into.
    """

    layout: ProcessedLayout
    episode_id: str
    task: str
    outcome: str | None
    bag_dir: str
    hand_cols: tuple[str, ...]
    environment_state: bool
    staging: str

    def load(self) -> EpisodeFrames:
        """The episode's frames (:func:`load_episode_frames`), with its outcome (and environment state)."""
        frames = load_episode_frames(self.layout, self.episode_id, self.task, Path(self.bag_dir), self.hand_cols)
        frames.outcome = self.outcome  # so a policy can be trained on successes only
        if self.environment_state:
            frames.add_environment_state()
        return frames

    def inputs(self) -> list[Path]:
        """What the job reads (and the folder it writes), for the executor's locality check."""
        return [Path(self.bag_dir), self.layout.aligned / self.episode_id, self.layout.denoised / self.episode_id,
                self.layout.retargeted / self.episode_id, Path(self.staging).parent]


def prepare_episode(job: PrepareJob) -> dict[str, Any]:
    """On a worker: load and validate one episode, decode its camera frames, compute its
    per-feature stats (images included) and stage its frames and table in ``job.staging``.

    Returns the small report the driver assembles the dataset from: episode_id, task,
    outcome, n (frames), state_names, action_names, filled, hw (the first frame's (H, W),
    None without frames), shape_error ((frame, (H, W)) of the first frame whose size differs
    from the first one's, else None), stats (feature -> min/max/mean/std/count), frames and
    table (the staged files). A bad episode's error (RecordingError naming the file,
    ConfigError) is returned as ``error``, so the driver raises the first in session order.
    """
    from dexvitac_lib.io import bag

    try:
        frames = job.load()
    except DexViTacError as exc:
        return {"episode_id": job.episode_id, "error": exc}
    staging = Path(job.staging)
    staging.mkdir(parents=True, exist_ok=True)
    n = len(frames)
    hw = shape_error = rgbs = None
    img_stats = ImageStats()
    for k, data in enumerate(frames.jpeg):
        try:
            rgb = bag.decode_jpeg(bytes(data))
        except DexViTacError as exc:
            return {"episode_id": job.episode_id, "error": exc}
        if rgbs is None:
            hw = tuple(rgb.shape[:2])
            rgbs = np.lib.format.open_memmap(staging / FRAMES_FILE, mode="w+", dtype=np.uint8, shape=(n, *hw, 3))
        if rgb.shape[:2] != hw:
            shape_error = (k, tuple(rgb.shape[:2]))
            break
        rgbs[k] = rgb
        img_stats.add(rgb)
    if rgbs is not None:
        rgbs.flush()
        del rgbs
    table = pa.table(_episode_columns(frames))
    with pa.OSFile(str(staging / TABLE_FILE), "wb") as sink, pa.ipc.new_file(sink, table.schema) as w:
        w.write_table(table)
    stats = {k: feature_stats(v) for k, v in frames.features().items()}
    stats[IMAGE_KEY] = img_stats.result()
    for key in ("timestamp", "frame_index"):
        stats[key] = feature_stats(np.asarray(table[key]))
    return {"episode_id": frames.episode_id, "task": frames.task, "outcome": frames.outcome, "n": n,
            "state_names": frames.state_names, "action_names": frames.action_names, "filled": frames.filled,
            "hw": hw, "shape_error": shape_error, "stats": stats,
            "frames": str(staging / FRAMES_FILE), "table": str(staging / TABLE_FILE)}


def _lost_episode(job: PrepareJob, why: str) -> dict[str, Any]:
    return {"episode_id": job.episode_id, "lost": why}


def _read_staged_table(path: str) -> pa.Table:
    with pa.memory_map(path) as src:
        return pa.ipc.open_file(src).read_all()


def _absolute(layout: ProcessedLayout) -> ProcessedLayout:
    """The layout with absolute paths (a worker's working folder may be another one)."""
    ab = lambda p: Path(os.path.abspath(p))  # noqa: E731 - not resolved: error messages keep the user's names
    return ProcessedLayout(ab(layout.root), ab(layout.session_dir), ab(layout.aligned), ab(layout.denoised),
                           ab(layout.retargeted), layout.robot)


def prepare_jobs(layout: ProcessedLayout, staging: Path, exclude: Iterable[str] = (),
                 environment_state: bool = False) -> list[PrepareJob]:
    """One :class:`PrepareJob` per passing episode of the session (minus ``exclude``), in
    session order; episode k stages its files in ``staging/<k>`` (no episode name in a path)."""
    from dexvitac_lib.io.session import load_session

    session = load_session(layout.session_dir)
    keep = set(passing_episodes(layout)) - set(exclude)
    hand_cols = robot_hand_columns(layout)
    ab = _absolute(layout)
    recs = [rec for rec in session.episodes if rec.episode_id in keep]
    return [PrepareJob(ab, rec.episode_id, rec.task, rec.outcome, os.path.abspath(session.episode_dir(rec)), hand_cols,
                       environment_state, os.path.abspath(staging / f"{k:06d}")) for k, rec in enumerate(recs)]


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def check_target(target: Path, layout: ProcessedLayout) -> None:
    """Refuse a target inside what the export reads, or holding the processed folder."""
    for folder in layout.inputs:
        if _inside(target, folder):
            raise ConfigError(f"export target {target} lies inside the input folder {folder}: choose another place")
    if _inside(layout.root, target):
        raise ConfigError(f"export target {target} contains the processed folder {layout.root}: choose another place")
    check_name(target.name, "export folder name")


def export_lerobot(processed: str | Path, out_dir: str | Path, *, video: VideoConfig | None = None,
                   overwrite: bool = False, progress: bool = False, robot_type: str | None = None,
                   exclude: dict[str, str] | None = None, environment_state: bool = False,
                   workers: int | Executor = 1) -> dict[str, Any]:
    """Write the passing episodes of a processed folder as a LeRobotDataset v3.0 in ``out_dir``.

    Args:
        processed: the processed folder (see the module doc).
        out_dir: the new dataset folder; must not exist unless ``overwrite``.
        video: encoder settings. overwrite: replace an existing dataset (only after the new
        one is complete). progress: a tqdm bar over episodes. robot_type: for info.json
        (default: ``robot`` of process.json). exclude: passing episodes to leave out
        (episode id -> reason, e.g. a later stage failed on it; kept in meta/dexvitac.json).
        environment_state: add the flat ``observation.environment_state`` (tactile + hand
        state, with stats) for LeRobot's own policies.
        workers: where each episode is prepared (:func:`prepare_episode`: loaded, validated,
        decoded, its stats computed, its frames and table staged in the temporary folder): a
        process count (1: in this process) or a :class:`~dexvitac_lib.parallel.Executor`.
        This process then writes the one video and the tables in session order, so the
        dataset is the same byte for byte whatever ``workers``. A job whose worker dies is
        run again (the Executor's ``retries``); if it dies every time, the export stops
        with :class:`~dexvitac_lib.parallel.WorkerLost` naming the episode and writes nothing.
        A local pool is spawned, not forked (a child forked after this process has decoded
        frames with OpenCV can inherit one of its threads' locks held, and hang), so a
        script that calls this with more than one worker needs an
        ``if __name__ == "__main__":`` guard.
    Returns:
        the info.json dict (the stage's report: :func:`export_report`).
    Raises:
        ConfigError: unsafe target or names; RecordingError: bad inputs, NaN features,
        no passing episode (the first bad episode in session order); WorkerLost.
    """
    from tqdm.auto import tqdm

    video = video or VideoConfig()
    layout = processed_layout(processed)
    target = Path(out_dir)
    check_target(target, layout)
    if target.exists() and not overwrite:
        raise ConfigError(f"export target {target} exists: pass overwrite=True (--overwrite) to replace it")
    check_owned(target, "export", is_export)  # replace only what an export wrote
    if robot_type is None and (layout.root / POINTER_FILE).exists():
        robot_type = _read_json(layout.root / POINTER_FILE).get("robot")
    from dexvitac_lib.io.session import load_session

    exclude = dict(exclude or {})
    for key, why in load_session(layout.session_dir).rejected.items():  # the index may have changed since
        exclude.setdefault(key, f"refused by the session index: {why}")
    ids = [e for e in passing_episodes(layout) if e not in exclude]
    if not ids:
        raise RecordingError(layout.aligned, "no episode passed the quality gate: nothing to export")

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}{PARTIAL_SUFFIX}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "meta").mkdir(parents=True)
    (tmp / IN_PROGRESS_FILE).write_text(f"export of {layout.root} started by pid {os.getpid()}\n")

    tasks: dict[str, int] = {}
    episodes_rows: list[dict[str, Any]] = []
    ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
    tables: list[pa.Table] = []
    rel = lambda p: os.path.relpath(Path(p).resolve(), target.resolve())  # noqa: E731 - no machine paths in a dataset
    provenance: dict[str, Any] = {"session_dir": rel(layout.session_dir), "processed": rel(layout.root),
                                  "excluded": exclude, "episodes": []}
    writer: _VideoWriter | None = None
    features: dict[str, Any] | None = None
    state_names: list[str] | None = None
    start = 0
    prepared = None
    try:
        (tmp / STAGING_DIR).mkdir()
        jobs = prepare_jobs(layout, tmp / STAGING_DIR, exclude, environment_state)
        # spawned, not forked: the driver has used OpenCV's decoding threads (a forked child can
        # inherit one of their locks held, and hang: seen in 2 of 4 runs of the pool test)
        prepared = iter_episodes(prepare_episode, jobs, workers, lost=_lost_episode, inputs=PrepareJob.inputs,
                                 outputs=[tmp], start="spawn")
        for rep in tqdm(prepared, total=len(jobs), desc="export", unit="episode", disable=not progress):
            if "lost" in rep:  # all or nothing: a dataset never silently lacks an episode
                raise WorkerLost(f"export of episode {rep['episode_id']}: {rep['lost']}; nothing was exported "
                                 "(export again)")
            if "error" in rep:
                raise rep["error"]
            e, n, episode_id = len(episodes_rows), rep["n"], rep["episode_id"]
            if state_names is None:
                state_names = rep["state_names"]
            elif rep["state_names"] != state_names:
                raise RecordingError(layout.retargeted / episode_id, f"state columns {rep['state_names']} "
                                     f"differ from the first episode's {state_names}")
            task_index = tasks.setdefault(rep["task"], len(tasks))
            if rep["hw"] is not None:
                if writer is None:
                    video_path = tmp / VIDEO_PATH.format(video_key=IMAGE_KEY, chunk_index=0, file_index=0)
                    writer = _VideoWriter(video_path, rep["hw"], video)
                    features = build_features(state_names, rep["action_names"], rep["hw"], video, environment_state)
                shape = features[IMAGE_KEY]["shape"][:2]
                for k, hw in [(0, rep["hw"]), *([rep["shape_error"]] if rep["shape_error"] else [])]:
                    if hw != tuple(shape):
                        raise RecordingError(episode_id, f"camera frame {k} is {hw}, the dataset's video is {shape}",
                                             stream="camera")
                for rgb in np.load(rep["frames"], mmap_mode="r"):
                    writer.add(np.ascontiguousarray(rgb))
                os.unlink(rep["frames"])  # encoded: its disk space is free again
            stats = rep["stats"]
            tables.append(_global_columns(_read_staged_table(rep["table"]), stats, e, start, task_index))
            ep_stats.append(stats)
            episodes_rows.append(_episode_row(e, rep["task"], n, start, stats))
            provenance["episodes"].append({"episode_index": e, "episode_id": episode_id, "task": rep["task"],
                                           "outcome": rep["outcome"], "length": n, "filled": rep["filled"]})
            start += n
        if writer is None:
            raise RecordingError(layout.aligned, "no episode to export")
        writer.close()
        writer = None

        data = pa.concat_tables(tables)
        data_path = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
        data_path.parent.mkdir(parents=True)
        pq.write_table(data, data_path)
        del data, tables  # they map the staged tables
        shutil.rmtree(tmp / STAGING_DIR)
        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True)
        pd.DataFrame(episodes_rows).to_parquet(ep_path, index=False)
        task_df = pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name="task"))
        task_df.to_parquet(tmp / TASKS_PATH)
        stats = {k: aggregate_stats([s[k] for s in ep_stats]) for k in ep_stats[0]}
        (tmp / STATS_PATH).write_text(json.dumps(_jsonable(stats), indent=4))
        (tmp / PROVENANCE_PATH).write_text(json.dumps({**provenance, "video": asdict(video)}, indent=2))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
            "total_episodes": len(episodes_rows), "total_frames": start, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": FPS,
            "splits": {"train": f"0:{len(episodes_rows)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
            # extra key (LeRobot ignores it): which feature carries which action layout
            "dexvitac_action_layouts": {k: list(v) for k, v in ACTION_LAYOUTS.items()},
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
    except BaseException:
        if prepared is not None:  # stop the jobs still running before their folder goes
            prepared.close()
        if writer is not None:
            try:
                writer.close()
            except Exception:  # the original error matters, not the half-written video
                pass
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    (tmp / IN_PROGRESS_FILE).unlink()
    if target.exists():  # overwrite: only now that the new dataset is complete
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old)
    else:
        tmp.rename(target)
    return info


class ExportSummary(TypedDict):
    """The export stage's :class:`~dexvitac_lib.reports.StageReport` summary (from info.json)."""

    total_episodes: int
    total_frames: int
    robot_type: str | None
    codebase_version: str


def export_report(dataset: str | Path) -> StageReport[ExportSummary]:
    """The export stage's :class:`~dexvitac_lib.reports.StageReport`, read from a complete
    export: ``done`` the exported episodes (in dataset order), ``failed`` the passing
    episodes left out with their reasons (``exclude`` and the session index's refusals),
    ``summary`` total_episodes, total_frames, robot_type and codebase_version."""
    root = check_complete(dataset)
    info, prov = _read_json(root / INFO_PATH), _read_json(root / PROVENANCE_PATH)
    return StageReport("export", done=[e["episode_id"] for e in prov.get("episodes", [])], failed=prov.get("excluded", {}),
                       summary=ExportSummary(total_episodes=info["total_episodes"], total_frames=info["total_frames"],
                                             robot_type=info.get("robot_type"), codebase_version=info["codebase_version"]))


def is_export(folder: Path) -> bool:
    """True when ``folder`` holds this exporter's own files (its provenance and info.json)."""
    try:
        doc = json.loads((folder / PROVENANCE_PATH).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and "episodes" in doc and (folder / INFO_PATH).is_file()


def check_complete(root: str | Path) -> Path:
    """Raise RecordingError unless ``root`` is a complete v3.0 export (not an interrupted one)."""
    root = Path(root)
    if PARTIAL_SUFFIX in root.name or (root / IN_PROGRESS_FILE).exists():
        raise RecordingError(root, "incomplete export (interrupted while being written): export again")
    if not (root / INFO_PATH).exists():
        partial = sorted(root.parent.glob(f".{root.name}{PARTIAL_SUFFIX}-*")) if root.parent.exists() else []
        hint = f"; an interrupted export was left in {partial[0]}" if partial else ""
        raise RecordingError(root, f"not a dataset export (no {INFO_PATH}){hint}")
    info = _read_json(root / INFO_PATH)
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise RecordingError(root / INFO_PATH, f"codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION!r}")
    return root
