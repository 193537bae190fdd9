"""RealSense T265 pose (VIO) source via ``pyrealsense2``.

The conversion from a pose frame to a pose ``Sample`` is the pure function
:func:`pose_sample_from_frame`; :class:`T265Source` only runs the pipeline loop around it.
``pyrealsense2`` is imported only when a real pipeline is opened, so this module imports
(and is tested) without it. Note: librealsense removed T265 support in v2.54.1, so a
real T265 needs librealsense / pyrealsense2 v2.53.1 or older (for a Python without a
wheel of that version, build librealsense v2.53.1 with its Python bindings).

Axes are the T265's own (+X right, +Y up, +Z back, i.e. out of the lens' rear), as
``streams.T265_AXES`` says; nothing is re-mapped here (arm retargeting solves R_c2b).
Velocities are the device's, in the same (odometry) frame as the position.
"""
from __future__ import annotations

import math
import threading
import time
from decimal import Decimal
from typing import TYPE_CHECKING, Any, Callable, Iterator, Protocol

import numpy as np

from dexvitac_lib.errors import ConfigError, DexViTacError
from dexvitac_lib.io.streams import POSE, Sample
from dexvitac_lib.io.drivers.base import Source

if TYPE_CHECKING:
    from dexvitac_lib.io.record import Clock


class PipelineLike(Protocol):
    """What T265Source needs from a (started) ``rs2.pipeline``."""

    def wait_for_frames(self, timeout_ms: int) -> Any: ...

    def stop(self) -> None: ...


def _vec3(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _ms_to_ns(stamp_ms: float) -> int:
    """ms (float) -> int ns through the float's shortest decimal: an epoch stamp in ms
    (~1.7e12) has a 0.24 us ulp, so ``stamp_ms * 1e6`` would smear the device's
    microsecond values; the decimal keeps them exact."""
    return int(round(Decimal(repr(stamp_ms)) * 1_000_000))


def pose_sample_from_frame(frame: Any, host_ns: int) -> Sample:
    """Pure conversion of one ``rs2.pose_frame`` into a pose ``Sample``.

    Args:
        frame: anything with ``get_pose_data()`` (an ``rs2.pose`` with ``translation``,
            ``rotation`` (fields x, y, z, w), ``velocity``, ``angular_velocity``,
            ``tracker_confidence``) and ``get_timestamp()`` (ms, float).
        host_ns: shared host clock at reception, int ns.
    Returns:
        Sample(stream="pose", device_ns = the frame timestamp in int ns) with position (3,)
        m, orientation (4,) xyzw, linear_velocity (3,) m/s, angular_velocity (3,) rad/s
        (all float64) and confidence np.uint8 (0 failed, 1 low, 2 medium, 3 high).
    Raises:
        DexViTacError: a confidence outside 0..3 or a non-finite timestamp.
    """
    pose = frame.get_pose_data()
    confidence = int(pose.tracker_confidence)
    if not 0 <= confidence <= 3:
        raise DexViTacError(f"T265 pose frame has tracker_confidence {confidence}, expected 0..3")
    stamp_ms = float(frame.get_timestamp())
    if not math.isfinite(stamp_ms):
        raise DexViTacError(f"T265 pose frame has a non-finite timestamp {stamp_ms}")
    q = pose.rotation
    return Sample(
        stream=POSE.name,
        host_ns=int(host_ns),
        device_ns=_ms_to_ns(stamp_ms),
        data={
            "position": _vec3(pose.translation),
            "orientation": np.array([q.x, q.y, q.z, q.w], dtype=np.float64),
            "linear_velocity": _vec3(pose.velocity),
            "angular_velocity": _vec3(pose.angular_velocity),
            "confidence": np.uint8(confidence),
        },
    )


def _realsense_pipeline(serial: str | None) -> PipelineLike:
    """Start an ``rs2.pipeline`` streaming poses from the T265 (the one with ``serial``)."""
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError:
        raise DexViTacError(
            "T265Source needs the RealSense SDK's Python bindings: `pip install pyrealsense2` "
            "(T265 support ends with librealsense v2.53.1, so use that version or older) "
            "and a RealSense T265 connected over USB"
        ) from None
    cfg = rs.config()
    if serial:
        cfg.enable_device(str(serial))
    cfg.enable_stream(rs.stream.pose)
    pipe = rs.pipeline()
    try:
        pipe.start(cfg)
    except RuntimeError as e:
        which = f"T265 {serial}" if serial else "a T265"
        raise DexViTacError(f"cannot start {which} pose stream: {e}") from None
    return pipe


class T265Source(Source):
    """Live pose Samples from a RealSense T265 (200 Hz).

    Args:
        serial: the device's serial number; None takes the first T265.
        clock: the shared host clock (``now_ns()``), e.g. the recorder's; None reads the
            system clock (``time.time_ns``). host_ns is read when ``wait_for_frames`` returns.
        pipeline_factory: ``serial -> started pipeline`` (tests inject a fake); default
            starts a pyrealsense2 pipeline with the pose stream enabled.
        timeout_ms: one ``wait_for_frames`` wait; bounds how long ``close()`` takes.
        stall_s: raise DexViTacError when no pose arrives for this long.

    ``frames`` counts poses yielded, ``repeats`` frames skipped because their frame
    number was not new.
    """

    stream = POSE.name
    live = True

    def __init__(
        self,
        serial: str | None = None,
        clock: Clock | None = None,
        *,
        pipeline_factory: Callable[[str | None], PipelineLike] | None = None,
        timeout_ms: int = 100,
        stall_s: float = 5.0,
    ) -> None:
        if timeout_ms <= 0 or stall_s <= 0:
            raise ConfigError(f"T265Source needs timeout_ms > 0 and stall_s > 0, got {timeout_ms}, {stall_s}")
        self.serial = serial
        self.clock = clock
        self._now_ns = clock.now_ns if clock is not None else time.time_ns
        self.timeout_ms = int(timeout_ms)
        self.stall_s = float(stall_s)
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self.frames = 0
        self.repeats = 0
        self._pipe: PipelineLike | None = (pipeline_factory or _realsense_pipeline)(serial)

    def __iter__(self) -> Iterator[Sample]:
        last_number = None
        last_pose = time.monotonic()
        while not self._closed.is_set():
            pipe = self._pipe
            if pipe is None:
                break
            if time.monotonic() - last_pose > self.stall_s:
                which = f"T265 {self.serial}" if self.serial else "the T265"
                raise DexViTacError(f"{which} delivered no pose for {self.stall_s:.1f} s")
            try:
                frames = pipe.wait_for_frames(self.timeout_ms)
            except RuntimeError:  # librealsense signals a timeout (and a stop) this way
                continue
            host_ns = self._now_ns()
            pose = frames.get_pose_frame()
            if not pose:
                continue
            number = pose.get_frame_number()
            if number == last_number:
                self.repeats += 1
                continue
            last_number = number
            last_pose = time.monotonic()
            self.frames += 1
            yield pose_sample_from_frame(pose, host_ns)

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass
