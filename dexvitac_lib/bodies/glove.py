"""Glove calibration: how an operator's Manus readings relate to their true joint angles."""
from __future__ import annotations

import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
from dexvitac_lib.errors import ConfigError, RecordingError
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
        if not np.isfinite(self.offset_deg).all():
            raise ConfigError(f"glove offsets must be finite, got {self.offset_deg}")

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


# ------------------------------------------------------------ calibration files
def save_glove_calibrations(path: str | Path, calibrations: Mapping[str, GloveCalibration]) -> Path:
    """Write operator -> calibration as JSON (``{"operators": {name: {"offset_deg": [20], "scale": [20]}}}``,
    ERGONOMICS order), the file ``retarget --glove-calibration`` reads."""
    doc = {"channels": list(ERGONOMICS),
           "operators": {op: {"offset_deg": list(c.offset_deg), "scale": list(c.scale)}
                         for op, c in sorted(calibrations.items())}}
    path = Path(path)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def load_glove_calibrations(path: str | Path) -> dict[str, GloveCalibration]:
    """Read a file of :func:`save_glove_calibrations`.

    Raises:
        RecordingError: unreadable, not that format, or another channel order (the file is named).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        if doc.get("channels", list(ERGONOMICS)) != list(ERGONOMICS):
            raise ValueError(f"channels {doc['channels']} are not the ERGONOMICS order")
        return {str(op): GloveCalibration(tuple(map(float, c["offset_deg"])), tuple(map(float, c["scale"])))
                for op, c in doc["operators"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError, ConfigError) as exc:
        raise RecordingError(path, f"glove calibration file unreadable ({exc.__class__.__name__}: {exc})") from None
