"""HIT LongLin-96 fingertip pads: contact -> true pressure map -> the sensor's 60 Hz frames.

Two stages, one concern each:

1. :func:`pad_pressure` / :func:`hand_pressure` - the true normal force per taxel (N).
   The pads are compliant contacts in the physics (PyBullet contact stiffness k and
   damping per pad link, see :mod:`.human_hand`): at each manifold point PyBullet's
   solver holds a spring of stiffness k, so the elastic normal force it applies there is
   k * penetration. We read the penetration (not PyBullet's ``normalForce``, which is ~0
   inside the collision margin and spikes on impacts) and take k * depth, projected on
   the pad normal, as each contacting body's force. Where that force lands on the 8x16
   grid comes from the geometry: rays cast from inside the pad out along its normal (the
   hand itself is filtered out; one ray per 2x2 taxels by default, interpolated) give
   how deep the other body's surface sits in the pad at each taxel; a Winkler foundation
   (pressure proportional to local depth) spreads the body's force over the taxels it
   indents. Total force is conserved.
   When the contact is at the pad's rim and no ray finds it, the manifold points are
   splatted with a Gaussian of the Hertz contact radius instead.

2. :class:`TactileSensorModel` - what the board reports for that true map: per-taxel
   gain spread, bias, white noise, thermal drift (warm-up + random walk), hysteresis,
   ghost touches, saturation at 20 N per pad and 12-bit quantisation; sampled at 1 kHz
   and published at 60 Hz as the mean of the samples since the previous frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pybullet as p

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import (ADC_MAX, FINGERS, FORCE_RANGE_N, NEWTONS_PER_COUNT, TACTILE_FRAME_HZ, TACTILE_SAMPLE_HZ, TACTILE_SHAPE)
from dexvitac_lib.bodies.human_hand import HAND_COLLISION_GROUP
from dexvitac_lib.bodies.pads import PadGeometry

_RAY_MASK = 0xFFFF & ~HAND_COLLISION_GROUP
_FINGERTIP_RADIUS_M = 0.008  # curvature of the pulp, for the Hertz contact radius


DEFAULT_GEOMETRY = PadGeometry()


# --------------------------------------------------------------------------- true map
def _rotation(quat) -> np.ndarray:
    return np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)


def _stiffness(client: int, body: int, link: int, cache: dict) -> float:
    """Contact stiffness of a link, N/m, or inf when it is rigid (none set)."""
    key = (body, link)
    if key not in cache:
        k = p.getDynamicsInfo(body, link, physicsClientId=client)[9]
        cache[key] = float(k) if k > 0 else np.inf
    return cache[key]


def _splat(xy: np.ndarray, forces: np.ndarray, sigma: np.ndarray, geometry: PadGeometry) -> np.ndarray:
    """Gaussian splat of point forces onto the grid, each normalised over the grid so
    its whole force lands on the pad (points off the rim end up on the rim)."""
    half = np.array([geometry.length_m, geometry.width_m]) / 2
    xy = np.clip(xy, -half, half)
    d2 = ((geometry.taxel_xy[None] - xy[:, None, None, :]) ** 2).sum(-1)  # (n, rows, cols)
    w = np.exp(-0.5 * d2 / sigma[:, None, None] ** 2)
    w /= w.sum(axis=(1, 2), keepdims=True)
    return (w * forces[:, None, None]).sum(0)


def _pad_forces(client: int, body: int, pad_link: int, contacts: list, cache: dict):
    """Elastic normal force of each body touching a pad.

    Returns (pad position (3,), rotation (3,3), {other body: (force N, depths [n],
    contact points [n x (3,)] world, forces [n])}) - an empty dict when nothing penetrates
    (lists: they are only needed as arrays when a rim contact is splatted).
    """
    k_pad = _stiffness(client, body, pad_link, cache)
    if not np.isfinite(k_pad):
        raise ConfigError(f"link {pad_link} of body {body} has no contact stiffness: tactile pads must be "
                          "compliant (HumanHand sets it)")
    contacts = [c for c in contacts if c[8] < 0.0]  # penetrating points only
    if not contacts:
        return None, None, {}
    pos, quat = p.getLinkState(body, pad_link, computeForwardKinematics=True, physicsClientId=client)[4:6]
    rot, pos = _rotation(quat), np.asarray(pos)
    nx, ny, nz = rot[:, 2].tolist()
    grouped: dict[int, list] = {}
    for c in contacts:  # a handful of points: plain Python beats small numpy arrays here
        k_other = _stiffness(client, c[2], c[4], cache)
        k = k_pad if k_other == np.inf else 1.0 / (1.0 / k_pad + 1.0 / k_other)  # series springs
        n = c[7]
        f = k * -c[8] * abs(n[0] * nx + n[1] * ny + n[2] * nz)  # normal component on the pad
        g = grouped.setdefault(c[2], [0.0, [], [], []])
        g[0] += f
        g[1].append(-c[8])
        g[2].append(c[5])
        g[3].append(f)
    per_body = {b: tuple(g) for b, g in grouped.items()}
    return pos, rot, per_body


def _pad_shapes(client: int, pos: np.ndarray, rot: np.ndarray, per_body: dict,
                geometry: PadGeometry) -> dict[int, np.ndarray]:
    """Where each body presses: {body: (rows, cols) weights summing to 1}.

    Rays from inside the pad out along its normal measure each body's indentation
    (Winkler: pressure ~ local depth); a body no ray finds (a rim contact) is splatted
    from its manifold points with the Hertz contact radius sqrt(R d)."""
    normal = rot[:, 2]
    origins = pos + geometry.ray_xyz @ rot.T
    hits = p.rayTestBatch((origins - geometry.ray_depth_m * normal).tolist(),
                          (origins + geometry.ray_reach_m * normal).tolist(),
                          collisionFilterMask=_RAY_MASK, physicsClientId=client)
    hit_body = np.array([h[0] for h in hits])
    span = geometry.ray_depth_m + geometry.ray_reach_m
    indent = np.maximum(geometry.ray_depth_m - np.array([h[2] for h in hits]) * span, 0.0)
    coarse = (geometry.rows // geometry.ray_stride, geometry.cols // geometry.ray_stride)
    shapes = {}
    for b, (_, depth, points, forces) in per_body.items():
        w = geometry.upsample(np.where(hit_body == b, indent, 0.0).reshape(coarse))
        if w.sum() <= 0:
            xy = ((np.array(points) - pos) @ rot)[:, :2]
            sigma = np.maximum(np.sqrt(_FINGERTIP_RADIUS_M * np.array(depth)), min(geometry.pitch_m))
            w = _splat(xy, np.array(forces), sigma, geometry)
        shapes[b] = w / w.sum()
    return shapes


def pad_pressure(client: int, hand_or_body, pad_link: int, geometry: PadGeometry = DEFAULT_GEOMETRY,
                 contacts: list | None = None) -> np.ndarray:
    """The true normal force on each taxel of one pad, N.

    Args:
        client: PyBullet client id.
        hand_or_body: a :class:`~.human_hand.HumanHand` or a body id.
        pad_link: the pad's link index (``hand.pad_link[finger]``); it must have a
            contact stiffness (the compliant pad).
        geometry: the taxel grid.
        contacts: this link's ``getContactPoints`` rows, if the caller has them already.
    Returns:
        (rows, cols) float64 N; sums to the elastic normal force the physics applies on
        the pad (k * penetration at each contact point, projected on the pad normal).
    """
    body = int(getattr(hand_or_body, "body", hand_or_body))
    if contacts is None:
        contacts = p.getContactPoints(bodyA=body, linkIndexA=pad_link, physicsClientId=client)
    pos, rot, per_body = _pad_forces(client, body, pad_link, contacts, {})
    out = np.zeros((geometry.rows, geometry.cols))
    if per_body:
        for b, w in _pad_shapes(client, pos, rot, per_body, geometry).items():
            out += per_body[b][0] * w
    return out


def _contacts_by_link(client: int, body: int) -> dict[int, list]:
    by_link: dict[int, list] = {}
    for c in p.getContactPoints(bodyA=body, physicsClientId=client):
        by_link.setdefault(c[3], []).append(c)
    return by_link


def hand_pressure(client: int, hand, geometry: PadGeometry = DEFAULT_GEOMETRY) -> np.ndarray:
    """True force maps of all five pads, N: (5, rows, cols), ``streams.FINGERS`` order.
    One contact query for the whole hand; rays only for pads in contact."""
    out = np.zeros((len(FINGERS), geometry.rows, geometry.cols))
    by_link = _contacts_by_link(client, hand.body)
    for i, f in enumerate(FINGERS):
        rows = by_link.get(hand.pad_link[f])
        if rows:
            out[i] = pad_pressure(client, hand.body, hand.pad_link[f], geometry, contacts=rows)
    return out


def hand_touch(client: int, hand) -> np.ndarray:
    """(5,) N: the total of :func:`hand_pressure` per pad (what the person feels), without
    the ray casts that place it on the taxels."""
    out = np.zeros(len(FINGERS))
    by_link = _contacts_by_link(client, hand.body)
    cache: dict = {}
    for i, f in enumerate(FINGERS):
        rows = by_link.get(hand.pad_link[f])
        if rows:
            per_body = _pad_forces(client, hand.body, hand.pad_link[f], rows, cache)[2]
            out[i] = sum(v[0] for v in per_body.values())
    return out


class HandPads:
    """:func:`hand_pressure` for a simulation loop: the same forces every step, the
    contact shapes (the rays) refreshed every ``refresh_every`` steps or at once when a
    pad's set of touching bodies changes. The total force per pad is always this step's;
    only where it lands may be up to ``refresh_every`` - 1 ms old.

    Args:
        client: PyBullet client id.
        hand: the :class:`~.human_hand.HumanHand`.
        geometry: the taxel grid.
        refresh_every: steps between ray casts per pad (1 = every step, like hand_pressure).
    """

    def __init__(self, client: int, hand, geometry: PadGeometry = DEFAULT_GEOMETRY, refresh_every: int = 4):
        if refresh_every < 1:
            raise ConfigError(f"HandPads.refresh_every must be >= 1, got {refresh_every}")
        self.client, self.hand, self.geometry, self.refresh_every = client, hand, geometry, refresh_every
        self._shapes: dict[int, tuple[int, dict[int, np.ndarray]]] = {}  # pad -> (age, shapes)
        self._own: dict = {}  # the hand's pad links' stiffness: the hand outlives this loop
        for link in hand.pad_link.values():
            _stiffness(client, hand.body, link, self._own)
        self.totals = np.zeros(len(FINGERS))
        """(5,) N per pad of the last :meth:`pressure`, summed as :func:`hand_touch` sums them."""

    def pressure(self) -> np.ndarray:
        """(5, rows, cols) true force per taxel, N, for the current physics state."""
        g = self.geometry
        out = np.zeros((len(FINGERS), g.rows, g.cols))
        self.totals = np.zeros(len(FINGERS))
        by_link = _contacts_by_link(self.client, self.hand.body)
        if not by_link:  # the hand touches nothing
            self._shapes.clear()
            return out
        stiffness = dict(self._own)  # others' per call: body ids may be reused after removeBody
        for i, f in enumerate(FINGERS):
            link = self.hand.pad_link[f]
            rows = by_link.get(link)
            if not rows:
                self._shapes.pop(i, None)
                continue
            pos, rot, per_body = _pad_forces(self.client, self.hand.body, link, rows, stiffness)
            if not per_body:
                self._shapes.pop(i, None)
                continue
            age, shapes = self._shapes.get(i, (self.refresh_every, {}))
            if age >= self.refresh_every or shapes.keys() != per_body.keys():
                age, shapes = 0, _pad_shapes(self.client, pos, rot, per_body, g)
            self._shapes[i] = (age + 1, shapes)
            self.totals[i] = sum(v[0] for v in per_body.values())
            for b, w in shapes.items():
                out[i] += per_body[b][0] * w
        return out


# --------------------------------------------------------------------------- sensor model
@dataclass(frozen=True)
class TactileSensorConfig:
    """Non-idealities of the five LongLin-96 pads and their board. Counts are 12-bit ADC
    counts (``streams.NEWTONS_PER_COUNT`` N each at nominal gain).

    Attributes:
        bias_counts, bias_std_counts: per-taxel offset, mean and spread, counts.
        gain_std: per-taxel relative gain spread (gain ~ N(1, gain_std)).
        noise_std_counts: white noise of each 1 kHz sample, counts.
        warmup_counts, warmup_tau_s: thermal warm-up: the offset rises by ~warmup_counts
            (per taxel, +-30 %) as 1 - exp(-t / tau) from power-on.
        drift_counts_per_sqrt_s: random walk of each pad's offset (thermal), counts/sqrt(s).
        hysteresis: unloading reads higher than loading by this fraction of the recent
            peak load (0.05 = 5 %); the memory fades with hysteresis_tau_s.
        ghost_rate_hz: spurious touches per pad per second (no contact).
        ghost_force_n: (min, max) total force of a ghost blob, N.
        ghost_duration_s: mean duration of a ghost (exponential), s.
        saturation_n: full scale per pad: the pad's total force is clipped to it, N.
        sample_hz, frame_hz: board sampling and publishing rates.
    """

    bias_counts: float = 4.0
    bias_std_counts: float = 2.0
    gain_std: float = 0.05
    noise_std_counts: float = 2.0
    warmup_counts: float = 8.0
    warmup_tau_s: float = 120.0
    drift_counts_per_sqrt_s: float = 0.5
    hysteresis: float = 0.05
    hysteresis_tau_s: float = 0.5
    ghost_rate_hz: float = 0.02
    ghost_force_n: tuple[float, float] = (0.2, 1.5)
    ghost_duration_s: float = 0.05
    saturation_n: float = FORCE_RANGE_N
    sample_hz: float = TACTILE_SAMPLE_HZ
    frame_hz: float = TACTILE_FRAME_HZ

    def __post_init__(self) -> None:
        nonneg = ("bias_counts", "bias_std_counts", "gain_std", "noise_std_counts", "warmup_counts",
                  "drift_counts_per_sqrt_s", "hysteresis", "ghost_rate_hz")
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ConfigError(f"TactileSensorConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.gain_std < 0.3 or not self.hysteresis < 0.5:
            raise ConfigError("TactileSensorConfig: gain_std must be < 0.3 and hysteresis < 0.5")
        for name in ("warmup_tau_s", "hysteresis_tau_s", "ghost_duration_s", "saturation_n", "sample_hz", "frame_hz"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"TactileSensorConfig.{name} must be > 0, got {getattr(self, name)}")
        lo, hi = self.ghost_force_n
        if not 0 < lo <= hi:
            raise ConfigError(f"TactileSensorConfig.ghost_force_n must be 0 < min <= max, got {self.ghost_force_n}")
        if self.frame_hz > self.sample_hz:
            raise ConfigError("TactileSensorConfig: frame_hz cannot exceed sample_hz")

    @classmethod
    def no_faults(cls, **kw) -> "TactileSensorConfig":
        """Only what every pad has: bias, gain spread, noise, saturation, quantisation -
        no drift, hysteresis or ghost touches."""
        return cls(**{"warmup_counts": 0.0, "drift_counts_per_sqrt_s": 0.0, "hysteresis": 0.0,
                      "ghost_rate_hz": 0.0, **kw})

    @classmethod
    def ideal(cls, **kw) -> "TactileSensorConfig":
        """A perfect pad: counts = round(force / NEWTONS_PER_COUNT), saturation only."""
        return cls.no_faults(**{"bias_counts": 0.0, "bias_std_counts": 0.0, "gain_std": 0.0,
                                "noise_std_counts": 0.0, **kw})


class TactileFrame(NamedTuple):
    """One published frame (unpacks as ``raw, force, n_samples, seq, device_ns``).

    raw: (5, 8, 16) uint16 counts; force: (5, 8, 16) float32 N (raw x nominal
    NEWTONS_PER_COUNT, so bias and faults stay visible); n_samples: 1 kHz samples in
    the frame; seq: frame number (uint32 wrap); device_ns: stamp of its last sample.
    """

    raw: np.ndarray
    force: np.ndarray
    n_samples: int
    seq: int
    device_ns: int


@dataclass
class _Ghost:
    pad: int
    blob: np.ndarray  # (rows, cols) N
    end_ns: int


class TactileSensorModel:
    """The five pads and their board as a stateful sampler.

    Call :meth:`sample` once per true 1 kHz sample, :meth:`frame` to publish (or
    :meth:`step`, which publishes by itself on the board's 60 Hz schedule).

    Args:
        config: the non-idealities.
        rng: numpy Generator (all randomness; same seed -> identical frames).
        t0_ns: true time of power-on (warm-up starts here), ns.
    """

    def __init__(self, config: TactileSensorConfig, rng: np.random.Generator, t0_ns: int = 0):
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"TactileSensorModel needs a seeded numpy Generator, got {type(rng).__name__}")
        self.config = config
        self.rng = rng
        self.t0_ns = int(t0_ns)
        c = config
        self.bias_counts = np.maximum(rng.normal(c.bias_counts, c.bias_std_counts, TACTILE_SHAPE), 0.0)
        self.gain = np.clip(rng.normal(1.0, c.gain_std, TACTILE_SHAPE), 0.5, 1.5)
        self.warmup_amp = c.warmup_counts * rng.uniform(0.7, 1.3, TACTILE_SHAPE)
        self._walk = np.zeros((TACTILE_SHAPE[0], 1, 1))
        self._peak = np.zeros(TACTILE_SHAPE)
        self._ghosts: list[_Ghost] = []
        self.ghost_onsets = 0
        self._dt_s = 1.0 / c.sample_hz
        self._dt_ns = int(round(1e9 / c.sample_hz))
        self._acc = np.zeros(TACTILE_SHAPE)
        self._n = 0
        self._last_ns: int | None = None
        self._seq = 0
        self._geometry = DEFAULT_GEOMETRY
        # constants of the 1 kHz path, worked out once (the same numbers each sample)
        self._decay = np.exp(-self._dt_s / c.hysteresis_tau_s)
        self._walk_std = c.drift_counts_per_sqrt_s * np.sqrt(self._dt_s)
        self._ghost_p = c.ghost_rate_hz * self._dt_s
        self._buf = np.empty(TACTILE_SHAPE)

    # -------------------------------------------------------------- 1 kHz
    def _offset(self, t_ns: int, walk_z: np.ndarray | None) -> np.ndarray:
        """The offset of every taxel at ``t_ns`` (counts), stepping the drift's random walk
        by ``walk_z`` ((5,) standard normals; None when the config has no drift)."""
        c = self.config
        off = self.bias_counts
        if c.warmup_counts > 0:
            off = off + self.warmup_amp * (1.0 - np.exp(-max(t_ns - self.t0_ns, 0) * 1e-9 / c.warmup_tau_s))
        if c.drift_counts_per_sqrt_s > 0:
            # = rng.normal(0, std, shape): numpy draws loc + scale * standard normal (loc = 0
            # changes at most the sign of a zero, which no count can show)
            self._walk += (self._walk_std * walk_z).reshape(self._walk.shape)
            off = off + self._walk
        return off

    def _ghost_force(self, t_ns: int) -> np.ndarray | None:
        c = self.config
        if c.ghost_rate_hz <= 0:
            return None
        onset = self.rng.random(TACTILE_SHAPE[0]) < self._ghost_p
        if not self._ghosts and not onset.any():  # nearly every sample: no ghost
            return None
        for pad in np.flatnonzero(onset):
            g = self._geometry
            xy = self.rng.uniform(-0.5, 0.5, 2) * np.array([g.length_m, g.width_m])
            sigma = self.rng.uniform(1.0, 2.5) * min(g.pitch_m)
            amp = self.rng.uniform(*c.ghost_force_n)
            blob = _splat(xy[None], np.array([amp]), np.array([sigma]), g)
            end = t_ns + int(self.rng.exponential(c.ghost_duration_s) * 1e9) + self._dt_ns
            self._ghosts.append(_Ghost(int(pad), blob, end))
            self.ghost_onsets += 1
        self._ghosts = [g for g in self._ghosts if g.end_ns > t_ns]
        if not self._ghosts:
            return None
        out = np.zeros(TACTILE_SHAPE)
        for g in self._ghosts:
            out[g.pad] += g.blob
        return out

    def sample(self, true_force: np.ndarray, t_true_ns: int) -> np.ndarray:
        """Take one 1 kHz sample of the true force maps and add it to the pending frame.

        Args:
            true_force: (5, 8, 16) N per taxel (:func:`hand_pressure`).
            t_true_ns: true simulation time of the sample, ns.
        Returns:
            (5, 8, 16) int64 ADC counts of this sample.
        """
        f = np.asarray(true_force, dtype=float)
        if f.shape != TACTILE_SHAPE:
            raise ValueError(f"expected true_force of shape {TACTILE_SHAPE}, got {f.shape}")
        c = self.config
        f = np.maximum(f, 0.0, out=self._buf)
        total = f.sum(axis=(1, 2), keepdims=True)  # pad full scale: the sensing layer saturates
        sat = c.saturation_n
        # the factor is 1 on every pad unless the most loaded one saturates (sat / x falls as x
        # grows; a NaN takes the full path, as before)
        if not sat / max(float(total.max()), 1e-12) >= 1.0:
            f *= np.minimum(1.0, sat / np.maximum(total, 1e-12))
        if c.hysteresis > 0:  # unloading reads above loading: fading memory of the peak
            peak = np.multiply(self._peak, self._decay, out=self._peak)
            np.maximum(f, peak, out=peak)
            f += c.hysteresis * (peak - f)
        ghost = self._ghost_force(t_true_ns)
        if ghost is not None:
            f += ghost
        # the drift's and the noise's normals in one draw, in the order they were drawn one by one
        n_walk = self._walk.size if c.drift_counts_per_sqrt_s > 0 else 0
        n_noise = f.size if c.noise_std_counts > 0 else 0
        z = self.rng.standard_normal(n_walk + n_noise) if n_walk + n_noise else None
        f *= self.gain
        f /= NEWTONS_PER_COUNT
        counts = f + self._offset(t_true_ns, None if z is None else z[:n_walk])
        if n_noise:
            counts += (c.noise_std_counts * z[n_walk:]).reshape(TACTILE_SHAPE)
        counts = np.minimum(np.maximum(np.rint(counts, out=counts), 0, out=counts), ADC_MAX, out=counts)
        self._acc += counts
        self._n += 1
        self._last_ns = int(t_true_ns)
        return counts.astype(np.int64)

    # -------------------------------------------------------------- 60 Hz
    def frame(self, device_ns: int | None = None) -> TactileFrame:
        """Publish the mean of the samples since the previous frame.

        Args:
            device_ns: the board clock's stamp for this frame (default: the true time of
                its last sample; the rig's clock model passes its own).
        """
        if self._n == 0:
            raise ValueError("TactileSensorModel.frame: no 1 kHz samples since the previous frame")
        raw = np.rint(self._acc / self._n).astype(np.uint16)
        out = TactileFrame(raw, (raw * NEWTONS_PER_COUNT).astype(np.float32), self._n,
                           self._seq & 0xFFFFFFFF, int(self._last_ns if device_ns is None else device_ns))
        self._acc[:] = 0.0
        self._n = 0
        self._seq += 1
        return out

    def step(self, true_force: np.ndarray, t_true_ns: int) -> TactileFrame | None:
        """:meth:`sample`, then a :meth:`frame` when the board's 60 Hz period is due
        (16 or 17 samples per frame at 1 kHz); None otherwise.

        Frame k (k = 1, 2, ...) holds the samples with true time in [t0 + (k-1) T, t0 + k T),
        T = 1/frame_hz: one second of samples from t0 gives exactly 60 frames."""
        self.sample(true_force, t_true_ns)
        boundary = self.t0_ns + int(round((self._seq + 1) * 1e9 / self.config.frame_hz))
        if t_true_ns + self._dt_ns >= boundary:  # the next sample falls in the next frame
            return self.frame()
        return None

