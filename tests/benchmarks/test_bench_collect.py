"""Benchmark: simulated collection speed and recording size (prints figures).

Run:  python -m pytest tests/benchmarks/test_bench_collect.py -m benchmarks -s -o addopts=""

For each task: one full episode (the demonstrator until done) with the camera at the
default 224x224 and the same episode without it. Prints simulated seconds per wall
second, wall seconds per episode, and bytes per recorded second per stream: the
serialized ROS2 message bytes (with the stream's time-reference side topic) and, for the
whole bag, its size on disk. ``BENCH_TASKS`` (comma-separated) limits the tasks.
"""
from __future__ import annotations

import os
import time

import pytest

from dexvitac_lib.io.streams import CAMERA_INFO_TOPIC, STREAMS

pytestmark = pytest.mark.benchmarks


def _stream_bytes(bag_dir) -> dict[str, int]:
    """Serialized message bytes per stream (its topic and its time-reference topic)."""
    from mcap.reader import make_reader

    out: dict[str, int] = {}
    for mcap in bag_dir.glob("*.mcap"):
        with open(mcap, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                name = next((s.name for s in STREAMS.values() if channel.topic.startswith(s.topic)),
                            "camera" if channel.topic == CAMERA_INFO_TOPIC else channel.topic)
                out[name] = out.get(name, 0) + len(message.data)
    return out


def test_bench_collect(tmp_path):
    from dexvitac_lib.sim.rig import run_episode
    from dexvitac_lib.sim.tasks import TASKS

    tasks = [t for t in os.environ.get("BENCH_TASKS", ",".join(TASKS)).split(",") if t]
    print(f"\n{'task':<10} {'camera':>6} {'sim s':>6} {'wall s':>7} {'sim s/wall s':>12} {'ok':>3}  "
          f"bytes per recorded s: tactile / glove / camera / pose | bag on disk")
    for task in tasks:
        for camera in (True, False):
            t0 = time.perf_counter()
            try:
                r = run_episode(task, 0, tmp_path / f"{task}_{camera}", camera=camera)
            except NotImplementedError:
                print(f"{task:<10} (not implemented yet)")
                break
            wall = time.perf_counter() - t0
            sizes = _stream_bytes(r.bag_dir)
            disk = sum(p.stat().st_size for p in r.bag_dir.glob("*.mcap"))
            per_s = " / ".join(f"{sizes.get(s, 0) / r.duration_s:,.0f}" for s in ("tactile", "glove", "camera", "pose"))
            print(f"{task:<10} {str(camera):>6} {r.duration_s:6.1f} {wall:7.1f} {r.duration_s / wall:12.2f} "
                  f"{'y' if r.success else 'n':>3}  {per_s} | {disk / r.duration_s:,.0f} B/s")
            assert r.counts["tactile"] > 0
