"""One episode = one ROS2 bag directory (rosbag2 v9, MCAP storage): write samples, read episodes.

Writing
-------
:class:`EpisodeWriter` turns :class:`~dexvitac_lib.io.streams.Sample` s into the messages of
the stream contract (``streams.py``) and writes them with rosbags' ``Writer`` (so the
directory gets a proper ``metadata.yaml``), through a small storage plugin built on the
``mcap`` package's writer. That plugin gives every chunk a CRC and lets us close chunks on
demand: a chunk is closed at the latest ``flush_interval_s`` of message (host) time after
it was opened, so a recorder killed with SIGKILL leaves every sample older than that on
disk. Chunks are closed on message time, never wall-clock time, so the same samples give
the same bytes.

Per message: ``header.stamp`` and the bag log time are the sample's host stamp; the tactile
device stamp goes in ``device_stamp``; glove, camera and pose device stamps go in a
``sensor_msgs/msg/TimeReference`` on ``<topic>/time_reference``, written just before the
message it belongs to (so a chunk boundary never separates a message from its stamp in a
way that loses it). Camera intrinsics go once in ``/gopro/camera_info``.

Reading
-------
:func:`read_episode` reads our bags and bags recorded by ``ros2 bag record`` on a real rig
(MCAP or sqlite3 storage). MCAP files are read record by record by our own scan, never
through an index alone: what the episode holds is decided by the data in the file, and
the file's summary (statistics, chunk index) and ``metadata.yaml`` (files, topics,
types, counts) are cross-checked against it. Every disagreement is a named entry of the
read report: ``metadata["truncated"]`` (fewer messages than declared) and
``metadata["index_mismatch"]`` (anything else: chunk time ranges, unlisted or doubly
listed files, renamed / retyped / missing topics, byte-identical copies of chunks, which
are read once, chunks without a CRC among checked ones). sqlite3 bags are read with rosbags.
Storage files and ``metadata.yaml`` that are not regular files (directory, FIFO, device,
dangling symlink) are refused before anything opens them. Damaged bags are handled, not
crashed on:

* a bag whose recorder died (no ``metadata.yaml``, MCAP file without summary/footer), a
  truncated MCAP file, or garbage inside one: with ``recover=True`` (default) every
  complete, CRC-valid chunk is kept - after damage the scan resynchronises on the next
  valid chunk (from the chunk index, else by search) - and ``episode.metadata["recovered"]``
  is True, with what was wrong and what was lost in ``metadata["recovery"]``; with
  ``recover=False`` a :class:`~dexvitac_lib.errors.RecordingError` is raised instead.
* an empty bag, a requested stream that is absent, a contract topic with the wrong type, a
  message that does not decode: :class:`~dexvitac_lib.errors.RecordingError` naming the
  file, the stream and the problem.
* topics outside the contract are skipped and listed in ``metadata["ignored_topics"]``.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import mmap
import os
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapFileWriter
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionMode
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from dexvitac_lib import __version__
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import (CAMERA, CAMERA_INFO_MSGTYPE, CAMERA_INFO_TOPIC, ERGONOMICS, FINGERS, GLOVE, MSG_DEFINITIONS, POSE, STREAM_NAMES, STREAMS, TACTILE, TACTILE_SHAPE, TIME_REFERENCE_MSGTYPE, Episode, FisheyeIntrinsics, Sample, StreamArrays, confidence_to_covariance, covariance_to_confidence)

log = logging.getLogger(__name__)

_NS = 1_000_000_000
_MAX_STAMP_NS = (2**31 - 1) * _NS  # builtin_interfaces/Time.sec is int32
_MAX_CHUNK_BYTES = 4 << 20
"""Also close a chunk once it holds this much (bounds memory with a big camera)."""
HAND_SIDE = "right"
CAMERA_FRAME_ID = "gopro_optical_frame"
ODOM_FRAME_ID = "odom_frame"  # realsense-ros T265 frame names
POSE_CHILD_FRAME_ID = "camera_pose_frame"
_TOPIC_STREAM = {s.topic: s.name for s in STREAMS.values()}
_TIMEREF_STREAM = {s.time_reference_topic: s.name for s in STREAMS.values() if not s.device_stamp_in_message}


@functools.cache
def typestore():
    """The rosbags typestore: ROS2 Humble types plus ``streams.MSG_DEFINITIONS`` (cached)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in MSG_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


# ============================================================================ writing
class _McapStorage:
    """rosbags storage-writer plugin on top of ``mcap.writer.Writer``.

    Implements the interface rosbags' ``Writer`` expects of a storage plugin (add_msgtype,
    add_connection, write, close, abort) and adds :meth:`flush`, which closes the open
    chunk and hands it to the OS, where it survives the death of this process.
    """

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        if compression != CompressionMode.NONE:
            raise ConfigError("episode bags use MCAP chunk compression (zstd), not rosbag2 file/message compression")
        self.path = path / f"{path.name}.mcap"
        self._file = self.path.open("xb")
        # chunk_size only as a backstop: EpisodeWriter closes chunks itself (flush()).
        # zstd chunks, as `ros2 bag record --storage-preset-profile zstd_fast` writes them:
        # noisy tactile arrays and successive JPEG frames of a slow scene shrink ~4-5x.
        self._mcap = McapFileWriter(self._file, chunk_size=4 * _MAX_CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2", library=f"dexvitac_lib {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, int] = {}

    def add_msgtype(self, connection) -> None:
        encoding = "ros2idl" if connection.msgdef.format == MessageDefinitionFormat.IDL else "ros2msg"
        self._schemas[connection.msgtype] = self._mcap.register_schema(
            connection.msgtype, encoding, connection.msgdef.data.encode()
        )

    def add_connection(self, connection, offered_qos_profiles: str) -> None:
        self._channels[connection.id] = self._mcap.register_channel(
            connection.topic,
            connection.ext.serialization_format,
            self._schemas[connection.msgtype],
            {"offered_qos_profiles": offered_qos_profiles},
        )

    def write(self, connection, timestamp: int, data) -> None:
        self._mcap.add_message(self._channels[connection.id], log_time=timestamp, data=bytes(data), publish_time=timestamp)

    def flush(self) -> None:
        self._mcap.flush()

    def close(self, version: int, metadata: str) -> None:
        # ros2's own MCAP plugin stores the bag metadata in the file as well.
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": metadata})
        self._mcap.finish()
        self._file.close()

    def abort(self) -> None:
        # Keep what was written as complete chunks; the reader recovers such a file.
        try:
            self._mcap.flush()
        finally:
            self._file.close()


class _Rosbag2Writer(Writer):
    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _McapStorage}


def _sec_nanosec(ns: int, what: str) -> tuple[int, int]:
    ns = int(ns)
    if not 0 <= ns <= _MAX_STAMP_NS:
        raise ConfigError(f"{what} {ns} ns is outside a ROS2 time stamp's range (0 .. 2^31 s)")
    return divmod(ns, _NS)


def _time(ts, ns: int, what: str):
    sec, nanosec = _sec_nanosec(ns, what)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _field(sample: Sample, name: str) -> np.ndarray:
    spec = STREAMS[sample.stream].fields[name]
    try:
        value = sample.data[name]
    except KeyError:
        raise ConfigError(f"{sample.stream} sample lacks field '{name}'") from None
    arr = np.asarray(value)
    if arr.shape != spec.shape:
        raise ConfigError(f"{sample.stream} field '{name}' has shape {arr.shape}, expected {spec.shape}")
    return arr.astype(spec.dtype, copy=False)


def _stamp_values(path: str, ns: int, what: str) -> dict[str, int]:
    sec, nanosec = _sec_nanosec(ns, what)
    return {path + ".sec": sec, path + ".nanosec": nanosec}


class _Template:
    """Serializes messages of one byte layout: a CDR template with numbers patched in."""

    _FORMATS = {"<f8": "<d", "<f4": "<f", "<i4": "<i", "<u4": "<I", "<i2": "<h", "<u2": "<H",
                "<i8": "<q", "<u8": "<Q", "|u1": "<B", "|i1": "<b"}

    def __init__(self, msgtype: str, blank) -> None:
        self.data = bytes(typestore().serialize_cdr(blank, msgtype))
        self.leaves: dict = {}
        _walk(typestore(), msgtype, self.data, 4, "", self.leaves, {}, [])
        self._packers = {p: struct.Struct(self._FORMATS[dt.str]) for p, (_, dt, _, arr) in self.leaves.items() if not arr}

    def fill(self, values: dict[str, Any]) -> bytes:
        buf = bytearray(self.data)
        for path, v in values.items():
            off, dt, count, is_array = self.leaves[path]
            if is_array:
                a = np.ascontiguousarray(v, dt)
                if a.size != count:
                    raise ConfigError(f"field '{path}' needs {count} values, got {a.size}")
                buf[off : off + a.nbytes] = a.tobytes()
            else:
                self._packers[path].pack_into(buf, off, v)
        return bytes(buf)


class EpisodeWriter:
    """Writes one episode's samples into a new ROS2 bag directory.

    Args:
        bag_dir: the episode's bag directory; must not exist yet.
        intrinsics: camera intrinsics, written once as ``sensor_msgs/msg/CameraInfo``
            (distortion model "equidistant", D = k1..k4) with the first message's stamp.
        flush_interval_s: a chunk is closed (reaches the disk) once it spans this much
            message time; bounds what a crash loses.

    Use as a context manager, or call :meth:`close`. On an exception inside the ``with``
    block the bag is left as a crash would leave it (complete chunks, no metadata.yaml),
    which :func:`read_episode` recovers.
    """

    def __init__(self, bag_dir: str | Path, intrinsics: FisheyeIntrinsics | None = None, *, flush_interval_s: float = 0.5):
        if not flush_interval_s > 0:
            raise ConfigError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        self.path = Path(bag_dir)
        if self.path.exists():
            raise RecordingError(self.path, "already exists; an episode bag is never overwritten")
        self.intrinsics = intrinsics
        self.counts: dict[str, int] = {}
        self._interval_ns = int(flush_interval_s * _NS)
        self._ts = typestore()
        self._bag = _Rosbag2Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._bag.open()
        self._conns: dict[str, Any] = {}
        self._templates: dict[str, _Template] = {}
        self._chunk_start_ns: int | None = None
        self._chunk_bytes = 0
        self._info_written = intrinsics is None
        self._closed = False

    # -- messages -------------------------------------------------------------------
    # tactile, glove, pose and time references have one byte layout per stream (constant
    # strings and array lengths), so each is serialized by patching its numbers into a
    # CDR template made once by rosbags; the camera image (variable length) and the
    # camera info go through rosbags' serializer.
    def _blank(self, msgtype: str, stream: str):
        """A ``msgtype`` message of the stream's fixed layout (numbers zero), for its template."""
        T = self._ts.types
        z = _time(self._ts, 0, "")
        hdr = lambda frame_id: T["std_msgs/msg/Header"](stamp=z, frame_id=frame_id)
        if msgtype == TIME_REFERENCE_MSGTYPE:  # the stream's name is its source
            return T[TIME_REFERENCE_MSGTYPE](header=hdr(""), time_ref=z, source=stream)
        if stream == TACTILE.name:
            n = int(np.prod(TACTILE_SHAPE))
            return T[TACTILE.msgtype](
                header=hdr(HAND_SIDE), device_stamp=z, seq=0, n_samples=0, n_fingers=TACTILE_SHAPE[0],
                rows=TACTILE_SHAPE[1], cols=TACTILE_SHAPE[2], finger_names=list(FINGERS),
                raw=np.zeros(n, np.uint16), force=np.zeros(n, np.float32),
            )
        if stream == GLOVE.name:
            erg = T["manus_ros2_msgs/msg/ManusErgonomics"]
            return T[GLOVE.msgtype](
                glove_id=0, side=HAND_SIDE, raw_node_count=0, raw_nodes=[], ergonomics_count=len(ERGONOMICS),
                ergonomics=[erg(type=name, value=0.0) for name in ERGONOMICS],
                raw_sensor_orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                raw_sensor_count=0, raw_sensor=[],
            )
        if stream == POSE.name:
            vec = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            return T[POSE.msgtype](
                header=hdr(ODOM_FRAME_ID), child_frame_id=POSE_CHILD_FRAME_ID,
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                    covariance=np.zeros(36),
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=vec, angular=vec), covariance=np.zeros(36)
                ),
            )
        raise ConfigError(f"no fixed-layout message for stream '{stream}'")

    def _values(self, s: Sample) -> dict[str, Any]:
        """The numbers of a sample's message, by field path (validated against the contract)."""
        v = _stamp_values("header.stamp", s.host_ns, "host stamp")
        if s.stream == TACTILE.name:
            v.update(_stamp_values("device_stamp", 0 if s.device_ns is None else s.device_ns, "tactile device stamp"))
            v.update(seq=int(_field(s, "seq")), n_samples=int(_field(s, "n_samples")),
                     raw=_field(s, "raw").ravel(), force=_field(s, "force").ravel())
        elif s.stream == GLOVE.name:
            del v["header.stamp.sec"], v["header.stamp.nanosec"]  # ManusGlove has no header
            v.update({f"ergonomics.{j}.value": x for j, x in enumerate(_field(s, "ergonomics").tolist())})
        elif s.stream == POSE.name:
            for path, name, axes in (("pose.pose.position", "position", "xyz"), ("pose.pose.orientation", "orientation", "xyzw"),
                                     ("twist.twist.linear", "linear_velocity", "xyz"), ("twist.twist.angular", "angular_velocity", "xyz")):
                v.update({f"{path}.{c}": x for c, x in zip(axes, _field(s, name).tolist())})
            cov = np.zeros(36)
            cov[::7] = confidence_to_covariance(int(_field(s, "confidence")))
            v["pose.covariance"] = v["twist.covariance"] = cov
        return v

    def _encode(self, topic: str, msgtype: str, stream: str, values: dict[str, Any]) -> bytes:
        tpl = self._templates.get(topic)
        if tpl is None:
            tpl = self._templates[topic] = _Template(msgtype, self._blank(msgtype, stream))
        return tpl.fill(values)

    def _camera_image(self, s: Sample) -> bytes:
        jpeg = s.data.get("jpeg")
        if not isinstance(jpeg, (bytes, bytearray, memoryview)):
            raise ConfigError(f"camera sample field 'jpeg' must be bytes, got {type(jpeg).__name__}")
        msg = self._ts.types[CAMERA.msgtype](header=self._header(s.host_ns, CAMERA_FRAME_ID), format="jpeg", data=np.frombuffer(jpeg, np.uint8))
        return self._ts.serialize_cdr(msg, CAMERA.msgtype)

    def _header(self, ns: int, frame_id: str):
        return self._ts.types["std_msgs/msg/Header"](stamp=_time(self._ts, ns, "host stamp"), frame_id=frame_id)

    def _camera_info(self, ns: int):
        i = self.intrinsics
        T = self._ts.types
        p = np.zeros((3, 4))
        p[:, :3] = i.K
        msg = T[CAMERA_INFO_MSGTYPE](
            header=self._header(ns, CAMERA_FRAME_ID),
            height=i.height,
            width=i.width,
            distortion_model="equidistant",
            d=i.D,
            k=i.K.ravel(),
            r=np.eye(3).ravel(),
            p=p.ravel(),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )
        return self._ts.serialize_cdr(msg, CAMERA_INFO_MSGTYPE)

    def _put(self, topic: str, msgtype: str, ns: int, data: bytes) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._bag.add_connection(topic, msgtype, typestore=self._ts)
        self._bag.write(conn, ns, data)
        self._chunk_bytes += len(data)
        if self._chunk_start_ns is None:
            self._chunk_start_ns = ns

    # -- public ---------------------------------------------------------------------
    def write(self, sample: Sample) -> None:
        """Write one sample (and its time reference / the camera info where due).

        Raises:
            ConfigError: the sample does not match the stream contract.
        """
        if self._closed:
            raise RecordingError(self.path, "write() after close()")
        spec = STREAMS.get(sample.stream)
        if spec is None:
            raise ConfigError(f"unknown stream '{sample.stream}' (expected one of {STREAM_NAMES})")
        # encode (and so validate) everything before anything is written
        if spec is CAMERA:
            data = self._camera_image(sample)
        else:
            data = self._encode(spec.topic, spec.msgtype, spec.name, self._values(sample))
        ref = None
        if not spec.device_stamp_in_message and sample.device_ns is not None:
            values = {**_stamp_values("header.stamp", sample.host_ns, "host stamp"),
                      **_stamp_values("time_ref", sample.device_ns, f"{spec.name} device stamp")}
            ref = self._encode(spec.time_reference_topic, TIME_REFERENCE_MSGTYPE, spec.name, values)
        host = int(sample.host_ns)
        if not self._info_written:
            self._put(CAMERA_INFO_TOPIC, CAMERA_INFO_MSGTYPE, host, self._camera_info(host))
            self._info_written = True
        if ref is not None:
            self._put(spec.time_reference_topic, TIME_REFERENCE_MSGTYPE, host, ref)
        self._put(spec.topic, spec.msgtype, host, data)
        self.counts[spec.name] = self.counts.get(spec.name, 0) + 1
        if host - self._chunk_start_ns >= self._interval_ns or self._chunk_bytes >= _MAX_CHUNK_BYTES:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (survives a kill of this process)."""
        if self._chunk_start_ns is not None and not self._closed:
            self._bag.storage.flush()
        self._chunk_start_ns = None
        self._chunk_bytes = 0

    def close(self) -> None:
        """Write the summary, footer and ``metadata.yaml``. Idempotent."""
        if self._closed:
            return
        if not self._info_written:  # intrinsics but no message at all
            self._put(CAMERA_INFO_TOPIC, CAMERA_INFO_MSGTYPE, 0, self._camera_info(0))
        self._closed = True
        self._bag.close()

    def abort(self) -> None:
        """Stop without finishing the bag: what a crash leaves (complete chunks only)."""
        if not self._closed:
            self._closed = True
            self._bag.abort()

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ============================================================================ raw reading
@dataclass
class _Topic:
    msgtype: str
    log_ns: list[int] = field(default_factory=list)
    raw: list[bytes] = field(default_factory=list)


@dataclass
class _RawBag:
    """Every message of a bag, grouped by topic, in log-time order within a topic."""

    storage: str
    files: list[str]
    topics: dict[str, _Topic]
    types_by_topic: dict[str, str]
    recovery: list[str] = field(default_factory=list)
    mismatches: list[str] = field(default_factory=list)  # "truncated: ..." / "index mismatch: ..."
    counts: dict[str, int] = field(default_factory=dict)  # every topic's messages in the files


def regular_file_problem(path: str | Path) -> str | None:
    """Why ``path`` is not a regular, readable file (checked without opening it, so a
    FIFO never blocks and a device is never read), or None when it is one."""
    path = Path(path)
    try:
        st = os.stat(path)  # follows symlinks: a link to a regular file is fine
    except FileNotFoundError:
        return "is a dangling symlink" if path.is_symlink() else "does not exist"
    except OSError as exc:
        return f"cannot be examined ({exc.strerror or exc})"
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        return "is a directory, not a file"
    if stat.S_ISFIFO(mode):
        return "is a named pipe (FIFO), not a regular file"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device file, not a regular file"
    if not stat.S_ISREG(mode):
        return "is not a regular file"
    if not os.access(path, os.R_OK):
        return "is not readable (permission denied)"
    return None


def _storage_files(path: Path) -> tuple[list[Path], list[Path]]:
    return sorted(path.glob("*.mcap")), sorted(path.glob("*.db3"))


def _read_rosbags(path: Path, wanted: set[str] | None) -> _RawBag:
    """Read with rosbags (a sqlite3 bag directory with metadata.yaml, or a bare .db3 file)."""
    topics: dict[str, _Topic] = {}
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for c in conns:
            topics.setdefault(c.topic, _Topic(c.msgtype))
        if conns:
            for conn, t, data in reader.messages(connections=conns):
                td = topics[conn.topic]
                td.log_ns.append(t)
                td.raw.append(data)
    if path.is_dir():
        files = [f.name for f in _storage_files(path)[1]]
    else:
        files = [path.name]
    return _RawBag("sqlite3", files, topics, types)


_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_CHUNK_INDEX, _OP_STATISTICS, _OP_DATA_END = 0x08, 0x0B, 0x0F
_MAX_OP = 0x0F
_FOOTER_BYTES = 9 + 20  # opcode + length + summary_start, summary_offset_start, summary_crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def _decompress(data: memoryview, compression: str, size: int) -> bytes | memoryview:
    if compression == "":
        return data
    if compression == "zstd":
        try:
            from compression import zstd  # Python >= 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise ValueError("string runs past its record")
    return bytes(buf[pos + 4 : end]).decode(), end


@dataclass
class _ChunkSeen:
    """A chunk as read: its byte offset, the time range its header declares and the
    log-time range and count of the messages it actually holds."""

    offset: int
    declared: tuple[int, int]
    held: tuple[int, int] | None
    messages: int


class _McapScan:
    """A linear scan of one MCAP file, the reader of every MCAP bag: keeps every
    complete, valid chunk, and checks the file's own summary against what it holds.

    The summary section (located through the footer) gives the chunk index and the
    message statistics; the scan then reads every record from the start. Where the
    record framing is damaged it resynchronises on the next chunk, from the chunk index
    when there is one, else by searching for the next record that parses as a valid
    chunk (CRC-checked), and reports the bytes it skipped. A byte-identical copy of a
    chunk is read once. Damage goes into ``problems`` (the episode counts as recovered);
    summary/index disagreements with the data into ``mismatches``.
    """

    def __init__(self, file: Path, seen: dict[bytes, str] | None = None):
        self.file = file
        self.seen = {} if seen is None else seen  # chunk digest -> where first read (shared by a bag's files)
        self.copies: list[tuple[int, str]] = []  # (offset, where the original was read)
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, str]] = {}  # id -> (topic, schema name)
        self.messages: list[tuple[int, int, bytes]] = []  # (channel, log_ns, data)
        self.problems: list[str] = []
        self.mismatches: list[str] = []
        self.complete = False
        self.chunks: list[_ChunkSeen] = []
        self.index: dict[int, tuple[int, int, int]] = {}  # chunk offset -> (length, start_t, end_t)
        self.stats: dict[int, int] | None = None  # channel id -> message count (summary statistics)
        self.unverified = 0  # chunks without a CRC

    def _records(self, buf, start: int, end: int, out: list):
        """Parse the records of buf[start:end] into ``out`` (raises on damage)."""
        pos = start
        while pos < end:
            if pos + 9 > end:
                raise ValueError(f"record header at byte {pos} cut off")
            op = buf[pos]
            (n,) = _U64.unpack_from(buf, pos + 1)
            body, pos = pos + 9, pos + 9 + n
            if pos > end:
                raise ValueError(f"record at byte {body - 9} claims {n} bytes, past the end")
            if op == 0 or op > _MAX_OP and op < 0x80:
                raise ValueError(f"invalid record opcode 0x{op:02x} at byte {body - 9}")
            if op == _OP_MESSAGE:
                if n < 22:
                    raise ValueError(f"message record at byte {body - 9} too short")
                (cid,) = _U16.unpack_from(buf, body)
                (t,) = _U64.unpack_from(buf, body + 6)
                out.append(("m", cid, t, bytes(buf[body + 22 : pos])))
            elif op == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(buf, body)
                name, _ = _string(buf, body + 2)
                out.append(("s", sid, name))
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", buf, body)
                topic, _ = _string(buf, body + 4)
                out.append(("c", cid, sid, topic))
            elif op == _OP_CHUNK:
                out.append(("chunk", body, pos))
            elif op == _OP_CHUNK_INDEX:
                start_t, end_t, offset, length = struct.unpack_from("<QQQQ", buf, body)
                out.append(("cidx", offset, length, start_t, end_t))
            elif op == _OP_STATISTICS:
                (total,) = _U64.unpack_from(buf, body)
                (nbytes,) = _U32.unpack_from(buf, body + 42)
                counts = {}
                for p in range(body + 46, body + 46 + nbytes, 10):
                    (cid,) = _U16.unpack_from(buf, p)
                    counts[cid] = _U64.unpack_from(buf, p + 2)[0]
                out.append(("stats", total, counts))
            elif op in (_OP_DATA_END, _OP_FOOTER):
                out.append(("end", op))
                return pos
        return pos

    def _commit(self, items: list) -> None:
        for it in items:
            if it[0] == "m":
                self.messages.append(it[1:])
            elif it[0] == "s":
                self.schemas[it[1]] = it[2]
            elif it[0] == "c":
                self.channels[it[1]] = (it[3], self.schemas.get(it[2], ""))

    def _chunk(self, buf, body: int, end: int) -> list:
        start_t, end_t, size = struct.unpack_from("<QQQ", buf, body)
        (crc,) = _U32.unpack_from(buf, body + 24)
        compression, p = _string(buf, body + 28)
        (clen,) = _U64.unpack_from(buf, p)
        if p + 8 + clen > end:
            raise ValueError("chunk data runs past its record")
        data = _decompress(buf[p + 8 : p + 8 + clen], compression, size)
        if len(data) != size:
            raise ValueError(f"chunk holds {len(data)} bytes, its header says {size}")
        if crc and zlib.crc32(data) != crc:
            raise ValueError("chunk fails its CRC check (data corrupted)")
        items: list = []
        self._records(data, 0, size, items)
        return [("crc", bool(crc)), ("times", start_t, end_t)] + items

    def run(self) -> "_McapScan":
        size = self.file.stat().st_size
        if size == 0:
            self.problems.append(f"{self.file.name} is empty (0 bytes)")
            return self
        with self.file.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            buf = memoryview(mm)
            try:
                self._summary(buf, size)
                self._scan(buf, mm, size)
            finally:
                buf.release()
        self._cross_check()
        return self

    def _summary(self, buf, size: int) -> None:
        """Chunk index, statistics and definitions from the summary section, if the
        footer locates one (a damaged summary is noted and ignored)."""
        at = size - 8 - _FOOTER_BYTES
        if size < 16 + _FOOTER_BYTES or bytes(buf[size - 8 :]) != _MAGIC or buf[at] != _OP_FOOTER:
            return
        (start,) = _U64.unpack_from(buf, at + 9)
        if start == 0:
            return
        items: list = []
        try:
            if not 8 <= start < at:
                raise ValueError(f"footer points to byte {start}")
            self._records(buf, start, at, items)
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            self.mismatches.append(f"index mismatch: {self.file.name}: summary section unreadable ({exc}); not used")
            return
        for it in items:
            if it[0] == "cidx":
                self.index[it[1]] = (it[2], it[3], it[4])
            elif it[0] == "stats":
                self.stats = it[2]
        self._commit([i for i in items if i[0] in ("s", "c")])

    def _try_chunk(self, buf, offset: int, size: int, length: int | None = None) -> list | None:
        """The items of a valid chunk record at ``offset`` (its length from the record, or
        ``length`` from the index when the header itself may be damaged), else None."""
        if length is None:
            if offset + 9 > size or buf[offset] != _OP_CHUNK:
                return None
            length = 9 + _U64.unpack_from(buf, offset + 1)[0]
        if length < 9 + 40 or offset + length > size:
            return None
        try:
            return self._chunk(buf, offset + 9, offset + length) + [("next", offset + length)]
        except Exception:  # noqa: BLE001 - any failure means "not a chunk here"
            return None

    def _resync(self, buf, mm, pos: int, size: int) -> tuple[int, list] | None:
        """The next valid chunk at or after ``pos``: (offset, items) or None."""
        for offset in sorted(o for o in self.index if o >= pos):
            items = self._try_chunk(buf, offset, size, self.index[offset][0])
            if items is not None:
                return offset, items
        p = pos
        while True:
            p = mm.find(bytes([_OP_CHUNK]), p + 1)
            if p < 0 or p + 9 > size:
                return None
            items = self._try_chunk(buf, p, size)
            if items is not None and next(i for i in items if i[0] == "crc")[1]:
                return p, items  # CRC-valid: not a chance match inside other data

    def _take_chunk(self, offset: int, items: list, digest: bytes) -> None:
        if digest in self.seen:
            self.copies.append((offset, self.seen[digest]))
            return
        self.seen[digest] = f"{self.file.name} byte {offset}"
        if not next(i for i in items if i[0] == "crc")[1]:
            self.unverified += 1
        times = next(i for i in items if i[0] == "times")
        stamps = [i[2] for i in items if i[0] == "m"]
        self.chunks.append(_ChunkSeen(offset, (times[1], times[2]), (min(stamps), max(stamps)) if stamps else None,
                                      len(stamps)))
        self._commit([i for i in items if i[0] in ("m", "s", "c")])

    def _scan(self, buf, mm, size: int) -> None:
        name = self.file.name
        if size < 8 or bytes(buf[:8]) != _MAGIC:
            self.problems.append(f"{name} is not an MCAP file (bad magic)")
            return
        pos, in_summary = 8, False
        while pos < size:
            problem = None
            if pos + 9 > size:
                problem = f"truncated at byte {size} inside a record header"
            else:
                end = pos + 9 + _U64.unpack_from(buf, pos + 1)[0]
                if end > size:
                    problem = (f"record at byte {pos} claims to end at byte {end}, past the end of the file "
                               f"({size} bytes: truncated or damaged)")
                else:
                    items: list = []
                    try:
                        self._records(buf, pos, end, items)
                    except (ValueError, struct.error, UnicodeDecodeError) as exc:
                        problem = f"damaged at byte {pos} ({exc})"
            if problem is None:
                kind = items[0][0] if items else None
                if kind == "chunk" and not in_summary:
                    digest = hashlib.blake2b(buf[pos:end], digest_size=16).digest()
                    try:
                        self._take_chunk(pos, self._chunk(buf, items[0][1], items[0][2]), digest)
                    except Exception as exc:  # noqa: BLE001 - decompressors raise their own types
                        # the record framing is intact, so skip just this chunk
                        self.problems.append(f"{name}: chunk at byte {pos} dropped: {exc}")
                elif kind == "end":
                    if items[0][1] == _OP_FOOTER:
                        self.complete = True
                        return
                    in_summary = True
                elif kind is not None and kind != "chunk":
                    if in_summary:  # only definitions are taken from the summary
                        items = [i for i in items if i[0] in ("s", "c")]
                    self._commit([i for i in items if i[0] in ("m", "s", "c")])
                pos = end
                continue
            if in_summary:
                self.problems.append(f"{name}: summary section {problem}; the data before it is complete")
                return
            found = self._resync(buf, mm, pos, size)
            if found is None:
                self.problems.append(f"{name}: {problem}; no valid chunk after it, {size - pos} bytes lost")
                return
            at, chunk_items = found
            lost = "the chunk's header" if at == pos else f"{at - pos} bytes skipped"
            self.problems.append(f"{name}: {problem}; resynchronised on the chunk at byte {at} ({lost})")
            nxt = next(i for i in chunk_items if i[0] == "next")[1]
            self._take_chunk(at, chunk_items, hashlib.blake2b(buf[at:nxt], digest_size=16).digest())
            pos = nxt
        if not self.complete:
            self.problems.append(f"{name} has no footer: the recorder did not finish it (killed, crashed, or the file was cut)")

    def _cross_check(self) -> None:
        """The summary's chunk index and statistics against the chunks and messages read."""
        name = self.file.name
        if self.copies:
            self.mismatches.append(f"index mismatch: {name}: {len(self.copies)} chunks are byte-identical copies of chunks "
                                   f"already read (the first, at byte {self.copies[0][0]}, of {self.copies[0][1]}); read once")
        by_offset = {c.offset: c for c in self.chunks}
        for offset, (_, start_t, end_t) in sorted(self.index.items()):
            c = by_offset.get(offset)
            if c is None:
                self.mismatches.append(f"index mismatch: {name}: the chunk index lists a chunk at byte {offset} that was not read")
            elif c.held is not None and (start_t, end_t) != c.held:
                self.mismatches.append(f"index mismatch: {name}: the chunk index gives the chunk at byte {offset} the time "
                                       f"range {start_t}..{end_t} ns, its messages span {c.held[0]}..{c.held[1]} ns")
        if self.index:
            for c in self.chunks:
                if c.offset not in self.index:
                    self.mismatches.append(f"index mismatch: {name}: the chunk at byte {c.offset} is not in the chunk index")
        for c in self.chunks:
            if c.held is not None and c.declared != c.held:
                self.mismatches.append(f"index mismatch: {name}: the chunk at byte {c.offset} declares the time range "
                                       f"{c.declared[0]}..{c.declared[1]} ns, its messages span {c.held[0]}..{c.held[1]} ns")
        if self.unverified and len(self.chunks) > self.unverified:
            self.mismatches.append(f"index mismatch: {name}: {self.unverified} of {len(self.chunks)} chunks carry no CRC "
                                   "(their contents cannot be verified)")
        if self.stats is not None:
            counts: dict[int, int] = {}
            for cid, _, _ in self.messages:
                counts[cid] = counts.get(cid, 0) + 1
            for cid in sorted(set(counts) | set(self.stats)):
                got, want = counts.get(cid, 0), self.stats.get(cid, 0)
                if got != want:
                    topic = self.channels.get(cid, (f"channel {cid}", ""))[0]
                    kind = "truncated" if got < want else "index mismatch"
                    self.mismatches.append(f"{kind}: {name}: the summary counts {want} messages on {topic}, the file holds {got}")


def _scan_mcap_files(path: Path, files: Sequence[Path], wanted: set[str] | None) -> _RawBag:
    topics: dict[str, _Topic] = {}
    types: dict[str, str] = {}
    problems: list[str] = []
    mismatches: list[str] = []
    counts: dict[str, int] = {}
    seen: dict[bytes, str] = {}  # a chunk is read once, whichever file holds a copy of it
    for f in files:
        scan = _McapScan(f, seen).run()
        problems += scan.problems
        mismatches += scan.mismatches
        undefined = 0
        rows: dict[str, list[tuple[int, bytes]]] = {}
        for cid, t, data in scan.messages:
            ch = scan.channels.get(cid)
            if ch is None:
                undefined += 1
                continue
            topic, msgtype = ch
            prev = types.setdefault(topic, msgtype)
            if prev != msgtype:
                mismatches.append(f"index mismatch: {f.name}: {topic} has type {msgtype} here, {prev} in an earlier file")
            counts[topic] = counts.get(topic, 0) + 1
            if wanted is None or topic in wanted:
                rows.setdefault(topic, []).append((t, data))
        if undefined:
            problems.append(f"{f.name}: {undefined} messages on channels whose definition was lost, dropped")
        for topic, msgs in rows.items():
            msgs.sort(key=lambda m: m[0])  # stable: file order among equal stamps
            td = topics.setdefault(topic, _Topic(types[topic]))
            td.log_ns += [m[0] for m in msgs]
            td.raw += [m[1] for m in msgs]
    for td in topics.values():  # several files: restore log-time order
        if any(b < a for a, b in zip(td.log_ns, td.log_ns[1:])):
            order = sorted(range(len(td.log_ns)), key=td.log_ns.__getitem__)
            td.log_ns = [td.log_ns[i] for i in order]
            td.raw = [td.raw[i] for i in order]
    return _RawBag("mcap", [f.name for f in files], topics, types, problems, mismatches, counts)


def _load_metadata(file: Path) -> tuple[dict[str, Any] | None, str | None]:
    """metadata.yaml's ``rosbag2_bagfile_information`` or (None, why it is unusable)."""
    import yaml

    problem = regular_file_problem(file)
    if problem == "does not exist":
        return None, "no metadata.yaml (the recorder did not close the bag)"
    if problem:
        return None, f"metadata.yaml {problem}; ignored"
    try:
        doc = yaml.safe_load(file.read_text())
        info = doc["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("not a mapping")
        return info, None
    except Exception as exc:  # noqa: BLE001 - YAML and structure errors of every kind
        return None, f"metadata.yaml unreadable ({type(exc).__name__}: {exc}); ignored"


def _check_metadata(info: dict[str, Any], raw: _RawBag, on_disk: list[str]) -> list[str]:
    """metadata.yaml against what the files hold: files, topics, types, counts."""
    out: list[str] = []
    try:
        listed = [str(p) for p in info.get("relative_file_paths") or []]
        for p in sorted({p for p in listed if listed.count(p) > 1}):
            out.append(f"index mismatch: metadata.yaml lists {p} {listed.count(p)} times; read once")
        for p in sorted(set(listed) - set(on_disk)):
            out.append(f"index mismatch: metadata.yaml lists {p}, which is not in the bag folder")
        for p in sorted(set(on_disk) - set(listed)):
            out.append(f"index mismatch: {p} is in the bag folder but not in metadata.yaml")
        declared: dict[str, tuple[str, int]] = {}
        for row in info.get("topics_with_message_count") or []:
            tm = row["topic_metadata"]
            declared[str(tm["name"])] = (str(tm["type"]), int(row["message_count"]))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        return out + [f"index mismatch: metadata.yaml is malformed ({type(exc).__name__}: {exc}); its topics not checked"]
    for topic in sorted(set(raw.counts) | set(declared)):
        got = raw.counts.get(topic, 0)
        if topic not in declared:
            out.append(f"index mismatch: {topic} ({got} messages) is in the file but not in metadata.yaml")
            continue
        msgtype, want = declared[topic]
        if topic in raw.types_by_topic and raw.types_by_topic[topic] != msgtype:
            out.append(f"index mismatch: metadata.yaml gives {topic} the type {msgtype}, the file {raw.types_by_topic[topic]}")
        if got < want:
            out.append(f"truncated: {topic} holds {got} of the {want} messages metadata.yaml declares")
        elif got > want:
            out.append(f"index mismatch: {topic} holds {got} messages, metadata.yaml declares {want}")
    return out


def _read_raw(path: Path, wanted: set[str] | None, recover: bool) -> _RawBag:
    """Every message of the bag, read from its storage files themselves (MCAP: our scan;
    sqlite3: rosbags), cross-checked against the file's summary and metadata.yaml."""
    if not path.exists():
        what = "is a dangling symlink" if path.is_symlink() else "does not exist"
        raise RecordingError(path, f"episode bag directory {what}")
    if not path.is_dir():
        raise RecordingError(path, f"expected an episode bag directory, got a file that {regular_file_problem(path) or 'is a regular file'}")
    mcaps, db3s = _storage_files(path)
    for f in mcaps + db3s:  # before any of them is opened: a FIFO would block, a device never end
        problem = regular_file_problem(f)
        if problem:
            raise RecordingError(f, f"storage file {f.name} {problem}; refused")
    info, meta_problem = _load_metadata(path / "metadata.yaml")
    if not mcaps and not db3s:
        what = "a metadata.yaml but no" if info is not None else "no usable metadata.yaml and no"
        raise RecordingError(path, f"not a ROS2 bag: {what} .mcap or .db3 storage file")
    if mcaps:
        raw = _scan_mcap_files(path, mcaps, wanted)
        if info is not None:
            raw.mismatches += _check_metadata(info, raw, [f.name for f in mcaps])
        damage = ([meta_problem] if meta_problem else []) + raw.recovery
        if damage and not recover:
            raise RecordingError(path, "; ".join(damage) + "; pass recover=True to salvage its complete chunks")
        raw.recovery = damage
        if damage:
            log.warning("%s: %s; recovered", path, damage[0])
        return raw
    if info is not None:
        try:
            return _read_rosbags(path, wanted)
        except Exception as exc:  # rosbags raises many types on damaged input
            failure = f"rosbags cannot read the sqlite3 bag ({type(exc).__name__}: {exc})"
    else:
        failure = meta_problem
    if not recover:
        raise RecordingError(path, failure + "; pass recover=True to salvage its complete chunks")
    log.warning("%s: %s; recovering", path, failure)
    try:
        raws = [_read_rosbags(f, wanted) for f in db3s]
    except Exception as exc:
        raise RecordingError(db3s[0], f"sqlite3 storage unreadable ({type(exc).__name__}: {exc})") from None
    raw = raws[0]
    for extra in raws[1:]:
        for topic, td in extra.topics.items():
            into = raw.topics.setdefault(topic, _Topic(td.msgtype))
            into.log_ns += td.log_ns
            into.raw += td.raw
        raw.types_by_topic.update(extra.types_by_topic)
    raw.files = [f.name for f in db3s]
    raw.recovery.insert(0, failure)
    return raw


# ============================================================================ decoding
# Messages are decoded through an accessor with the same three methods in two forms:
# _Columns reads every message of a topic at once, as numpy columns, when the messages
# share one CDR byte layout (same length and same string / sequence lengths, which is
# what a sensor driver publishes); _Decoded deserializes message by message with the
# rosbags typestore otherwise. Paths are dotted field names ("header.stamp.sec",
# "ergonomics.3.value").
_PRIMITIVES = {
    "bool": "u1", "byte": "u1", "char": "u1", "octet": "u1", "int8": "i1", "uint8": "u1",
    "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
    "int64": "<i8", "uint64": "<u8", "float32": "<f4", "float64": "<f8",
}


class _NotUniform(Exception):
    """The messages of a topic do not share one byte layout."""


def _walk(store, msgtype: str, buf: bytes, pos: int, path: str, leaves: dict, strings: dict, fixed: list) -> int:
    """Lay out one CDR (little-endian) message: record where each primitive, primitive
    array and string sits. ``fixed`` collects the byte ranges (length prefixes, string
    bytes) that must be equal in every message for the layout to be shared."""

    def align(p: int, n: int) -> int:  # CDR aligns relative to the payload (after 4 bytes)
        return 4 + (p - 4 + n - 1) // n * n

    def string(p: int, at: str) -> int:
        p = align(p, 4)
        (n,) = _U32.unpack_from(buf, p)
        fixed.append((p, p + 4 + n))
        strings[at] = (p + 4, p + 4 + max(0, n - 1))
        return p + 4 + n

    def items(sub, count: int, p: int, at: str) -> int:
        if sub[0] == 1 and sub[1][0] != "string":  # primitive array: contiguous
            dt = np.dtype(_PRIMITIVES[sub[1][0]])
            if count:
                p = align(p, dt.itemsize)
            leaves[at] = (p, dt, count, True)
            return p + dt.itemsize * count
        for i in range(count):
            p = element(sub, p, f"{at}.{i}")
        return p

    def element(node, p: int, at: str) -> int:
        kind, desc = node
        if kind == 2:
            return _walk(store, desc, buf, p, at, leaves, strings, fixed)
        if kind == 1:
            if desc[0] == "string":
                return string(p, at)
            if desc[0] not in _PRIMITIVES:
                raise _NotUniform(desc[0])
            dt = np.dtype(_PRIMITIVES[desc[0]])
            p = align(p, dt.itemsize)
            leaves[at] = (p, dt, 1, False)
            return p + dt.itemsize
        if kind == 3:
            return items(desc[0], desc[1], p, at)
        p = align(p, 4)  # sequence: uint32 count, then the items
        (count,) = _U32.unpack_from(buf, p)
        fixed.append((p, p + 4))
        leaves[at + "#"] = (p, np.dtype("<u4"), 1, False)
        return items(desc[0], count, p + 4, at)

    for name, node in store.fielddefs[msgtype][1]:
        pos = element(node, pos, f"{path}.{name}" if path else name)
    return pos


class _Columns:
    """All messages of a topic as one (N, L) byte matrix read at fixed offsets."""

    def __init__(self, raws: list, msgtype: str):
        first = bytes(raws[0])
        size = len(first)
        if size < 4 or first[:2] != b"\x00\x01" or any(len(r) != size for r in raws):
            raise _NotUniform("lengths differ or not little-endian CDR")
        self.leaves: dict = {}
        self.strings: dict = {}
        fixed: list = [(0, 4)]
        try:
            end = _walk(typestore(), msgtype, first, 4, "", self.leaves, self.strings, fixed)
        except (struct.error, KeyError) as exc:
            raise _NotUniform(str(exc)) from None
        if end > size:
            raise _NotUniform("message shorter than its layout")
        self.n = len(raws)
        self.mat = np.frombuffer(b"".join(raws), np.uint8).reshape(self.n, size)
        for a, b in fixed:
            if a < b and not (self.mat[:, a:b] == self.mat[0, a:b]).all():
                raise _NotUniform("string or sequence lengths differ")
        self.first = first

    def num(self, path: str, dtype) -> np.ndarray:
        off, dt, count, is_array = self.leaves[path]
        col = np.ascontiguousarray(self.mat[:, off : off + dt.itemsize * count]).view(dt)
        return (col if is_array else col[:, 0]).astype(dtype, copy=False)

    def str(self, path: str) -> list[str]:
        a, b = self.strings[path]
        return [self.first[a:b].decode()] * self.n

    def count(self, path: str) -> np.ndarray:
        return self.num(path + "#", np.int64)


def _resolve(msg, path: str):
    for part in path.split("."):
        msg = msg[int(part)] if part.isdigit() else getattr(msg, part)
    return msg


class _Decoded:
    """Message-by-message fallback with the same interface as _Columns."""

    def __init__(self, msgs: list):
        self.msgs = msgs
        self.n = len(msgs)

    def num(self, path: str, dtype) -> np.ndarray:
        values = [_resolve(m, path) for m in self.msgs]
        if values and isinstance(values[0], np.ndarray):
            return np.stack(values).astype(dtype, copy=False)
        return np.array(values, dtype)

    def str(self, path: str) -> list[str]:
        return [_resolve(m, path) for m in self.msgs]

    def count(self, path: str) -> np.ndarray:
        return np.array([len(_resolve(m, path)) for m in self.msgs], np.int64)


def _access(td: _Topic, topic: str, stream: str | None, where: Path):
    """The fast column accessor if the topic's messages share a layout, else decoded messages."""
    try:
        return _Columns(td.raw, td.msgtype)
    except _NotUniform:
        return _Decoded(_deserialize(td, topic, stream, where))


def _deserialize(td: _Topic, topic: str, stream: str | None, where: Path) -> list:
    des = typestore().deserialize_cdr
    msgtype = td.msgtype
    out = []
    for i, data in enumerate(td.raw):
        try:
            out.append(des(data, msgtype))
        except Exception as exc:
            raise RecordingError(
                where, f"message {i} on {topic} does not decode as {td.msgtype} ({type(exc).__name__}: {exc})", stream
            ) from None
    return out


def _stamp(a, path: str) -> np.ndarray:
    return a.num(path + ".sec", np.int64) * _NS + a.num(path + ".nanosec", np.int64)


_ERG_ALIASES = {n.lower(): i for i, n in enumerate(ERGONOMICS)}
_ERG_PREFIXES = ("ergonomicsdatatype_", "leftfinger", "rightfinger", "left", "right")


@functools.lru_cache(maxsize=256)
def _ergonomics_index(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """For a message's ergonomics type names: (positions in the message, canonical indices)."""
    src, dst = [], []
    for j, name in enumerate(names):
        key = name.lower().replace(" ", "")
        for p in _ERG_PREFIXES:
            if key not in _ERG_ALIASES and key.startswith(p):
                key = key[len(p) :]
        if key in _ERG_ALIASES and _ERG_ALIASES[key] not in dst:
            src.append(j)
            dst.append(_ERG_ALIASES[key])
    return np.array(src, np.intp), np.array(dst, np.intp)


def ergonomics_from_pairs(names: Sequence[str], values: Sequence[float]) -> np.ndarray:
    """Map Manus (type, value) pairs BY NAME onto the canonical ``ERGONOMICS`` order.

    Names may carry a hand prefix ("LeftFingerThumbMCPSpread") and come in any order;
    unknown names are ignored; a missing channel is NaN. Returns (20,) float32 degrees.
    """
    src, dst = _ergonomics_index(tuple(names))
    out = np.full(len(ERGONOMICS), np.nan, np.float32)
    out[dst] = np.asarray(values, np.float32)[src]
    return out


def _decode_tactile(a, td: _Topic, where: Path) -> StreamArrays:
    n, size = a.n, int(np.prod(TACTILE_SHAPE))
    dims = np.stack([a.num(k, np.int64) for k in ("n_fingers", "rows", "cols")], axis=1)
    counts = np.stack([a.count("raw"), a.count("force")], axis=1)
    bad = np.flatnonzero((dims != TACTILE_SHAPE).any(axis=1) | (counts != size).any(axis=1))
    if bad.size:
        i = int(bad[0])
        raise RecordingError(
            where, f"message {i}: {'x'.join(map(str, dims[i]))} taxels with {counts[i, 0]} raw / {counts[i, 1]} force values, expected {TACTILE_SHAPE}", TACTILE.name
        )
    names = a.count("finger_names")
    if (names != 0).any():
        got = list(zip(*[a.str(f"finger_names.{j}") for j in range(int(names[0]))])) if (names == names[0]).all() else None
        if got is None or any(g != FINGERS for g in got):
            raise RecordingError(where, f"finger order differs from {list(FINGERS)}", TACTILE.name)
    device = _stamp(a, "device_stamp")
    return StreamArrays(
        TACTILE.name,
        _stamp(a, "header.stamp"),
        None if not device.any() else device,
        {
            "raw": a.num("raw", np.uint16).reshape(n, *TACTILE_SHAPE),
            "force": a.num("force", np.float32).reshape(n, *TACTILE_SHAPE),
            "seq": a.num("seq", np.uint32),
            "n_samples": a.num("n_samples", np.uint16),
        },
    )


def _decode_glove(a, td: _Topic, where: Path) -> StreamArrays:
    out = np.full((a.n, len(ERGONOMICS)), np.nan, np.float32)
    counts = a.count("ergonomics")
    if isinstance(a, _Decoded) and (counts != counts[0]).any():  # entries vary: one by one
        for i, m in enumerate(a.msgs):
            out[i] = ergonomics_from_pairs([e.type for e in m.ergonomics], [e.value for e in m.ergonomics])
    elif counts[0]:
        k = int(counts[0])
        names = list(zip(*[a.str(f"ergonomics.{j}.type") for j in range(k)]))
        values = np.stack([a.num(f"ergonomics.{j}.value", np.float32) for j in range(k)], axis=1)
        groups: dict[tuple[str, ...], list[int]] = {}
        for i, nm in enumerate(names):  # normally one group: the same names every message
            groups.setdefault(nm, []).append(i)
        for nm, rows in groups.items():
            src, dst = _ergonomics_index(nm)
            out[np.ix_(rows, dst)] = values[np.ix_(rows, src)]
    # ManusGlove has no header: the host stamp is the log (receive) time.
    return StreamArrays(GLOVE.name, np.asarray(td.log_ns, np.int64), None, {"ergonomics": out})


def _decode_camera(a, td: _Topic, where: Path) -> StreamArrays:
    jpeg = np.empty(a.n, object)
    if isinstance(a, _Columns):
        off, _, count, _ = a.leaves["data"]
        jpeg[:] = [bytes(r[off : off + count]) for r in a.mat]
    else:
        jpeg[:] = [m.data.tobytes() for m in a.msgs]
    return StreamArrays(CAMERA.name, _stamp(a, "header.stamp"), None, {"jpeg": jpeg})


def _confidence(cov: np.ndarray) -> np.ndarray:
    values, inverse = np.unique(cov, return_inverse=True)
    return np.array([covariance_to_confidence(c) for c in values], np.uint8)[inverse]


def _decode_pose(a, td: _Topic, where: Path) -> StreamArrays:
    def vec(path: str, axes: str) -> np.ndarray:
        return np.stack([a.num(f"{path}.{c}", np.float64) for c in axes], axis=1)

    return StreamArrays(
        POSE.name,
        _stamp(a, "header.stamp"),
        None,
        {
            "position": vec("pose.pose.position", "xyz"),
            "orientation": vec("pose.pose.orientation", "xyzw"),
            "linear_velocity": vec("twist.twist.linear", "xyz"),
            "angular_velocity": vec("twist.twist.angular", "xyz"),
            "confidence": _confidence(a.num("pose.covariance", np.float64)[:, 0]),
        },
    )


_DECODERS = {TACTILE.name: _decode_tactile, GLOVE.name: _decode_glove, CAMERA.name: _decode_camera, POSE.name: _decode_pose}


def _match_device(host: np.ndarray, ref_host: np.ndarray, ref_dev: np.ndarray) -> np.ndarray | None:
    """Device stamp for each message from time references with the same host stamp."""
    if len(ref_host) == len(host) and np.array_equal(ref_host, host):
        return ref_dev
    pending: dict[int, list[int]] = {}
    for h, d in zip(ref_host.tolist(), ref_dev.tolist()):
        pending.setdefault(h, []).append(d)
    out = np.empty(len(host), np.int64)
    for i, h in enumerate(host.tolist()):
        queue = pending.get(h)
        if not queue:
            return None
        out[i] = queue.pop(0)
    return out


def _intrinsics(msg, where: Path, notes: list[str]) -> FisheyeIntrinsics | None:
    model = msg.distortion_model.lower()
    if model not in ("equidistant", "fisheye", "kannala_brandt") or len(msg.d) < 4:
        notes.append(f"camera_info has distortion model '{msg.distortion_model}' with {len(msg.d)} coefficients; not Kannala-Brandt, intrinsics not loaded")
        return None
    k = msg.k
    try:
        return FisheyeIntrinsics(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]), tuple(float(x) for x in msg.d[:4]))
    except ValueError as exc:
        raise RecordingError(where, f"camera_info is invalid: {exc}", CAMERA.name) from None


def _check_names(streams: Iterable[str] | None) -> list[str]:
    if streams is None:
        return list(STREAM_NAMES)
    names = [streams] if isinstance(streams, str) else list(streams)
    unknown = [s for s in names if s not in STREAMS]
    if unknown:
        raise ConfigError(f"unknown stream(s) {unknown}; the streams are {list(STREAM_NAMES)}")
    return names


def read_episode(bag_dir: str | Path, streams: Iterable[str] | None = None, *, recover: bool = True) -> Episode:
    """Load an episode's bag into numpy arrays per stream.

    Args:
        bag_dir: the episode's bag directory (rosbag2; MCAP or sqlite3 storage).
        streams: stream names to load (default: every contract stream present). A
            requested stream that is absent raises.
        recover: salvage a bag whose recorder died or whose file is damaged (see the
            module docstring) instead of raising.
    Returns:
        :class:`~dexvitac_lib.io.streams.Episode`; per stream ``host_ns`` (N,) int64,
        ``device_ns`` (N,) int64 or None, fields as in ``streams.STREAMS`` with a leading
        N axis (camera ``jpeg``: (N,) object array of bytes). ``metadata`` has
        ``storage``, ``files``, ``message_counts`` (per topic), ``ignored_topics``,
        ``recovered`` and ``recovery`` (notes), ``truncated`` and ``index_mismatch``
        (cross-check findings), ``warnings`` (those findings, then decoding notes).
    Raises:
        RecordingError: naming the file, the stream and what is wrong.
    """
    path = Path(bag_dir)
    names = _check_names(streams)
    wanted: set[str] = {CAMERA_INFO_TOPIC}
    for n in names:
        wanted.add(STREAMS[n].topic)
        if not STREAMS[n].device_stamp_in_message:
            wanted.add(STREAMS[n].time_reference_topic)
    raw = _read_raw(path, wanted, recover)
    where = path / raw.files[0] if raw.files else path
    counts = {t: len(td.raw) for t, td in raw.topics.items()}
    if not any(counts.values()):
        problem = "the bag holds no messages" if not raw.recovery else "nothing could be recovered: " + "; ".join(raw.recovery)
        raise RecordingError(where, problem)

    notes: list[str] = []
    out: dict[str, StreamArrays] = {}
    for name in names:
        spec = STREAMS[name]
        td = raw.topics.get(spec.topic)
        if td is None or not td.raw:
            if streams is None:
                continue
            present = sorted(t for t, c in counts.items() if c)
            raise RecordingError(where, f"no messages on {spec.topic}; the bag has {present}", name)
        if td.msgtype != spec.msgtype:
            raise RecordingError(where, f"topic {spec.topic} has type {td.msgtype}, expected {spec.msgtype}", name)
        arrays = _DECODERS[name](_access(td, spec.topic, name, where), td, where)
        if not spec.device_stamp_in_message:
            ref = raw.topics.get(spec.time_reference_topic)
            if ref is not None and ref.raw:
                if ref.msgtype != TIME_REFERENCE_MSGTYPE:
                    raise RecordingError(where, f"{spec.time_reference_topic} has type {ref.msgtype}", name)
                refs = _access(ref, spec.time_reference_topic, name, where)
                arrays.device_ns = _match_device(arrays.host_ns, _stamp(refs, "header.stamp"), _stamp(refs, "time_ref"))
                if arrays.device_ns is None:
                    notes.append(f"{name}: {spec.time_reference_topic} does not cover every message; device stamps not loaded")
        out[name] = arrays

    intrinsics = None
    info = raw.topics.get(CAMERA_INFO_TOPIC)
    if info is not None and info.raw:
        intrinsics = _intrinsics(_deserialize(info, CAMERA_INFO_TOPIC, CAMERA.name, where)[0], where, notes)

    known = set(_TOPIC_STREAM) | set(_TIMEREF_STREAM) | {CAMERA_INFO_TOPIC}
    metadata = {
        "storage": raw.storage,
        "files": raw.files,
        "message_counts": counts,
        "ignored_topics": sorted(t for t in raw.types_by_topic if t not in known),
        "recovered": bool(raw.recovery),
        "recovery": raw.recovery,
        "truncated": [m for m in raw.mismatches if m.startswith("truncated")],
        "index_mismatch": [m for m in raw.mismatches if not m.startswith("truncated")],
        "warnings": raw.mismatches + notes,
    }
    return Episode(path=path, streams=out, intrinsics=intrinsics, metadata=metadata)


def require_streams(episode: Episode, names: Iterable[str]) -> None:
    """Raise RecordingError naming the first of ``names`` the episode lacks (or has empty)."""
    for name in _check_names(names):
        if name not in episode.streams or len(episode.streams[name]) == 0:
            raise RecordingError(episode.path, f"episode has no '{name}' stream; it has {sorted(episode.streams)}", name)


def decode_jpeg(data: bytes, source: str | Path = "<jpeg bytes>") -> np.ndarray:
    """Decode one camera frame. Returns (H, W, 3) uint8 RGB.

    Raises:
        RecordingError: the bytes are not a decodable image (``source`` names where from).
    """
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if len(data) else None
    if img is None:
        raise RecordingError(source, f"{len(data)} bytes are not a decodable JPEG image", CAMERA.name)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
