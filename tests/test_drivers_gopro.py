"""GoPro adapter: OpenCV capture of a file, MP4 + stamps, intrinsics files, bad input."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dexvitac_lib.io.drivers import gopro
from dexvitac_lib.io.drivers.base import Source
from dexvitac_lib.io.drivers.gopro import (GoProCaptureSource, GoProFileSource, encode_jpeg, load_intrinsics, read_stamps, save_intrinsics, write_stamps)
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import CAMERA, FisheyeIntrinsics

W, H, N = 64, 48, 12
T0 = 1_700_000_000_000_000_000  # epoch ns: would lose digits through float64


def _frame(i: int) -> np.ndarray:
    """BGR test frame: dark background, a bright 12x12 square whose x moves 4 px/frame."""
    img = np.full((H, W, 3), (40, 80, 120), np.uint8)
    img[18:30, 4 * i : 4 * i + 12] = 250
    return img


def _square_x(bgr: np.ndarray) -> float:
    cols = np.flatnonzero(bgr.mean(axis=2).max(axis=0) > 200)
    return float(cols.mean())


@pytest.fixture(scope="module")
def mp4(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "GX010001.MP4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 60.0, (W, H))
    assert w.isOpened()
    for i in range(N):
        w.write(_frame(i))
    w.release()
    return path


def _stamps(tmp_path, n=N, device=True, name="stamps.csv"):
    host = T0 + np.arange(n, dtype=np.int64) * 16_666_667 + 3
    dev = np.arange(n, dtype=np.int64) * 16_666_000 + 500 if device else None
    return write_stamps(tmp_path / name, host, dev), host, dev


def _decode(sample) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(sample.data["jpeg"], np.uint8), cv2.IMREAD_COLOR)


# ------------------------------------------------------------------------ MP4 + stamps
def test_file_source_frames_and_stamps(tmp_path, mp4):
    csv, host, dev = _stamps(tmp_path)
    src = GoProFileSource(mp4, csv)
    assert isinstance(src, Source) and not src.live and len(src) == N
    samples = list(src)
    assert [s.host_ns for s in samples] == host.tolist()  # exact int64, no float round trip
    assert [s.device_ns for s in samples] == dev.tolist()
    for i, s in enumerate(samples):
        assert s.stream == CAMERA.name and set(s.data) == set(CAMERA.fields)
        assert isinstance(s.data["jpeg"], bytes) and s.data["jpeg"][:2] == b"\xff\xd8"
        img = _decode(s)
        assert img.shape == (H, W, 3)
        assert abs(_square_x(img) - (4 * i + 5.5)) < 1.0  # frame i really is frame i
        assert np.abs(img[5, 50].astype(int) - (40, 80, 120)).max() < 12  # BGR order kept
    again = [s.data["jpeg"] for s in GoProFileSource(mp4, csv)]
    assert again == [s.data["jpeg"] for s in samples]  # deterministic bytes


def test_file_source_resize_quality_and_no_device_column(tmp_path, mp4):
    csv, host, _ = _stamps(tmp_path, device=False)
    small = list(GoProFileSource(mp4, csv, jpeg_quality=95, size=(32, 24)))
    assert all(s.device_ns is None for s in small)
    assert _decode(small[0]).shape == (24, 32, 3)
    low = list(GoProFileSource(mp4, csv, jpeg_quality=20, size=(32, 24)))
    assert sum(map(len, (s.data["jpeg"] for s in low))) < sum(map(len, (s.data["jpeg"] for s in small)))


def test_stamps_round_trip_and_format(tmp_path):
    csv, host, dev = _stamps(tmp_path, n=3)
    assert csv.read_text().splitlines()[:2] == ["host_ns,device_ns", f"{T0 + 3},500"]
    h, d = read_stamps(csv)
    assert h.dtype == np.int64 and h.tolist() == host.tolist() and d.tolist() == dev.tolist()
    (tmp_path / "blank.csv").write_text("host_ns\n5\n\n7\n\n")
    h, d = read_stamps(tmp_path / "blank.csv")
    assert h.tolist() == [5, 7] and d is None


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("time,frame\n1,2\n", "header"),
        ("host_ns\n1\n2\nabc\n", "line 4: not an int64"),
        ("host_ns,device_ns\n1,1\n2\n", "line 3: expected 2 values"),
        ("host_ns\n1\n3\n3\n", "line 4: host_ns does not increase"),
        ("host_ns,device_ns\n1,10\n2,20\n3,15\n", "line 4: device_ns does not increase"),
        ("host_ns\n99999999999999999999\n", "not an int64"),
    ],
)
def test_bad_stamps(tmp_path, text, match):
    (tmp_path / "s.csv").write_text(text)
    with pytest.raises(RecordingError, match=match) as e:
        read_stamps(tmp_path / "s.csv")
    assert "s.csv" in str(e.value) and e.value.stream == "camera"


def test_file_source_errors(tmp_path, mp4):
    csv, _, _ = _stamps(tmp_path)
    with pytest.raises(RecordingError, match="video file not found"):
        GoProFileSource(tmp_path / "missing.mp4", csv)
    with pytest.raises(RecordingError, match="stamps file not found"):
        GoProFileSource(mp4, tmp_path / "missing.csv")
    for n in (N - 1, N + 1):
        short, _, _ = _stamps(tmp_path, n=n, name=f"s{n}.csv")
        with pytest.raises(RecordingError, match=f"video has {N} frames but s{n}.csv has {n} stamps"):
            GoProFileSource(mp4, short)
    (tmp_path / "junk.mp4").write_bytes(b"\x00junk" * 200)
    with pytest.raises(RecordingError, match="junk.mp4"):
        GoProFileSource(tmp_path / "junk.mp4", csv)
    with pytest.raises(ConfigError):
        GoProFileSource(mp4, csv, jpeg_quality=0)


_VideoCapture = cv2.VideoCapture


class _NoCount:
    """A VideoCapture whose container does not report a frame count (as some don't)."""

    def __init__(self, *a):
        self._c = _VideoCapture(*a)

    def get(self, prop):
        return 0.0 if prop == cv2.CAP_PROP_FRAME_COUNT else self._c.get(prop)

    def __getattr__(self, name):
        return getattr(self._c, name)


@pytest.mark.parametrize("n", [N - 2, N + 2])
def test_count_mismatch_found_while_reading(tmp_path, mp4, monkeypatch, n):
    monkeypatch.setattr(gopro.cv2, "VideoCapture", _NoCount)
    csv, _, _ = _stamps(tmp_path, n=n)
    src = GoProFileSource(mp4, csv)
    got = []
    with pytest.raises(RecordingError, match="video has"):
        for s in src:
            got.append(s)
    assert len(got) == min(n, N)


# ------------------------------------------------------------------------ OpenCV capture
class _Clock:
    def __init__(self):
        self.t = 0

    def now_ns(self):
        self.t += 1000
        return self.t


def test_capture_source_on_a_file(mp4):
    clock = _Clock()
    src = GoProCaptureSource(str(mp4), clock=clock, jpeg_quality=90)
    assert not src.live
    samples = list(src)
    assert len(samples) == N
    assert [s.host_ns for s in samples] == [1000 * (i + 1) for i in range(N)]
    # a file's device stamp is the frame's presentation time: 60 fps
    np.testing.assert_allclose([s.device_ns for s in samples], np.arange(N) * 1e9 / 60.0, atol=1.0)
    assert [round(_square_x(_decode(s))) for s in samples] == [round(4 * i + 5.5) for i in range(N)]
    files = list(GoProFileSource(mp4, write_stamps(mp4.with_suffix(".csv"), np.arange(N) + 1)))
    assert [s.data["jpeg"] for s in files] == [s.data["jpeg"] for s in samples]  # same encoder


def test_capture_source_close_and_errors(tmp_path, mp4):
    src = GoProCaptureSource(mp4)
    src.close()
    assert list(src) == []  # closed before the first frame
    src = GoProCaptureSource(mp4)
    it = iter(src)
    next(it)
    src.close()
    assert list(it) == []  # a suspended loop ends at its next step
    with pytest.raises(RecordingError, match="no such video"):
        GoProCaptureSource(tmp_path / "nope.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"junk" * 100)
    with pytest.raises(RecordingError, match="cannot open"):
        GoProCaptureSource(tmp_path / "junk.mp4")
    with pytest.raises(ConfigError):
        GoProCaptureSource(mp4, size=(0, 10))


def test_capture_source_missing_camera_index():
    with pytest.raises(RecordingError, match="camera index 97"):
        GoProCaptureSource(97)


def test_encode_jpeg_resizes_to_width_height():
    img = np.zeros((100, 200, 3), np.uint8)
    out = cv2.imdecode(np.frombuffer(encode_jpeg(img, 80, size=(50, 20)), np.uint8), cv2.IMREAD_COLOR)
    assert out.shape == (20, 50, 3)


# ------------------------------------------------------------------------ intrinsics
EXPECTED = FisheyeIntrinsics(1920, 1080, 796.8, 797.6, 962.3, 535.1, (0.021, -0.004, 0.0012, -0.0003))


def test_intrinsics_ours_round_trip(tmp_path):
    assert load_intrinsics(save_intrinsics(EXPECTED, tmp_path / "gopro.json")) == EXPECTED
    (tmp_path / "gopro.yaml").write_text(
        "width: 1920\nheight: 1080\nfx: 796.8\nfy: 797.6\ncx: 962.3\ncy: 535.1\nk: [0.021, -0.004, 0.0012, -0.0003]\n"
    )
    assert load_intrinsics(tmp_path / "gopro.yaml") == EXPECTED


def test_intrinsics_tool_layouts(tmp_path):
    ros = """image_width: 1920
image_height: 1080
camera_name: gopro
camera_matrix:
  rows: 3
  cols: 3
  data: [796.8, 0, 962.3, 0, 797.6, 535.1, 0, 0, 1]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [0.021, -0.004, 0.0012, -0.0003]
"""
    (tmp_path / "ros.yaml").write_text(ros)
    assert load_intrinsics(tmp_path / "ros.yaml") == EXPECTED
    kalibr = """cam0:
  camera_model: pinhole
  distortion_model: equidistant
  intrinsics: [796.8, 797.6, 962.3, 535.1]
  distortion_coeffs: [0.021, -0.004, 0.0012, -0.0003]
  resolution: [1920, 1080]
  rostopic: /gopro/image_raw
"""
    (tmp_path / "camchain.yaml").write_text(kalibr)
    assert load_intrinsics(tmp_path / "camchain.yaml") == EXPECTED
    openicc = {
        "image_width": 1920, "image_height": 1080, "intrinsic_type": "FISHEYE", "fps": 60.0,
        "intrinsics": {"focal_length": 796.8, "aspect_ratio": 797.6 / 796.8, "principal_pt_x": 962.3,
                       "principal_pt_y": 535.1, "skew": 0.0, "radial_distortion_1": 0.021,
                       "radial_distortion_2": -0.004, "radial_distortion_3": 0.0012, "radial_distortion_4": -0.0003},
    }
    (tmp_path / "gopro_intrinsics.json").write_text(json.dumps(openicc))
    got = load_intrinsics(tmp_path / "gopro_intrinsics.json")
    assert got.fy == pytest.approx(797.6) and got.fx == 796.8 and got.k == EXPECTED.k and got.cy == 535.1


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("a.json", '{"width": 10, "height": 10, "fx": 5, "fy": 5, "cx": 5}', "lack key 'cy'"),
        ("b.json", '{"hello": 1}', "lack key"),
        ("c.json", "{not json", "not valid JSON"),
        ("d.yaml", "- 1\n- 2\n", "mapping"),
        ("e.yaml", "cam0:\n  distortion_model: radtan\n  intrinsics: [1,1,1,1]\n  distortion_coeffs: [0,0,0,0]\n"
                   "  resolution: [10, 10]\n", "radtan"),
        ("f.json", '{"width": 10, "height": 10, "fx": -5, "fy": 5, "cx": 5, "cy": 5, "k": [0,0,0,0]}', "invalid"),
        ("g.json", '{"width": 10, "height": 10, "fx": 5, "fy": 5, "cx": 5, "cy": 5, "k": [0,0,0]}', "4 distortion"),
        ("h.json", json.dumps({"image_width": 10, "image_height": 10, "intrinsics": {"focal_length": 5, "skew": 0.5}}),
         "skew"),
    ],
)
def test_intrinsics_errors(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(RecordingError, match=match) as e:
        load_intrinsics(tmp_path / name)
    assert name in str(e.value)


def test_intrinsics_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        load_intrinsics(tmp_path / "none.json")


def test_mp4_and_stamps_recorded_into_a_bag(tmp_path, mp4):
    """GoProFileSource + intrinsics file -> record.record_offline -> bag -> read_episode."""
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.record import record_offline

    csv, host, dev = _stamps(tmp_path)
    intr = load_intrinsics(save_intrinsics(EXPECTED, tmp_path / "intr.json"))
    expected = [s.data["jpeg"] for s in GoProFileSource(mp4, csv)]
    stats = record_offline([GoProFileSource(mp4, csv)], tmp_path / "ep", intrinsics=intr)
    assert stats.counts["camera"] == N
    ep = read_episode(tmp_path / "ep")
    cam = ep["camera"]
    assert cam.host_ns.tolist() == host.tolist() and cam.device_ns.tolist() == dev.tolist()
    assert list(cam.fields["jpeg"]) == expected
    assert ep.intrinsics == EXPECTED
