"""Tactile board over a serial link: frame format, CRC, incremental parser, source, simulator.

The board samples the five HIT LongLin-96 pads (8x16 taxels each) at 1 kHz and sends, at
60 Hz, one frame holding the mean of the samples taken since the previous frame.

Frame (all multi-byte fields little-endian; 1300 bytes)
-------------------------------------------------------
======  =====  ===========  ===========================================================
offset  bytes  field        meaning
======  =====  ===========  ===========================================================
0       2      sync         0xA5 0x5A (``SYNC``)
2       1      frame_type   0x01 = averaged ADC frame (``FRAME_TYPE_ADC``)
3       1      version      0x01 (``FRAME_VERSION``); defines the layout below
4       4      seq          u32 frame sequence number, +1 per frame, wraps at 2^32
8       8      device_ns    u64 board clock at the frame's last 1 kHz sample, ns
16      2      n_samples    u16 number of 1 kHz samples averaged into this frame
                            (16 or 17 at 60 Hz; sum over a second = 1000)
18      1280   adc          640 x u16 ADC counts, 12 bit (0..4095), finger-major
                            (thumb, index, middle, ring, little), then row-major 8x16:
                            index = (finger * 8 + row) * 16 + col
1298    2      crc          u16 CRC-16/MODBUS of bytes 2..1297 (everything after sync)
======  =====  ===========  ===========================================================

Bandwidth: 1300 B x 60 Hz = 78 kB/s = 780 kbit/s with 8N1 framing (10 bits per byte),
85 % of the default 921600 baud link.

CRC-16/MODBUS: reflected polynomial 0xA001 (0x8005), init 0xFFFF, no final xor; its
check value for b"123456789" is 0x4B37.

Resync: the parser looks for the sync word, checks type/version, then the CRC. On any
failure it drops only the first sync byte and searches again, so a real frame that
starts inside a truncated or corrupted one is still found. Everything it drops is
counted in ``ParserStats``.
"""
from __future__ import annotations

import os
import struct
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Iterable, Iterator

import numpy as np

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import (ADC_MAX, NEWTONS_PER_COUNT, TACTILE, TACTILE_FRAME_HZ, TACTILE_SAMPLE_HZ, TACTILE_SHAPE, Sample)
from dexvitac_lib.io.drivers.base import Source

if TYPE_CHECKING:
    from dexvitac_lib.io.record import Clock

SYNC = b"\xa5\x5a"
FRAME_TYPE_ADC = 0x01
FRAME_VERSION = 0x01
_HEADER = struct.Struct("<BBIQH")  # frame_type, version, seq, device_ns, n_samples
N_TAXELS = int(np.prod(TACTILE_SHAPE))
HEADER_SIZE = len(SYNC) + _HEADER.size  # 18
PAYLOAD_SIZE = 2 * N_TAXELS  # 1280
FRAME_SIZE = HEADER_SIZE + PAYLOAD_SIZE + 2  # 1300
DEFAULT_BAUDRATE = 921600
_U32 = 1 << 32


# --------------------------------------------------------------------------- CRC
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_modbus(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MODBUS (reflected poly 0xA001, init 0xFFFF) of ``data``, table-driven."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for b in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


# --------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class TactileFrame:
    """One decoded board frame.

    Attributes:
        seq: u32 sequence number.
        device_ns: board clock at the frame's last sample, int ns.
        n_samples: number of 1 kHz samples averaged in this frame.
        raw: (5, 8, 16) uint16 ADC counts (12 bit), finger-major.
    """

    seq: int
    device_ns: int
    n_samples: int
    raw: np.ndarray


def encode_frame(raw: np.ndarray, seq: int, device_ns: int, n_samples: int) -> bytes:
    """The bytes of one frame (see the module's table).

    Args:
        raw: (5, 8, 16) ADC counts, integers in 0..4095.
        seq: sequence number, 0 <= seq < 2^32.
        device_ns: board clock, 0 <= device_ns < 2^64, ns.
        n_samples: 1 kHz samples in the frame, 0 <= n_samples < 2^16.
    Raises:
        ConfigError: a value outside its field's range or a wrong shape.
    """
    raw = np.asarray(raw)
    if raw.shape != TACTILE_SHAPE:
        raise ConfigError(f"tactile frame needs raw of shape {TACTILE_SHAPE}, got {raw.shape}")
    if raw.size and (raw.min() < 0 or raw.max() > ADC_MAX):
        raise ConfigError(f"ADC counts must be in 0..{ADC_MAX}, got {raw.min()}..{raw.max()}")
    if not (0 <= seq < _U32 and 0 <= device_ns < (1 << 64) and 0 <= n_samples < (1 << 16)):
        raise ConfigError(f"frame header out of range: seq={seq} device_ns={device_ns} n_samples={n_samples}")
    body = _HEADER.pack(FRAME_TYPE_ADC, FRAME_VERSION, seq, device_ns, n_samples)
    body += raw.astype("<u2").tobytes()
    return SYNC + body + struct.pack("<H", crc16_modbus(body))


def decode_frame(frame: bytes) -> TactileFrame:
    """Decode exactly one frame of ``FRAME_SIZE`` bytes; raises ValueError if it is not valid."""
    if len(frame) != FRAME_SIZE or frame[:2] != SYNC:
        raise ValueError(f"not a tactile frame ({len(frame)} bytes)")
    if crc16_modbus(frame[2:-2]) != struct.unpack_from("<H", frame, FRAME_SIZE - 2)[0]:
        raise ValueError("CRC mismatch")
    ftype, version, seq, device_ns, n_samples = _HEADER.unpack_from(frame, 2)
    if (ftype, version) != (FRAME_TYPE_ADC, FRAME_VERSION):
        raise ValueError(f"unknown frame type/version {ftype}/{version}")
    raw = np.frombuffer(frame, dtype="<u2", count=N_TAXELS, offset=HEADER_SIZE)
    raw = raw.astype(np.uint16).reshape(TACTILE_SHAPE)
    if int(raw.max()) > ADC_MAX:
        raise ValueError(f"ADC count {int(raw.max())} exceeds 12 bits")
    return TactileFrame(seq, device_ns, n_samples, raw)


@dataclass
class ParserStats:
    """What the parser saw. All counts since the parser was created.

    Attributes:
        frames: valid frames returned.
        bad_frames: sync + known header found but the CRC (or an ADC range check) failed.
        bytes_skipped: bytes dropped while resynchronising (garbage, bad frames, and at
            ``finish()`` an incomplete trailing frame).
        seq_gaps: times the sequence number jumped by more than 1.
        frames_lost: frames missing according to those jumps (sum of jump - 1).
    """

    frames: int = 0
    bad_frames: int = 0
    bytes_skipped: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0


class FrameParser:
    """Incremental parser: feed it bytes in any chunking, get whole frames back."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._last_seq: int | None = None
        self.stats = ParserStats()

    def feed(self, data: bytes) -> list[TactileFrame]:
        """Append ``data`` and return the frames completed by it, in stream order."""
        self._buf += data
        out: list[TactileFrame] = []
        buf = self._buf
        pos = 0
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing 0xA5: it may be the first half of the next sync word.
                keep = 1 if pos < len(buf) and buf[-1] == SYNC[0] else 0
                self.stats.bytes_skipped += len(buf) - pos - keep
                pos = len(buf) - keep
                break
            self.stats.bytes_skipped += start - pos
            pos = start
            if len(buf) - start < HEADER_SIZE:
                break
            if (buf[start + 2], buf[start + 3]) != (FRAME_TYPE_ADC, FRAME_VERSION):
                pos = start + 1  # a false sync in garbage
                self.stats.bytes_skipped += 1
                continue
            if len(buf) - start < FRAME_SIZE:
                break
            try:
                frame = decode_frame(bytes(buf[start : start + FRAME_SIZE]))
            except ValueError:
                self.stats.bad_frames += 1
                self.stats.bytes_skipped += 1
                pos = start + 1
                continue
            self._count_seq(frame.seq)
            out.append(frame)
            pos = start + FRAME_SIZE
        del buf[:pos]
        return out

    def finish(self) -> None:
        """End of stream: count what is left in the buffer (an incomplete frame) as skipped."""
        self.stats.bytes_skipped += len(self._buf)
        self._buf.clear()

    def _count_seq(self, seq: int) -> None:
        self.stats.frames += 1
        if self._last_seq is not None:
            jump = (seq - self._last_seq) % _U32
            if jump != 1:
                # jump 0 (a repeat) or a huge jump (backwards) is a reset, not a loss.
                if 1 < jump < _U32 // 2:
                    self.stats.frames_lost += jump - 1
                self.stats.seq_gaps += 1
        self._last_seq = seq


# --------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class TactileCalibration:
    """Per-taxel conversion ``force_N = gain * (raw - offset)``.

    Attributes:
        gain: (5, 8, 16) N per ADC count.
        offset: (5, 8, 16) ADC counts at no load.
    """

    gain: np.ndarray
    offset: np.ndarray

    def __post_init__(self) -> None:
        for name in ("gain", "offset"):
            try:
                value = np.array(np.broadcast_to(np.asarray(getattr(self, name), dtype=np.float64), TACTILE_SHAPE))
            except ValueError as e:
                raise ConfigError(f"tactile calibration {name} must broadcast to {TACTILE_SHAPE}: {e}") from None
            value.setflags(write=False)
            if not np.all(np.isfinite(value)):
                raise ConfigError(f"tactile calibration {name} has non-finite values")
            object.__setattr__(self, name, value)
        if np.any(self.gain <= 0):
            raise ConfigError("tactile calibration gain must be > 0 N/count everywhere")

    @classmethod
    def nominal(cls) -> "TactileCalibration":
        """streams.NEWTONS_PER_COUNT everywhere, zero offset."""
        return cls(np.full(TACTILE_SHAPE, NEWTONS_PER_COUNT), np.zeros(TACTILE_SHAPE))

    def to_newtons(self, raw: np.ndarray) -> np.ndarray:
        """(..., 5, 8, 16) ADC counts -> same shape float32 N (not clipped: a taxel below
        its no-load offset reads negative, which the denoise stage handles)."""
        return (self.gain * (np.asarray(raw, dtype=np.float64) - self.offset)).astype(np.float32)


@lru_cache(maxsize=1)
def _nominal() -> TactileCalibration:
    return TactileCalibration.nominal()


def load_calibration(path: str | Path) -> TactileCalibration:
    """Load a calibration from an ``.npz`` with arrays ``gain`` (N/count) and ``offset``
    (counts), each (5, 8, 16) or broadcastable to it."""
    path = Path(path)
    try:
        with np.load(path) as z:
            return TactileCalibration(z["gain"], z["offset"])
    except FileNotFoundError:
        raise RecordingError(path, "tactile calibration file not found", stream="tactile") from None
    except KeyError as e:
        raise RecordingError(path, f"tactile calibration lacks array {e}", stream="tactile") from None
    except (ValueError, ConfigError, OSError) as e:
        raise RecordingError(path, f"bad tactile calibration: {e}", stream="tactile") from None


# --------------------------------------------------------------------------- source
def _is_regular_file(p: str | Path) -> bool:
    try:
        return Path(p).is_file()
    except (OSError, ValueError):
        return False


class TactileSerialSource(Source):
    """Tactile Samples from the board's byte stream.

    Args:
        port_or_file: a serial port ("/dev/ttyUSB0", "COM3", a pty slave path, a pyserial
            URL), a path to a regular file of captured bytes, or any binary file-like
            object with ``read(n)``.
        baudrate: serial speed (ignored for files).
        clock: the shared host clock (``now_ns()``), e.g. the recorder's; None reads the
            system clock (``time.time_ns``, as ``record.SystemClock``). A sample's host_ns
            is this clock when the bytes completing its frame were read.
        calibration: ADC -> N conversion; default ``TactileCalibration.nominal()``.
        read_size: bytes asked for per read.
        timeout_s: serial read timeout; bounds how long ``close()`` takes to take effect.

    A serial port is live (runs until ``close()``); a file or file-like ends at EOF.
    ``stats`` is the parser's ``ParserStats``.
    """

    stream = TACTILE.name

    def __init__(
        self,
        port_or_file: str | Path | IO[bytes],
        baudrate: int = DEFAULT_BAUDRATE,
        clock: Clock | None = None,
        calibration: TactileCalibration | None = None,
        *,
        read_size: int = 4096,
        timeout_s: float = 0.05,
    ) -> None:
        if read_size <= 0 or timeout_s <= 0:
            raise ConfigError("read_size and timeout_s must be > 0")
        self.clock = clock
        self._now_ns = clock.now_ns if clock is not None else time.time_ns
        self.calibration = calibration or _nominal()
        self.read_size = read_size
        self.parser = FrameParser()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._iterating = False
        self._owns = True
        if hasattr(port_or_file, "read"):
            self.name = str(getattr(port_or_file, "name", "<file-like>"))
            self._io: Any = port_or_file
            self._owns = False
            self.live = False
        elif _is_regular_file(port_or_file):
            self.name = str(port_or_file)
            self._io = open(port_or_file, "rb")
            self.live = False
        else:
            import serial

            self.name = str(port_or_file)
            try:
                self._io = serial.serial_for_url(self.name, baudrate=baudrate, timeout=timeout_s)
            except (serial.SerialException, ValueError, OSError) as e:
                raise RecordingError(self.name, f"cannot open the tactile serial port: {e}", stream=self.stream) from None
            self.live = True

    @property
    def stats(self) -> ParserStats:
        return self.parser.stats

    def __iter__(self) -> Iterator[Sample]:
        with self._lock:
            if self._closed.is_set() or self._iterating:
                return
            self._iterating = True
        try:
            while not self._closed.is_set():
                try:
                    data = self._io.read(self.read_size)
                except (OSError, ValueError) as e:
                    raise RecordingError(self.name, f"reading the tactile stream failed: {e}", stream=self.stream) from None
                if not data:
                    if self.live:
                        continue  # read timeout (or cancel_read): look at the close flag
                    self.parser.finish()
                    break
                host_ns = self._now_ns()
                for frame in self.parser.feed(data):
                    yield frame_to_sample(frame, host_ns, self.calibration)
        finally:
            with self._lock:
                self._iterating = False
                self._release()

    def close(self) -> None:
        """Stop: a running loop ends after its current read (at most ``timeout_s``) and
        closes the port itself; closing a port under a blocked read is not safe."""
        with self._lock:
            self._closed.set()
            if not self._iterating:
                self._release()
            elif hasattr(self._io, "cancel_read"):
                self._io.cancel_read()  # pyserial: wake the blocked read now

    def _release(self) -> None:
        if self._owns:
            self._owns = False
            try:
                self._io.close()
            except OSError:  # a vanished USB port must not make close() raise
                pass


def frame_to_sample(frame: TactileFrame, host_ns: int, calibration: TactileCalibration | None = None) -> Sample:
    """Pure conversion of a decoded frame into a tactile ``Sample``.

    data: raw (5,8,16) uint16, force (5,8,16) float32 N, seq np.uint32, n_samples np.uint16.
    """
    calibration = calibration or _nominal()
    return Sample(
        stream=TACTILE.name,
        host_ns=int(host_ns),
        device_ns=int(frame.device_ns),
        data={
            "raw": frame.raw,
            "force": calibration.to_newtons(frame.raw),
            "seq": np.uint32(frame.seq),
            "n_samples": np.uint16(frame.n_samples),
        },
    )


# --------------------------------------------------------------------------- simulator
def samples_in_frame(k: int, sample_hz: float = TACTILE_SAMPLE_HZ, frame_hz: float = TACTILE_FRAME_HZ) -> int:
    """How many 1 kHz samples frame ``k`` (0-based) holds when frames are cut every
    1/frame_hz: floor((k+1) r) - floor(k r), r = sample_hz / frame_hz (16 or 17 at 60 Hz)."""
    r = sample_hz / frame_hz
    return int(np.floor((k + 1) * r + 1e-9) - np.floor(k * r + 1e-9))


def synthetic_frames(n: int, seed: int = 0, start_seq: int = 0, start_ns: int = 0) -> list[TactileFrame]:
    """``n`` deterministic frames at nominal timing: a press (Gaussian blob moving along
    each pad) over a noisy no-load level. For exercising a rig without the board."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0 : TACTILE_SHAPE[1], 0 : TACTILE_SHAPE[2]]
    frames = []
    sample_count = 0
    for k in range(n):
        ns = samples_in_frame(k)
        sample_count += ns
        device_ns = start_ns + int(round((sample_count - 1) * 1e9 / TACTILE_SAMPLE_HZ))
        c = (k % TACTILE_SHAPE[2]) + rng.uniform(-0.5, 0.5, size=(TACTILE_SHAPE[0], 1, 1))
        blob = 2000.0 * np.exp(-((rows - 3.5) ** 2 / 4.0 + (cols - c) ** 2 / 6.0))
        raw = 40.0 + blob + rng.normal(0.0, 5.0, TACTILE_SHAPE)
        raw = np.clip(np.rint(raw), 0, ADC_MAX).astype(np.uint16)
        frames.append(TactileFrame((start_seq + k) % _U32, device_ns, ns, raw))
    return frames


class TactileSerialSimulator:
    """Writes board frames to a port, as the board would (for tests and rigs without it).

    Args:
        port: an int file descriptor (e.g. a pty master), a binary file-like with
            ``write``, or a serial port name / pyserial URL.
        baudrate: for a serial port name.
    """

    def __init__(self, port: int | str | IO[bytes], baudrate: int = DEFAULT_BAUDRATE) -> None:
        self._fd: int | None = None
        self._io: Any = None
        self._owns = False
        if isinstance(port, int):
            self._fd = port
        elif hasattr(port, "write"):
            self._io = port
        else:
            import serial

            try:
                self._io = serial.serial_for_url(str(port), baudrate=baudrate)
            except (serial.SerialException, ValueError, OSError) as e:
                raise RecordingError(str(port), f"cannot open the port to simulate the board: {e}", stream="tactile") from None
            self._owns = True
        self.bytes_written = 0

    def write_bytes(self, data: bytes) -> None:
        """Write raw bytes (a frame, garbage, a truncated frame ...), all of them."""
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view) if self._fd is not None else self._io.write(view)
            n = len(view) if n is None else n
            view = view[n:]
            self.bytes_written += n
        if self._io is not None and hasattr(self._io, "flush"):
            self._io.flush()

    def write_frame(self, frame: TactileFrame) -> bytes:
        """Encode and write one frame; returns its bytes."""
        data = encode_frame(frame.raw, frame.seq, frame.device_ns, frame.n_samples)
        self.write_bytes(data)
        return data

    def play(self, frames: Iterable[TactileFrame], rate_hz: float | None = TACTILE_FRAME_HZ) -> int:
        """Write frames paced at ``rate_hz`` (None: as fast as the port takes them);
        returns the number written."""
        t0 = time.monotonic()
        n = 0
        for n, frame in enumerate(frames, 1):
            if rate_hz:
                delay = t0 + (n - 1) / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            self.write_frame(frame)
        return n

    def close(self) -> None:
        if self._owns:
            self._io.close()
            self._owns = False


def corrupt(frame_bytes: bytes, index: int, xor: int = 0x01) -> bytes:
    """A copy of ``frame_bytes`` with one byte flipped (a transmission error)."""
    b = bytearray(frame_bytes)
    b[index] ^= xor
    return bytes(b)


__all__ = [
    "SYNC", "FRAME_TYPE_ADC", "FRAME_VERSION", "FRAME_SIZE", "HEADER_SIZE", "DEFAULT_BAUDRATE",
    "crc16_modbus", "TactileFrame", "encode_frame", "decode_frame", "ParserStats", "FrameParser",
    "TactileCalibration", "load_calibration", "TactileSerialSource", "frame_to_sample",
    "samples_in_frame", "synthetic_frames", "TactileSerialSimulator", "corrupt",
]
