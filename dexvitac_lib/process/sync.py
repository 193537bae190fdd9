"""Tactile-anchored alignment of the four DexViTac streams (paper Sec. III-B, offline stage).

Every tactile frame (60 Hz) is an *anchor*; for each anchor we pick one message of every
other stream, or none when nothing lies within the stream's tolerance. The output is a
table of message positions (``<stream>_index``: the position of the message among that
stream's messages in the bag), never copies of the data, so later stages read the bag.

Two methods:

``paper`` - the paper's rule, on the host (shared ROS2 clock) stamps as recorded:
    * camera (60 Hz): frame-level alignment = the nearest frame to the anchor.
    * glove (120 Hz): *integer downsampling*. On jittery stamps with drops, "take every
      second sample" is ill-defined (one drop shifts the phase for good), so we define it
      on nominal slots: the glove's phase (stamps modulo its period P) is estimated per
      5 s window by a circular mean and unwrapped across windows (following drift);
      message k occupies slot ``round((t_k - phase) / P)`` and anchor a takes the first
      message in its slot ``round((t_a - phase) / P)``. A perfect 120 Hz clock
      phase-locked to the anchors gives exactly every second sample. An empty slot (a
      dropped message) gives no match: the rule does not borrow a neighbour.
    * pose (200 Hz): binary-search nearest neighbour on header stamps.
    Every match is accepted only within the stream's tolerance (default: half an anchor
    period, 8.33 ms).

``offset`` - the improved method:
    1. per stream, a robust clock line ``host = a * x + b`` (x = the device stamp when the
       recording has one, else the nominal slot index) replaces each jittery host stamp
       by its fitted value (jitter and drift removed, drops handled by x);
    2. per stream, a constant latency relative to the tactile clock, by cross-correlating
       event signals on the de-jittered stamps (:func:`estimate_latencies`): the rate of
       the denoised total force vs the glove's flexion velocity (force follows flexion in
       contact) and vs the wrist's deceleration (the hand stops when it touches); the
       camera's image motion (mean frame difference) vs the wrist's angular speed (the
       camera rides on the wrist), chained through the pose's latency. An estimate is used
       only when its correlation peak is clear (``min_xcorr``), else the latency is 0.
       Device latencies are constants, so :func:`align_session` pools the accepted
       estimates of all episodes (median) and aligns every episode with them - only
       where at least 3 episodes' lags agree within a sample period of the stream
       (:func:`pool_latencies`); a refused stream stays at 0, the reason in the summary;
    3. nearest-neighbour matching of the corrected stamps to the corrected anchors.

Measured on data/sample (20 simulated episodes; sensor latencies tactile ~2, glove ~15,
camera ~45, pose ~4 ms, each with a per-episode spread): |error| of the worst episode's
p95, paper -> offset (pooled): camera 60 -> 15 ms (mean 42 -> 4.7 ms), glove 17 -> 18 ms
(its latency is not observable in the simulated signals: the estimate is rejected, so a
calibrated ``SyncConfig.latency_ns`` is the remedy), pose 5 -> 5 ms; see
tests/test_sync.py.

A rig calibration (:mod:`.calibration`, ``align --calibration rig_calibration.json``)
measures the latencies once per rig from a calibration routine; they go into
``SyncConfig.latency_ns``: ``paper`` then applies its rule to the host stamps minus the
latencies, ``offset`` uses them instead of the cross-correlation estimates, except the
camera's, which it refines per episode within one camera period of the calibrated value
(``SyncConfig.prior_ns``), keeping the calibration without a clear correlation peak.
Measured on random rigs 11-15 (tests/benchmarks/test_bench_calibration.py, 32 px camera,
2.5 s held-out pipetting episode): the camera-vs-wrist peaks inside the window are only
0.03-0.10, so at the default ``refine_min_xcorr`` (0.3, the offset method's own bar) the
calibration is kept on all five (p95 4-12 ms, <= 8.3 ms on 1 of 5). Accepting the in-window
maximum (``refine_min_xcorr`` 0) gave p95 4-8 ms (5 of 5) there, but that threshold was
picked on those rigs: on rigs 17-20, not looked at before (16's calibration is refused: its
wrist stops are too inconsistent), it found an interior peak on 1 of 4 and there made p95
worse (13 -> 14 ms). Not validated, so it is not the default.

Both are vectorised (``numpy.searchsorted``; no Python loop per sample).

Entry points: :func:`align` (``align_paper`` / ``align_offset``) on an in-memory
:class:`~dexvitac_lib.io.streams.Episode`; :func:`align_episode_dir` (bag dir -> aligned dir);
:func:`align_session` (a whole session, in parallel, with the quality gate).

Output files per episode (``DIR/<episode_id>/``):
    ``aligned.parquet`` - one row per anchor: ``t_anchor_ns`` int64, ``tactile_index``,
    ``camera_index``, ``glove_index``, ``pose_index`` (nullable Int64, <NA> = no match),
    ``<stream>_offset_ns`` int64 (the latency removed from that stream, 0 for ``paper``).
    ``sync_report.json`` - method, bag_dir, episode_id, offsets, per stream ``messages``,
    ``matched``, ``unmatched`` (anchors without a match), ``dropped`` (messages estimated
    lost: nominal count over the stamp span minus messages) and, with ground truth, ``abs_error_ms`` {mean, p95, max}
    (error = true time of the matched message - true time of the anchor frame), and the
    episode's quality-gate verdict.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TypedDict

import numpy as np
import pandas as pd

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.parallel import Executor, map_episodes
from dexvitac_lib.reports import StageReport
from dexvitac_lib.process.quality import estimated_drops
from dexvitac_lib.safety import check_disjoint
from dexvitac_lib.io.streams import ERGONOMICS, STREAMS, TACTILE_FRAME_HZ, Episode
from dexvitac_lib.process.aligned import ALIGNED_FILE, REPORT_FILE

ANCHOR = "tactile"
MATCHED = ("camera", "glove", "pose")
SESSION_REPORT_FILE = "session_report.json"
_HALF_ANCHOR_NS = int(round(0.5e9 / TACTILE_FRAME_HZ))
_STRETCH_CHANNELS = np.array([i for i, c in enumerate(ERGONOMICS) if c.endswith("Stretch")])


@dataclass(frozen=True)
class SyncConfig:
    """Alignment settings.

    Attributes:
        tolerance_ns: per stream, the largest |stamp difference| a match may have (ns);
            streams not named use ``default_tolerance_ns``.
        default_tolerance_ns: half an anchor period (8.33 ms) by default.
        latency_ns: fixed latencies (ns, relative to tactile) of the streams named, e.g.
            from a rig calibration (:mod:`.calibration`). ``paper``: subtracted from the
            host stamps before the paper's rule; ``offset``: they replace the
            cross-correlation estimate. ``{}`` (default): ``paper`` uses the stamps as
            recorded, ``offset`` estimates all.
        prior_ns: ``offset`` method - latencies (ns, relative to tactile) that are refined per
            episode: the cross-correlation searches only within +/- ``refine_window_ns`` of
            the prior and keeps the prior unless it finds a peak there (a maximum inside
            the window, not at its edge, reaching ``refine_min_xcorr``). :func:`align_session`
            puts a rig calibration's ``refine_streams`` here.
        refine_window_ns: half-width of the refinement search (default one camera period:
            a calibrated latency is right to within a frame, its per-episode drift is not).
        refine_min_xcorr: smallest peak correlation accepted by the refinement; default the
            offset method's own ``min_xcorr`` bar (0.3). On short task episodes image motion vs
            wrist speed correlates only 0.03-0.10, so the calibration is then kept; 0 (accept
            the in-window maximum) helped on the rigs it was chosen on and not on fresh ones
            (see the module doc).
        refine_streams: streams whose calibrated latency :func:`align_session` refines per
            episode with the ``offset`` method (the camera: its latency varies by a few ms
            from one recording to the next, more than the calibration's error).
        estimate_latency: ``offset`` method - estimate latencies at all (False: only the
            clock-line de-jittering).
        max_lag_ns: largest latency the cross-correlation searches (+/-).
        min_xcorr: smallest peak correlation coefficient accepted as a latency estimate.
        pool_min_episodes: session pooling (:func:`pool_latencies`) - fewest episodes with
            an accepted lag for a stream's latency to be pooled.
        pool_max_iqr_periods: session pooling - largest interquartile range of the
            accepted lags, in periods of the stream itself (see :func:`pool_latencies`).
        smooth_ns: moving-average window applied to event signals before differencing.
        latency_pairs: (stream, reference) cross-correlations, in order; a stream's
            latency = its lag behind the reference + the reference's latency.
    """

    tolerance_ns: dict[str, int] = field(default_factory=dict)
    default_tolerance_ns: int = _HALF_ANCHOR_NS
    latency_ns: dict[str, int] = field(default_factory=dict)
    prior_ns: dict[str, int] = field(default_factory=dict)
    refine_window_ns: int = int(round(1e9 / 60))
    refine_min_xcorr: float = 0.3
    refine_streams: tuple[str, ...] = ("camera",)
    estimate_latency: bool = True
    max_lag_ns: int = 100_000_000
    min_xcorr: float = 0.3
    # 3: the fewest lags whose interquartile range says anything about their agreement
    pool_min_episodes: int = 3
    # one sample period: lags further apart than that disagree on which sample matches
    pool_max_iqr_periods: float = 1.0
    smooth_ns: int = 20_000_000
    latency_pairs: tuple[tuple[str, str], ...] = (("glove", "tactile"), ("pose", "tactile"), ("camera", "pose"))

    def __post_init__(self) -> None:
        for pair in self.latency_pairs:
            if len(pair) != 2 or not set(pair) <= set(STREAMS) or pair[0] == ANCHOR:
                raise ConfigError(f"SyncConfig: latency pair {pair} must be (stream, reference stream), stream != tactile")
        for name in (*self.tolerance_ns, *self.latency_ns, *self.prior_ns, *self.refine_streams):
            if name not in STREAMS:
                raise ConfigError(f"SyncConfig: unknown stream '{name}' (streams: {sorted(STREAMS)})")
        if self.default_tolerance_ns <= 0 or any(v <= 0 for v in self.tolerance_ns.values()):
            raise ConfigError("SyncConfig: tolerances must be positive nanoseconds")
        if self.max_lag_ns <= 0 or self.smooth_ns <= 0 or self.refine_window_ns <= 0:
            raise ConfigError("SyncConfig: max_lag_ns, smooth_ns and refine_window_ns must be positive")
        if self.pool_min_episodes < 1 or self.pool_max_iqr_periods <= 0:
            raise ConfigError("SyncConfig: pool_min_episodes must be >= 1 and pool_max_iqr_periods > 0")
        if not (0.0 <= self.min_xcorr <= 1.0 and 0.0 <= self.refine_min_xcorr <= 1.0):
            raise ConfigError(f"SyncConfig: min_xcorr and refine_min_xcorr must lie in [0, 1], "
                              f"got {self.min_xcorr}, {self.refine_min_xcorr}")

    def tolerance(self, stream: str) -> int:
        return int(self.tolerance_ns.get(stream, self.default_tolerance_ns))


@dataclass
class AlignResult:
    """The alignment of one episode.

    Attributes:
        method: "paper" or "offset".
        t_anchor_ns: (N,) int64 anchor times (host clock; de-jittered for ``offset``).
        tactile_index: (N,) int64 position of each anchor frame among the tactile messages.
        indices: stream -> (N,) int64 matched message position, -1 = no match.
        offsets_ns: stream -> latency removed from that stream's stamps (ns).
        report: per stream counts and, with ground truth, errors (see module doc).
    """

    method: str
    t_anchor_ns: np.ndarray
    tactile_index: np.ndarray
    indices: dict[str, np.ndarray]
    offsets_ns: dict[str, int]
    report: dict[str, Any]

    def to_frame(self) -> pd.DataFrame:
        """The ``aligned.parquet`` table (nullable Int64 indices, <NA> = no match)."""
        cols: dict[str, Any] = {
            "t_anchor_ns": pd.array(self.t_anchor_ns, dtype="int64"),
            "tactile_index": pd.array(self.tactile_index, dtype="Int64"),
        }
        for s in MATCHED:
            idx = self.indices.get(s, np.full(len(self.t_anchor_ns), -1, np.int64))
            cols[f"{s}_index"] = pd.arrays.IntegerArray(np.where(idx >= 0, idx, 0).astype(np.int64), idx < 0)
        for s in (ANCHOR, *MATCHED):
            cols[f"{s}_offset_ns"] = pd.array(np.full(len(self.t_anchor_ns), self.offsets_ns.get(s, 0)), dtype="int64")
        return pd.DataFrame(cols)


# --------------------------------------------------------------------------- matching
def match_nearest(anchor_ns: np.ndarray, stamps_ns: np.ndarray, tolerance_ns: int) -> np.ndarray:
    """For each anchor, the position of the message with the nearest stamp.

    Stamps need not be sorted or unique. Ties go to the earlier stamp, then to the
    earlier message. Vectorised binary search (``searchsorted``).

    Args:
        anchor_ns: (N,) int64 anchor times.
        stamps_ns: (M,) int64 message stamps, in bag order.
        tolerance_ns: largest accepted |stamp - anchor|.
    Returns:
        (N,) int64 message positions (into ``stamps_ns``), -1 where no message lies
        within tolerance (or the stream is empty).
    """
    anchor_ns = np.asarray(anchor_ns, np.int64)
    stamps_ns = np.asarray(stamps_ns, np.int64)
    out = np.full(anchor_ns.shape, -1, np.int64)
    if stamps_ns.size == 0 or anchor_ns.size == 0:
        return out
    d = np.diff(stamps_ns)
    ordered = bool((d >= 0).all())  # recordings almost always are: skip the sort
    order = None if ordered else np.argsort(stamps_ns, kind="stable")
    s = stamps_ns if ordered else stamps_ns[order]
    ds = d if ordered else np.diff(s)
    # The nearest stamp is found by one binary search among the midpoints between
    # neighbours: an anchor exactly on a midpoint goes left (the earlier stamp).
    mid = s[:-1] + ds // 2
    pick = np.searchsorted(mid, anchor_ns, side="left")
    repeat = np.concatenate([[False], ds == 0])  # same stamp as the message before
    if repeat.any():  # duplicate stamps: step back to the first message of the group
        back = repeat[pick]
        while back.any():
            pick = pick - back
            back = repeat[pick]
    ok = np.abs(s[pick] - anchor_ns) <= tolerance_ns
    out[ok] = pick[ok] if ordered else order[pick[ok]]
    return out


def nominal_slots(stamps_ns: np.ndarray, period_ns: float, window_ns: int = 5_000_000_000
                  ) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """Nominal sample slots of a sorted, jittery stream.

    The stream's phase (its stamps modulo the period) is estimated per ``window_ns`` by
    a circular mean - robust to jitter of a good fraction of the period, unlike counting
    rounded stamp differences, whose rounding errors accumulate as a random walk - and
    unwrapped from window to window, which follows clock drift. A sample's slot is
    ``round((t - phase(t)) / period)``: a drop leaves a slot empty, a duplicate shares one.

    Args:
        stamps_ns: (M,) int64 stamps, sorted ascending (M >= 1).
        period_ns: nominal period; window_ns: phase window.
    Returns:
        slots (M,) int64, and ``slot_of(t_ns) -> int64 slots`` for any times.
    """
    ref = int(stamps_ns[0])
    t = (np.asarray(stamps_ns, np.int64) - ref).astype(np.float64)
    win = (t // window_ns).astype(np.int64)
    n_win = int(win[-1]) + 1
    z = np.bincount(win, np.cos(2 * np.pi * t / period_ns), n_win) + 1j * np.bincount(win, np.sin(2 * np.pi * t / period_ns), n_win)
    filled = np.abs(z) > 0
    ang = np.angle(z[filled]) if filled.any() else np.zeros(1)
    ang = np.unwrap(ang)
    centres = (np.flatnonzero(filled) + 0.5) * window_ns if filled.any() else np.zeros(1)

    def slot_of(times_ns: np.ndarray) -> np.ndarray:
        x = (np.asarray(times_ns, np.int64) - ref).astype(np.float64)
        phase = np.interp(x, centres, ang) / (2 * np.pi) * period_ns
        return np.rint((x - phase) / period_ns).astype(np.int64)

    return _resolve_collisions(slot_of(stamps_ns), np.asarray(stamps_ns, np.int64)), slot_of


def _resolve_collisions(slots: np.ndarray, stamps_ns: np.ndarray, passes: int = 4) -> np.ndarray:
    """Two distinct messages in one slot next to an empty slot: the one nearer the empty
    slot belongs there (a late message rounds into its successor's slot, an early one
    into its predecessor's). Exact duplicate stamps keep sharing their slot."""
    s = slots.copy()
    for _ in range(passes):
        if s.size < 2:
            break
        same = (s[1:] == s[:-1]) & (stamps_ns[1:] != stamps_ns[:-1])
        prev_gap = np.concatenate([[True], s[1:-1] - s[:-2] > 1]) if s.size > 2 else np.array([True])
        late = np.flatnonzero(same & prev_gap[: same.size])  # move message i back
        s[late] -= 1
        same = (s[1:] == s[:-1]) & (stamps_ns[1:] != stamps_ns[:-1])
        next_gap = np.concatenate([s[2:] - s[1:-1] > 1, [True]]) if s.size > 2 else np.array([True])
        early = np.flatnonzero(same & next_gap[: same.size]) + 1  # move message i+1 forward
        s[early] += 1
        if late.size == 0 and early.size == 0:
            break
    return s


def match_slots(anchor_ns: np.ndarray, stamps_ns: np.ndarray, period_ns: float, tolerance_ns: int) -> np.ndarray:
    """The paper's integer downsampling (see module doc): the first message in the
    anchor's nominal slot, accepted within tolerance.

    Args:
        anchor_ns: (N,) int64; stamps_ns: (M,) int64 in bag order (need not be sorted);
        period_ns: the stream's nominal period; tolerance_ns: largest |stamp - anchor|.
    Returns:
        (N,) int64 message positions, -1 = empty slot or outside tolerance.
    """
    anchor_ns = np.asarray(anchor_ns, np.int64)
    stamps_ns = np.asarray(stamps_ns, np.int64)
    out = np.full(anchor_ns.shape, -1, np.int64)
    if stamps_ns.size == 0 or anchor_ns.size == 0:
        return out
    order = np.argsort(stamps_ns, kind="stable")
    s = stamps_ns[order]
    slots, slot_of = nominal_slots(s, period_ns)
    want = slot_of(anchor_ns)
    k = np.minimum(np.searchsorted(slots, want, side="left"), s.size - 1)
    ok = (slots[k] == want) & (np.abs(s[k] - anchor_ns) <= tolerance_ns)
    out[ok] = order[k[ok]]
    return out


# --------------------------------------------------------------------------- clocks
def fit_clock(host_ns: np.ndarray, device_ns: np.ndarray | None, period_ns: float) -> np.ndarray:
    """De-jittered host stamps from a robust clock line ``host = a * x + b``.

    x is the device stamp when there is one (exact under drops), else the nominal slot
    index (:func:`nominal_slots`) - reliable only while the jitter stays well below the
    period (~P/4): a message late by more than P/2 lands in its neighbour's slot. The
    fit is least squares, refitted once without the points beyond 4 robust sigmas (a
    late message, a stamp glitch).

    Args:
        host_ns: (M,) int64 host stamps in bag order; device_ns: (M,) int64 or None.
        period_ns: nominal period of the stream.
    Returns:
        (M,) int64 fitted host stamps, in bag order.
    """
    host_ns = np.asarray(host_ns, np.int64)
    if host_ns.size < 3:
        return host_ns.copy()
    ref = host_ns.min()
    y = (host_ns - ref).astype(np.float64)
    if device_ns is not None and len(device_ns) == len(host_ns):
        dev = np.asarray(device_ns, np.int64)
        x = (dev - dev.min()).astype(np.float64)
    else:
        order = np.argsort(host_ns, kind="stable")
        slots, _ = nominal_slots(host_ns[order], period_ns)
        x = np.empty(host_ns.size, np.float64)
        x[order] = slots
    if np.ptp(x) == 0:
        return host_ns.copy()
    a, b = np.polyfit(x, y, 1)
    r = y - (a * x + b)
    sigma = 1.4826 * np.median(np.abs(r - np.median(r))) + 1.0
    keep = np.abs(r) <= 4.0 * sigma
    if keep.sum() >= 2 and np.ptp(x[keep]) > 0:
        a, b = np.polyfit(x[keep], y[keep], 1)
    return ref + np.rint(a * x + b).astype(np.int64)


# --------------------------------------------------------------------------- latency
def _on_grid(t_ns: np.ndarray, x: np.ndarray, grid: np.ndarray, smooth: int) -> np.ndarray:
    """x(t) resampled on ``grid`` (1 ms), smoothed by a ``smooth``-sample boxcar, then
    differentiated (per ms); NaN samples are dropped first."""
    ok = np.isfinite(x)
    order = np.argsort(t_ns[ok], kind="stable")
    t, v = t_ns[ok][order].astype(np.float64), x[ok][order]
    if t.size < 4:
        return np.zeros(grid.size)
    y = np.interp(grid, t, v)
    if smooth > 1:
        y = np.convolve(y, np.ones(smooth) / smooth, mode="same")
    return np.gradient(y)


def xcorr_lag(ref: np.ndarray, sig: np.ndarray, max_lag: int, centre: int = 0) -> tuple[float, float]:
    """Lag (in grid samples) maximising corr(ref(t), sig(t + lag)) over
    ``centre +/- max_lag``, and that correlation.

    ``sig`` late by L samples relative to ``ref`` gives lag = +L. Sub-sample peak by
    parabolic interpolation. Returns (centre, 0) for a flat signal.
    """
    a = ref - ref.mean()
    b = sig - sig.mean()
    na, nb = np.sqrt(a @ a), np.sqrt(b @ b)
    if na == 0 or nb == 0:
        return float(centre), 0.0
    # c[mid + k] = sum_t a[t] b[t + k], by FFT (numpy's: scipy.signal costs seconds to import)
    n = 1 << int(np.ceil(np.log2(a.size + b.size)))
    full = np.fft.irfft(np.fft.rfft(b, n) * np.conj(np.fft.rfft(a, n)), n)
    c = np.concatenate([full[n - (a.size - 1):], full[: b.size]]) / (na * nb)
    mid = a.size - 1
    lo, hi = max(mid + centre - max_lag, 0), min(mid + centre + max_lag, c.size - 1)
    k = lo + int(np.argmax(c[lo : hi + 1]))
    peak = float(c[k])
    frac = 0.0
    if lo < k < hi:
        y0, y1, y2 = c[k - 1], c[k], c[k + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    return float(k - mid + frac), peak


def _camera_motion(jpeg: np.ndarray) -> np.ndarray:
    """(M,) mean absolute difference between consecutive decoded frames (grey, 1/4
    size, 0..1); frame k holds the motion over (k-1, k]; NaN where undecodable."""
    import cv2

    out = np.full(len(jpeg), np.nan)
    prev = None
    for k, data in enumerate(jpeg):  # one decode per frame is the unavoidable cost
        img = None
        if data is not None and len(data):
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_4)
        if img is None:
            prev = None
            continue
        g = img.astype(np.float32) / 255.0
        if prev is not None and prev.shape == g.shape:
            out[k] = float(np.abs(g - prev).mean())
        prev = g
    return out


def event_signals(episode: Episode, stamps: dict[str, np.ndarray], camera: bool = True
                  ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per source, (stamps (M,) ns, signal (M,)) used by the latency estimate:

    * ``tactile``: total denoised force over all taxels (N);
    * ``glove``: summed flexion (the 15 Stretch channels, deg);
    * ``pose``: minus the wrist speed (m/s) - rises when the hand decelerates;
    * ``pose_rot``: wrist angular speed (rad/s), the reference for the camera;
    * ``camera``: image motion energy (mean |frame difference|), when ``camera`` and the
      episode carries JPEG frames.
    """
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    tac = episode.streams.get("tactile")
    if tac is not None and "force" in tac.fields and len(tac) and "tactile" in stamps:
        from dexvitac_lib.process.denoise import denoise_episode

        # Denoised first: 640 taxels of bias and thermal drift would swamp the contacts.
        order = np.argsort(stamps["tactile"], kind="stable")
        clean = denoise_episode(np.asarray(tac.fields["force"])[order]).force
        out["tactile"] = (stamps["tactile"][order], clean.reshape(len(tac), -1).sum(axis=1, dtype=np.float64))
    glove = episode.streams.get("glove")
    if glove is not None and "ergonomics" in glove.fields and len(glove) and "glove" in stamps:
        e = np.asarray(glove.fields["ergonomics"], np.float64)
        out["glove"] = (stamps["glove"], e[:, _STRETCH_CHANNELS].sum(axis=1))
    pose = episode.streams.get("pose")
    if pose is not None and len(pose) > 2 and "pose" in stamps:
        t = stamps["pose"].astype(np.float64) * 1e-9
        if "linear_velocity" in pose.fields:
            v = np.asarray(pose.fields["linear_velocity"], np.float64)
        elif "position" in pose.fields:
            v = np.gradient(np.asarray(pose.fields["position"], np.float64), t, axis=0)
        else:
            v = None
        if v is not None:
            out["pose"] = (stamps["pose"], -np.linalg.norm(v, axis=1))
        if "angular_velocity" in pose.fields:
            out["pose_rot"] = (stamps["pose"], np.linalg.norm(np.asarray(pose.fields["angular_velocity"], np.float64), axis=1))
    cam = episode.streams.get("camera")
    if camera and cam is not None and "jpeg" in cam.fields and len(cam) > 2 and "camera" in stamps:
        t = stamps["camera"]
        mid = np.concatenate([t[:1], t[:-1] + (t[1:] - t[:-1]) // 2])  # motion between frames k-1 and k
        out["camera"] = (mid, _camera_motion(cam.fields["jpeg"]))
    return out


def estimate_latencies(
    episode: Episode, stamps: dict[str, np.ndarray], config: SyncConfig
) -> tuple[dict[str, int], dict[str, dict[str, float]]]:
    """Latency of each stream relative to tactile by event cross-correlation.

    For each ``(stream, reference)`` in ``config.latency_pairs`` (in order), the lag of
    the stream's event signal behind the reference's (both resampled on a 1 ms grid of
    the de-jittered stamps, smoothed, differentiated) is added to the reference's own
    latency (tactile: 0). Streams in ``config.latency_ns`` keep that value (and serve
    as references with it). A lag is used only when its correlation peak reaches
    ``min_xcorr`` inside +/- ``max_lag_ns``; else the stream keeps latency 0. Streams in
    ``config.prior_ns`` are searched only within +/- ``refine_window_ns`` of their prior
    (threshold ``refine_min_xcorr``), which they keep without a peak there (diagnostics
    then add "prior_ms").

    Args:
        episode: the episode (force, ergonomics, pose velocities, JPEG frames are read).
        stamps: stream -> (M,) int64 de-jittered host stamps.
    Returns:
        offsets (stream -> ns) and diagnostics (stream -> {"reference", "lag_ms",
        "xcorr", "used"}).
    """
    offsets = {s: int(config.latency_ns.get(s, config.prior_ns.get(s, 0))) for s in stamps}
    diag: dict[str, dict[str, Any]] = {}
    pairs = [(s, r) for s, r in config.latency_pairs if s not in config.latency_ns]  # fixed ones stay
    need_cam = any(s == "camera" for s, _ in pairs)
    sig = event_signals(episode, stamps, camera=need_cam)
    if "tactile" not in sig:
        return offsets, diag
    t_ref = sig["tactile"][0]
    grid_ns = 1_000_000
    grid = np.arange(int(t_ref.min()), int(t_ref.max()) + 1, grid_ns, dtype=np.int64).astype(np.float64)
    if grid.size < 10:
        return offsets, diag
    smooth = max(1, config.smooth_ns // grid_ns)
    max_lag = config.max_lag_ns // grid_ns
    for stream, ref in pairs:
        key_s, key_r = stream, ("pose_rot" if (stream == "camera" and ref == "pose") else ref)
        if key_s not in sig or key_r not in sig or stream not in offsets:
            continue
        # the reference's stamps move by its own latency before correlating
        t_r = sig[key_r][0] - offsets.get(ref, 0)
        a = _on_grid(t_r, sig[key_r][1], grid, smooth)
        b = _on_grid(sig[key_s][0], sig[key_s][1], grid, smooth)
        if stream in config.prior_ns:  # refine around the prior: its lag behind the reference
            centre = int(round((config.prior_ns[stream] - offsets.get(ref, 0)) / grid_ns))
            half, floor = max(1, config.refine_window_ns // grid_ns), config.refine_min_xcorr
        else:
            centre, half, floor = 0, max_lag, config.min_xcorr
        lag, peak = xcorr_lag(a, b, half, centre)
        used = peak >= floor and peak > 0 and abs(lag - centre) < half  # a maximum at the edge is no peak
        diag[stream] = {"reference": ref, "lag_ms": round(lag * grid_ns / 1e6, 3), "xcorr": round(peak, 3),
                        "used": bool(used)}
        if stream in config.prior_ns:
            diag[stream]["prior_ms"] = round(config.prior_ns[stream] / 1e6, 3)
        if used:
            offsets[stream] = offsets.get(ref, 0) + int(round(lag * grid_ns))
    return offsets, diag


# --------------------------------------------------------------------------- methods
def _anchor(episode: Episode) -> tuple[np.ndarray, np.ndarray]:
    """Anchor frames: tactile messages in stamp order -> (t_anchor_ns, tactile_index)."""
    if ANCHOR not in episode.streams or len(episode.streams[ANCHOR]) == 0:
        raise RecordingError(episode.path, "no tactile frames: nothing to anchor the alignment on", stream=ANCHOR)
    host = np.asarray(episode.streams[ANCHOR].host_ns, np.int64)
    order = np.argsort(host, kind="stable")
    return host[order], order.astype(np.int64)


def align_paper(episode: Episode, config: SyncConfig | None = None, truth: pd.DataFrame | None = None) -> AlignResult:
    """The paper's rule on recorded host stamps (see module doc).

    Args:
        episode: the episode (only stamps are read).
        config: tolerances; truth: optional ``truth.parquet`` table for error figures.
    """
    config = config or SyncConfig()
    offsets = {s: int(config.latency_ns.get(s, 0)) for s in (ANCHOR, *MATCHED)}  # calibrated latencies, else 0
    t_anchor, tac_idx = _anchor(episode)
    t_anchor = t_anchor - offsets[ANCHOR]
    indices: dict[str, np.ndarray] = {}
    for s in MATCHED:
        if s not in episode.streams:
            indices[s] = np.full(t_anchor.size, -1, np.int64)
            continue
        stamps = np.asarray(episode.streams[s].host_ns, np.int64) - offsets[s]
        tol = config.tolerance(s)
        if s == "glove":
            indices[s] = match_slots(t_anchor, stamps, STREAMS[s].period_ns, tol)
        else:  # camera: frame-level nearest; pose: binary-search nearest
            indices[s] = match_nearest(t_anchor, stamps, tol)
    return _result("paper", episode, t_anchor, tac_idx, indices, offsets, truth, {})


def align_offset(episode: Episode, config: SyncConfig | None = None, truth: pd.DataFrame | None = None) -> AlignResult:
    """Clock-line de-jittering + cross-correlated latencies + nearest matching.

    Args and result as :func:`align_paper`; ``report["latency"]`` holds the
    cross-correlation diagnostics per stream.
    """
    config = config or SyncConfig()
    _anchor(episode)  # raises when there is no tactile stream
    fitted: dict[str, np.ndarray] = {}
    for s, arr in episode.streams.items():
        if s in STREAMS and len(arr):
            fitted[s] = fit_clock(arr.host_ns, arr.device_ns, STREAMS[s].period_ns)
    offsets: dict[str, int] = {s: int(config.prior_ns.get(s, 0)) for s in (ANCHOR, *MATCHED)}
    diag: dict[str, dict[str, float]] = {}
    if config.estimate_latency:
        est, diag = estimate_latencies(episode, fitted, config)
        offsets.update({s: v for s, v in est.items() if s in offsets})
    offsets.update({s: int(v) for s, v in config.latency_ns.items()})
    order = np.argsort(fitted[ANCHOR], kind="stable")
    t_anchor = fitted[ANCHOR][order] - offsets[ANCHOR]
    indices = {
        s: match_nearest(t_anchor, fitted[s] - offsets[s], config.tolerance(s)) if s in fitted
        else np.full(t_anchor.size, -1, np.int64)
        for s in MATCHED
    }
    return _result("offset", episode, t_anchor, order.astype(np.int64), indices, offsets, truth, {"latency": diag})


METHODS: dict[str, Callable[..., AlignResult]] = {"paper": align_paper, "offset": align_offset}


def align(episode: Episode, method: str = "paper", config: SyncConfig | None = None,
          truth: pd.DataFrame | None = None) -> AlignResult:
    """Align one episode with the named method ("paper" or "offset")."""
    if method not in METHODS:
        raise ConfigError(f"unknown alignment method '{method}' (choose from {sorted(METHODS)})")
    return METHODS[method](episode, config, truth)


# --------------------------------------------------------------------------- report
def _true_times(truth: pd.DataFrame, stream: str, n: int) -> np.ndarray:
    """(n,) float true times (ns) by message position; NaN where the sidecar has none."""
    out = np.full(n, np.nan)
    rows = truth[truth["stream"] == stream]
    idx = rows["index"].to_numpy(np.int64)
    ok = (idx >= 0) & (idx < n)
    out[idx[ok]] = rows["t_true_ns"].to_numpy(np.float64)[ok]
    return out


def error_stats(err_ns: np.ndarray) -> dict[str, float] | None:
    """|error| mean, p95 and max in ms (None for no finite error)."""
    e = np.abs(err_ns[np.isfinite(err_ns)]) / 1e6
    if e.size == 0:
        return None
    return {"mean": round(float(e.mean()), 4), "p95": round(float(np.percentile(e, 95)), 4),
            "max": round(float(e.max()), 4), "n": int(e.size)}


def match_errors(result: AlignResult, episode: Episode, truth: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per matched stream, (N,) float true-time error (ns) of each match, NaN = no match."""
    n_tac = len(episode.streams[ANCHOR])
    t_anchor_true = _true_times(truth, ANCHOR, n_tac)[result.tactile_index]
    out = {}
    for s, idx in result.indices.items():
        n = len(episode.streams[s]) if s in episode.streams else 0
        tt = _true_times(truth, s, n)
        err = np.full(idx.size, np.nan)
        ok = idx >= 0
        err[ok] = tt[idx[ok]] - t_anchor_true[ok]
        out[s] = err
    return out


def _result(method, episode, t_anchor, tac_idx, indices, offsets, truth, extra) -> AlignResult:
    res = AlignResult(method, t_anchor, tac_idx, indices, offsets, {})
    errors = match_errors(res, episode, truth) if truth is not None else {}
    streams: dict[str, Any] = {}
    tac = episode.streams[ANCHOR]
    streams[ANCHOR] = {"messages": len(tac), "matched": int(t_anchor.size), "unmatched": 0,
                       "dropped": estimated_drops(tac.host_ns, STREAMS[ANCHOR].period_ns)}
    for s, idx in indices.items():
        arr = episode.streams.get(s)
        st = {"messages": len(arr) if arr is not None else 0, "matched": int((idx >= 0).sum()),
              "unmatched": int((idx < 0).sum()),
              "dropped": estimated_drops(arr.host_ns, STREAMS[s].period_ns) if arr is not None else 0}
        if s in errors:
            st["abs_error_ms"] = error_stats(errors[s])
        streams[s] = st
    res.report = {"method": method, "anchors": int(t_anchor.size), "offsets_ns": dict(offsets),
                  "streams": streams, "has_truth": truth is not None, **extra}
    return res


# --------------------------------------------------------------------------- files
def write_aligned(result: AlignResult, out_dir: str | Path, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``aligned.parquet`` and ``sync_report.json`` into ``out_dir``; return the report."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result.to_frame().to_parquet(out / ALIGNED_FILE, index=False)
    report = {**(extra or {}), **result.report}
    (out / REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True, default=_json_default))
    return report


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def align_loaded(episode: Episode, out_dir: str | Path, method: str = "paper", config: SyncConfig | None = None,
                 truth: pd.DataFrame | None = None, quality_config=None) -> dict[str, Any]:
    """Gate, align and write one in-memory episode; returns the written report.

    The quality verdict goes into the report (``quality``); the episode is aligned even
    when it fails the gate, so that it can be inspected, but the session report keeps it
    out of the stage report's ``done``.
    """
    from dexvitac_lib.process import quality

    verdict = quality.check_episode(episode, quality_config)
    result = align(episode, method, config, truth)
    extra = {"bag_dir": str(episode.path), "episode_id": Path(str(episode.path)).name,
             "quality": verdict.to_dict()}
    return write_aligned(result, out_dir, extra)


def align_episode_dir(bag_dir: str | Path, out_dir: str | Path, method: str = "paper",
                      config: SyncConfig | None = None, quality_config=None) -> dict[str, Any]:
    """Read one episode's bag (and its ground truth, if any), align it, write
    ``out_dir/aligned.parquet`` + ``out_dir/sync_report.json``; returns the report.

    Raises:
        RecordingError: the bag or its sidecar cannot be read, or it has no tactile frames.
    """
    from dexvitac_lib.io import bag, truth as truth_mod

    episode = bag.read_episode(bag_dir)
    return align_loaded(episode, out_dir, method, config, truth_mod.read_truth(bag_dir), quality_config)


def _episode_job(args: tuple) -> dict[str, Any]:
    """Process-pool worker: never raises, returns a status record."""
    episode_id, bag_dir, out_dir, method, config, quality_config = args
    try:
        report = align_episode_dir(bag_dir, out_dir, method, config, quality_config)
        q = report["quality"]
        return {"episode_id": episode_id, "status": "aligned", "passed": q["passed"], "reasons": q["reasons"],
                "streams": report["streams"], "offsets_ns": report["offsets_ns"]}
    except Exception as exc:  # reported, never dropped: one bad episode must not stop a session
        return {"episode_id": episode_id, "status": "error", "passed": False,
                "reasons": [f"{exc.__class__.__name__}: {exc}"]}


def _latency_job(args: tuple) -> dict[str, Any]:
    """Process-pool worker of the pooling pass: one episode's latency estimates."""
    episode_id, bag_dir, config = args
    from dexvitac_lib.io import bag

    try:
        episode = bag.read_episode(bag_dir)
        fitted = {s: fit_clock(a.host_ns, a.device_ns, STREAMS[s].period_ns)
                  for s, a in episode.streams.items() if s in STREAMS and len(a)}
        _, diag = estimate_latencies(episode, fitted, config)
        return {"episode_id": episode_id, "latency": diag}
    except Exception as exc:  # the alignment pass reports the error
        return {"episode_id": episode_id, "error": f"{exc.__class__.__name__}: {exc}"}


def pool_latencies(diags: list[dict[str, dict[str, Any]]], config: SyncConfig
                   ) -> tuple[dict[str, int], dict[str, str]]:
    """Session latencies (ns) from per-episode diagnostics, pooled only where the
    episodes agree.

    Per stream of ``config.latency_pairs`` (in order), the lags accepted per episode
    (``used``) are pooled - their median, chained through the reference's pooled latency
    as in :func:`estimate_latencies` - when there are at least ``pool_min_episodes`` of
    them and their interquartile range is at most ``pool_max_iqr_periods`` of the
    stream's own sample period. Otherwise the stream is refused, with the reason: a
    correlation peak that passes ``min_xcorr`` can still sit at a wrong lag, and episodes
    whose lags disagree by more than a sample period do not agree on which sample is the
    matching one, so their median would pick one at random.

    Args:
        diags: per episode, stream -> {"lag_ms", "used", ...} (:func:`estimate_latencies`).
        config: pairs and the pooling thresholds.
    Returns:
        (pooled stream -> ns, refused stream -> reason); streams with no accepted lag at
        all are refused too; streams in ``config.latency_ns`` or ``prior_ns`` are skipped.
    """
    out: dict[str, int] = {}
    refused: dict[str, str] = {}
    for stream, ref in config.latency_pairs:
        if stream in config.latency_ns or stream in config.prior_ns:  # given, or refined per episode
            continue
        lags = np.array([d[stream]["lag_ms"] for d in diags if d.get(stream, {}).get("used")], np.float64)
        bound_ms = config.pool_max_iqr_periods * STREAMS[stream].period_ns / 1e6
        if lags.size == 0:
            refused[stream] = f"no episode's correlation peak reached min_xcorr {config.min_xcorr}"
            continue
        iqr = float(np.subtract(*np.percentile(lags, [75, 25])))
        if lags.size < config.pool_min_episodes:
            refused[stream] = (f"only {lags.size} episode(s) with an accepted lag "
                               f"(at least {config.pool_min_episodes} needed)")
        elif iqr > bound_ms:
            refused[stream] = (f"accepted lags disagree: {np.round(np.sort(lags), 1).tolist()} ms over "
                               f"{lags.size} episodes, interquartile range {iqr:.1f} ms > {bound_ms:.1f} ms "
                               f"({config.pool_max_iqr_periods:g} x the {stream} period)")
        else:
            out[stream] = out.get(ref, 0) + int(round(float(np.median(lags)) * 1e6))
    return out, refused


class AlignSummary(TypedDict, total=False):
    """The alignment stage's :class:`~dexvitac_lib.reports.StageReport` summary."""

    method: str  # "paper" / "offset"
    session_dir: str
    pooled_latency_ns: dict[str, int] | None  # stream -> latency (ns) pooled over the session; None: not pooled
    latency_refused: dict[str, str]  # stream -> why its latency was not pooled (it is then left at 0)
    calibration: str  # the rig_calibration.json used, when one was


def align_session(session_dir: str | Path, out_dir: str | Path, method: str = "paper", workers: int | Executor = 2,
                  progress: bool = True, config: SyncConfig | None = None, quality_config=None,
                  pool: bool = True, calibration: str | Path | None = None) -> StageReport[AlignSummary]:
    """Align every episode of a session in parallel; write ``out_dir/session_report.json``.

    Each episode goes to ``out_dir/<episode_id>/``. Returns (and writes) the stage's
    :class:`~dexvitac_lib.reports.StageReport`: ``details`` lists every episode with its
    status ("aligned" / "error"), gate verdict and reasons; ``done`` holds only those
    aligned *and* passing the gate; ``failed`` maps each excluded episode to its reasons
    (one line); ``summary``: method, session_dir, pooled_latency_ns (None unless pooled),
    calibration (when given).

    Args:
        session_dir: folder with session.json; out_dir: output root; method: "paper" /
        "offset"; workers: processes (1 = in this process) or an Executor; progress: tqdm bars;
        pool: ``offset`` only - first estimate latencies on every episode, then align all
        with the session medians (:func:`pool_latencies`) where the episodes agree (a
        refused stream stays at 0 in every episode; ``summary["latency_refused"]`` says
        why); streams given in ``config.latency_ns`` are kept as given.
        calibration: a ``rig_calibration.json`` (:func:`load_latencies`):
        its latencies join ``config.latency_ns`` (those given there win) for either
        method, except that ``offset`` refines those of ``config.refine_streams`` per
        episode around the calibrated value (``config.prior_ns``); None: the method as
        configured.
    """
    from dataclasses import replace

    from dexvitac_lib.io import session as session_mod

    if method not in METHODS:
        raise ConfigError(f"unknown alignment method '{method}' (choose from {sorted(METHODS)})")
    config = config or SyncConfig()
    if calibration is not None:
        cal = {s: v for s, v in load_latencies(calibration).items() if s not in config.latency_ns}
        # offset: the refine_streams' calibrated latencies are priors, refined per episode
        prior = {s: v for s, v in cal.items() if method == "offset" and s in config.refine_streams}
        config = replace(config, latency_ns={**{s: v for s, v in cal.items() if s not in prior}, **config.latency_ns},
                         prior_ns={**prior, **config.prior_ns})
    sess = session_mod.load_session(session_dir)
    out = Path(out_dir)
    check_disjoint([sess.root], out, input_what="session")  # never write into the recording
    out.mkdir(parents=True, exist_ok=True)
    pooled: dict[str, int] | None = None
    refused: dict[str, str] = {}
    to_estimate = [p for p in config.latency_pairs if p[0] not in config.latency_ns and p[0] not in config.prior_ns]
    if method == "offset" and pool and config.estimate_latency and to_estimate:
        est = map_episodes(_latency_job, [(r.episode_id, str(sess.episode_dir(r)), config) for r in sess.episodes],
                           workers, "latency", progress, inputs=lambda j: [j[1]], outputs=[out],
                           lost=lambda j, why: {"episode_id": j[0], "error": why})
        pooled, refused = pool_latencies([e.get("latency", {}) for e in est], config)
        # a refused stream stays at 0 in every episode: its per-episode estimates are what was refused
        config = replace(config, latency_ns={**{s: 0 for s in refused}, **pooled, **config.latency_ns})
    jobs = [(r.episode_id, str(sess.episode_dir(r)), str(out / r.episode_id), method, config, quality_config)
            for r in sess.episodes]
    results = map_episodes(_episode_job, jobs, workers, f"align ({method})", progress, inputs=lambda j: [j[1]],
                           outputs=[out], lost=lambda j, why: {"episode_id": j[0], "status": "error", "passed": False,
                                                               "reasons": [why]})
    summary: AlignSummary = {"method": method, "session_dir": str(session_dir), "pooled_latency_ns": pooled,
                             **({"latency_refused": refused} if pooled is not None else {}),
                             **({} if calibration is None else {"calibration": str(calibration)})}
    report = StageReport(
        "align", done=[r["episode_id"] for r in results if r["status"] == "aligned" and r["passed"]],
        failed={**{k: f"refused by the session index: {v}" for k, v in sess.rejected.items()},
                **{r["episode_id"]: r["reasons"] for r in results if not (r["status"] == "aligned" and r["passed"])}},
        summary=summary, details=results)
    (out / SESSION_REPORT_FILE).write_text(json.dumps(report.to_dict(), indent=2, sort_keys=True, default=_json_default))
    return report


def read_session_report(aligned_root: str | Path) -> StageReport[AlignSummary]:
    """The alignment stage's report, ``aligned_root/session_report.json`` (``done``: the
    episodes that passed the quality gate; ``summary``: method, session_dir,
    pooled_latency_ns, calibration)."""
    path = Path(aligned_root) / SESSION_REPORT_FILE
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"unreadable alignment report ({exc})") from None
    try:
        return StageReport.from_dict(doc, "align")
    except ConfigError as exc:
        raise RecordingError(path, str(exc)) from None


def summarise_errors(reports: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Pool per-episode ``abs_error_ms`` into per-stream figures weighted by match count
    (mean weighted; p95 and max are the worst episode's - conservative)."""
    out: dict[str, dict[str, float]] = {}
    for s in MATCHED:
        rows = [r["streams"][s]["abs_error_ms"] for r in reports
                if r.get("streams", {}).get(s, {}).get("abs_error_ms")]
        if rows:
            n = np.array([x["n"] for x in rows], float)
            out[s] = {"mean": round(float(np.average([x["mean"] for x in rows], weights=n)), 4),
                      "p95_worst": max(x["p95"] for x in rows), "max": max(x["max"] for x in rows),
                      "n": int(n.sum())}
    return out


FORMAT = "dexvitac-rig-calibration/1"


def load_latencies(path: str | Path) -> dict[str, int]:
    """Stream -> latency relative to tactile (ns) from a ``rig_calibration.json``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"rig calibration unreadable ({exc.__class__.__name__}: {exc})") from None
    lat = doc.get("latency_ns") if isinstance(doc, dict) else None
    if doc.get("format") != FORMAT or not isinstance(lat, dict):
        raise RecordingError(path, f"not a rig calibration (format {doc.get('format')!r}, expected {FORMAT!r})")
    bad = [s for s, v in lat.items() if s not in STREAMS or not isinstance(v, int)]
    if bad:
        raise RecordingError(path, f"rig calibration: bad latency entries for {bad} (streams {sorted(STREAMS)}, int ns)")
    return {s: int(v) for s, v in lat.items()}
