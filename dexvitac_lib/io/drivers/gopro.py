"""GoPro fisheye camera: live OpenCV capture, MP4 + per-frame stamps, intrinsics files.

Two sources of camera Samples (``data = {"jpeg": bytes}``, JPEG of the BGR frame as
OpenCV decodes it, so any JPEG decoder gives the true RGB image):

* :class:`GoProCaptureSource` - ``cv2.VideoCapture`` of a device index (a GoPro in webcam
  mode or behind an HDMI capture card) or of a video file, stamped with the host clock
  as frames are read (like LeRobot's OpenCV camera ``index_or_path``).
* :class:`GoProFileSource` - an MP4 recorded on the camera plus a stamps CSV giving each
  frame's host (and optionally device) time.

Stamps CSV
----------
UTF-8 text, one header line, then one line per video frame in frame order::

    host_ns,device_ns
    1700000000000000000,5000000
    1700000000016666667,21666667

``host_ns`` (required): int64 ns on the shared host clock. ``device_ns`` (optional
column): int64 ns on the camera's clock; leave the column out when there is none. Both
must strictly increase. Blank lines are ignored. :func:`write_stamps` writes this format.

Intrinsics files (:func:`load_intrinsics`)
------------------------------------------
JSON (``.json``) or YAML (``.yaml``/``.yml``), any of these layouts (Kannala-Brandt,
i.e. OpenCV ``cv2.fisheye``; pixels):

* ours: ``{width, height, fx, fy, cx, cy, k: [k1, k2, k3, k4]}`` (optional
  ``model: kannala_brandt | equidistant | kb4``) - what :func:`save_intrinsics` writes;
* ROS ``camera_calibration`` (fisheye) YAML: ``image_width, image_height,
  distortion_model: equidistant, camera_matrix: {data: [9]}, distortion_coefficients:
  {data: [4]}``;
* Kalibr camchain: ``{cam0: {camera_model: pinhole, distortion_model: equidistant,
  intrinsics: [fu, fv, pu, pv], distortion_coeffs: [k1..k4], resolution: [w, h]}}``;
* OpenImuCameraCalibrator / UMI GoPro JSON: ``{image_width, image_height,
  intrinsic_type: FISHEYE, intrinsics: {focal_length, aspect_ratio, principal_pt_x,
  principal_pt_y, radial_distortion_1..4, skew}}`` (fy = focal_length * aspect_ratio).
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import cv2
import numpy as np

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import CAMERA, FisheyeIntrinsics, Sample
from dexvitac_lib.io.drivers.base import Source

if TYPE_CHECKING:
    from dexvitac_lib.io.record import Clock

STREAM = CAMERA.name


# --------------------------------------------------------------------------- frames
def _check_encoding(jpeg_quality: int, size: tuple[int, int] | None) -> None:
    if not 1 <= int(jpeg_quality) <= 100:
        raise ConfigError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
    if size is not None and (len(size) != 2 or min(size) <= 0):
        raise ConfigError(f"size must be (width, height) > 0 px, got {size}")


def encode_jpeg(bgr: np.ndarray, jpeg_quality: int = 90, size: tuple[int, int] | None = None) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 BGR frame, resized to ``size`` = (W, H) if given
    (area interpolation, the right one for shrinking)."""
    if size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(size):
        bgr = cv2.resize(bgr, tuple(int(v) for v in size), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ConfigError(f"JPEG encoding failed for a frame of shape {bgr.shape}")
    return buf.tobytes()


def _open_capture(target: int | str, name: str) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(target)
    if not cap.isOpened():
        cap.release()
        raise RecordingError(name, "OpenCV cannot open this video (not a video, or no such camera)", stream=STREAM)
    return cap


# --------------------------------------------------------------------------- live capture
class GoProCaptureSource(Source):
    """Camera Samples from ``cv2.VideoCapture``.

    Args:
        index_or_path: a camera index (int or digit string, e.g. 0 -> /dev/video0), a
            device path, a stream URL, or a video file.
        clock: the shared host clock (``now_ns()``), e.g. the recorder's; None reads the
            system clock (``time.time_ns``). host_ns is read right after each frame is read.
        jpeg_quality: 1..100.
        size: (width, height) of the JPEG images; None keeps the capture size.
        capture_size: (width, height) to ask a camera for (e.g. (1920, 1080)).
        fps: frame rate to ask a camera for (e.g. 60).

    A camera is live (ends on ``close()``, after the frame being read) and has no device
    stamp (device_ns None). A file ends at its last frame and its device_ns is the
    frame's presentation time in the file (ns from the file's start).
    """

    stream = STREAM

    def __init__(
        self,
        index_or_path: int | str | Path,
        clock: Clock | None = None,
        jpeg_quality: int = 90,
        size: tuple[int, int] | None = None,
        *,
        capture_size: tuple[int, int] | None = None,
        fps: float | None = None,
    ) -> None:
        _check_encoding(jpeg_quality, size)
        self.clock = clock
        self._now_ns = clock.now_ns if clock is not None else time.time_ns
        self.jpeg_quality = int(jpeg_quality)
        self.size = size
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._iterating = False
        target: int | str
        if isinstance(index_or_path, int) or (isinstance(index_or_path, str) and index_or_path.isdigit()):
            target = int(index_or_path)
            self.name, self.live = f"camera index {target}", True
        else:
            target = str(index_or_path)
            self.name = target
            path = Path(target)
            if "://" in target:
                self.live = True
            elif path.exists():
                self.live = not path.is_file()  # /dev/video* nodes are live
            else:
                raise RecordingError(target, "no such video file or camera device", stream=STREAM)
        self._cap = _open_capture(target, self.name)
        if self.live:
            if capture_size:
                self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(capture_size[0]))
                self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(capture_size[1]))
            if fps:
                self._cap.set(cv2.CAP_PROP_FPS, float(fps))

    def __iter__(self) -> Iterator[Sample]:
        with self._lock:
            if self._closed.is_set() or self._iterating:
                return
            self._iterating = True
        try:
            while not self._closed.is_set():
                ok, bgr = self._cap.read()
                host_ns = self._now_ns()
                if not ok:
                    if self.live and not self._closed.is_set():
                        raise RecordingError(self.name, "the camera stopped delivering frames", stream=STREAM)
                    break
                device_ns = None if self.live else int(round(self._cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6))
                yield Sample(STREAM, host_ns, device_ns, {"jpeg": encode_jpeg(bgr, self.jpeg_quality, self.size)})
        finally:
            with self._lock:
                self._iterating = False
                self._cap.release()

    def close(self) -> None:
        # VideoCapture is not safe to release during a read in another thread: a running
        # loop releases it itself after the frame being read.
        with self._lock:
            self._closed.set()
            if not self._iterating:
                self._cap.release()


# --------------------------------------------------------------------------- MP4 + stamps
def write_stamps(path: str | Path, host_ns: np.ndarray, device_ns: np.ndarray | None = None) -> Path:
    """Write a stamps CSV (module docstring) for (N,) int64 host (and device) stamps."""
    host = np.asarray(host_ns, dtype=np.int64)
    lines = ["host_ns" if device_ns is None else "host_ns,device_ns"]
    if device_ns is None:
        lines += [str(int(h)) for h in host]
    else:
        dev = np.asarray(device_ns, dtype=np.int64)
        if dev.shape != host.shape:
            raise ConfigError(f"host_ns {host.shape} and device_ns {dev.shape} differ in length")
        lines += [f"{int(h)},{int(d)}" for h, d in zip(host, dev)]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def read_stamps(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a stamps CSV -> ((N,) int64 host_ns, (N,) int64 device_ns or None).

    Raises:
        RecordingError: missing file, bad header, a non-integer or missing value, or
            stamps that do not strictly increase (naming the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordingError(path, "camera stamps file not found", stream=STREAM) from None
    except (OSError, UnicodeDecodeError) as e:
        raise RecordingError(path, f"cannot read the camera stamps: {e}", stream=STREAM) from None
    lines = [(i, ln.strip()) for i, ln in enumerate(text.splitlines(), 1) if ln.strip()]
    if not lines:
        raise RecordingError(path, "camera stamps file is empty", stream=STREAM)
    header = [c.strip() for c in lines[0][1].split(",")]
    if header not in (["host_ns"], ["host_ns", "device_ns"]):
        raise RecordingError(path, f"line {lines[0][0]}: header must be 'host_ns' or 'host_ns,device_ns', got {lines[0][1]!r}", stream=STREAM)
    rows = np.empty((len(lines) - 1, len(header)), dtype=np.int64)
    for r, (lineno, line) in enumerate(lines[1:]):
        cells = line.split(",")
        if len(cells) != len(header):
            raise RecordingError(path, f"line {lineno}: expected {len(header)} values, got {line!r}", stream=STREAM)
        try:
            rows[r] = [int(c) for c in cells]
        except (ValueError, OverflowError):
            raise RecordingError(path, f"line {lineno}: not an int64 ns stamp: {line!r}", stream=STREAM) from None
    for col, name in enumerate(header):
        bad = np.flatnonzero(np.diff(rows[:, col]) <= 0)
        if bad.size:
            lineno = lines[int(bad[0]) + 2][0]
            raise RecordingError(path, f"line {lineno}: {name} does not increase ({rows[bad[0] + 1, col]} after {rows[bad[0], col]})", stream=STREAM)
    return rows[:, 0].copy(), (rows[:, 1].copy() if len(header) == 2 else None)


class GoProFileSource(Source):
    """Camera Samples from an MP4 and its stamps CSV (finite, in frame order).

    Args:
        mp4_path: the video.
        stamps_path: the stamps CSV (module docstring), one line per video frame.
        jpeg_quality: 1..100.
        size: (width, height) of the JPEG images; None keeps the video's size.
    Raises:
        RecordingError: missing files, unreadable video, a stamp count that differs from
            the frame count (here, or while reading if the container's count was wrong),
            non-monotonic stamps.
    """

    stream = STREAM
    live = False

    def __init__(self, mp4_path: str | Path, stamps_path: str | Path, jpeg_quality: int = 90,
                 size: tuple[int, int] | None = None) -> None:
        _check_encoding(jpeg_quality, size)
        self.mp4_path, self.stamps_path = Path(mp4_path), Path(stamps_path)
        self.jpeg_quality, self.size = int(jpeg_quality), size
        if not self.mp4_path.is_file():
            raise RecordingError(self.mp4_path, "camera video file not found", stream=STREAM)
        self.host_ns, self.device_ns = read_stamps(self.stamps_path)
        cap = _open_capture(str(self.mp4_path), str(self.mp4_path))
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        if count > 0 and count != len(self.host_ns):
            raise RecordingError(self.mp4_path, self._mismatch(count), stream=STREAM)

    def _mismatch(self, frames: int | str) -> str:
        return f"video has {frames} frames but {self.stamps_path.name} has {len(self.host_ns)} stamps"

    def __len__(self) -> int:
        return len(self.host_ns)

    def __iter__(self) -> Iterator[Sample]:
        cap = _open_capture(str(self.mp4_path), str(self.mp4_path))
        try:
            for i, host in enumerate(self.host_ns):
                ok, bgr = cap.read()
                if not ok:
                    raise RecordingError(self.mp4_path, self._mismatch(i), stream=STREAM)
                device = None if self.device_ns is None else int(self.device_ns[i])
                yield Sample(STREAM, int(host), device, {"jpeg": encode_jpeg(bgr, self.jpeg_quality, self.size)})
            if cap.grab():
                raise RecordingError(self.mp4_path, self._mismatch(f"more than {len(self.host_ns)}"), stream=STREAM)
        finally:
            cap.release()


# --------------------------------------------------------------------------- intrinsics
def _load_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordingError(path, "intrinsics file not found", stream=STREAM) from None
    except (OSError, UnicodeDecodeError) as e:
        raise RecordingError(path, f"cannot read the intrinsics file: {e}", stream=STREAM) from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml  # JSON is YAML too

            # OpenCV FileStorage headers ("%YAML:1.0") are not valid YAML 1.1 directives.
            data = yaml.safe_load("\n".join(l for l in text.splitlines() if not l.startswith("%YAML")))
    except Exception as e:  # noqa: BLE001 - any parser error becomes one clear message
        raise RecordingError(path, f"not valid JSON/YAML: {e}", stream=STREAM) from None
    if not isinstance(data, dict):
        raise RecordingError(path, "intrinsics file must hold a mapping", stream=STREAM)
    return data


def _matrix_data(v: Any) -> list[float]:
    return list(v["data"]) if isinstance(v, dict) else list(np.ravel(v))


def _parse_intrinsics(d: dict[str, Any]) -> FisheyeIntrinsics:
    """Pick the layout by its keys (see the module docstring)."""
    kb = ("kannala_brandt", "kannala-brandt", "equidistant", "kb4", "fisheye")
    if "fx" in d:  # ours
        if str(d.get("model", "kannala_brandt")).lower() not in kb:
            raise ValueError(f"model {d['model']!r} is not Kannala-Brandt")
        return FisheyeIntrinsics(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                                 float(d["cx"]), float(d["cy"]), tuple(float(x) for x in d["k"]))
    if "camera_matrix" in d:  # ROS camera_calibration
        if str(d.get("distortion_model", "equidistant")).lower() not in kb:
            raise ValueError(f"distortion_model {d['distortion_model']!r} is not equidistant (Kannala-Brandt)")
        K = _matrix_data(d["camera_matrix"])
        D = _matrix_data(d["distortion_coefficients"])
        if len(K) != 9:
            raise ValueError(f"camera_matrix needs 9 values, got {len(K)}")
        return FisheyeIntrinsics(int(d["image_width"]), int(d["image_height"]), float(K[0]), float(K[4]),
                                 float(K[2]), float(K[5]), tuple(float(x) for x in D))
    if "intrinsics" in d and isinstance(d["intrinsics"], dict):  # OpenImuCameraCalibrator / UMI
        if str(d.get("intrinsic_type", "FISHEYE")).upper() != "FISHEYE":
            raise ValueError(f"intrinsic_type {d['intrinsic_type']!r} is not FISHEYE")
        i = d["intrinsics"]
        if abs(float(i.get("skew", 0.0))) > 1e-9:
            raise ValueError("a non-zero skew is not supported by the Kannala-Brandt model used here")
        f = float(i["focal_length"])
        return FisheyeIntrinsics(int(d["image_width"]), int(d["image_height"]), f, f * float(i.get("aspect_ratio", 1.0)),
                                 float(i["principal_pt_x"]), float(i["principal_pt_y"]),
                                 tuple(float(i[f"radial_distortion_{n}"]) for n in range(1, 5)))
    cams = sorted(k for k, v in d.items() if isinstance(v, dict) and "distortion_coeffs" in v)
    if cams:  # Kalibr camchain: the first camera
        c = d[cams[0]]
        if str(c.get("distortion_model", "equidistant")).lower() not in kb:
            raise ValueError(f"{cams[0]} distortion_model {c['distortion_model']!r} is not equidistant")
        fu, fv, pu, pv = (float(x) for x in c["intrinsics"])
        w, h = (int(x) for x in c["resolution"])
        return FisheyeIntrinsics(w, h, fu, fv, pu, pv, tuple(float(x) for x in c["distortion_coeffs"]))
    raise KeyError("fx")


def load_intrinsics(path: str | Path) -> FisheyeIntrinsics:
    """Kannala-Brandt intrinsics from a JSON/YAML calibration file (layouts: module docstring).

    Raises:
        RecordingError: missing/unreadable file, unknown layout, a missing key, a
            non-fisheye model or invalid values (naming the file and the problem).
    """
    path = Path(path)
    data = _load_mapping(path)
    try:
        return _parse_intrinsics(data)
    except KeyError as e:
        raise RecordingError(path, f"intrinsics lack key {e} (layouts: fx/fy/cx/cy/k, ROS camera_calibration, "
                                   "Kalibr camchain, OpenImuCameraCalibrator)", stream=STREAM) from None
    except (TypeError, ValueError) as e:
        raise RecordingError(path, f"invalid intrinsics: {e}", stream=STREAM) from None


def save_intrinsics(intr: FisheyeIntrinsics, path: str | Path) -> Path:
    """Write ``intr`` as our JSON layout (readable by :func:`load_intrinsics`)."""
    path = Path(path)
    d = {"model": "kannala_brandt", "width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy,
         "cx": intr.cx, "cy": intr.cy, "k": list(intr.k)}
    path.write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")
    return path
