"""Synthetic episodes and sessions for tests and benchmarks (not a device, not the simulated rig)."""
from __future__ import annotations

from pathlib import Path
import numpy as np
import pandas as pd
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import ERGONOMICS, STREAMS, Episode
from dexvitac_lib.io.streams import FisheyeIntrinsics
from dexvitac_lib.io.record import record_offline
from dexvitac_lib.process.sync import _STRETCH_CHANNELS


# --------------------------------------------------------------------------- synthetic
SYNTH_LATENCY_MS = {"tactile": 2.0, "glove": 15.0, "camera": 45.0, "pose": 4.0}


SYNTH_JITTER_MS = {"tactile": 0.4, "glove": 2.5, "camera": 4.0, "pose": 0.8}


def synthetic_episode(duration_s: float = 20.0, seed: int = 0, *, latency_ms: dict[str, float] | None = None,
                      jitter_ms: dict[str, float] | None = None, drop_prob: float = 0.003,
                      drift_ppm: float = 30.0, fields: bool = True, images: bool = False,
                      host_epoch_ns: int = 1_700_000_000 * 10**9) -> tuple[Episode, pd.DataFrame, dict[str, np.ndarray]]:
    """A small four-stream episode with known truth, for tests, benchmarks and notebooks.

    Timing: each stream samples at its nominal rate (device clock drift, random phase);
    host stamp = true time + latency + zero-mean gamma jitter, FIFO (never overtakes);
    device stamp = device epoch + drifting clock; messages dropped with ``drop_prob``.
    Signals (``fields``): grasps every ~2.5 s - the wrist decelerates onto the object,
    fingers flex, force rises with flexion beyond contact, hold, release; tactile raw =
    truth + per-taxel bias + slow thermal drift + noise + rare ghost spikes, 12-bit
    quantised. ``images`` adds 32x32 JPEG frames whose texture shifts with wrist yaw.

    Returns:
        (Episode, truth table as ``truth.parquet``, {"force": (N,5,8,16), "contact": (N,5)}
        or {} without ``fields``).
    """
    from dexvitac_lib.io.streams import FORCE_RANGE_N, NEWTONS_PER_COUNT, StreamArrays, TACTILE_SHAPE

    rng = np.random.default_rng(seed)
    lat = {**SYNTH_LATENCY_MS, **(latency_ms or {})}
    jit = {**SYNTH_JITTER_MS, **(jitter_ms or {})}
    dur = int(duration_s * 1e9)
    # grasp schedule (true time, s): contact onset c_i, release at c_i + hold
    onsets = np.arange(1.5, duration_s - 1.0, 2.5)
    onsets = onsets + rng.uniform(-0.3, 0.3, onsets.size)
    hold = 1.0

    def bump(t, c, w):  # smooth 0..1..0 bump centred on c, half-width w
        x = np.clip((t[:, None] - c[None, :]) / w, -1, 1)
        return (0.5 * (1 + np.cos(np.pi * x))).sum(axis=1) if c.size else np.zeros_like(t)

    def ramp(t, a, w):  # smooth step 0 -> 1 from a - w to a + w
        x = np.clip((t[:, None] - a[None, :] + w) / (2 * w), 0, 1)
        return (0.5 - 0.5 * np.cos(np.pi * x)).sum(axis=1) if a.size else np.zeros_like(t)

    def flex(t):  # deg, summed over the stretch channels / 15
        return 70.0 * (ramp(t, onsets, 0.25) - ramp(t, onsets + hold, 0.25))

    def force(t):  # N per finger, rises with flexion beyond the contact angle (35 deg)
        return np.clip(0.08 * (flex(t) - 35.0), 0, None) * (flex(t) > 35.0)

    def speed(t):  # m/s: approach ends at contact, retreat starts at release
        return 0.3 * (bump(t, onsets - 0.35, 0.35) + bump(t, onsets + hold + 0.35, 0.35)) + 0.01

    def yaw(t):  # rad, turns while moving
        return 0.6 * (ramp(t, onsets - 0.35, 0.35) - ramp(t, onsets + hold + 0.35, 0.35))

    streams: dict[str, StreamArrays] = {}
    rows = []
    for name in ("tactile", "glove", "camera", "pose"):
        period = 1e9 / STREAMS[name].rate_hz
        drift = drift_ppm * rng.uniform(-1, 1)  # each device's crystal errs its own way
        true_period = period / (1 + drift * 1e-6)
        t_true = (rng.uniform(0, true_period) + true_period * np.arange(int(dur / true_period))).astype(np.int64)
        k = 4.0
        jitter = (rng.gamma(k, 1.0, t_true.size) - k) / np.sqrt(k) * jit[name] * 1e6
        host = np.maximum.accumulate(t_true + int(lat[name] * 1e6) + np.rint(jitter).astype(np.int64)) + host_epoch_ns
        device = int(rng.integers(60, 3600) * 10**9) + np.rint(t_true * (1 + drift * 1e-6)).astype(np.int64)
        keep = rng.random(t_true.size) >= drop_prob
        t_true, host, device = t_true[keep], host[keep], device[keep]
        ts = t_true * 1e-9
        f: dict[str, np.ndarray] = {}
        if name == "tactile":
            f["seq"] = np.flatnonzero(keep).astype(np.uint32)
            f["n_samples"] = np.full(ts.size, 17, np.uint16)
        if fields and name == "tactile":
            per_finger = force(ts)[:, None] * np.array([1.0, 1.0, 0.8, 0.0, 0.0])
            truth_f = np.zeros((ts.size, *TACTILE_SHAPE), np.float32)
            patch = np.outer(np.hanning(5)[1:-1], np.hanning(5)[1:-1])
            patch /= patch.sum()
            truth_f[:, :, 3:6, 6:9] = per_finger[:, :, None, None] * patch
            bias = rng.normal(0.03, 0.01, TACTILE_SHAPE)
            thermal = 0.02 * np.sin(2 * np.pi * ts / (4 * duration_s))[:, None, None, None] * rng.uniform(0.5, 1.5, TACTILE_SHAPE)
            noise = rng.normal(0, 0.004, truth_f.shape)
            ghosts = (rng.random(truth_f.shape) < 2e-4) * rng.uniform(0.05, 0.3, truth_f.shape)
            counts = np.clip(np.rint((truth_f + bias + thermal + noise + ghosts) / NEWTONS_PER_COUNT), 0, (1 << 12) - 1)
            f["raw"] = counts.astype(np.uint16)
            f["force"] = np.minimum(counts * NEWTONS_PER_COUNT, FORCE_RANGE_N).astype(np.float32)
            tactile_truth = {"force": truth_f, "contact": per_finger > 0}
        elif fields and name == "glove":
            e = np.zeros((ts.size, len(ERGONOMICS)), np.float32)
            e[:, _STRETCH_CHANNELS] = flex(ts)[:, None] + rng.normal(0, 0.5, (ts.size, _STRETCH_CHANNELS.size))
            f["ergonomics"] = e
        elif fields and name == "pose":
            v = speed(ts)
            f["linear_velocity"] = np.stack([v, np.zeros_like(v), np.zeros_like(v)], 1) + rng.normal(0, 0.005, (ts.size, 3))
            f["position"] = np.cumsum(f["linear_velocity"] / STREAMS[name].rate_hz, axis=0)
            om = np.gradient(yaw(ts), ts) if ts.size > 1 else np.zeros_like(ts)
            f["angular_velocity"] = np.stack([np.zeros_like(om), om, np.zeros_like(om)], 1)
            f["orientation"] = np.tile([0.0, 0.0, 0.0, 1.0], (ts.size, 1))
            f["confidence"] = np.full(ts.size, 3, np.uint8)
        elif name == "camera":
            jpeg = np.empty(ts.size, object)
            if images:
                import cv2

                tex = cv2.GaussianBlur(rng.uniform(0, 255, (32, 400)).astype(np.float32), (0, 0), 2.0)
                shift = np.rint(300 * yaw(ts) / 0.6).astype(int)
                for i, sft in enumerate(shift):
                    jpeg[i] = cv2.imencode(".jpg", tex[:, sft : sft + 32].astype(np.uint8))[1].tobytes()
            else:
                jpeg[:] = b""
            f["jpeg"] = jpeg
        streams[name] = StreamArrays(name, host, device, f)
        rows.append(pd.DataFrame({"stream": name, "index": np.arange(t_true.size), "t_true_ns": t_true,
                                  "t_stamp_ns": host}))
    if not fields:
        tactile_truth = {}
    truth = pd.concat(rows, ignore_index=True)
    return Episode(path=f"synthetic_{seed}", streams=streams), truth, tactile_truth



# ============================================================================ synthetic session
def collect_synthetic(
    task: str,
    episodes: int,
    seed: int,
    out_dir: str | Path,
    *,
    duration_s: float = 5.0,
    reset_s: float = 10.0,
    camera_size: tuple[int, int] = (64, 48),
):
    """Record a session of synthetic episodes (every stream) through :func:`record_offline`.

    Episode i starts ``reset_s`` after episode i-1 ended, so demos/hour is meaningful.
    The outcome is "unlabelled" (synthetic data has no task to succeed at).
    Returns the saved :class:`~dexvitac_lib.io.session.Session`.
    """
    from dexvitac_lib.testing.synthetic_source import DEFAULT_START_NS, SyntheticSource
    from dexvitac_lib.io.session import EpisodeRecord, Session
    from dexvitac_lib.io.streams import STREAM_NAMES

    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    root = Path(out_dir)
    session = Session.create(root, extra={"generator": "synthetic", "seed": int(seed)})
    intrinsics = FisheyeIntrinsics.equidistant(*camera_size)
    start = DEFAULT_START_NS
    for i in range(episodes):
        episode_id = f"{task}_{i:04d}"
        rel = f"episodes/{episode_id}"
        ep_seed = int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])
        sources = [SyntheticSource(n, duration_s, seed=ep_seed, start_ns=start, camera_size=camera_size) for n in STREAM_NAMES]
        st = record_offline(sources, root / rel, intrinsics)
        session.add(
            EpisodeRecord(
                episode_id=episode_id,
                task=task,
                environment="synthetic",
                operator="synthetic",
                start_ns=st.start_ns,
                end_ns=st.end_ns,
                duration_s=st.duration_s,
                outcome="unlabelled",
                path=rel,
            )
        )
        start = st.end_ns + int(reset_s * 1e9)
    session.save()
    return session
