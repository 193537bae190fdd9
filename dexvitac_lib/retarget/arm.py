"""Arm retargeting (paper Eq. 2-3), R_c2b auto-calibration, and arm IK.

Eq. 2-3 map the T265's motion relative to its first pose, ``(p_cam(t), R_cam(t))`` in
its own frame {cam}, to an end-effector trajectory in the robot base frame {base}:

    p_ee(t) = p_ee(0) + R_c2b p_cam(t)                       (Eq. 2)
    R_ee(t) = R_c2b R_cam(t) R_c2b^T R_ee(0)                 (Eq. 3, frame-consistent)

The paper prints Eq. 3 as ``R_c2b R_cam(t) R_ee(0)``; taken literally it gives
``R_ee(0) = R_c2b R_ee(0)`` at t = 0 (where R_cam = I), i.e. a jump unless R_c2b = I. The
rotation increment measured in {cam} is expressed in {base} by conjugation, which is
what the default computes; ``literal=True`` reproduces the printed formula.

Calibration: the user moves the T265 along the base +x, +y, +z axes as prompted
(:data:`CALIBRATION_PROMPTS`); :func:`calibrate_r_c2b` fits each stroke's direction in
{cam} and solves the rotation mapping them onto the base axes (Kabsch / SVD, det = +1).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError

AXES = ("x", "y", "z")
CALIBRATION_PROMPTS = {
    a: f"Hold the T265 still, then move it in a straight line along the robot base +{a} axis "
       f"by about 20 cm (follow a table edge or ruler if you can), then hold still."
    for a in AXES
}


class CalibrationError(ConfigError):
    """A calibration motion cannot determine R_c2b; the message says why and what to redo."""


# ------------------------------------------------------------------- Eq. 2-3 ---------
def incremental_ee_poses(p_cam: np.ndarray, R_cam: np.ndarray, p_ee0: np.ndarray, R_ee0: np.ndarray,
                         R_c2b: np.ndarray, *, literal: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """End-effector poses from T265 motion, vectorised over frames.

    Args:
        p_cam: (N, 3) m, T265 position relative to its first pose, in {cam}.
        R_cam: (N, 3, 3) T265 rotation relative to its first pose, in {cam}.
        p_ee0, R_ee0: (3,) m and (3, 3), initial end-effector pose in {base}.
        R_c2b: (3, 3) rotation {cam} -> {base}.
        literal: use Eq. 3 exactly as printed (see module docstring).
    Returns:
        p_ee (N, 3) m and R_ee (N, 3, 3), in {base}.
    """
    p_cam, R_cam = np.asarray(p_cam, float), np.asarray(R_cam, float)
    if p_cam.ndim != 2 or p_cam.shape[1] != 3 or R_cam.shape != (len(p_cam), 3, 3):
        raise ConfigError(f"p_cam must be (N, 3) and R_cam (N, 3, 3), got {p_cam.shape}, {R_cam.shape}")
    R_c2b = np.asarray(R_c2b, float)
    p_ee = np.asarray(p_ee0, float) + p_cam @ R_c2b.T
    left = R_c2b @ R_cam if literal else R_c2b @ R_cam @ R_c2b.T
    return p_ee, left @ np.asarray(R_ee0, float)


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw -> (N, 3, 3)."""
    return Rotation.from_quat(np.asarray(quat_xyzw, float)).as_matrix()


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 4) xyzw, w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return q * np.where(q[..., 3:] < 0, -1.0, 1.0)


# -------------------------------------------------------------- calibration ---------
@dataclass(frozen=True)
class Calibration:
    """R_c2b with its residuals.

    R_c2b: (3, 3) rotation {cam} -> {base}, det +1. residual_deg: (3,) angle between each
    fitted stroke direction (rotated to {base}) and its base axis. residual_mm: RMS
    distance of all recorded positions from their commanded axis lines, mm.
    travel_m: (3,) length of each stroke along its fitted direction.
    """

    R_c2b: np.ndarray
    residual_deg: np.ndarray
    residual_mm: float
    travel_m: np.ndarray


def _stroke_direction(axis: str, pts: np.ndarray, min_travel_m: float, max_straightness: float,
                      min_samples: int) -> tuple[np.ndarray, float]:
    pts = np.asarray(pts, float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CalibrationError(f"axis {axis}: positions must be (N, 3), got {pts.shape}")
    if len(pts) < min_samples:
        raise CalibrationError(f"axis {axis}: only {len(pts)} samples, need at least {min_samples}")
    if not np.isfinite(pts).all():
        raise CalibrationError(f"axis {axis}: positions contain NaN/inf (tracking lost?) - repeat the stroke")
    c = pts - pts.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    u = vt[0]
    if np.dot(pts[-1] - pts[0], u) < 0:  # sign: from the start of the stroke to its end
        u = -u
    proj = c @ u
    travel = float(proj.max() - proj.min())
    if travel < min_travel_m:
        raise CalibrationError(f"axis {axis}: moved only {travel * 1e3:.0f} mm, need at least "
                               f"{min_travel_m * 1e3:.0f} mm - repeat with a longer stroke")
    lateral = float(np.sqrt((s[1] ** 2 + s[2] ** 2) / len(pts)))
    if lateral > max_straightness * travel:
        raise CalibrationError(f"axis {axis}: the motion is not a straight line (off-line RMS "
                               f"{lateral * 1e3:.0f} mm over {travel * 1e3:.0f} mm) - repeat it straighter")
    return u, travel


def calibrate_r_c2b(strokes: Mapping[str, np.ndarray], *, min_travel_m: float = 0.05,
                    max_straightness: float = 0.15, min_axis_angle_deg: float = 60.0,
                    max_residual_deg: float = 10.0, min_samples: int = 10) -> Calibration:
    """Solve R_c2b from T265 positions recorded while the user moved along base +x, +y, +z.

    Args:
        strokes: {"x": (N, 3), "y": (M, 3), "z": (K, 3)} T265 positions in {cam}, m.
        min_travel_m: shortest accepted stroke. max_straightness: largest accepted
        off-line RMS as a fraction of the stroke length. min_axis_angle_deg: smallest
        accepted angle between two strokes (distinct, non-colinear axes).
        max_residual_deg: largest accepted misfit of a stroke after the fit.
        min_samples: fewest positions per stroke.
    Returns:
        :class:`Calibration`.
    Raises:
        CalibrationError naming the axis and the reason: a missing, short, curved or
        non-finite stroke; two strokes nearly parallel or the three coplanar; a left-handed
        set (one stroke went the wrong way); a misfit above ``max_residual_deg``.
    """
    missing = [a for a in AXES if a not in strokes]
    if missing:
        raise CalibrationError(f"no stroke recorded for axis {', '.join(missing)} (need x, y and z)")
    dirs, travel = zip(*(_stroke_direction(a, strokes[a], min_travel_m, max_straightness, min_samples)
                         for a in AXES))
    U = np.array(dirs)  # rows: fitted stroke directions in {cam}
    for i in range(3):
        for j in range(i + 1, 3):
            ang = np.degrees(np.arccos(np.clip(abs(U[i] @ U[j]), 0.0, 1.0)))
            if ang < min_axis_angle_deg:
                raise CalibrationError(f"strokes {AXES[i]} and {AXES[j]} are nearly colinear ({ang:.0f} deg "
                                       f"apart, need >= {min_axis_angle_deg:.0f}) - move along distinct axes")
    det = float(np.linalg.det(U))
    if abs(det) < np.sin(np.radians(min_axis_angle_deg)) ** 2 * 0.5:
        raise CalibrationError(f"the three strokes nearly lie in one plane (|det| = {abs(det):.2f}) - "
                               f"move along three perpendicular axes")
    if det < 0:
        raise CalibrationError("the strokes form a left-handed set: one of them went along the negative "
                               "axis - repeat, moving towards +x, +y and +z")
    # Kabsch: R = argmin sum |R u_i - e_i|^2 over proper rotations
    Us, _, Vt = np.linalg.svd(U.T)  # H = sum u_i e_i^T = U^T
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ Us.T))])
    R = Vt.T @ D @ Us.T
    res_deg = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", U @ R.T, np.eye(3)), -1.0, 1.0)))
    if res_deg.max() > max_residual_deg:
        a = AXES[int(res_deg.argmax())]
        raise CalibrationError(f"stroke {a} misses its axis by {res_deg.max():.1f} deg after the fit "
                               f"(limit {max_residual_deg:.0f}) - the strokes are not mutually perpendicular")
    off = []
    for i, a in enumerate(AXES):
        d = (np.asarray(strokes[a], float) - np.asarray(strokes[a], float).mean(axis=0)) @ R.T
        off.append(d - np.outer(d[:, i], np.eye(3)[i]))
    res_mm = float(1e3 * np.sqrt(np.mean(np.concatenate([np.sum(o ** 2, axis=1) for o in off]))))
    return Calibration(R, res_deg, res_mm, np.array(travel))


def simulate_calibration_strokes(R_c2b: np.ndarray, rng: np.random.Generator, *, travel_m: float = 0.20,
                                 n: int = 90, noise_m: float = 1e-3, direction_err_deg: float = 0.3,
                                 wobble_m: float = 3e-3) -> dict[str, np.ndarray]:
    """T265 positions (in {cam}) of a simulated user doing the calibration strokes.

    Model, per axis: the hand follows base axis ``e`` tilted by a random direction error
    (Gaussian, ``direction_err_deg`` per component: a guided, not perfect, stroke), with a
    smooth minimum-jerk speed profile, a lateral tremor between the endpoints (two random
    sinusoids of 2-4 cycles per stroke, amplitude ``wobble_m``, vanishing at the ends),
    held still a moment at both ends, and the T265's
    i.i.d. position noise ``noise_m`` per axis. Positions are expressed in {cam} via
    ``R_c2b^T`` and start from an arbitrary offset.
    """
    out = {}
    R_c2b = np.asarray(R_c2b, float)
    start = rng.normal(0, 0.05, 3)
    for i, a in enumerate(AXES):
        e = np.eye(3)[i]
        tilt = Rotation.from_rotvec(np.radians(rng.normal(0, direction_err_deg, 3)) * (1 - e)).as_matrix()
        d = tilt @ e
        s = np.linspace(-0.15, 1.15, n).clip(0, 1)
        s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5  # minimum-jerk profile
        perp = np.linalg.svd(d[None])[2][1:]  # two unit vectors orthogonal to d
        phase = rng.uniform(0, 2 * np.pi, 2)
        freq = rng.uniform(4.0, 8.0, 2)  # tremor / jitter: 2-4 cycles per stroke
        env = np.sin(np.pi * s)[:, None]  # the stroke starts and ends on its (tilted) line
        lat = wobble_m * env * (np.sin(np.pi * freq[0] * s[:, None] + phase[0]) * perp[0]
                                + np.sin(np.pi * freq[1] * s[:, None] + phase[1]) * perp[1])
        base = start + travel_m * s[:, None] * d + lat
        out[a] = base @ R_c2b + rng.normal(0, noise_m, (n, 3))  # (R^T p) per row
        start = base[-1]
    return out


