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
