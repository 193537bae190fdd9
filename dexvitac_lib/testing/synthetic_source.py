"""Synthetic sources: contract-valid samples of any stream at its nominal rate.

For testing the recording pipeline (and the ``collect --synthetic`` skeleton) without a
device or a simulation. The values are smooth, seeded signals, not physics: they only
have to be valid, deterministic and distinguishable.

Timing: sample k of a stream is due at ``k / rate`` seconds after the start (a tactile
frame: at its last 1 kHz board sample, see :meth:`SyntheticSource.due_ns`). Offline
(``live=False``) the host stamp is ``start_ns`` + that time + a seeded receive latency
(0.2-0.8 ms, smaller than a period, so stamps stay increasing); live (``live=True``) the
source waits until the clock reaches the due time and stamps the sample with the clock
on release. ``speed`` > 1 runs an accelerated clock (a :class:`ScaledClock`) for tests.
The device stamp is the due time on the device's own clock (a seeded offset).
"""
from __future__ import annotations

import math
import threading
from typing import Iterator

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import (ADC_MAX, ERGONOMICS, ERGONOMICS_RANGE_DEG, NEWTONS_PER_COUNT, STREAMS, TACTILE, TACTILE_SAMPLE_HZ, TACTILE_SHAPE, Sample)
from dexvitac_lib.io.record import ScaledClock, sleep_until
from dexvitac_lib.io.drivers.base import Source

DEFAULT_START_NS = 1_700_000_000 * 1_000_000_000
"""A fixed epoch for offline synthetic episodes (2023-11-14), so output is reproducible."""


def _samples_through(k: int) -> int:
    """Number of 1 kHz tactile board samples in frames 0..k (60 Hz frames)."""
    return math.floor((k + 1) * TACTILE_SAMPLE_HZ / TACTILE.rate_hz + 1e-9)


class SyntheticSource(Source):
    """Contract-valid samples of one stream at its nominal rate.

    Args:
        stream: a name in ``streams.STREAMS``.
        duration_s: how long the source runs (samples due in [0, duration_s)).
        seed: seeds the values, latencies and the device clock offset.
        live: pace samples in (accelerated) real time and stamp them with ``clock``.
        speed: clock acceleration when ``clock`` is not given.
        clock: shared clock with ``now_ns()`` (live mode); default a new ScaledClock(speed).
        start_ns: first due time, offline mode (live mode starts at the clock's now).
        camera_size: (width, height) of synthetic camera frames, px.

    Tactile frames are published at 60 Hz, at (and device-stamped with) the time of their
    last 1 kHz board sample, and carry ``n_samples`` = the number of board samples since
    the previous frame (16 or 17, summing to exactly 1000 per second) and consecutive
    ``seq`` from 0.
    """

    def __init__(
        self,
        stream: str,
        duration_s: float,
        seed: int = 0,
        live: bool = False,
        speed: float = 1.0,
        clock=None,
        *,
        start_ns: int = DEFAULT_START_NS,
        camera_size: tuple[int, int] = (64, 48),
    ):
        if stream not in STREAMS:
            raise ConfigError(f"unknown stream '{stream}'")
        if not duration_s > 0:
            raise ConfigError(f"duration_s must be > 0, got {duration_s}")
        self.stream = stream
        self.duration_s = float(duration_s)
        self.seed = int(seed)
        self.live = bool(live)
        self.clock = clock if clock is not None else (ScaledClock(speed) if live else None)
        self.start_ns = int(start_ns)
        self.camera_size = camera_size
        self._stop = threading.Event()

    @property
    def n_samples(self) -> int:
        """Number of samples the source yields (if not closed early)."""
        return math.ceil(self.duration_s * self.spec.rate_hz - 1e-9)

    def due_ns(self, k: int) -> int:
        """Due time of sample k after the start, ns. A tactile frame is due at its last
        1 kHz board sample (which is also its device stamp)."""
        if self.stream == TACTILE.name:
            return (_samples_through(k) - 1) * 1_000_000
        return int(round(k * 1e9 / self.spec.rate_hz))

    def close(self) -> None:
        self._stop.set()

    def __iter__(self) -> Iterator[Sample]:
        # one Generator per stream, seeded from (seed, stream) so streams are independent
        rng = np.random.default_rng([self.seed, list(STREAMS).index(self.stream)])
        device_offset = int(rng.integers(1, 1000)) * 1_000_000_000
        make = getattr(self, f"_{self.stream}")
        start = self.clock.now_ns() if self.live else self.start_ns
        for k in range(self.n_samples):
            if self._stop.is_set():
                return
            due = self.due_ns(k)
            data = make(k, due * 1e-9, rng)
            if self.live:
                sleep_until(self.clock, start + due, self._stop)
                if self._stop.is_set():
                    return
                host = self.clock.now_ns()
            else:
                host = start + due + int(rng.integers(200_000, 800_000))
            yield Sample(self.stream, host, device_offset + due, data)

    # -- per-stream values (t in seconds since start) ---------------------------------
    def _tactile(self, k: int, t: float, rng: np.random.Generator) -> dict:
        n = _samples_through(k) - _samples_through(k - 1)
        phase = np.linspace(0, 2 * np.pi, TACTILE_SHAPE[0], endpoint=False)[:, None, None]
        level = 0.5 + 0.5 * np.sin(2 * np.pi * 0.5 * t + phase)
        raw = np.clip(level * 2000 + rng.integers(0, 64, TACTILE_SHAPE), 0, ADC_MAX).astype(np.uint16)
        return {
            "raw": raw,
            "force": (raw * NEWTONS_PER_COUNT).astype(np.float32),
            "seq": np.uint32(k),
            "n_samples": np.uint16(n),
        }

    def _glove(self, k: int, t: float, rng: np.random.Generator) -> dict:
        lo = np.array([ERGONOMICS_RANGE_DEG[c][0] for c in ERGONOMICS])
        hi = np.array([ERGONOMICS_RANGE_DEG[c][1] for c in ERGONOMICS])
        s = 0.5 + 0.5 * np.sin(2 * np.pi * 0.3 * t + np.arange(len(ERGONOMICS)) * 0.3)
        return {"ergonomics": (lo + (hi - lo) * s + rng.normal(0, 0.2, len(ERGONOMICS))).astype(np.float32)}

    def _camera(self, k: int, t: float, rng: np.random.Generator) -> dict:
        import cv2

        w, h = self.camera_size
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
        img[..., 2] = int(127 + 127 * math.sin(t))
        x = int((0.5 + 0.4 * math.sin(2 * math.pi * 0.2 * t)) * w)
        cv2.circle(img, (x, h // 2), max(2, h // 6), (255, 255, 255), -1)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
        assert ok
        return {"jpeg": jpeg.tobytes()}

    def _pose(self, k: int, t: float, rng: np.random.Generator) -> dict:
        w = 2 * math.pi * 0.25
        pos = np.array([0.1 * math.sin(w * t), 0.05 * math.cos(w * t), -0.02 * t])
        vel = np.array([0.1 * w * math.cos(w * t), -0.05 * w * math.sin(w * t), -0.02])
        yaw = 0.3 * math.sin(w * t)
        quat = np.array([0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])
        omega = np.array([0.0, 0.3 * w * math.cos(w * t), 0.0])
        return {
            "position": pos + rng.normal(0, 1e-4, 3),
            "orientation": quat,
            "linear_velocity": vel,
            "angular_velocity": omega,
            "confidence": np.uint8(3 if k % 400 else 2),
        }
