"""Sensor models of the simulated rig: per-device clocks, the Manus glove and the T265.

Pure numpy/scipy (no PyBullet): each model turns ground truth sampled by the rig into
what the real device would deliver. All models work on whole episodes at once (arrays
over samples), draw every random number from the ``numpy.random.Generator`` they are
given, and are therefore deterministic for a given seed.

Time model (all int64 ns)
-------------------------
``t`` is the true simulation time. A device samples at ``t`` and stamps the sample with
its own clock ``device_ns = device_epoch + t * (1 + drift_ppm 1e-6)`` (a free-running
crystal, epoch = its uptime at episode start). The host receives the sample later:
``host_ns = host_epoch + t + latency + jitter``, where ``latency`` is the device's
constant transport delay (USB/radio + driver + ROS2 callback) and ``jitter`` a zero-mean
right-skewed (gamma) variation. Transport is FIFO, so host stamps never go backwards: a
late message delays the ones queued behind it. A few messages are lost (``drop_prob``).
In the simulation a device samples the world after a physics step, so its sample times
(and hence its device stamps) sit on the 1 ms step grid: a 60 Hz device shows 16/17 ms
intervals, exactly the state the sample was taken from.

Because the latency is a constant per device and the jitter a few ms, an aligner that
estimates and removes each stream's offset beats matching raw host stamps, whose error
is dominated by the latency differences between devices (camera ~45 ms vs tactile ~2 ms).
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import ERGONOMICS
from dexvitac_lib.bodies.glove import GloveCalibration, _ERGO_HI, _ERGO_LO

_NS = 1_000_000_000
_MS = 1_000_000


# --------------------------------------------------------------------------- clocks
@dataclass(frozen=True)
class ClockConfig:
    """Timing of one device as the host sees it.

    Attributes:
        offset_ns: mean transport latency, device sample -> host receive stamp (ns, >= 0).
        jitter_ns: standard deviation of the latency around its mean (ns, >= 0).
        drift_ppm: device clock rate error (parts per million; + = runs fast).
        drop_prob: probability that a message never reaches the host, per sample (0..1).
        offset_spread_ns: standard deviation of the per-episode latency around
            ``offset_ns`` (re-plugging, host load); 0 = exactly ``offset_ns``.
        device_jitter_ns: standard deviation of the device's own stamp (timer resolution,
            firmware scheduling), ns.
    """

    offset_ns: int
    jitter_ns: int
    drift_ppm: float = 0.0
    drop_prob: float = 0.0
    offset_spread_ns: int = 0
    device_jitter_ns: int = 0

    def __post_init__(self) -> None:
        if self.offset_ns < 0 or self.jitter_ns < 0 or self.offset_spread_ns < 0 or self.device_jitter_ns < 0:
            raise ConfigError(f"clock offsets and jitters must be >= 0 ns: {self}")
        if not 0.0 <= self.drop_prob < 1.0:
            raise ConfigError(f"drop_prob must be in [0, 1), got {self.drop_prob}")
        if abs(self.drift_ppm) > 1000:
            raise ConfigError(f"drift_ppm {self.drift_ppm} is beyond any crystal (|drift| <= 1000 ppm)")
        # The skewed jitter reaches 2 sigma below its mean; latency must stay positive.
        if self.offset_ns < 2 * self.jitter_ns + 4 * self.offset_spread_ns:
            raise ConfigError(
                f"offset_ns {self.offset_ns} too small for jitter_ns {self.jitter_ns} / offset_spread_ns "
                f"{self.offset_spread_ns}: a message would arrive before it was sampled"
            )


DEFAULT_CLOCKS: dict[str, ClockConfig] = {
    # HIT LongLin-96 board over USB serial (CDC): a frame is written when complete and
    # read by a polling node; ~1-3 ms, sub-ms jitter, quartz board clock.
    "tactile": ClockConfig(offset_ns=2 * _MS, jitter_ns=400_000, drift_ppm=20.0, drop_prob=1e-3,
                           offset_spread_ns=200_000, device_jitter_ns=10_000),
    # Manus Quantum Metagloves: 2.4 GHz radio to the dongle, Manus Core, ROS2 node:
    # ~10-20 ms end to end with a few ms of jitter; radio packet loss ~0.5 %.
    "glove": ClockConfig(offset_ns=15 * _MS, jitter_ns=2_500_000, drift_ppm=30.0, drop_prob=5e-3,
                         offset_spread_ns=1 * _MS, device_jitter_ns=50_000),
    # GoPro over USB (webcam mode / capture): exposure + encode + USB + decode, tens of
    # ms with a few ms of jitter; an occasional frame lost.
    "camera": ClockConfig(offset_ns=45 * _MS, jitter_ns=4 * _MS, drift_ppm=10.0, drop_prob=2e-3,
                          offset_spread_ns=3 * _MS, device_jitter_ns=20_000),
    # RealSense T265 over USB 3: pose computed on the device, a few ms to the host.
    "pose": ClockConfig(offset_ns=4 * _MS, jitter_ns=800_000, drift_ppm=15.0, drop_prob=1e-3,
                        offset_spread_ns=300_000, device_jitter_ns=5_000),
}
"""Realistic defaults per stream (see the comments for the reasoning behind each)."""


@dataclass(frozen=True)
class Stamps:
    """Stamps of a device's nominal samples.

    Attributes:
        t_true_ns: (N,) int64 true sample times (as given).
        host_ns: (N,) int64 host receive stamps (meaningless where dropped).
        device_ns: (N,) int64 device clock stamps.
        dropped: (N,) bool, True where the message never reached the host.
    """

    t_true_ns: np.ndarray
    host_ns: np.ndarray
    device_ns: np.ndarray
    dropped: np.ndarray

    @property
    def kept(self) -> np.ndarray:
        """(M,) indices of the samples that reached the host."""
        return np.flatnonzero(~self.dropped)


class SensorClock:
    """One device's clock and transport to the host (see the module docstring).

    Args:
        config: the device's timing.
        rng: draws the episode's latency, the device epoch, jitter and drops.
        host_epoch_ns: host clock reading at true time 0 (e.g. the episode start on the
            session clock).
    Attributes:
        latency_ns: this episode's mean latency (``offset_ns`` + spread), ns.
        device_epoch_ns: device clock reading at true time 0, ns.
    """

    def __init__(self, config: ClockConfig, rng: np.random.Generator, host_epoch_ns: int = 0):
        self.config = config
        self.rng = rng
        self.host_epoch_ns = int(host_epoch_ns)
        self.latency_ns = int(round(config.offset_ns + config.offset_spread_ns * rng.standard_normal()))
        # Device uptime at episode start: somewhere between a minute and ten hours.
        self.device_epoch_ns = int(rng.integers(60 * _NS, 10 * 3600 * _NS))

    def sample_times(self, duration_ns: int, period_ns: int, grid_ns: int = 1) -> np.ndarray:
        """True times at which the device samples during ``[0, duration_ns)``.

        The device's own clock ticks at the nominal period, so in true time the period is
        ``period / (1 + drift)``; the first sample falls at a random phase. Times are
        rounded up to ``grid_ns`` (the physics step: a sample sees the world after a step).

        Returns: (N,) int64 ns, strictly increasing.
        """
        if period_ns <= 0 or grid_ns <= 0 or duration_ns < 0:
            raise ConfigError(f"bad sampling: duration {duration_ns} ns, period {period_ns} ns, grid {grid_ns} ns")
        true_period = period_ns / (1.0 + self.config.drift_ppm * 1e-6)
        phase = self.rng.uniform(0.0, true_period)
        t = phase + true_period * np.arange(int(math.ceil(duration_ns / true_period)) + 1)
        t = (np.ceil(t / grid_ns) * grid_ns).astype(np.int64)
        t = np.unique(t)  # a period shorter than the grid would repeat a step
        return t[t < duration_ns]

    def stamp(self, t_true_ns: np.ndarray) -> Stamps:
        """Host and device stamps (and drops) for samples taken at ``t_true_ns`` (N,) ns."""
        t = np.asarray(t_true_ns, dtype=np.int64)
        if t.ndim != 1 or (t.size > 1 and np.any(np.diff(t) <= 0)):
            raise ValueError("t_true_ns must be a strictly increasing 1-D array")
        cfg, n = self.config, t.size
        # Zero-mean, unit-variance, right-skewed: Gamma(k=4) standardised (lower bound -2).
        k = 4.0
        jitter = (self.rng.gamma(k, 1.0, n) - k) / math.sqrt(k) * cfg.jitter_ns
        arrival = t + self.latency_ns + np.round(jitter).astype(np.int64)
        # FIFO transport: a message never overtakes the one before; stamps strictly increase
        # (by >= 1 ns) so that every consumer sees one well-defined order.
        i = np.arange(n, dtype=np.int64)
        arrival = np.maximum.accumulate(arrival - i) + i
        host = self.host_epoch_ns + arrival
        dev_noise = np.round(cfg.device_jitter_ns * self.rng.standard_normal(n)).astype(np.int64)
        device = (self.device_epoch_ns + np.round(t * (1.0 + cfg.drift_ppm * 1e-6)).astype(np.int64)
                  + dev_noise)
        dropped = self.rng.random(n) < cfg.drop_prob
        return Stamps(t, host.astype(np.int64), device.astype(np.int64), dropped)


@dataclass(frozen=True)
class GloveConfig:
    """Manus Quantum Metaglove measurement model (values in degrees).

    Attributes:
        noise_deg: white noise per sample (IMU/EMF sensor noise), deg.
        drift_deg_per_sqrt_s: per-channel random-walk drift (sensor bias drift), deg/sqrt(s).
        dropout_rate_hz: rate at which radio dropouts start, per second.
        dropout_mean_s: mean dropout length (exponential), s.

    Dropouts: when the glove's radio link drops, Manus Core keeps publishing at its
    fixed rate with the last values it received, so the stream shows a frozen stretch
    (held last value) rather than a gap; lost ROS messages (gaps) are the clock's
    ``drop_prob``. Both happen in real recordings.
    """

    noise_deg: float = 0.4
    drift_deg_per_sqrt_s: float = 0.15
    dropout_rate_hz: float = 0.05
    dropout_mean_s: float = 0.15

    def __post_init__(self) -> None:
        for name in ("noise_deg", "drift_deg_per_sqrt_s", "dropout_rate_hz", "dropout_mean_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"GloveConfig.{name} must be >= 0, got {getattr(self, name)}")


class GloveModel:
    """True human joint angles -> Manus ergonomics values.

    Args:
        config: noise, drift and dropout model.
        calibration: the operator's calibration (``GloveCalibration.for_operator``).
        rng: draws noise, drift and dropouts.
    """

    def __init__(self, config: GloveConfig, calibration: GloveCalibration, rng: np.random.Generator):
        self.config, self.calibration, self.rng = config, calibration, rng

    def measure(self, q_rad: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ergonomics values for the joint angles sampled at ``t_ns``.

        Args:
            q_rad: (N, 20) true joint angles, rad, HUMAN_JOINTS order (= ERGONOMICS order;
                positive = flexion / abduction as in Manus).
            t_ns: (N,) int64 true sample times, increasing.
        Returns:
            ergonomics (N, 20) float32 deg clipped to ``ERGONOMICS_RANGE_DEG``, and
            held (N,) bool: samples that repeat the last value because of a dropout.
        """
        q = np.asarray(q_rad, dtype=float)
        t = np.asarray(t_ns, dtype=np.int64)
        if q.ndim != 2 or q.shape[1] != len(ERGONOMICS) or t.shape != (q.shape[0],):
            raise ValueError(f"expected q (N, {len(ERGONOMICS)}) and t (N,), got {q.shape} and {t.shape}")
        cfg, n = self.config, q.shape[0]
        cal = self.calibration
        value = np.rad2deg(q) * np.asarray(cal.scale) + np.asarray(cal.offset_deg)
        dt = np.diff(t, prepend=t[:1]) / _NS
        drift = np.cumsum(self.rng.standard_normal((n, q.shape[1])) * np.sqrt(dt)[:, None], axis=0)
        value = value + cfg.drift_deg_per_sqrt_s * drift + cfg.noise_deg * self.rng.standard_normal(value.shape)
        value = np.clip(value, _ERGO_LO, _ERGO_HI)
        held = self._dropouts(t)
        # Forward-fill: a held sample repeats the last sample that got through.
        src = np.where(held, 0, np.arange(n))
        src = np.maximum.accumulate(src)
        return value[src].astype(np.float32), held

    def _dropouts(self, t: np.ndarray) -> np.ndarray:
        """(N,) bool: inside a radio dropout (a Poisson process of exponential bursts)."""
        held = np.zeros(t.size, bool)
        if t.size == 0 or self.config.dropout_rate_hz == 0:
            return held
        span_s = (t[-1] - t[0]) / _NS
        n_bursts = self.rng.poisson(self.config.dropout_rate_hz * span_s)
        starts = t[0] + self.rng.uniform(0, span_s, n_bursts) * _NS
        lengths = self.rng.exponential(self.config.dropout_mean_s, n_bursts) * _NS
        for s, ln in zip(starts, lengths):
            held |= (t > s) & (t <= s + ln)
        held[0] = False  # the first sample always has a value to hold
        return held


# --------------------------------------------------------------------------- T265
OPTICAL_TO_T265 = np.diag([1.0, -1.0, -1.0])
"""Rotation taking T265-axes coordinates (+X right, +Y up, +Z back) to an optical-
convention frame (+x right, +y down, +z forward out of the lenses); its own inverse. Pass
it as ``mount_to_t265`` when the mount pose is given in the optical convention.
``HumanHand.t265_mount_pose`` is already in T265 axes (the default, identity)."""

_CONF_NOISE_SCALE = np.array([30.0, 10.0, 3.0, 1.0])
"""Noise/drift multiplier per tracker confidence 0..3 (lower confidence, worse tracking)."""


def prompted_calibration_recording(operator: str, *, seed: int = 0, hold_s: float = 1.0, rate_hz: float = 120.0,
                                   pose_sd_deg: float = 3.0, config: GloveConfig = GloveConfig()
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """A simulated per-operator glove calibration session, as a real Manus set-up records
    it: the operator holds each prompted pose (``bodies.glove.prompted_poses``) for
    ``hold_s`` while the glove (with the operator's own calibration error,
    ``GloveCalibration.for_operator``, noise and drift) is read at ``rate_hz``.

    A wearer matches a shown pose only approximately: each pose is held with a per-joint
    error of ``pose_sd_deg`` (our estimate: a few degrees), constant over the hold.
    Returns (readings (P, S, 20) deg, prompted poses (P, 20) rad) for
    ``bodies.glove.fit_calibration``.
    """
    from dexvitac_lib.bodies.glove import prompted_poses

    rng = np.random.default_rng([seed, zlib.crc32(f"prompted-calibration:{operator}".encode())])
    poses = prompted_poses()
    n = max(int(round(hold_s * rate_hz)), 1)
    model = GloveModel(GloveConfig(config.noise_deg, config.drift_deg_per_sqrt_s, 0.0, config.dropout_mean_s),
                       GloveCalibration.for_operator(operator), rng)
    t = (np.arange(n) * (_NS / rate_hz)).astype(np.int64)
    out = []
    for q in poses:
        held = q + np.radians(pose_sd_deg) * rng.standard_normal(q.shape)
        out.append(model.measure(np.repeat(held[None], n, 0), t)[0])
    return np.asarray(out, float), poses


@dataclass(frozen=True)
class T265Config:
    """RealSense T265 visual-inertial odometry model.

    Attributes:
        pos_noise_m: white position noise at confidence 3 (m, per axis).
        rot_noise_rad: white orientation noise at confidence 3 (rad, per axis).
        drift_m_per_sqrt_s: position random walk at confidence 3 (m/sqrt(s), per axis).
        drift_per_m: extra position random walk per metre travelled (VIO scale drift;
            Intel quotes < 1 % of distance).
        yaw_drift_rad_per_sqrt_s: heading random walk about the start frame's Y axis.
        vel_noise_mps, gyro_noise_radps: white noise on the reported velocities.
        burst_rate_hz: rate at which low-confidence bursts start (per s).
        burst_mean_s: mean burst length (exponential), s.
        burst_levels_p: probability of a burst's confidence being 0, 1, 2.
    """

    pos_noise_m: float = 0.5e-3
    rot_noise_rad: float = 1e-3
    drift_m_per_sqrt_s: float = 0.5e-3
    drift_per_m: float = 0.01
    yaw_drift_rad_per_sqrt_s: float = 1e-3
    vel_noise_mps: float = 0.005
    gyro_noise_radps: float = 0.01
    burst_rate_hz: float = 0.1
    burst_mean_s: float = 0.4
    burst_levels_p: tuple[float, float, float] = (0.05, 0.35, 0.60)

    def __post_init__(self) -> None:
        for name in ("pos_noise_m", "rot_noise_rad", "drift_m_per_sqrt_s", "drift_per_m",
                     "yaw_drift_rad_per_sqrt_s", "vel_noise_mps", "gyro_noise_radps",
                     "burst_rate_hz", "burst_mean_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"T265Config.{name} must be >= 0, got {getattr(self, name)}")
        if len(self.burst_levels_p) != 3 or abs(sum(self.burst_levels_p) - 1.0) > 1e-9 or min(self.burst_levels_p) < 0:
            raise ConfigError(f"burst_levels_p must be 3 probabilities summing to 1, got {self.burst_levels_p}")


@dataclass(frozen=True)
class Odometry:
    """T265 odometry in its start frame (T265 axes), one row per sample.

    Attributes: position (N,3) m; orientation (N,4) xyzw; linear_velocity (N,3) m/s and
    angular_velocity (N,3) rad/s, both in the start frame; confidence (N,) uint8 0..3.
    """

    position: np.ndarray
    orientation: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    confidence: np.ndarray


class T265Model:
    """True T265 mount pose in the world -> T265 odometry relative to its start pose.

    The odometry frame is the T265's own frame (T265 axes) at the first sample; the
    pose at sample i is that of the device in this frame, ``T_0^-1 T_i``. (A real T265
    additionally levels its start frame with gravity; the rig's start pose is what the
    paper's incremental retargeting needs either way.)

    Args:
        config: noise, drift and confidence model.
        rng: draws all of them.
        mount_to_t265: (3,3) rotation from T265-axes coordinates to the mount frame the
            poses are given in; None = identity (the mount pose is in T265 axes, as
            ``HumanHand.t265_mount_pose`` returns it); ``OPTICAL_TO_T265`` for an
            optical-convention mount.
    """

    def __init__(self, config: T265Config, rng: np.random.Generator,
                 mount_to_t265: np.ndarray | None = None):
        self.config, self.rng = config, rng
        fix = np.eye(3) if mount_to_t265 is None else np.asarray(mount_to_t265, dtype=float)
        self.r_fix = Rotation.from_matrix(fix)

    def measure(self, pos_world: np.ndarray, quat_world: np.ndarray, t_ns: np.ndarray) -> Odometry:
        """Odometry for the mount poses sampled at ``t_ns``.

        Args:
            pos_world: (N,3) m, mount position in the world.
            quat_world: (N,4) xyzw, mount orientation in the world.
            t_ns: (N,) int64 true sample times, strictly increasing.
        """
        p = np.asarray(pos_world, float)
        t = np.asarray(t_ns, np.int64)
        n = t.size
        if p.shape != (n, 3) or np.shape(quat_world) != (n, 4) or n == 0:
            raise ValueError(f"expected pos (N,3), quat (N,4), t (N,) with N > 0; got {p.shape}, "
                             f"{np.shape(quat_world)}, {t.shape}")
        cfg, rng = self.config, self.rng
        r_dev = Rotation.from_quat(quat_world) * self.r_fix  # device (T265 axes) in world
        r0_inv = r_dev[0].inv()
        pos = r0_inv.apply(p - p[0])
        rot = r0_inv * r_dev

        conf = self._confidence(t)
        scale = _CONF_NOISE_SCALE[conf]
        dt = np.diff(t, prepend=t[:1]) / _NS
        # VIO drift: a random walk in time plus one proportional to distance travelled,
        # both faster when tracking is poor; heading drifts about the start frame's +Y.
        step = np.linalg.norm(np.diff(pos, axis=0, prepend=pos[:1]), axis=1)
        sd = (cfg.drift_m_per_sqrt_s * np.sqrt(dt) + cfg.drift_per_m * step) * scale
        drift = np.cumsum(rng.standard_normal((n, 3)) * sd[:, None], axis=0)
        yaw = np.cumsum(rng.standard_normal(n) * cfg.yaw_drift_rad_per_sqrt_s * np.sqrt(dt) * scale)
        r_yaw = Rotation.from_rotvec(np.outer(yaw, [0.0, 1.0, 0.0]))
        pos_est = r_yaw.apply(pos) + drift
        rot_est = r_yaw * rot

        # Velocities from the (drifting, noise-free) estimate: the device's filter is smooth.
        tsec = (t - t[0]) / _NS
        if n > 1:
            lin = np.gradient(pos_est, tsec, axis=0)
            rel = rot_est[:-1].inv() * rot_est[1:]
            w_body = rel.as_rotvec() / np.diff(tsec)[:, None]
            w = rot_est[:-1].apply(w_body)  # expressed in the start frame
            ang = np.vstack([w, w[-1:]])
        else:
            lin, ang = np.zeros((1, 3)), np.zeros((1, 3))
        lin = lin + cfg.vel_noise_mps * scale[:, None] * rng.standard_normal((n, 3))
        ang = ang + cfg.gyro_noise_radps * scale[:, None] * rng.standard_normal((n, 3))

        pos_out = pos_est + cfg.pos_noise_m * scale[:, None] * rng.standard_normal((n, 3))
        noise_rot = Rotation.from_rotvec(cfg.rot_noise_rad * scale[:, None] * rng.standard_normal((n, 3)))
        quat = _continuous((rot_est * noise_rot).as_quat())
        # The T265 computes its pose in float32 (librealsense rs2_pose); the driver widens
        # to the float64 ROS fields, so the recorded values carry float32 precision only.
        f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
        return Odometry(f32(pos_out), f32(quat), f32(lin), f32(ang), conf.astype(np.uint8))

    def _confidence(self, t: np.ndarray) -> np.ndarray:
        """(N,) int tracker confidence: 3, with bursts of 0-2 (Poisson starts, exp lengths)."""
        conf = np.full(t.size, 3, dtype=np.int64)
        cfg = self.config
        span_s = (t[-1] - t[0]) / _NS
        n_bursts = self.rng.poisson(cfg.burst_rate_hz * span_s)
        starts = t[0] + self.rng.uniform(0, span_s, n_bursts) * _NS
        lengths = self.rng.exponential(cfg.burst_mean_s, n_bursts) * _NS
        levels = self.rng.choice(3, n_bursts, p=cfg.burst_levels_p)
        for s, ln, lv in zip(starts, lengths, levels):
            inside = (t >= s) & (t < s + ln)
            conf[inside] = np.minimum(conf[inside], lv)
        return conf


def _continuous(quat: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive ones lie in the same hemisphere (N,4) xyzw,
    starting with w >= 0 (q and -q are the same rotation; a consumer that interpolates
    or differentiates needs them continuous)."""
    if quat.shape[0] == 0:
        return quat
    same = np.sign(np.einsum("ij,ij->i", quat[1:], quat[:-1]))
    same[same == 0] = 1.0
    first = -1.0 if quat[0, 3] < 0 else 1.0
    flips = np.cumprod(np.concatenate([[first], same]))
    return quat * flips[:, None]
