"""T265 adapter without a T265: fake rs2 frames, a fake pipeline, a fake pyrealsense2."""
from __future__ import annotations

import sys
import threading
import time
import types
from types import SimpleNamespace as NS

import numpy as np
import pytest

from dexvitac_lib.io.drivers.base import Source
from dexvitac_lib.io.drivers.t265 import T265Source, pose_sample_from_frame
from dexvitac_lib.errors import ConfigError, DexViTacError
from dexvitac_lib.io.streams import POSE


def _v(x, y, z):
    return NS(x=x, y=y, z=z)


class FakePoseFrame:
    """Mimics rs2.pose_frame: get_pose_data(), get_timestamp() in ms, get_frame_number()."""

    def __init__(self, k: int, confidence: int = 3, stamp_ms: float | None = None):
        self.k = k
        self.pose = NS(
            translation=_v(0.1 * k, -0.2, 0.3 + k),
            rotation=NS(x=0.1, y=0.2, z=0.3, w=0.9273618495495704),  # rs2 field order x,y,z,w
            velocity=_v(1.0, 2.0, 3.0 * k),
            angular_velocity=_v(-0.5, 0.25, 0.125 * k),
            acceleration=_v(9, 9, 9),
            tracker_confidence=confidence,
            mapper_confidence=1,
        )
        self.stamp_ms = 1_700_000_000_123.456 + 5.0 * k if stamp_ms is None else stamp_ms

    def get_pose_data(self):
        return self.pose

    def get_timestamp(self):
        return self.stamp_ms

    def get_frame_number(self):
        return self.k

    def __bool__(self):
        return True


def test_pose_sample_from_frame_fields():
    s = pose_sample_from_frame(FakePoseFrame(2, confidence=2), host_ns=42)
    assert s.stream == POSE.name and s.host_ns == 42
    assert s.device_ns == 1_700_000_000_133_456_000  # (123.456 + 10) ms -> ns, exact
    assert set(s.data) == set(POSE.fields)
    np.testing.assert_array_equal(s.data["position"], [0.2, -0.2, 2.3])
    np.testing.assert_array_equal(s.data["orientation"], [0.1, 0.2, 0.3, 0.9273618495495704])  # xyzw
    np.testing.assert_array_equal(s.data["linear_velocity"], [1.0, 2.0, 6.0])
    np.testing.assert_array_equal(s.data["angular_velocity"], [-0.5, 0.25, 0.25])
    assert s.data["confidence"] == 2 and s.data["confidence"].dtype == np.uint8
    for name, spec in POSE.fields.items():
        assert np.asarray(s.data[name]).shape == spec.shape, name
        assert np.asarray(s.data[name]).dtype == np.dtype(spec.dtype), name


def test_pose_sample_keeps_t265_axes():
    """No axis re-mapping: a move along the T265's +Z (back) stays +Z."""
    f = FakePoseFrame(0)
    f.pose.translation = _v(0.0, 0.0, 1.5)
    np.testing.assert_array_equal(pose_sample_from_frame(f, 0).data["position"], [0.0, 0.0, 1.5])


@pytest.mark.parametrize("bad", [dict(confidence=4), dict(confidence=-1), dict(stamp_ms=float("nan"))])
def test_pose_sample_rejects_bad_frames(bad):
    with pytest.raises(DexViTacError):
        pose_sample_from_frame(FakePoseFrame(0, **bad), 0)


class FakePipeline:
    """Serves scripted framesets; None in the script is a timeout (RuntimeError, as rs2)."""

    def __init__(self, script, on_empty=None):
        self.script = list(script)
        self.on_empty = on_empty
        self.stopped = False
        self.waits = []

    def wait_for_frames(self, timeout_ms):
        self.waits.append(timeout_ms)
        if self.stopped:
            raise RuntimeError("pipeline stopped")
        if not self.script:
            if self.on_empty:
                self.on_empty()
            time.sleep(timeout_ms / 1000.0)
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        item = self.script.pop(0)
        if item is None:
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        return NS(get_pose_frame=lambda: item)

    def stop(self):
        self.stopped = True


class StepClock:
    def __init__(self):
        self.t = 0

    def now_ns(self):
        self.t += 5_000_000
        return self.t


def test_pipeline_loop_with_fake_pipeline():
    f = [FakePoseFrame(k) for k in range(6)]
    # a timeout, a frameset without a pose, and a repeated frame number in between
    script = [f[0], None, f[1], False, f[2], f[2], f[3], f[4], f[5]]
    pipe = FakePipeline(script)
    seen_serial = []
    src = T265Source("908412110", clock=StepClock(), timeout_ms=20,
                     pipeline_factory=lambda s: seen_serial.append(s) or pipe)
    assert isinstance(src, Source) and src.live and seen_serial == ["908412110"]
    got = []
    for s in src:
        got.append(s)
        if len(got) == 6:
            src.close()
    assert pipe.stopped and set(pipe.waits) == {20}
    assert [s.device_ns for s in got] == [pose_sample_from_frame(x, 0).device_ns for x in f]
    hosts = [s.host_ns for s in got]
    assert hosts == sorted(hosts) and len(set(hosts)) == 6
    assert src.frames == 6 and src.repeats == 1
    src.close()  # idempotent


def test_close_from_another_thread_ends_a_waiting_loop():
    pipe = FakePipeline([FakePoseFrame(0)])
    src = T265Source(pipeline_factory=lambda s: pipe, timeout_ms=10, stall_s=30)
    got = []
    t = threading.Thread(target=lambda: got.extend(src), daemon=True)
    t.start()
    time.sleep(0.1)
    src.close()
    t.join(2.0)
    assert not t.is_alive() and len(got) == 1


def test_stall_raises():
    src = T265Source(pipeline_factory=lambda s: FakePipeline([]), timeout_ms=10, stall_s=0.05)
    with pytest.raises(DexViTacError, match="no pose"):
        list(src)


def test_bad_config():
    with pytest.raises(ConfigError):
        T265Source(pipeline_factory=lambda s: FakePipeline([]), timeout_ms=0)


def test_missing_pyrealsense2_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import now raises ImportError
    with pytest.raises(DexViTacError, match=r"pip install pyrealsense2.*T265"):
        T265Source()


def test_default_factory_configures_the_pose_stream(monkeypatch):
    """The real factory path against a stand-in pyrealsense2 module."""
    calls = []

    class Config:
        def enable_device(self, serial):
            calls.append(("device", serial))

        def enable_stream(self, stream):
            calls.append(("stream", stream))

    class Pipeline:
        def start(self, cfg):
            calls.append(("start", type(cfg).__name__))

        def wait_for_frames(self, timeout_ms):
            return NS(get_pose_frame=lambda: FakePoseFrame(len(calls)))

        def stop(self):
            calls.append(("stop",))

    rs = types.ModuleType("pyrealsense2")
    rs.config, rs.pipeline, rs.stream = Config, Pipeline, NS(pose="POSE")
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    src = T265Source("123")
    assert calls == [("device", "123"), ("stream", "POSE"), ("start", "Config")]
    sample = next(iter(src))
    assert sample.stream == "pose"
    src.close()
    assert calls[-1] == ("stop",)

    class FailingPipeline(Pipeline):
        def start(self, cfg):
            raise RuntimeError("No device connected")

    rs.pipeline = FailingPipeline
    with pytest.raises(DexViTacError, match="No device connected"):
        T265Source()


def test_poses_recorded_into_a_bag(tmp_path):
    """T265Source (fake pipeline) -> record.record_offline -> bag -> read_episode."""
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.record import record_offline

    frames = [FakePoseFrame(k, confidence=k % 4) for k in range(20)]
    holder = {}
    pipe = FakePipeline(frames, on_empty=lambda: holder["src"].close())
    holder["src"] = src = T265Source(clock=StepClock(), pipeline_factory=lambda s: pipe, timeout_ms=5)
    expected = [pose_sample_from_frame(f, 0) for f in frames]
    stats = record_offline([src], tmp_path / "ep")
    assert stats.counts["pose"] == 20
    p = read_episode(tmp_path / "ep")["pose"]
    assert p.host_ns.tolist() == [5_000_000 * (k + 1) for k in range(20)]
    assert p.device_ns.tolist() == [e.device_ns for e in expected]
    for name in ("position", "orientation", "linear_velocity", "angular_velocity", "confidence"):
        np.testing.assert_array_equal(p.fields[name], np.stack([e.data[name] for e in expected]), err_msg=name)
