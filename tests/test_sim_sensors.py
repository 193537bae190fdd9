"""Sensor models of the simulated rig: clocks, Manus glove, T265 odometry."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.sim.sensors import (DEFAULT_CLOCKS, ClockConfig, GloveConfig, OPTICAL_TO_T265, GloveModel, SensorClock, T265Config, T265Model)
from dexvitac_lib.bodies.glove import GloveCalibration
from dexvitac_lib.io.streams import CAMERA, ERGONOMICS, ERGONOMICS_RANGE_DEG, TACTILE

MS = 1_000_000


def rng(seed=0):
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------- clocks
def test_clock_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        ClockConfig(offset_ns=-1, jitter_ns=0)
    with pytest.raises(ConfigError):
        ClockConfig(offset_ns=10 * MS, jitter_ns=MS, drop_prob=1.0)
    with pytest.raises(ConfigError):  # jitter could make a message arrive before it exists
        ClockConfig(offset_ns=MS, jitter_ns=MS)


def test_clock_reproduces_configured_latency_jitter_drift_and_drops():
    cfg = ClockConfig(offset_ns=40 * MS, jitter_ns=3 * MS, drift_ppm=50.0, drop_prob=0.01)
    clock = SensorClock(cfg, rng(1), host_epoch_ns=10**18)
    t = clock.sample_times(600 * 10**9, CAMERA.period_ns, grid_ns=MS)  # 10 min at 60 Hz
    s = clock.stamp(t)
    delay = (s.host_ns - clock.host_epoch_ns - t).astype(float)
    assert clock.latency_ns == cfg.offset_ns  # no spread configured
    assert abs(delay.mean() - cfg.offset_ns) < 0.05 * cfg.jitter_ns
    assert abs(delay.std() - cfg.jitter_ns) < 0.05 * cfg.jitter_ns
    assert delay.min() > 0  # never received before it was sampled
    assert np.all(np.diff(s.host_ns) > 0)  # FIFO transport, strictly ordered
    n = t.size
    assert abs(s.dropped.sum() - cfg.drop_prob * n) < 4 * np.sqrt(cfg.drop_prob * n)
    slope = np.polyfit(t.astype(float), (s.device_ns - s.device_ns[0]).astype(float), 1)[0]
    assert slope == pytest.approx(1 + cfg.drift_ppm * 1e-6, abs=1e-7)
    # The device ticks at its nominal period on its own clock.
    assert np.median(np.diff(s.device_ns)) == pytest.approx(CAMERA.period_ns, abs=MS)
    assert np.all(t % MS == 0) and t[-1] < 600 * 10**9


def test_latency_spread_between_episodes():
    cfg = ClockConfig(offset_ns=45 * MS, jitter_ns=4 * MS, offset_spread_ns=3 * MS)
    lat = np.array([SensorClock(cfg, rng(i)).latency_ns for i in range(400)], float)
    assert abs(lat.mean() - cfg.offset_ns) < 4 * cfg.offset_spread_ns / np.sqrt(lat.size)
    assert lat.std() == pytest.approx(cfg.offset_spread_ns, rel=0.15)


def test_clock_deterministic_for_seed():
    a = SensorClock(DEFAULT_CLOCKS["glove"], rng(5)).stamp(np.arange(1, 1000) * 8 * MS)
    b = SensorClock(DEFAULT_CLOCKS["glove"], rng(5)).stamp(np.arange(1, 1000) * 8 * MS)
    assert np.array_equal(a.host_ns, b.host_ns) and np.array_equal(a.device_ns, b.device_ns)
    assert np.array_equal(a.dropped, b.dropped)


def test_offset_correction_beats_nearest_host_stamp():
    """With the default clocks, matching camera frames to tactile frames by raw host stamp
    is worse than after removing each stream's constant latency: an aligner that estimates
    the offsets has something to gain."""
    r = rng(2)
    tac, cam = SensorClock(DEFAULT_CLOCKS["tactile"], r), SensorClock(DEFAULT_CLOCKS["camera"], r)
    t_tac = tac.sample_times(60 * 10**9, TACTILE.period_ns, MS)
    t_cam = cam.sample_times(60 * 10**9, CAMERA.period_ns, MS)
    h_tac, h_cam = tac.stamp(t_tac).host_ns, cam.stamp(t_cam).host_ns

    def match_error_ms(anchor_stamp, other_stamp):
        j = np.clip(np.searchsorted(other_stamp, anchor_stamp), 1, other_stamp.size - 1)
        j = np.where(np.abs(other_stamp[j - 1] - anchor_stamp) < np.abs(other_stamp[j] - anchor_stamp), j - 1, j)
        return np.abs(t_cam[j] - t_tac).mean() / MS

    raw = match_error_ms(h_tac, h_cam)
    corrected = match_error_ms(h_tac - tac.latency_ns, h_cam - cam.latency_ns)
    assert corrected < 0.5 * raw


# --------------------------------------------------------------------------- glove
LO = np.array([ERGONOMICS_RANGE_DEG[c][0] for c in ERGONOMICS])
HI = np.array([ERGONOMICS_RANGE_DEG[c][1] for c in ERGONOMICS])


def glove_times(n, hz=120.0):
    return np.round(np.arange(n) * 1e9 / hz).astype(np.int64)


def test_glove_values_stay_in_manus_ranges():
    q = rng(3).uniform(-4.0, 4.0, (2000, 20))  # far beyond any human joint
    model = GloveModel(GloveConfig(), GloveCalibration.for_operator("op1"), rng(4))
    ergo, _ = model.measure(q, glove_times(2000))
    assert ergo.dtype == np.float32 and ergo.shape == (2000, 20)
    assert np.all(ergo >= LO.astype(np.float32)) and np.all(ergo <= HI.astype(np.float32))
    assert np.any(ergo == HI.astype(np.float32)) and np.any(ergo == LO.astype(np.float32))


def test_glove_ideal_is_degrees_and_calibration_applies():
    q = np.deg2rad(rng(5).uniform(0.0, 25.0, (50, 20)))
    ideal = GloveConfig(noise_deg=0, drift_deg_per_sqrt_s=0, dropout_rate_hz=0)
    ergo, held = GloveModel(ideal, GloveCalibration.identity(), rng(0)).measure(q, glove_times(50))
    np.testing.assert_allclose(ergo, np.rad2deg(q), atol=1e-4)
    assert not held.any()
    cal = GloveCalibration.for_operator("op2")
    assert cal == GloveCalibration.for_operator("op2") != GloveCalibration.for_operator("op1")
    ergo2, _ = GloveModel(ideal, cal, rng(0)).measure(q, glove_times(50))
    np.testing.assert_allclose(ergo2, np.rad2deg(q) * np.array(cal.scale) + np.array(cal.offset_deg), atol=1e-4)


def test_glove_noise_drift_and_held_dropouts():
    n = 120 * 60
    q = np.full((n, 20), np.deg2rad(20.0))
    t = glove_times(n)
    noisy, _ = GloveModel(GloveConfig(noise_deg=0.5, drift_deg_per_sqrt_s=0, dropout_rate_hz=0),
                          GloveCalibration.identity(), rng(6)).measure(q, t)
    assert np.std(noisy - 20.0) == pytest.approx(0.5, rel=0.05)
    # Drift: a random walk, spread grows like sqrt(time) across channels.
    drifting, _ = GloveModel(GloveConfig(noise_deg=0, drift_deg_per_sqrt_s=0.2, dropout_rate_hz=0),
                             GloveCalibration.identity(), rng(7)).measure(q, t)
    assert np.abs(drifting[-1] - 20.0).mean() > np.abs(drifting[n // 100] - 20.0).mean()
    # Dropouts: Manus Core repeats the last value it received.
    model = GloveModel(GloveConfig(dropout_rate_hz=1.0, dropout_mean_s=0.2), GloveCalibration.identity(), rng(8))
    ramp = np.deg2rad(np.linspace(0, 60, n))[:, None].repeat(20, 1)
    ergo, held = model.measure(ramp, t)
    assert 0.05 < held.mean() < 0.4
    idx = np.flatnonzero(held)
    assert np.array_equal(ergo[idx], ergo[idx - 1])
    assert not np.array_equal(ergo[np.flatnonzero(~held)[1:]], ergo[np.flatnonzero(~held)[1:] - 1])


def test_glove_rejects_wrong_shape():
    with pytest.raises(ValueError, match="expected q"):
        GloveModel(GloveConfig(), GloveCalibration.identity(), rng()).measure(np.zeros((3, 19)), glove_times(3))


# --------------------------------------------------------------------------- T265
IDEAL_T265 = T265Config(pos_noise_m=0, rot_noise_rad=0, drift_m_per_sqrt_s=0, drift_per_m=0,
                        yaw_drift_rad_per_sqrt_s=0, vel_noise_mps=0, gyro_noise_radps=0, burst_rate_hz=0)


def motion(direction_mount, n=200, speed=0.1, start_rot=None):
    """Mount moving at constant speed along one of its own axes, from a tilted start."""
    r0 = start_rot or Rotation.from_euler("xyz", [30, -50, 120], degrees=True)
    t = np.arange(n, dtype=np.int64) * 5 * MS
    p0 = np.array([0.3, -0.2, 1.1])
    pos = p0 + np.outer(t / 1e9 * speed, r0.apply(direction_mount))
    quat = np.tile(r0.as_quat(), (n, 1))
    return pos, quat, t


@pytest.mark.parametrize("mount_axis, t265_axis", [
    ((1, 0, 0), (1, 0, 0)),    # mount right  -> T265 +X (right)
    ((0, -1, 0), (0, 1, 0)),   # mount up (-y, optical) -> T265 +Y (up)
    ((0, 0, -1), (0, 0, 1)),   # backwards (against the lens) -> T265 +Z (back)
])
def test_t265_known_translation_maps_to_t265_axes(mount_axis, t265_axis):
    """A mount given in the optical convention (x right, y down, z forward)."""
    pos, quat, t = motion(np.array(mount_axis, float))
    odo = T265Model(IDEAL_T265, rng(), mount_to_t265=OPTICAL_TO_T265).measure(pos, quat, t)
    expect = np.outer((t - t[0]) / 1e9 * 0.1, t265_axis)
    np.testing.assert_allclose(odo.position, expect, atol=1e-9)
    np.testing.assert_allclose(odo.linear_velocity, np.tile(np.multiply(t265_axis, 0.1), (t.size, 1)), atol=1e-9)
    np.testing.assert_allclose(odo.orientation, np.tile([0, 0, 0, 1.0], (t.size, 1)), atol=1e-9)
    assert np.all(odo.confidence == 3)


def test_t265_rotation_maps_to_t265_axes():
    # Turning left (yaw about the optical frame's -y = up) at 0.5 rad/s -> +Y angular velocity.
    t = np.arange(100, dtype=np.int64) * 5 * MS
    r0 = Rotation.from_euler("xyz", [10, 20, 30], degrees=True)
    rots = r0 * Rotation.from_rotvec(np.outer(t / 1e9 * 0.5, [0, -1, 0]))
    odo = T265Model(IDEAL_T265, rng(), mount_to_t265=OPTICAL_TO_T265).measure(np.zeros((t.size, 3)), rots.as_quat(), t)
    np.testing.assert_allclose(odo.angular_velocity, np.tile([0, 0.5, 0], (t.size, 1)), atol=1e-6)
    rel = Rotation.from_quat(odo.orientation[-1]).as_rotvec()
    np.testing.assert_allclose(rel, [0, 0.5 * t[-1] / 1e9, 0], atol=1e-9)


def test_t265_default_mount_is_already_in_t265_axes():
    pos, quat, t = motion(np.array([0.0, 0.0, -1.0]))  # moving forward (along -Z, where it looks)
    odo = T265Model(IDEAL_T265, rng()).measure(pos, quat, t)
    np.testing.assert_allclose(odo.position[-1], [0, 0, -0.1 * t[-1] / 1e9], atol=1e-9)


def test_t265_noise_drift_and_confidence_bursts():
    n = 200 * 120
    pos, quat, t = motion(np.array([1.0, 0, 0]), n=n, speed=0.05)
    cfg = T265Config(burst_rate_hz=0.5)
    odo = T265Model(cfg, rng(9)).measure(pos, quat, t)
    assert odo.confidence.dtype == np.uint8 and set(np.unique(odo.confidence)) <= {0, 1, 2, 3}
    low = odo.confidence < 3
    assert 0.02 < low.mean() < 0.6
    # Bursts: low-confidence samples come in runs, not isolated.
    runs = np.count_nonzero(np.diff(low.astype(int)) == 1)
    assert low.sum() / max(runs, 1) > 10
    err = np.linalg.norm(odo.position - np.outer((t - t[0]) / 1e9 * 0.05, [1, 0, 0]), axis=1)
    assert err[:20].mean() < 0.005 and err.max() < 0.2 and err[-1] > err[:20].mean()
    assert np.all(np.einsum("ij,ij->i", odo.orientation[1:], odo.orientation[:-1]) > 0)  # continuous quats
    a = T265Model(cfg, rng(9)).measure(pos, quat, t)
    assert np.array_equal(a.position, odo.position) and np.array_equal(a.confidence, odo.confidence)
