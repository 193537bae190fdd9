"""Ground-truth sidecars written by the simulated rig inside an episode's bag directory.

``truth.parquet`` - one row per recorded message:
    stream      str    tactile / glove / camera / pose
    index       int64  position of the message among that stream's messages in the bag
    t_true_ns   int64  true simulation time of the sample
    t_stamp_ns  int64  the host stamp the message carries (header / log time)

``tactile_truth.npz`` - array ``force_cn`` (N, 5, 8, 16) uint16: the noise- and fault-free
taxel forces of each recorded tactile frame, in bag order, in units of 0.01 N (the
sensor's resolution; stored as integers because the float tails of the pad model, far
below 0.01 N, made the file 40x larger); and ``contact`` (N, 5) bool: whether each
fingertip truly touched something in that frame. :func:`read_tactile_truth` returns the
forces in newtons (float32).

A real rig has neither file; every consumer treats them as optional.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dexvitac_lib.errors import RecordingError

TRUTH_FILE = "truth.parquet"
TACTILE_TRUTH_FILE = "tactile_truth.npz"
TACTILE_TRUTH_STEP_N = 0.01
"""Resolution of the stored tactile truth (N): forces are kept as integer hundredths."""
TRUTH_COLUMNS = ("stream", "index", "t_true_ns", "t_stamp_ns")


def write_truth(bag_dir: str | Path, table: pd.DataFrame) -> Path:
    """Write the timing sidecar; ``table`` must have exactly ``TRUTH_COLUMNS``."""
    missing = set(TRUTH_COLUMNS) - set(table.columns)
    if missing:
        raise ValueError(f"truth table lacks columns {sorted(missing)}")
    out = Path(bag_dir) / TRUTH_FILE
    t = table.loc[:, list(TRUTH_COLUMNS)].astype(
        {"stream": "string", "index": "int64", "t_true_ns": "int64", "t_stamp_ns": "int64"}
    )
    t.to_parquet(out, index=False, compression="zstd")
    return out


def _check_regular(path: Path) -> None:
    """Refuse a sidecar that is not a regular file before opening it (a FIFO would block)."""
    from dexvitac_lib.io.bag import regular_file_problem

    problem = regular_file_problem(path)
    if problem:
        raise RecordingError(path, f"sidecar {path.name} {problem}")


def read_truth(bag_dir: str | Path) -> pd.DataFrame | None:
    """The timing sidecar of an episode, or None when it has none (a real recording)."""
    path = Path(bag_dir) / TRUTH_FILE
    if not path.exists() and not path.is_symlink():
        return None
    _check_regular(path)
    try:
        table = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise RecordingError(path, f"ground-truth sidecar unreadable ({exc.__class__.__name__}: {exc})") from None
    missing = set(TRUTH_COLUMNS) - set(table.columns)
    if missing:
        raise RecordingError(path, f"ground-truth sidecar lacks columns {sorted(missing)}")
    return table


def write_tactile_truth(bag_dir: str | Path, force: np.ndarray, contact: np.ndarray) -> Path:
    """Write the noise-free tactile sidecar: force (N,5,8,16) N (kept to 0.01 N, clipped
    to the uint16 range), contact (N,5) bool."""
    out = Path(bag_dir) / TACTILE_TRUTH_FILE
    cn = np.clip(np.round(np.asarray(force, np.float64) / TACTILE_TRUTH_STEP_N), 0, np.iinfo(np.uint16).max)
    np.savez_compressed(out, force_cn=cn.astype(np.uint16), contact=np.asarray(contact, bool))
    return out


def read_tactile_truth(bag_dir: str | Path) -> dict[str, np.ndarray] | None:
    """``{"force": (N,5,8,16), "contact": (N,5)}`` or None when the episode has none."""
    path = Path(bag_dir) / TACTILE_TRUTH_FILE
    if not path.exists() and not path.is_symlink():
        return None
    _check_regular(path)
    try:
        with np.load(path) as z:
            per_n = np.float32(round(1.0 / TACTILE_TRUTH_STEP_N))  # steps per newton
            return {"force": z["force_cn"].astype(np.float32) / per_n, "contact": z["contact"]}
    except Exception as exc:
        raise RecordingError(path, f"tactile ground truth unreadable ({exc})") from None
