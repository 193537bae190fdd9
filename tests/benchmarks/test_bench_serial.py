"""Tactile serial adapter throughput (prints figures; run: pytest tests/benchmarks/test_bench_serial.py -m benchmarks -s)."""
from __future__ import annotations

import os
import threading
import time

import pytest

from dexvitac_lib.io.drivers.tactile_serial import (FRAME_SIZE, FrameParser, TactileSerialSimulator, TactileSerialSource, corrupt, crc16_modbus, encode_frame, synthetic_frames)
from dexvitac_lib.io.streams import TACTILE_FRAME_HZ

pytestmark = pytest.mark.benchmarks


def _stream(n: int, bad_every: int = 0) -> bytes:
    out = []
    for i, f in enumerate(synthetic_frames(n, seed=0)):
        b = encode_frame(f.raw, f.seq, f.device_ns, f.n_samples)
        out.append(corrupt(b, 500) if bad_every and i % bad_every == 0 else b)
    return b"".join(out)


def test_bench_crc_and_parser():
    payload = os.urandom(FRAME_SIZE - 4)
    reps = 2000
    t = time.perf_counter()
    for _ in range(reps):
        crc16_modbus(payload)
    crc_us = (time.perf_counter() - t) / reps * 1e6
    data = _stream(600, bad_every=50)  # 10 s of frames, 2 % corrupted
    p = FrameParser()
    t = time.perf_counter()
    for i in range(0, len(data), 4096):
        p.feed(data[i : i + 4096])
    dt = time.perf_counter() - t
    per_frame_us = dt / 600 * 1e6
    print(f"\nCRC-16/MODBUS over one frame ({FRAME_SIZE - 4} B): {crc_us:.0f} us")
    print(f"parser: {600 / dt:.0f} frames/s, {len(data) / dt / 1e6:.2f} MB/s, {per_frame_us:.0f} us/frame "
          f"-> {per_frame_us * TACTILE_FRAME_HZ / 1e4:.2f} % of one core at 60 Hz; stats {p.stats}")
    assert p.stats.frames == 588


def test_bench_pty_end_to_end():
    n = 1200
    data_frames = synthetic_frames(n, seed=1)
    master, slave = os.openpty()
    try:
        src = TactileSerialSource(os.ttyname(slave), timeout_s=0.02)
        got = []
        reader = threading.Thread(target=lambda: got.extend(src), daemon=True)
        reader.start()
        sim = TactileSerialSimulator(master)
        t = time.perf_counter()
        cpu = time.process_time()
        sim.play(data_frames, rate_hz=None)
        while len(got) < n and time.perf_counter() - t < 60:
            time.sleep(0.001)
        dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
        src.close()
        reader.join(2)
        print(f"\npty end to end (writer + reader in one process): {len(got) / dt:.0f} frames/s, "
              f"{len(got) * FRAME_SIZE / dt / 1e6:.2f} MB/s, CPU {100 * dcpu / dt:.0f} % of one core; "
              f"{len(got)}/{n} frames, stats {src.stats}")
        assert len(got) == n
    finally:
        os.close(slave)
        os.close(master)
