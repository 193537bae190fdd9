"""Recorder sustain and reader throughput (prints figures; run with -m benchmarks -s).

    python -m pytest tests/benchmarks/test_bench_recorder.py -m benchmarks -s

The recorder runs a 10-minute synthetic episode of every stream through the live,
threaded pipeline on a clock accelerated SPEED times, so it has to sustain SPEED times the
real rig's message rate; a drop-free run at SPEED x means headroom of SPEED x.
"""
from __future__ import annotations

import os
import time

import pytest

from dexvitac_lib.io.bag import read_episode
from dexvitac_lib.testing.synthetic_source import SyntheticSource
from dexvitac_lib.io.record import Recorder, ScaledClock
from dexvitac_lib.io.streams import STREAM_NAMES, STREAMS, FisheyeIntrinsics

DURATION_S = 600.0
SPEED = float(os.environ.get("DEXVITAC_BENCH_SPEED", "20"))


@pytest.mark.benchmarks
def test_recorder_sustain_and_reader_throughput(tmp_path):
    clock = ScaledClock(SPEED)
    sources = [SyntheticSource(n, DURATION_S, seed=0, live=True, clock=clock) for n in STREAM_NAMES]
    bag = tmp_path / "ten_minutes"
    cpu0, wall0 = time.process_time(), time.perf_counter()
    rec = Recorder(sources, bag, clock, FisheyeIntrinsics.equidistant(64, 48)).start()
    rec.wait()
    stats = rec.stop()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(f"\nrecorder: {DURATION_S:.0f} s episode at {SPEED:g}x in {wall:.1f} s wall, CPU {100 * cpu / wall:.0f} % of one core")
    print(f"{'stream':<8} {'written':>8} {'drops':>6} {'samples/s (wall)':>17} {'nominal x speed':>16}")
    for n in STREAM_NAMES:
        print(f"{n:<8} {stats.counts[n]:>8} {stats.drops[n]:>6} {stats.counts[n] / wall:>17.0f} {STREAMS[n].rate_hz * SPEED:>16.0f}")
    total = sum(stats.counts.values())
    print(f"total {total} samples, {total / wall:.0f} samples/s; buffer high-water marks "
          + ", ".join(f"{n}={rec.buffers[n].high_water}" for n in STREAM_NAMES))
    assert stats.errors == {}

    size = sum(f.stat().st_size for f in bag.iterdir())
    t0 = time.perf_counter()
    ep = read_episode(bag)
    dt = time.perf_counter() - t0
    messages = sum(ep.metadata["message_counts"].values())
    print(f"reader: {size / 1e6:.1f} MB, {messages} messages in {dt:.2f} s = {size / 1e6 / dt:.1f} MB/s, {messages / dt:.0f} messages/s")
    assert {n: len(ep[n]) for n in STREAM_NAMES} == stats.counts
