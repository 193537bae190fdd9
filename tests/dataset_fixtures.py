"""Small processed folders for the dataset / pipeline tests (not a test module).

A synthetic session (record.collect_synthetic) goes through the real alignment and
denoising stages; the retargeted table is generated here (smooth, seeded joint and pose
curves in the documented ``retargeted.parquet`` format), so these tests need neither
PyBullet IK nor the retargeting stage.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from dexvitac_lib.dataset import export as dx
from dexvitac_lib.process.layout import POINTER_FILE, STAGE_DIRS

N_ARM = 6


ROBOT = "inspire_xarm6"


def fake_retargeted(t_anchor_ns: np.ndarray, seed: int, robot: str = ROBOT) -> pd.DataFrame:
    """A retargeted table for the given anchors: smooth curves, unit quaternions; the hand
    columns and the arm's joint count of ``robot`` (from the robot registry)."""
    from dexvitac_lib.retarget.stage import hand_columns

    rng = np.random.default_rng(seed)
    t = (t_anchor_ns - t_anchor_ns[0]) / 1e9
    cols: dict[str, np.ndarray] = {"t_anchor_ns": t_anchor_ns.astype(np.int64)}
    for i, c in enumerate(hand_columns(robot)):
        cols[c] = 0.5 + 0.4 * np.sin(2 * np.pi * (0.3 + 0.1 * i) * t + rng.uniform(0, 6))
    for i, c in enumerate(("ee_x", "ee_y", "ee_z")):
        cols[c] = 0.3 + 0.05 * np.sin(2 * np.pi * 0.2 * t + i) + rng.normal(0, 1e-4, len(t))
    ang = 0.3 * np.sin(2 * np.pi * 0.25 * t)
    cols.update(ee_qx=np.zeros_like(t), ee_qy=np.sin(ang / 2), ee_qz=np.zeros_like(t), ee_qw=np.cos(ang / 2))
    for j in range(1, arm_joints(robot) + 1):
        cols[f"arm_j{j}"] = 0.2 * j * np.sin(2 * np.pi * 0.15 * t + j)
    cols["fingertip_err_mm"] = np.abs(rng.normal(3.0, 1.0, len(t)))
    cols["flags"] = np.zeros(len(t), np.int64)
    return pd.DataFrame(cols)


def arm_joints(robot: str) -> int:
    """The arm's joint count (xArm6: 6, Panda: 7), as the retargeting stage writes ``arm_j*``."""
    return 7 if robot.endswith("_panda") else N_ARM


def write_fake_retargeted(aligned_root: Path, out_root: Path, seed: int = 0, robot: str = ROBOT) -> list[str]:
    """A retargeted.parquet for every aligned episode; returns the episode ids."""
    ids = []
    for i, d in enumerate(sorted(p.parent for p in Path(aligned_root).glob("*/aligned.parquet"))):
        table = pd.read_parquet(d / "aligned.parquet")
        (out_root / d.name).mkdir(parents=True, exist_ok=True)
        fake_retargeted(table["t_anchor_ns"].to_numpy(np.int64), seed + i, robot).to_parquet(out_root / d.name / dx.RETARGETED_FILE, index=False)
        ids.append(d.name)
    return ids


def make_session(root: Path, episodes: int = 2, duration_s: float = 1.5, seed: int = 0, task: str = "pipetting",
                 camera_size: tuple[int, int] = (64, 48)) -> Path:
    """A synthetic session folder (camera_size = (width, height))."""
    from dexvitac_lib.testing.synthetic import collect_synthetic

    collect_synthetic(task, episodes, seed, root, duration_s=duration_s, camera_size=camera_size)
    return root


def make_processed(root: Path, episodes: int = 2, duration_s: float = 1.5, seed: int = 0,
                   camera_size: tuple[int, int] = (64, 48), robot: str = ROBOT) -> Path:
    """A processed folder (session + aligned + denoised + fake retargeted + process.json)."""
    from dexvitac_lib.process import denoise, sync

    root = Path(root)
    session = make_session(root / "session", episodes, duration_s, seed, camera_size=camera_size)
    proc = root / "processed"
    sync.align_session(session, proc / STAGE_DIRS["align"], workers=1, progress=False)
    denoise.denoise_aligned(proc / STAGE_DIRS["align"], proc / STAGE_DIRS["denoise"], workers=1, progress=False)
    write_fake_retargeted(proc / STAGE_DIRS["align"], proc / STAGE_DIRS["retarget"], seed, robot)
    (proc / POINTER_FILE).write_text(json.dumps({"session_dir": str(session.resolve()), "robot": robot}))
    return proc
