"""An MP4 of a rollout: the wrist fisheye with the five pads' tactile maps beneath it.

Encoded with PyAV (``av``, pinned in environment.txt), H.264 ``yuv420p`` at the env's
60 Hz. Each pad's 8x16 taxel map (N) is drawn as a heat map on a shared scale
(0..``vmax_n``) in the order thumb, index, middle, ring, little.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dexvitac_lib.errors import ConfigError

FPS = 60
DEFAULT_VMAX_N = 0.5
"""Per-taxel force at full colour (N): a firm pinch spreads ~2-5 N over a pad's ~20-40
loaded taxels, i.e. ~0.1-0.3 N each, so 0.5 N keeps contact visible without saturating."""


def tactile_strip(tactile: np.ndarray, width: int, vmax_n: float = DEFAULT_VMAX_N) -> np.ndarray:
    """(5, 8, 16) N -> (h, width, 3) uint8 RGB: the five pads side by side, each pad's
    16 taxel rows upright (8 wide), coloured with the inferno map."""
    import cv2

    tactile = np.asarray(tactile, np.float32)
    if tactile.shape != (5, 8, 16):
        raise ConfigError(f"tactile frame must be (5, 8, 16), got {tactile.shape}")
    tile_w = max(8, width // 5)
    tile_h = 2 * tile_w  # a pad is 8 x 16 taxels: twice as tall as wide
    tiles = []
    for pad in tactile:
        u8 = np.clip(pad.T / vmax_n * 255.0, 0, 255).astype(np.uint8)  # (16, 8): rows along the finger
        big = cv2.resize(u8, (tile_w, tile_h), interpolation=cv2.INTER_NEAREST)
        tiles.append(cv2.cvtColor(cv2.applyColorMap(big, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB))
    strip = np.concatenate(tiles, axis=1)
    out = np.zeros((tile_h, width, 3), np.uint8)
    out[:, : min(width, strip.shape[1])] = strip[:, :width]
    return out


def compose_frame(image: np.ndarray | None, tactile: np.ndarray, width: int = 160,
                  vmax_n: float = DEFAULT_VMAX_N) -> np.ndarray:
    """The fisheye image (H, W, 3) uint8 (or a black square without a camera) over the
    tactile strip; height and width rounded down to even numbers (H.264 needs them)."""
    if image is None:
        image = np.zeros((width, width, 3), np.uint8)
    strip = tactile_strip(tactile, image.shape[1], vmax_n)
    frame = np.concatenate([image, strip], axis=0)
    h, w = frame.shape[0] // 2 * 2, frame.shape[1] // 2 * 2
    return np.ascontiguousarray(frame[:h, :w])


def write_rollout_video(path: str | Path, images: np.ndarray | None, tactile: np.ndarray, fps: int = FPS,
                        vmax_n: float = DEFAULT_VMAX_N) -> Path:
    """Write ``path`` (MP4): frame t = fisheye ``images[t]`` (T, H, W, 3) uint8 (None:
    tactile only) over the tactile maps ``tactile[t]`` (T, 5, 8, 16) N. Returns the path."""
    import av

    path = Path(path)
    tactile = np.asarray(tactile)
    if images is not None and len(images) != len(tactile):
        raise ConfigError(f"{path}: {len(images)} images for {len(tactile)} tactile frames")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = None
        for t in range(len(tactile)):
            frame = compose_frame(None if images is None else images[t], tactile[t], vmax_n=vmax_n)
            if stream is None:
                stream = container.add_stream("libx264", rate=fps)
                stream.width, stream.height = frame.shape[1], frame.shape[0]
                stream.pix_fmt = "yuv420p"
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    return path
