"""Manus Quantum Metaglove sources, from ``manus_ros2_msgs/msg/ManusGlove`` messages.

* :class:`ManusBagSource` replays the glove stream of a recorded bag (ours, or one from
  ``ros2 bag record`` on a real rig), as a finite source.
* :class:`ManusTopicSource` subscribes to a live ROS2 topic (the Manus ROS2 node's
  ``/manus_glove_0``) with ``rclpy``, which is only imported when it is used.

Both map the message's ergonomics (type, value) pairs BY NAME onto the canonical
``streams.ERGONOMICS`` order (:func:`dexvitac_lib.io.bag.ergonomics_from_pairs`).
"""
from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Iterator

from dexvitac_lib.io.bag import ergonomics_from_pairs, read_episode
from dexvitac_lib.errors import DexViTacError
from dexvitac_lib.io.streams import GLOVE, Sample
from dexvitac_lib.io.drivers.base import Source


class ManusBagSource(Source):
    """Glove samples of a recorded episode bag, in bag order (host and device stamps kept)."""

    stream = GLOVE.name
    live = False

    def __init__(self, bag_dir: str | Path):
        self.bag_dir = Path(bag_dir)
        self._closed = False

    def __iter__(self) -> Iterator[Sample]:
        glove = read_episode(self.bag_dir, [GLOVE.name])[GLOVE.name]
        erg = glove.fields["ergonomics"]
        dev = glove.device_ns
        for i, host in enumerate(glove.host_ns.tolist()):
            if self._closed:
                return
            yield Sample(GLOVE.name, host, None if dev is None else int(dev[i]), {"ergonomics": erg[i].copy()})

    def close(self) -> None:
        self._closed = True


class ManusTopicSource(Source):
    """Live glove samples from a ROS2 topic, stamped on receipt with ``clock``.

    Args:
        topic: the ManusGlove topic.
        clock: the shared clock (``now_ns()``); default the system clock.
        glove_id: only messages of this glove are used (the topic may carry both hands).
    Raises:
        DexViTacError: ROS2 (``rclpy``, ``manus_ros2_msgs``) is not installed/sourced.
    """

    stream = GLOVE.name
    live = True

    def __init__(self, topic: str = GLOVE.topic, clock=None, glove_id: int | None = None):
        from dexvitac_lib.io.record import SystemClock

        self.topic = topic
        self.clock = clock if clock is not None else SystemClock()
        self.glove_id = glove_id
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        try:
            import rclpy  # type: ignore[import-not-found]
            from rosidl_runtime_py.utilities import get_message  # type: ignore[import-not-found]
        except ImportError as exc:
            raise DexViTacError(
                f"ManusTopicSource needs ROS2 Python (rclpy) with manus_ros2_msgs: source your ROS2 "
                f"setup.bash first ({exc}); to read a recording use ManusBagSource"
            ) from None
        try:
            msg_type = get_message(GLOVE.msgtype)
        except (AttributeError, ModuleNotFoundError, ValueError) as exc:
            raise DexViTacError(f"ROS2 message type {GLOVE.msgtype} not found ({exc}); build manus_ros2_msgs") from None
        self._rclpy = rclpy
        if not rclpy.ok():
            rclpy.init()
        self._node = rclpy.create_node("dexvitac_manus_source")
        self._node.create_subscription(msg_type, topic, self._on_message, 100)

    def _on_message(self, msg) -> None:
        host = self.clock.now_ns()  # shared-clock receive stamp
        if self.glove_id is not None and int(msg.glove_id) != self.glove_id:
            return
        names = [e.type for e in msg.ergonomics]
        values = [e.value for e in msg.ergonomics]
        self._queue.put(Sample(GLOVE.name, host, None, {"ergonomics": ergonomics_from_pairs(names, values)}))

    def __iter__(self) -> Iterator[Sample]:
        try:
            while not self._stop.is_set():
                self._rclpy.spin_once(self._node, timeout_sec=0.05)
                while True:
                    try:
                        yield self._queue.get_nowait()
                    except queue.Empty:
                        break
        finally:
            self._node.destroy_node()

    def close(self) -> None:
        if not self._stop.is_set():
            self._stop.set()
