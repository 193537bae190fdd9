"""The recording pipeline: sensor nodes, bounded buffers, one shared clock, one bag per episode.

::

    source ──► SensorNode (thread) ──► BoundedBuffer ─┐
    source ──► SensorNode (thread) ──► BoundedBuffer ─┼─► central node ──► EpisodeWriter ──► bag/
    ...                                                 ┘   (merges by host stamp)

Each sensor is a node: a thread that takes samples from its
:class:`~dexvitac_lib.io.drivers.base.Source` and puts them into its own bounded, thread-safe
buffer. A live device cannot wait, so for a live source a full buffer drops the incoming
sample and counts it (``RecordStats.drops``): losses are reported, never hidden. A
non-live source (a recording) waits instead. The central node drains
every buffer, orders each batch by host stamp (ties by stream name) and writes it to one
episode bag. All live sources stamp their samples with the same clock (the recorder's);
the recorder refuses a source that carries a different one.

:func:`record_offline` runs the same buffers and central node without threads for finite
sources (a recording, the simulated rig): deterministic, so the same sources give the
same bytes.
"""
from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Protocol, Sequence


from dexvitac_lib.io.bag import EpisodeWriter
from dexvitac_lib.errors import ConfigError, DexViTacError, RecordingError
from dexvitac_lib.io.streams import FisheyeIntrinsics, Sample

log = logging.getLogger(__name__)


# ============================================================================ clocks
class Clock(Protocol):
    def now_ns(self) -> int: ...


class SystemClock:
    """The host's system clock (what ROS2's system clock reads), int ns since the epoch."""

    speed = 1.0

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, ns: int, stop: threading.Event | None = None) -> None:
        """Block until ``now_ns() >= ns`` or ``stop`` is set."""
        sleep_until(self, ns, stop)


class ScaledClock:
    """A clock running ``speed`` times faster than real time, from ``start_ns``.

    ``now_ns()`` = start_ns + speed * (monotonic time since creation). Lets tests run
    minutes of live recording in seconds. Thread-safe (its state never changes).
    """

    def __init__(self, speed: float = 1.0, start_ns: int | None = None):
        if not speed > 0:
            raise ConfigError(f"clock speed must be > 0, got {speed}")
        self.speed = float(speed)
        self.start_ns = time.time_ns() if start_ns is None else int(start_ns)
        self._t0 = time.perf_counter_ns()

    def now_ns(self) -> int:
        return self.start_ns + int((time.perf_counter_ns() - self._t0) * self.speed)

    def sleep_until(self, ns: int, stop: threading.Event | None = None) -> None:
        """Block until ``now_ns() >= ns`` or ``stop`` is set."""
        sleep_until(self, ns, stop)


def sleep_until(clock: Clock, ns: int, stop: threading.Event | None = None) -> None:
    """Block until ``clock.now_ns() >= ns`` or ``stop`` is set (``clock.speed``: its rate
    relative to real time, 1 if it has none)."""
    speed = getattr(clock, "speed", 1.0)
    while (wait_s := (ns - clock.now_ns()) / speed / 1e9) > 0:
        if stop is None:
            time.sleep(wait_s)
        elif stop.wait(wait_s):
            return


# ============================================================================ buffers, nodes
class BoundedBuffer:
    """A thread-safe FIFO of at most ``capacity`` items.

    ``put`` never blocks unless asked to: when full, the new item is dropped and counted
    in ``dropped`` (a live sensor cannot be made to wait).
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ConfigError(f"buffer capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.dropped = 0
        self.accepted = 0
        self.high_water = 0
        self._items: deque = deque()
        self._lock = threading.Lock()
        self._not_full = threading.Condition(self._lock)

    def put(self, item: Any, block: bool = False, timeout: float | None = None) -> bool:
        """Add ``item``; returns False (and counts a drop) if it had to be dropped."""
        with self._lock:
            if block:
                if not self._not_full.wait_for(lambda: len(self._items) < self.capacity, timeout):
                    self.dropped += 1
                    return False
            elif len(self._items) >= self.capacity:
                self.dropped += 1
                return False
            self._items.append(item)
            self.accepted += 1
            self.high_water = max(self.high_water, len(self._items))
            return True

    def drain(self) -> list:
        """Remove and return everything buffered, oldest first."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._not_full.notify_all()
        return items

    def full(self) -> bool:
        return len(self._items) >= self.capacity

    def __len__(self) -> int:
        return len(self._items)


class SensorNode(threading.Thread):
    """A thread that runs ``for sample in source: buffer.put(sample)``.

    An exception from the source ends the node and is kept in ``error`` (the recording
    of the other streams goes on). ``stop()`` closes the source, which ends its loop.
    """

    def __init__(self, source, buffer: BoundedBuffer, *, block: bool = False):
        super().__init__(name=f"sensor-node-{source.stream}", daemon=True)
        self.source = source
        self.buffer = buffer
        self.block = block
        self.error: BaseException | None = None
        self.produced = 0

    def run(self) -> None:
        try:
            for sample in self.source:
                self.produced += 1
                self.buffer.put(sample, block=self.block)
        except BaseException as exc:  # reported in RecordStats.errors
            self.error = exc
            log.error("sensor node %s failed: %s", self.source.stream, exc)

    def stop(self) -> None:
        self.source.close()


@dataclass
class RecordStats:
    """What a recording wrote, per stream.

    Attributes:
        bag_dir: the episode's bag directory.
        counts: samples written to the bag.
        drops: samples lost to a full buffer.
        first_ns, last_ns: first / last host stamp written, ns.
        start_ns, end_ns: episode start and end on the shared clock, ns (offline: the
            first and last host stamp).
        errors: stream -> error message, for sources that failed.
    """

    bag_dir: Path
    counts: dict[str, int] = field(default_factory=dict)
    drops: dict[str, int] = field(default_factory=dict)
    first_ns: dict[str, int] = field(default_factory=dict)
    last_ns: dict[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    errors: dict[str, str] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def rate_hz(self, stream: str) -> float:
        """Mean rate of a stream from its first to its last stamp."""
        n = self.counts.get(stream, 0)
        span = self.last_ns.get(stream, 0) - self.first_ns.get(stream, 0)
        return (n - 1) / (span / 1e9) if n > 1 and span > 0 else float("nan")


class _CentralNode:
    """Drains the buffers, orders each batch by (host stamp, stream) and writes it."""

    def __init__(self, writer: EpisodeWriter, buffers: dict[str, BoundedBuffer], stats: RecordStats):
        self.writer = writer
        self.buffers = buffers
        self.stats = stats

    def step(self) -> int:
        batch: list[Sample] = []
        for name in sorted(self.buffers):
            batch += self.buffers[name].drain()
        batch.sort(key=lambda s: (s.host_ns, s.stream))
        st = self.stats
        for s in batch:
            self.writer.write(s)
            st.counts[s.stream] = st.counts.get(s.stream, 0) + 1
            st.first_ns.setdefault(s.stream, s.host_ns)
            st.last_ns[s.stream] = s.host_ns
        return len(batch)


def _unique_streams(sources: Sequence) -> None:
    names = [s.stream for s in sources]
    if len(set(names)) != len(names):
        raise ConfigError(f"one source per stream, got {names}")


# ============================================================================ live
class Recorder:
    """Live recording of one episode from live sources into ``bag_dir``.

    Args:
        sources: one :class:`~dexvitac_lib.io.drivers.base.Source` per stream; each must
            stamp its samples with ``clock`` (a source with a ``clock`` attribute that is
            a different clock is refused).
        bag_dir: the new episode bag directory.
        clock: the shared clock (default :class:`SystemClock`).
        intrinsics: camera intrinsics for the bag's camera_info.
        capacity: samples per sensor buffer.
        flush_interval_s: at most this much recorded time is lost on a crash.
        poll_s: how often the central node drains the buffers, seconds (real time).

    ``start()``, then ``wait()`` for finite sources or ``stop()`` whenever; ``stop()``
    returns :class:`RecordStats`. Also a context manager (stops on exit).
    """

    def __init__(
        self,
        sources: Iterable,
        bag_dir: str | Path,
        clock: Clock | None = None,
        intrinsics: FisheyeIntrinsics | None = None,
        *,
        capacity: int = 4096,
        flush_interval_s: float = 0.5,
        poll_s: float = 0.005,
    ):
        self.sources = list(sources)
        _unique_streams(self.sources)
        self.clock = clock if clock is not None else SystemClock()
        for s in self.sources:
            other = getattr(s, "clock", None)
            if other is not None and other is not self.clock:
                raise ConfigError(f"source '{s.stream}' stamps with another clock than the recorder's: one shared clock")
        self.bag_dir = Path(bag_dir)
        self.intrinsics = intrinsics
        self.flush_interval_s = flush_interval_s
        self.poll_s = poll_s
        self.buffers = {s.stream: BoundedBuffer(capacity) for s in self.sources}
        # a recording or simulation (not live) can wait for the writer; a device cannot
        self.nodes = [SensorNode(s, self.buffers[s.stream], block=not s.live) for s in self.sources]
        self.stats = RecordStats(self.bag_dir)
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: EpisodeWriter | None = None
        self._failure: BaseException | None = None

    def start(self) -> "Recorder":
        if self._thread is not None:
            raise RecordingError(self.bag_dir, "recorder already started")
        self._writer = EpisodeWriter(self.bag_dir, self.intrinsics, flush_interval_s=self.flush_interval_s)
        self._central = _CentralNode(self._writer, self.buffers, self.stats)
        self.stats.start_ns = self.clock.now_ns()
        self._thread = threading.Thread(target=self._run, name="central-node", daemon=True)
        self._thread.start()
        for n in self.nodes:
            n.start()
        return self

    def _run(self) -> None:
        idle_since = time.monotonic()
        try:
            while not self._halt.is_set():
                if self._central.step():
                    idle_since = time.monotonic()
                elif time.monotonic() - idle_since > self.flush_interval_s:
                    self._writer.flush()  # nothing new for a while: put the tail on disk
                    idle_since = time.monotonic()
                self._halt.wait(self.poll_s)
        except BaseException as exc:
            self._failure = exc
            log.error("central node failed: %s", exc)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until every source has ended by itself; True if they all did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for n in self.nodes:
            n.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return not any(n.is_alive() for n in self.nodes)

    def stop(self, join_timeout_s: float = 5.0) -> RecordStats:
        """Close the sources, write what is buffered, finish the bag; returns the stats."""
        if self._thread is None:
            raise RecordingError(self.bag_dir, "recorder was never started")
        for n in self.nodes:
            n.stop()
        for n in self.nodes:
            n.join(join_timeout_s)
        self._halt.set()
        self._thread.join()
        st = self.stats
        st.end_ns = self.clock.now_ns()
        try:
            if self._failure is None:
                self._central.step()
        finally:
            if self._failure is None:
                self._writer.close()
            else:
                self._writer.abort()
        for n in self.nodes:
            name = n.source.stream
            st.drops[name] = self.buffers[name].dropped
            st.counts.setdefault(name, 0)
            if n.error is not None:
                st.errors[name] = f"{type(n.error).__name__}: {n.error}"
            elif n.is_alive():
                st.errors[name] = "source did not stop within the join timeout"
        if self._failure is not None:
            if isinstance(self._failure, DexViTacError):
                raise self._failure
            raise RecordingError(self.bag_dir, f"writing failed: {type(self._failure).__name__}: {self._failure}")
        return st

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc) -> None:
        if self._thread is not None and self._writer is not None and not self._halt.is_set():
            self.stop()


# ============================================================================ offline
def record_offline(
    sources: Iterable,
    bag_dir: str | Path,
    intrinsics: FisheyeIntrinsics | None = None,
    *,
    capacity: int = 4096,
    flush_interval_s: float = 0.5,
) -> RecordStats:
    """Record finite sources into one episode bag, deterministically.

    Merges the sources by host stamp (ties by stream name) and passes the samples
    through the same buffers and central node as :class:`Recorder`, in this thread: a
    full buffer makes the central node drain instead of dropping, so nothing is lost
    and the same sources always give the same bag bytes.
    """
    sources = list(sources)
    _unique_streams(sources)
    stats = RecordStats(Path(bag_dir))
    buffers = {s.stream: BoundedBuffer(capacity) for s in sources}
    try:
        with EpisodeWriter(bag_dir, intrinsics, flush_interval_s=flush_interval_s) as writer:
            central = _CentralNode(writer, buffers, stats)
            for sample in heapq.merge(*sources, key=lambda s: (s.host_ns, s.stream)):
                buf = buffers[sample.stream]
                if buf.full():
                    central.step()
                buf.put(sample)
            central.step()
    finally:
        for s in sources:
            s.close()
    for name, buf in buffers.items():
        stats.counts.setdefault(name, 0)
        stats.drops[name] = buf.dropped
    if stats.first_ns:
        stats.start_ns = min(stats.first_ns.values())
        stats.end_ns = max(stats.last_ns.values())
    return stats


