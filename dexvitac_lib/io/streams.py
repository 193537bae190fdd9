"""The data contract: the four DexViTac streams, their units, shapes, rates and ROS2 types.

Everything that records, reads or processes a DexViTac episode goes through the names
defined here, so a real rig and the simulated rig are interchangeable.

Time
----
All timestamps are int64 nanoseconds.

* ``host_ns``  - the shared host clock (ROS2 system clock) at which the sample was
  received. It is written in ``header.stamp`` where the message has a header, and as the
  bag's log (receive) time of every message.
* ``device_ns`` - the device's own clock, where the device has one. The tactile message
  carries it in ``device_stamp``; glove, camera and pose messages have no field for it,
  so the recorder writes a ``sensor_msgs/msg/TimeReference`` on ``<topic>/time_reference``
  for each message (``header.stamp`` = host stamp, ``time_ref`` = device stamp). A bag
  recorded by ``ros2 bag record`` on a real rig without those topics simply has no device
  stamps for those streams (``device_ns is None``).

Streams
-------
=========  =========================================  =======  ==============================
stream     topic / message type                        rate     fields (per sample)
=========  =========================================  =======  ==============================
tactile    /dexvitac/tactile                           60 Hz    raw (5,8,16) uint16 ADC counts
           dexvitac_msgs/msg/TactileArray              frames   force (5,8,16) float32 N
                                                       of 1 kHz seq uint32, n_samples uint16
glove      /manus_glove_0                              120 Hz   ergonomics (20,) float32 deg
           manus_ros2_msgs/msg/ManusGlove
camera     /gopro/image_raw/compressed                 60 Hz    jpeg (bytes, fisheye image)
           sensor_msgs/msg/CompressedImage
           /gopro/camera_info  sensor_msgs/msg/CameraInfo, once per episode (Kannala-Brandt)
pose       /camera/odom/sample                         200 Hz   position (3,) m, orientation
           nav_msgs/msg/Odometry                                (4,) xyzw, linear_velocity (3,)
                                                                m/s, angular_velocity (3,)
                                                                rad/s, confidence uint8 0-3
=========  =========================================  =======  ==============================
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# --------------------------------------------------------------------------- tactile
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
N_FINGERS = len(FINGERS)
TAXEL_ROWS = 8
TAXEL_COLS = 16
TACTILE_SHAPE = (N_FINGERS, TAXEL_ROWS, TAXEL_COLS)
PAD_AREA_MM2 = 140.0
"""Sensing area of one HIT LongLin-96 pad (8x16 taxels)."""
FORCE_RANGE_N = 20.0
"""Full scale per pad; readings saturate here."""
FORCE_RESOLUTION_N = 0.01
ADC_BITS = 12
ADC_MAX = (1 << ADC_BITS) - 1
NEWTONS_PER_COUNT = FORCE_RANGE_N / ADC_MAX
"""Nominal conversion of a taxel's ADC count to newtons (the board applies per-taxel gain)."""
TACTILE_SAMPLE_HZ = 1000.0
"""The board samples every taxel at 1 kHz ..."""
TACTILE_FRAME_HZ = 60.0
"""... and publishes the mean of the samples since the previous frame at 60 Hz (the
alignment anchors). ``n_samples`` says how many 1 kHz samples a frame holds, so that a
recording can be checked for lost samples: sum(n_samples) == 1000 * duration."""

# --------------------------------------------------------------------------- glove
GLOVE_HZ = 120.0
MANUS_FINGERS: tuple[str, ...] = ("Thumb", "Index", "Middle", "Ring", "Pinky")
MANUS_JOINTS: tuple[str, ...] = ("MCPSpread", "MCPStretch", "PIPStretch", "DIPStretch")
ERGONOMICS: tuple[str, ...] = tuple(f + j for f in MANUS_FINGERS for j in MANUS_JOINTS)
"""The 20 Manus ergonomics channels, degrees, in our canonical order (finger-major)."""
ERGONOMICS_RANGE_DEG: dict[str, tuple[float, float]] = {
    # Typical Manus Core ergonomics ranges (degrees). Spread is abduction (+) /
    # adduction (-) about the MCP; stretch is flexion (+) / extension (-).
    "ThumbMCPSpread": (-40.0, 60.0),
    "ThumbMCPStretch": (-30.0, 90.0),
    "ThumbPIPStretch": (-30.0, 90.0),
    "ThumbDIPStretch": (-30.0, 90.0),
    **{f + "MCPSpread": (-30.0, 30.0) for f in MANUS_FINGERS[1:]},
    **{f + "MCPStretch": (-30.0, 100.0) for f in MANUS_FINGERS[1:]},
    **{f + "PIPStretch": (-10.0, 120.0) for f in MANUS_FINGERS[1:]},
    **{f + "DIPStretch": (-10.0, 90.0) for f in MANUS_FINGERS[1:]},
}
STRETCH_SPREAD_DROPPED = "MiddleMCPSpread"
"""The paper's hand state h_t is a 19-DOF stretch/spread vector. Manus measures each
finger's spread against the hand's midline, which runs along the middle finger, so the
middle finger's own spread is the reference (near zero, and its variation is whole-hand
yaw already captured by the wrist pose). We drop it: 20 ergonomics - 1 = 19 DOF."""
STRETCH_SPREAD: tuple[str, ...] = tuple(c for c in ERGONOMICS if c != STRETCH_SPREAD_DROPPED)
STRETCH_SPREAD_INDEX = np.array([ERGONOMICS.index(c) for c in STRETCH_SPREAD])


def stretch_spread(ergonomics: np.ndarray) -> np.ndarray:
    """The 19-DOF stretch/spread vector h_t from the 20 ergonomics values.

    Args:
        ergonomics: (..., 20) degrees, canonical ``ERGONOMICS`` order.
    Returns:
        (..., 19) degrees, ``STRETCH_SPREAD`` order.
    """
    ergonomics = np.asarray(ergonomics)
    if ergonomics.shape[-1] != len(ERGONOMICS):
        raise ValueError(f"expected (..., {len(ERGONOMICS)}) ergonomics, got {ergonomics.shape}")
    return ergonomics[..., STRETCH_SPREAD_INDEX]


# --------------------------------------------------------------------------- camera
CAMERA_HZ = 60.0
CAMERA_FOV_DEG = 177.0
REAL_CAMERA_SIZE = (1920, 1080)
SIM_CAMERA_SIZE = (224, 224)
"""Default simulated image size (width, height): small, policy-sized."""


@dataclass(frozen=True)
class FisheyeIntrinsics:
    """Kannala-Brandt (OpenCV ``cv2.fisheye``) intrinsics, stored once per episode.

    Projection: theta = angle from the optical axis, r(theta) = theta (1 + k1 th^2 +
    k2 th^4 + k3 th^6 + k4 th^8), u = fx * r * x/rho + cx, v = fy * r * y/rho + cy.
    Written in the bag as ``sensor_msgs/msg/CameraInfo`` with distortion_model
    "equidistant", D = (k1, k2, k3, k4), K = [fx 0 cx; 0 fy cy; 0 0 1].

    Attributes: width, height (px); fx, fy, cx, cy (px); k (k1..k4, dimensionless).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"invalid fisheye intrinsics: {self}")
        if len(self.k) != 4:
            raise ValueError("Kannala-Brandt needs exactly 4 distortion coefficients")

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """(4,) distortion vector k1..k4."""
        return np.array(self.k, dtype=float)

    @classmethod
    def equidistant(cls, width: int, height: int, fov_deg: float = CAMERA_FOV_DEG) -> "FisheyeIntrinsics":
        """An ideal equidistant lens (r = f theta) whose FOV fills the image's shorter side."""
        f = (min(width, height) / 2.0) / math.radians(fov_deg / 2.0)
        return cls(width, height, f, f, width / 2.0, height / 2.0)


# --------------------------------------------------------------------------- pose
POSE_HZ = 200.0
T265_AXES = "+X right, +Y up, +Z back (out of the lens' rear)"
T265_LINEAR_ACCEL_COV = 0.01
"""realsense-ros encodes tracker confidence c (0-3) in the odometry covariance diagonal:
pose variance = linear_accel_cov * 10**(3 - c). We write and read it the same way."""


def confidence_to_covariance(confidence: int) -> float:
    """Pose covariance diagonal value for a T265 tracker confidence (0 failed ... 3 high)."""
    return T265_LINEAR_ACCEL_COV * 10.0 ** (3 - int(confidence))


def covariance_to_confidence(cov: float) -> int:
    """Inverse of :func:`confidence_to_covariance`, clipped to 0..3."""
    if not cov > 0:
        return 0
    return int(np.clip(round(3 - math.log10(cov / T265_LINEAR_ACCEL_COV)), 0, 3))


# --------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class FieldSpec:
    """One field of a stream sample: shape (per sample), numpy dtype, unit."""

    shape: tuple[int, ...]
    dtype: str
    unit: str


@dataclass(frozen=True)
class StreamSpec:
    """A stream of the contract: where it lives in a bag and what a sample holds."""

    name: str
    topic: str
    msgtype: str
    rate_hz: float
    fields: dict[str, FieldSpec]
    device: str
    device_stamp_in_message: bool

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    @property
    def time_reference_topic(self) -> str:
        """Side topic carrying device stamps for messages that have no field for them."""
        return self.topic + "/time_reference"


TACTILE = StreamSpec(
    name="tactile",
    topic="/dexvitac/tactile",
    msgtype="dexvitac_msgs/msg/TactileArray",
    rate_hz=TACTILE_FRAME_HZ,
    fields={
        "raw": FieldSpec(TACTILE_SHAPE, "uint16", "ADC counts (12 bit)"),
        "force": FieldSpec(TACTILE_SHAPE, "float32", "N"),
        "seq": FieldSpec((), "uint32", "frame sequence number"),
        "n_samples": FieldSpec((), "uint16", "1 kHz samples averaged in this frame"),
    },
    device="HIT LongLin-96 x5 (8x16 taxels, 0-20 N)",
    device_stamp_in_message=True,
)
GLOVE = StreamSpec(
    name="glove",
    topic="/manus_glove_0",
    msgtype="manus_ros2_msgs/msg/ManusGlove",
    rate_hz=GLOVE_HZ,
    fields={"ergonomics": FieldSpec((len(ERGONOMICS),), "float32", "deg")},
    device="Manus Quantum Metagloves",
    device_stamp_in_message=False,
)
CAMERA = StreamSpec(
    name="camera",
    topic="/gopro/image_raw/compressed",
    msgtype="sensor_msgs/msg/CompressedImage",
    rate_hz=CAMERA_HZ,
    fields={"jpeg": FieldSpec((), "bytes", "JPEG-encoded fisheye image")},
    device="GoPro Hero 12 + Max Lens Mod 2.0 (177 deg)",
    device_stamp_in_message=False,
)
POSE = StreamSpec(
    name="pose",
    topic="/camera/odom/sample",
    msgtype="nav_msgs/msg/Odometry",
    rate_hz=POSE_HZ,
    fields={
        "position": FieldSpec((3,), "float64", "m (T265 axes)"),
        "orientation": FieldSpec((4,), "float64", "quaternion xyzw"),
        "linear_velocity": FieldSpec((3,), "float64", "m/s"),
        "angular_velocity": FieldSpec((3,), "float64", "rad/s"),
        "confidence": FieldSpec((), "uint8", "tracker confidence 0-3"),
    },
    device="RealSense T265 (VIO)",
    device_stamp_in_message=False,
)
STREAMS: dict[str, StreamSpec] = {s.name: s for s in (TACTILE, GLOVE, CAMERA, POSE)}
STREAM_NAMES: tuple[str, ...] = tuple(STREAMS)
CAMERA_INFO_TOPIC = "/gopro/camera_info"
CAMERA_INFO_MSGTYPE = "sensor_msgs/msg/CameraInfo"
TIME_REFERENCE_MSGTYPE = "sensor_msgs/msg/TimeReference"

# Message definitions not in the standard ROS2 typestore. They are embedded in every bag
# we write, so any MCAP / ROS2 tool decodes it without our package.
MSG_DEFINITIONS: dict[str, str] = {
    "dexvitac_msgs/msg/TactileArray": """\
# One 60 Hz frame of the five HIT LongLin-96 fingertip arrays.
# header.stamp: host (shared clock) receive time; header.frame_id: hand side.
std_msgs/Header header
# The tactile board's own clock at the frame's last sample.
builtin_interfaces/Time device_stamp
# Frame sequence number from the board (wraps at 2^32).
uint32 seq
# Number of 1 kHz samples averaged into this frame (nominally 16 or 17).
uint16 n_samples
uint8 n_fingers
uint8 rows
uint8 cols
# Finger names, length n_fingers: thumb, index, middle, ring, little.
string[] finger_names
# ADC counts (12 bit), row-major [finger][row][col], length n_fingers*rows*cols.
uint16[] raw
# Calibrated force per taxel in newtons, same layout as raw.
float32[] force
""",
    "manus_ros2_msgs/msg/ManusRawNode": """\
int32 node_id
int32 parent_node_id
string joint_type
string chain_type
geometry_msgs/Pose pose
""",
    "manus_ros2_msgs/msg/ManusErgonomics": """\
string type
float32 value
""",
    "manus_ros2_msgs/msg/ManusGlove": """\
int32 glove_id
string side
int32 raw_node_count
manus_ros2_msgs/ManusRawNode[] raw_nodes
int32 ergonomics_count
manus_ros2_msgs/ManusErgonomics[] ergonomics
geometry_msgs/Quaternion raw_sensor_orientation
int32 raw_sensor_count
geometry_msgs/Pose[] raw_sensor
""",
}


# --------------------------------------------------------------------------- samples
@dataclass(slots=True)
class Sample:
    """One sample as a driver (real or simulated) hands it to the recorder.

    Attributes:
        stream: a name in ``STREAMS``.
        host_ns: shared host clock stamp, int ns.
        device_ns: the device's own clock stamp, int ns, or None.
        data: field name -> value, as in the stream's ``fields`` (arrays of the field's
            shape and dtype; ``jpeg`` as bytes).
    """

    stream: str
    host_ns: int
    device_ns: int | None
    data: dict[str, Any]


@dataclass
class StreamArrays:
    """One stream of an episode as numpy arrays (what the reader returns).

    Attributes:
        name: stream name.
        host_ns: (N,) int64 host stamps, in bag order.
        device_ns: (N,) int64 device stamps, or None when the recording has none.
        fields: field name -> (N, *shape) array (``jpeg``: (N,) object array of bytes).
    """

    name: str
    host_ns: np.ndarray
    device_ns: np.ndarray | None
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.host_ns.shape[0])


@dataclass
class Episode:
    """A whole episode loaded from its bag directory.

    Attributes:
        path: the bag directory.
        streams: stream name -> StreamArrays (only the streams present in the bag).
        intrinsics: the camera's intrinsics, if the bag has a camera_info message.
        metadata: free-form episode metadata (task, operator, ... when known).
    """

    path: Any
    streams: dict[str, StreamArrays]
    intrinsics: FisheyeIntrinsics | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> StreamArrays:
        return self.streams[name]
