"""Glove calibration: how an operator's Manus readings relate to their true joint angles."""
from __future__ import annotations

import zlib
from dataclasses import dataclass
import numpy as np
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import ERGONOMICS, ERGONOMICS_RANGE_DEG


# --------------------------------------------------------------------------- glove
_ERGO_LO = np.array([ERGONOMICS_RANGE_DEG[c][0] for c in ERGONOMICS])


_ERGO_HI = np.array([ERGONOMICS_RANGE_DEG[c][1] for c in ERGONOMICS])


@dataclass(frozen=True)
class GloveCalibration:
    """An operator's glove calibration: ergonomics = scale * true angle + offset.

    A Manus calibration fits each wearer with a few poses; the residual error is a
    per-channel offset of a few degrees and a gain error of a few percent, different
    for each operator (hand size, glove fit) and stable across their episodes.

    Attributes:
        offset_deg: (20,) deg, ERGONOMICS order.
        scale: (20,) dimensionless.
    """

    offset_deg: tuple[float, ...]
    scale: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.offset_deg) != len(ERGONOMICS) or len(self.scale) != len(ERGONOMICS):
            raise ConfigError(f"a glove calibration needs {len(ERGONOMICS)} offsets and scales")
        if not all(0.5 <= s <= 1.5 for s in self.scale):
            raise ConfigError(f"glove scale out of [0.5, 1.5]: {self.scale}")

    @classmethod
    def identity(cls) -> "GloveCalibration":
        return cls((0.0,) * len(ERGONOMICS), (1.0,) * len(ERGONOMICS))

    @classmethod
    def for_operator(cls, operator: str, offset_sd_deg: float = 3.0, scale_sd: float = 0.05) -> "GloveCalibration":
        """The (deterministic) calibration of a named operator: same name, same values."""
        rng = np.random.default_rng(zlib.crc32(f"glove-calibration:{operator}".encode()))
        off = rng.normal(0.0, offset_sd_deg, len(ERGONOMICS))
        scale = np.clip(rng.normal(1.0, scale_sd, len(ERGONOMICS)), 0.8, 1.2)
        return cls(tuple(float(v) for v in off), tuple(float(v) for v in scale))


# ------------------------------------------------------------ prompted-pose calibration
PROMPTED_POSE_FRACTIONS: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7, 0.9)
"""The prompted calibration poses, as the fraction of each joint's range (lower -> upper
limit of ``JOINT_LIMITS_RAD``): from an open hand through three half-closed ones to a near fist - the
kind of poses a Manus calibration prompts the wearer to hold, spanning each channel's
range so that offset and gain are both identified."""


def prompted_poses(fractions: tuple[float, ...] = PROMPTED_POSE_FRACTIONS) -> np.ndarray:
    """(P, 20) rad: the prompted poses, ``HUMAN_JOINTS`` order."""
    from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD

    lo, hi = JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1]
    return np.array([lo + f * (hi - lo) for f in fractions])


def fit_calibration(readings_deg: np.ndarray, poses_rad: np.ndarray) -> GloveCalibration:
    """An operator's glove calibration from a prompted-pose recording: per channel, the
    least-squares line ``reading = scale * angle + offset`` through every sample.

    Args:
        readings_deg: (P, S, 20) ergonomics, deg: S samples while holding each of P poses
            (non-finite samples are ignored).
        poses_rad: (P, 20) the prompted joint angles, rad.
    Returns:
        the fitted calibration (scale clipped to [0.5, 1.5]; a channel whose prompted
        poses span under 5 deg gets scale 1 and the mean offset).
    Raises:
        ConfigError: shapes disagree, or a channel has no finite sample.
    """
    r = np.asarray(readings_deg, float)
    q = np.degrees(np.asarray(poses_rad, float))
    n = len(ERGONOMICS)
    if r.ndim != 3 or r.shape[2] != n or q.shape != (r.shape[0], n):
        raise ConfigError(f"prompted calibration: readings (P, S, {n}) deg and poses (P, {n}) rad, "
                          f"got {r.shape} and {q.shape}")
    x = np.broadcast_to(q[:, None, :], r.shape).reshape(-1, n)
    y = r.reshape(-1, n)
    off, scale = np.zeros(n), np.ones(n)
    for c in range(n):
        ok = np.isfinite(y[:, c])
        if not ok.any():
            raise ConfigError(f"prompted calibration: channel {ERGONOMICS[c]} has no finite sample")
        xc, yc = x[ok, c], y[ok, c]
        if np.ptp(xc) >= 5.0:
            scale[c], off[c] = np.polyfit(xc, yc, 1)
        else:
            off[c] = float(np.mean(yc - xc))
    return GloveCalibration(tuple(float(v) for v in off), tuple(float(v) for v in np.clip(scale, 0.5, 1.5)))
