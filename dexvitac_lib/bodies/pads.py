"""LongLin-96 pad geometry: the 8×16 taxel grid in the pad frame."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
import numpy as np
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import (TAXEL_COLS, TAXEL_ROWS)
from dexvitac_lib.bodies.human_hand import PAD_SIZE_M, PAD_THICKNESS_M


# --------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class PadGeometry:
    """The taxel grid of one pad, in the pad frame (origin at the centre of the outer
    face, +z the outward normal, +x towards the fingertip, +y across the finger).

    Attributes:
        rows, cols: taxel counts (8 across, 16 along).
        length_m: pad size along +x (the columns), m.
        width_m: pad size along +y (the rows), m.
        ray_depth_m: how far inside the face the taxel rays start (deeper indentation is
            not seen by the rays; the force itself is still counted), m.
        ray_reach_m: how far outside the face they end, m.
        ray_stride: one ray per ray_stride x ray_stride block of taxels, the depth field
            interpolated (bilinear) onto the taxels: 1 = a ray per taxel (128); 2 = 32
            rays, 4x cheaper, enough for contacts wider than ~2 mm (narrower ones fall
            back to the manifold splat).
    """

    rows: int = TAXEL_ROWS
    cols: int = TAXEL_COLS
    length_m: float = PAD_SIZE_M[0]
    width_m: float = PAD_SIZE_M[1]
    ray_depth_m: float = PAD_THICKNESS_M
    ray_reach_m: float = 0.001
    ray_stride: int = 2

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1 or self.length_m <= 0 or self.width_m <= 0:
            raise ConfigError(f"PadGeometry needs positive rows, cols and size, got {self}")
        if self.ray_depth_m <= 0 or self.ray_reach_m < 0:
            raise ConfigError("PadGeometry: ray_depth_m > 0 and ray_reach_m >= 0 required")
        if self.ray_stride < 1 or self.rows % self.ray_stride or self.cols % self.ray_stride:
            raise ConfigError(f"PadGeometry.ray_stride must divide rows and cols, got {self.ray_stride}")

    @property
    def area_mm2(self) -> float:
        return self.length_m * self.width_m * 1e6

    @property
    def pitch_m(self) -> tuple[float, float]:
        """Taxel pitch (along x, along y), m."""
        return self.length_m / self.cols, self.width_m / self.rows

    @cached_property
    def taxel_xy(self) -> np.ndarray:
        """(rows, cols, 2) taxel centres (x, y) in the pad frame, m: row r at
        y = (r - (rows-1)/2) * pitch_y, column c at x = (c - (cols-1)/2) * pitch_x."""
        px, py = self.pitch_m
        x = (np.arange(self.cols) - (self.cols - 1) / 2) * px
        y = (np.arange(self.rows) - (self.rows - 1) / 2) * py
        return np.stack(np.meshgrid(x, y, indexing="xy"), axis=-1)

    @cached_property
    def ray_xyz(self) -> np.ndarray:
        """(n_rays, 3) ray origins on the face (pad frame, z = 0): block centres, m."""
        s = self.ray_stride
        xy = self.taxel_xy.reshape(self.rows // s, s, self.cols // s, s, 2).mean(axis=(1, 3))
        return np.concatenate([xy.reshape(-1, 2), np.zeros((xy.shape[0] * xy.shape[1], 1))], axis=1)

    @cached_property
    def _upsample(self) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear interpolation matrices (rows x rows/s, cols x cols/s), edge-clamped."""
        def matrix(n: int) -> np.ndarray:
            s = self.ray_stride
            m = n // s
            pos = np.clip((np.arange(n) - (s - 1) / 2) / s, 0, m - 1)  # taxel -> coarse index
            lo = np.floor(pos).astype(int)
            hi = np.minimum(lo + 1, m - 1)
            w = np.zeros((n, m))
            w[np.arange(n), lo] += 1 - (pos - lo)
            w[np.arange(n), hi] += pos - lo
            return w
        return matrix(self.rows), matrix(self.cols)

    def upsample(self, coarse: np.ndarray) -> np.ndarray:
        """(rows/s, cols/s) ray values -> (rows, cols) taxel values (bilinear)."""
        wr, wc = self._upsample
        return wr @ coarse @ wc.T

    @cached_property
    def taxel_centres(self) -> np.ndarray:
        """(rows, cols, 3) taxel centres in the pad frame, m (z = 0, on the face)."""
        xy = self.taxel_xy
        return np.concatenate([xy, np.zeros(xy.shape[:2] + (1,))], axis=-1)
