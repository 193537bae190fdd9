"""Tactile serial adapter: frame layout, CRC, parser resync, calibration, a real pty."""
from __future__ import annotations

import os
import struct
import threading
import time

import numpy as np
import pytest

from dexvitac_lib.io.drivers.base import Source
from dexvitac_lib.io.drivers.tactile_serial import (FRAME_SIZE, FrameParser, TactileCalibration, TactileFrame, TactileSerialSimulator, TactileSerialSource, corrupt, crc16_modbus, decode_frame, encode_frame, load_calibration, samples_in_frame, synthetic_frames)
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import ADC_MAX, NEWTONS_PER_COUNT, TACTILE, TACTILE_SHAPE


def _crc_bitwise(data: bytes) -> int:
    """Independent reference: bit-by-bit CRC-16/MODBUS."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def _enc(f: TactileFrame) -> bytes:
    return encode_frame(f.raw, f.seq, f.device_ns, f.n_samples)


def _garbage(rng: np.random.Generator, n: int) -> bytes:
    g = rng.integers(0, 256, n, dtype=np.uint8)
    g[g == 0xA5] = 0x00  # no accidental sync word: keeps the expected counts exact
    return g.tobytes()


# ------------------------------------------------------------------------ CRC and layout
def test_crc_check_value_and_reference():
    assert crc16_modbus(b"123456789") == 0x4B37
    assert crc16_modbus(b"") == 0xFFFF
    rng = np.random.default_rng(1)
    for n in (1, 2, 17, 1296):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16_modbus(data) == _crc_bitwise(data)


def test_frame_layout_matches_the_documented_table():
    raw = np.zeros(TACTILE_SHAPE, np.uint16)
    raw[2, 3, 5] = 0x0ABC
    raw[4, 7, 15] = ADC_MAX
    b = encode_frame(raw, seq=0x01020304, device_ns=123_456_789_012, n_samples=17)
    assert len(b) == FRAME_SIZE == 1300
    assert b[:2] == b"\xa5\x5a" and b[2] == 0x01 and b[3] == 0x01
    assert struct.unpack_from("<I", b, 4)[0] == 0x01020304
    assert struct.unpack_from("<Q", b, 8)[0] == 123_456_789_012
    assert struct.unpack_from("<H", b, 16)[0] == 17
    assert struct.unpack_from("<H", b, 18 + 2 * ((2 * 8 + 3) * 16 + 5))[0] == 0x0ABC
    assert struct.unpack_from("<H", b, 18 + 2 * 639)[0] == ADC_MAX
    assert struct.unpack_from("<H", b, 1298)[0] == crc16_modbus(b[2:1298])
    f = decode_frame(b)
    assert (f.seq, f.device_ns, f.n_samples) == (0x01020304, 123_456_789_012, 17)
    np.testing.assert_array_equal(f.raw, raw)
    assert f.raw.dtype == np.uint16


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(raw=np.full(TACTILE_SHAPE, ADC_MAX + 1)),
        dict(raw=np.full(TACTILE_SHAPE, -1)),
        dict(raw=np.zeros((5, 16, 8))),
        dict(seq=1 << 32),
        dict(device_ns=-1),
        dict(n_samples=1 << 16),
    ],
)
def test_encode_rejects_out_of_range(kwargs):
    args = dict(raw=np.zeros(TACTILE_SHAPE), seq=0, device_ns=0, n_samples=16) | kwargs
    with pytest.raises(ConfigError):
        encode_frame(**args)


def test_samples_per_frame_sum_to_1khz():
    counts = [samples_in_frame(k) for k in range(600)]  # 10 s of frames
    assert set(counts) == {16, 17}
    assert sum(counts) == 10_000
    frames = synthetic_frames(120, seed=3)
    assert [f.n_samples for f in frames] == counts[:120]
    # device clock at each frame's last sample: 1 ms per sample
    assert frames[-1].device_ns == (sum(counts[:120]) - 1) * 1_000_000
    a, b = synthetic_frames(4, seed=3), synthetic_frames(4, seed=3)
    assert all(np.array_equal(x.raw, y.raw) for x, y in zip(a, b))


# ------------------------------------------------------------------------ parser
def test_parser_any_chunking_and_split_sync_word():
    frames = synthetic_frames(6, seed=0)
    data = b"".join(map(_enc, frames))
    for chunk in (1, 2, 7, FRAME_SIZE - 1, FRAME_SIZE + 1, len(data)):
        p = FrameParser()
        out = []
        for i in range(0, len(data), chunk):
            out += p.feed(data[i : i + chunk])
        assert [f.seq for f in out] == [f.seq for f in frames], chunk
        assert all(np.array_equal(a.raw, b.raw) for a, b in zip(out, frames))
        assert (p.stats.frames, p.stats.bad_frames, p.stats.bytes_skipped) == (6, 0, 0)


def test_parser_resyncs_and_counts():
    rng = np.random.default_rng(7)
    frames = synthetic_frames(8, seed=1)
    g1 = _garbage(rng, 333)
    bad = corrupt(_enc(frames[2]), 700)  # payload byte flipped: CRC must fail
    trunc = _enc(frames[4])[:600]  # frame cut short, next frame follows immediately
    fake = b"\xa5\x5a\x01\x01" + _garbage(rng, 50)  # false sync with a plausible header
    stream = (
        g1 + _enc(frames[0]) + _enc(frames[1]) + bad + _enc(frames[3]) + trunc + _enc(frames[5])
        + fake + _enc(frames[6]) + _enc(frames[7]) + b"\xa5\x5a\x01"
    )
    p = FrameParser()
    out = []
    for i in range(0, len(stream), 100):
        out += p.feed(stream[i : i + 100])
    assert [f.seq for f in out] == [0, 1, 3, 5, 6, 7]
    assert p.stats.bad_frames == 3  # corrupted, truncated, fake header
    assert p.stats.seq_gaps == 2 and p.stats.frames_lost == 2
    skipped = len(g1) + len(bad) + len(trunc) + len(fake)
    assert p.stats.bytes_skipped == skipped
    p.finish()  # the 3 trailing bytes of an incomplete header
    assert p.stats.bytes_skipped == skipped + 3


def test_parser_rejects_12bit_overflow_with_valid_crc():
    f = synthetic_frames(1)[0]
    body = bytearray(_enc(f)[2:-2])
    body[16:18] = struct.pack("<H", 0xF000)  # first ADC value, over 12 bits
    frame = b"\xa5\x5a" + bytes(body) + struct.pack("<H", crc16_modbus(body))
    p = FrameParser()
    assert len(p.feed(frame + _enc(f))) == 1
    assert p.stats.bad_frames == 1 and p.stats.frames == 1


def test_sequence_wrap_is_not_a_gap():
    frames = synthetic_frames(4, start_seq=(1 << 32) - 2)
    assert [f.seq for f in frames] == [(1 << 32) - 2, (1 << 32) - 1, 0, 1]
    p = FrameParser()
    p.feed(b"".join(map(_enc, frames)))
    assert p.stats.seq_gaps == 0 and p.stats.frames_lost == 0


# ------------------------------------------------------------------------ calibration
def test_calibration_nominal_and_loaded(tmp_path):
    raw = synthetic_frames(1, seed=2)[0].raw
    nominal = TactileCalibration.nominal().to_newtons(raw)
    assert nominal.dtype == np.float32 and nominal.shape == TACTILE_SHAPE
    np.testing.assert_allclose(nominal, raw * NEWTONS_PER_COUNT, rtol=1e-6)
    assert abs(NEWTONS_PER_COUNT * ADC_MAX - 20.0) < 1e-9

    rng = np.random.default_rng(0)
    gain = rng.uniform(0.004, 0.006, TACTILE_SHAPE)
    offset = rng.uniform(0, 50, TACTILE_SHAPE)
    np.savez(tmp_path / "cal.npz", gain=gain, offset=offset)
    cal = load_calibration(tmp_path / "cal.npz")
    np.testing.assert_allclose(cal.to_newtons(raw), gain * (raw - offset), rtol=1e-6)
    assert cal.to_newtons(raw)[1, 2, 3] == pytest.approx(gain[1, 2, 3] * (raw[1, 2, 3] - offset[1, 2, 3]), rel=1e-6)


def test_calibration_errors(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        load_calibration(tmp_path / "missing.npz")
    np.savez(tmp_path / "nogain.npz", offset=np.zeros(TACTILE_SHAPE))
    with pytest.raises(RecordingError, match="gain"):
        load_calibration(tmp_path / "nogain.npz")
    np.savez(tmp_path / "shape.npz", gain=np.ones((5, 16, 8)), offset=np.zeros(TACTILE_SHAPE))
    with pytest.raises(RecordingError, match="shape.npz"):
        load_calibration(tmp_path / "shape.npz")
    with pytest.raises(ConfigError):
        TactileCalibration(np.zeros(TACTILE_SHAPE), np.zeros(TACTILE_SHAPE))


# ------------------------------------------------------------------------ sources
class _CountingClock:
    def __init__(self) -> None:
        self.t = 1_000

    def now_ns(self) -> int:
        self.t += 1_000
        return self.t


def _check_samples(samples, frames, calibration=None):
    cal = calibration or TactileCalibration.nominal()
    assert [int(s.data["seq"]) for s in samples] == [f.seq for f in frames]
    for s, f in zip(samples, frames):
        assert s.stream == TACTILE.name and s.device_ns == f.device_ns
        assert set(s.data) == set(TACTILE.fields)
        assert s.data["raw"].dtype == np.uint16 and s.data["raw"].shape == TACTILE_SHAPE
        np.testing.assert_array_equal(s.data["raw"], f.raw)
        assert s.data["force"].dtype == np.float32
        np.testing.assert_array_equal(s.data["force"], cal.to_newtons(f.raw))
        assert s.data["seq"].dtype == np.uint32 and s.data["n_samples"].dtype == np.uint16
        assert int(s.data["n_samples"]) == f.n_samples


def test_file_source_is_finite_and_stamps_from_clock(tmp_path):
    frames = synthetic_frames(5, seed=4)
    path = tmp_path / "capture.bin"
    path.write_bytes(b"junk" + b"".join(map(_enc, frames)) + _enc(frames[0])[:10])
    clock = _CountingClock()
    cal = TactileCalibration(np.full(TACTILE_SHAPE, 0.01), np.full(TACTILE_SHAPE, 30.0))
    with TactileSerialSource(path, clock=clock, calibration=cal, read_size=1000) as src:
        assert isinstance(src, Source) and not src.live
        samples = list(src)
    _check_samples(samples, frames, cal)
    hosts = [s.host_ns for s in samples]
    assert hosts == sorted(hosts) and hosts[0] > 1_000 and hosts[-1] <= clock.t
    assert len(set(hosts)) > 1  # stamped per read, not once for the whole file
    assert src.stats.bytes_skipped == 4 + 10 and src.stats.frames == 5


def test_file_like_source_and_close_before_reading(tmp_path):
    import io

    frames = synthetic_frames(3, seed=8)
    data = b"".join(map(_enc, frames))
    _check_samples(list(TactileSerialSource(io.BytesIO(data), read_size=333)), frames)
    src = TactileSerialSource(io.BytesIO(data))
    src.close()
    assert list(src) == []
    gain = np.full(TACTILE_SHAPE, 0.01)
    cal = TactileCalibration(gain, 0.0)
    gain[:] = 1.0  # the calibration keeps its own copy
    assert cal.to_newtons(np.full(TACTILE_SHAPE, 100))[0, 0, 0] == pytest.approx(1.0)


def test_bad_port_is_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="tactile"):
        TactileSerialSource(str(tmp_path / "no_such_tty"))


def test_through_a_pseudo_terminal():
    """Frames written on a pty master by the simulator come back through the source on
    the slave, with garbage, a corrupted frame and a sequence gap in between."""
    master, slave = os.openpty()
    try:
        src = TactileSerialSource(os.ttyname(slave), baudrate=921600, timeout_s=0.02)
        assert src.live
        frames = synthetic_frames(40, seed=5)
        sent = frames[:10] + frames[11:20] + frames[22:]  # seq 10 corrupted, 20-21 never sent
        rng = np.random.default_rng(9)
        garbage = _garbage(rng, 700)
        sim = TactileSerialSimulator(master)

        def board():
            sim.play(frames[:5], rate_hz=None)
            sim.write_bytes(garbage)
            sim.play(frames[5:10], rate_hz=None)
            sim.write_bytes(corrupt(_enc(frames[10]), 1000))
            sim.play(frames[11:20], rate_hz=600.0)
            time.sleep(0.15)  # a quiet line (many read timeouts) must not end a live source
            sim.play(frames[22:], rate_hz=None)

        got = []
        t_before = time.time_ns()
        reader = threading.Thread(target=lambda: got.extend(src), daemon=True)
        reader.start()
        writer = threading.Thread(target=board, daemon=True)
        writer.start()
        deadline = time.monotonic() + 20.0
        while len(got) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.01)
        writer.join(5.0)
        src.close()
        reader.join(2.0)
        assert not reader.is_alive(), "close() did not stop a blocked live source"
        _check_samples(got, sent)
        assert all(t_before <= s.host_ns <= time.time_ns() for s in got)
        st = src.stats
        assert st.bad_frames == 1 and st.seq_gaps == 2 and st.frames_lost == 3
        assert st.bytes_skipped == len(garbage) + FRAME_SIZE
        assert sim.bytes_written == len(sent) * FRAME_SIZE + len(garbage) + FRAME_SIZE
    finally:
        os.close(slave)
        os.close(master)


def test_live_recording_through_the_recorder(tmp_path):
    """pty -> TactileSerialSource -> record.Recorder (shared clock) -> bag -> read_episode."""
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.record import Recorder, SystemClock

    clock = SystemClock()
    master, slave = os.openpty()
    try:
        src = TactileSerialSource(os.ttyname(slave), clock=clock, timeout_s=0.02)
        frames = synthetic_frames(30, seed=6)
        rec = Recorder([src], tmp_path / "ep", clock=clock).start()
        TactileSerialSimulator(master).play(frames, rate_hz=600.0)
        deadline = time.monotonic() + 10.0
        while rec.stats.counts.get("tactile", 0) < len(frames) and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = rec.stop()
    finally:
        os.close(slave)
        os.close(master)
    assert stats.counts["tactile"] == len(frames) and stats.drops["tactile"] == 0
    t = read_episode(tmp_path / "ep")["tactile"]
    assert t.fields["seq"].tolist() == [f.seq for f in frames]
    assert t.device_ns.tolist() == [f.device_ns for f in frames]
    np.testing.assert_array_equal(t.fields["raw"], np.stack([f.raw for f in frames]))
    np.testing.assert_array_equal(t.fields["force"], np.stack([f.raw * np.float64(NEWTONS_PER_COUNT) for f in frames]).astype(np.float32))
    assert t.fields["n_samples"].tolist() == [f.n_samples for f in frames]
    assert np.all(np.diff(t.host_ns) >= 0)
