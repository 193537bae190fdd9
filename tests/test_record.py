"""The recording pipeline: nodes, buffers, shared clock, live and offline recording, SIGKILL."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from dexvitac_lib.io.bag import read_episode
from dexvitac_lib.io.drivers.base import Source
from dexvitac_lib.testing.synthetic_source import SyntheticSource
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.record import BoundedBuffer, Recorder, ScaledClock, record_offline
from dexvitac_lib.io.streams import STREAM_NAMES, STREAMS, FisheyeIntrinsics

NS = 1_000_000_000
NOMINAL = {name: spec.rate_hz for name, spec in STREAMS.items()}


def test_bounded_buffer_drops_and_counts_when_full():
    buf = BoundedBuffer(3)
    assert [buf.put(i) for i in range(5)] == [True, True, True, False, False]
    assert buf.dropped == 2 and buf.accepted == 3 and len(buf) == 3
    assert buf.drain() == [0, 1, 2] and len(buf) == 0
    assert buf.put(9) and buf.drain() == [9]
    with pytest.raises(ConfigError):
        BoundedBuffer(0)


def test_synthetic_source_is_contract_valid_and_seeded():
    for name, spec in STREAMS.items():
        a, b = list(SyntheticSource(name, 1.0, seed=4)), list(SyntheticSource(name, 1.0, seed=4))
        assert len(a) == spec.rate_hz
        assert all(np.diff([s.host_ns for s in a]) > 0)
        for s, t in zip(a, b):
            assert s.host_ns == t.host_ns and s.device_ns == t.device_ns
            for field, fs in spec.fields.items():
                if fs.dtype == "bytes":
                    assert isinstance(s.data[field], bytes) and s.data[field] == t.data[field]
                else:
                    v = np.asarray(s.data[field])
                    assert v.shape == fs.shape and v.dtype == np.dtype(fs.dtype)
                    assert np.array_equal(v, t.data[field])
    tactile = list(SyntheticSource("tactile", 2.0))
    assert [int(s.data["seq"]) for s in tactile] == list(range(120))
    assert sum(int(s.data["n_samples"]) for s in tactile) == 2000
    assert {int(s.data["n_samples"]) for s in tactile} == {16, 17}
    other = list(SyntheticSource("glove", 1.0, seed=5))
    assert not np.array_equal(other[3].data["ergonomics"], list(SyntheticSource("glove", 1.0, seed=4))[3].data["ergonomics"])


def test_live_recorder_keeps_every_sample_at_nominal_rates_for_60s(tmp_path):
    """60 s of every stream through the threaded recorder, on a clock running 10x (6 s)."""
    clock = ScaledClock(speed=10.0)
    sources = [SyntheticSource(n, 60.0, seed=1, live=True, clock=clock) for n in STREAM_NAMES]
    rec = Recorder(sources, tmp_path / "live", clock, FisheyeIntrinsics.equidistant(64, 48)).start()
    assert rec.wait(timeout=60.0)
    stats = rec.stop()
    assert stats.errors == {}
    assert stats.drops == {n: 0 for n in STREAM_NAMES}
    assert stats.counts == {n: int(60 * NOMINAL[n]) for n in STREAM_NAMES}
    assert stats.duration_s >= 60.0
    ep = read_episode(tmp_path / "live")
    for name in STREAM_NAMES:
        s = ep[name]
        assert len(s) == 60 * NOMINAL[name]
        assert np.all(np.diff(s.host_ns) > 0)
        # host stamps are receive times on a 10x clock, so thread scheduling jitter is
        # amplified 10x: take the rate from a least-squares fit over all samples. On a
        # loaded machine the threads run late for a while (a slower or, catching up, a
        # faster fitted rate): that is load, not loss - nothing may be dropped (above).
        period_s = np.polyfit(np.arange(len(s)), (s.host_ns - s.host_ns[0]) / NS, 1)[0]
        assert 0.5 * NOMINAL[name] <= 1 / period_s <= 1.05 * NOMINAL[name]
        # device stamps are the exact nominal schedule
        due = [sources[STREAM_NAMES.index(name)].due_ns(k) for k in range(len(s))]
        assert np.array_equal(np.diff(s.device_ns), np.diff(due))
    tactile = ep["tactile"]
    assert np.array_equal(tactile.fields["seq"], np.arange(3600))
    assert int(tactile.fields["n_samples"].astype(np.int64).sum()) == 60_000  # 1 kHz sampling, nothing lost


class _Burst(Source):
    """A live device that delivers its samples all at once (faster than anything drains)."""

    stream = "pose"
    live = True

    def __iter__(self):
        yield from SyntheticSource("pose", 10.0, seed=2)


def test_recorder_reports_buffer_overflow_honestly(tmp_path):
    """A live source faster than the central node drains: every sample is written or counted."""
    rec = Recorder([_Burst()], tmp_path / "flood", capacity=8, poll_s=0.05).start()
    assert rec.wait(timeout=30.0)
    stats = rec.stop()
    assert stats.drops["pose"] > 0
    assert stats.counts["pose"] + stats.drops["pose"] == 2000
    assert len(read_episode(tmp_path / "flood")["pose"]) == stats.counts["pose"]


class _Failing(Source):
    stream = "glove"
    live = True

    def __iter__(self):
        yield from SyntheticSource("glove", 0.1)
        raise OSError("USB unplugged")


def test_a_recording_replayed_through_the_live_recorder_waits_instead_of_dropping(tmp_path):
    rec = Recorder([SyntheticSource("pose", 10.0, seed=2)], tmp_path / "replay", capacity=8, poll_s=0.01).start()
    assert rec.wait(timeout=30.0)
    stats = rec.stop()
    assert stats.drops == {"pose": 0} and stats.counts == {"pose": 2000}


def test_a_failing_source_is_reported_and_the_others_recorded(tmp_path):
    rec = Recorder([_Failing(), SyntheticSource("pose", 0.5)], tmp_path / "fail").start()
    assert rec.wait(timeout=10)
    stats = rec.stop()
    assert "USB unplugged" in stats.errors["glove"]
    assert stats.counts == {"glove": 12, "pose": 100}
    assert len(read_episode(tmp_path / "fail")["pose"]) == 100


def test_one_shared_clock(tmp_path):
    with pytest.raises(ConfigError, match="one shared clock"):
        Recorder([SyntheticSource("pose", 1.0, live=True, clock=ScaledClock(2.0))], tmp_path / "x", ScaledClock(2.0))
    with pytest.raises(ConfigError, match="one source per stream"):
        Recorder([SyntheticSource("pose", 1.0), SyntheticSource("pose", 1.0)], tmp_path / "y")


def test_record_offline_is_deterministic_and_merged_by_host_stamp(tmp_path):
    def run(dst):
        return record_offline([SyntheticSource(n, 1.5, seed=9) for n in STREAM_NAMES], dst / "ep", capacity=16)

    a, b = run(tmp_path / "a"), run(tmp_path / "b")
    assert a.counts == b.counts == {n: int(1.5 * NOMINAL[n]) for n in STREAM_NAMES}
    assert a.drops == {n: 0 for n in STREAM_NAMES}  # offline never drops: the buffer is drained instead
    for f in ("ep.mcap", "metadata.yaml"):
        assert (tmp_path / "a" / "ep" / f).read_bytes() == (tmp_path / "b" / "ep" / f).read_bytes()
    from mcap.reader import make_reader

    with open(tmp_path / "a" / "ep" / "ep.mcap", "rb") as f:
        log = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert log == sorted(log)


_CHILD = textwrap.dedent(
    """
    import sys, time
    from dexvitac_lib.testing.synthetic_source import SyntheticSource
    from dexvitac_lib.io.record import Recorder, SystemClock
    from dexvitac_lib.io.streams import STREAM_NAMES
    clock = SystemClock()
    rec = Recorder([SyntheticSource(n, 60.0, seed=3, live=True, clock=clock) for n in STREAM_NAMES], sys.argv[1], clock)
    rec.start()
    print(rec.stats.start_ns, flush=True)
    rec.wait()
    """
)


def test_sigkill_mid_episode_loses_at_most_the_last_second(tmp_path):
    bag = tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(bag)], stdout=subprocess.PIPE, env=env, text=True)
    try:
        start_ns = int(proc.stdout.readline())
        time.sleep(2.5)
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()  # the recorder never closed the bag
    ep = read_episode(bag)
    assert ep.metadata["recovered"]
    assert set(ep.streams) == set(STREAM_NAMES)
    for name in STREAM_NAMES:
        s = ep[name]
        assert s.host_ns[0] >= start_ns
        assert kill_ns - s.host_ns[-1] <= 1 * NS, f"{name}: lost {(kill_ns - s.host_ns[-1]) / 1e9:.2f} s"
        # nothing missing before the loss: the device stamps follow the schedule unbroken
        src = SyntheticSource(name, 60.0, seed=3)
        assert np.array_equal(np.diff(s.device_ns), np.diff([src.due_ns(k) for k in range(len(s))]))
    assert np.array_equal(ep["tactile"].fields["seq"], np.arange(len(ep["tactile"])))
