"""Rig latency calibration: each stream's latency relative to the tactile clock, from a
calibration recording (``collect --task calibration``: wrist stops and fingertip taps).

Device latencies (transport + driver + callback) are constants of a rig, so they are
measured once per rig and session from sharp events every stream sees at the same true
instant, and subtracted at alignment (``align SESSION --calibration FILE``).

Events (one per landing of the hand on the table, found from the tactile stream):

* **tactile onset** - a pad's force rises by ``onset_n`` after a quiet spell and stays (:func:`landings`). A
  tactile frame is the mean of the board's 1 kHz samples since the previous frame, so
  the landing instant within a frame follows from the frame means around it and a model
  of the pads' loading (:func:`onset_fits`; for a tap, the tapping pad's own force),
  whose shape is shared by all landings of a kind. This is the weakest link: a few ms
  per landing.
* **glove** (a tap) - the tapping finger's knuckle flexion (MCP stretch) rises at a
  steady rate and stops when the table stops the fingertip: the knee of the angle.
* **pose** (a wrist stop) - the T265's track along its motion (integrated from its
  reported velocity, :func:`pose_track`: its position is noisy) moves steadily and stops
  when the hand lands: the knee of the track.
* **camera** (a wrist stop) - the wrist camera sees the hand's movement: the image
  motion between consecutive frames (:func:`image_motion`, median optical flow) follows
  the T265's displacement between the frames' instants; the lag that makes them agree
  best over the stop's whole movement (:func:`camera_lag`), added to the pose's knee.

Each knee is a least-squares fit of steady motion that stops (settling over a few ms,
:func:`fit_knee`) on the de-jittered host stamps (``sync.fit_clock``: a line through
host vs device stamps), in a short window around a coarse detection (:func:`stop_knee`).
Per event and stream the lag of the knee behind the tactile onset is one latency
sample (the camera's: its lag behind the pose at the same stop, plus the pose's
latency); the stream's latency is their median (robust to a missed or doubled event) and
its confidence interval a bootstrap over the events. Clock drift of every device
against the host comes from the host-vs-device clock lines (:func:`drift_ppm`).

The estimate is refused (:class:`CalibrationError`, naming the stream and the reason)
when a stream has fewer than ``min_events`` usable events or its interval is wider than
``max_ci_ms`` - e.g. a recording without taps has no glove events.

Output ``rig_calibration.json``: ``latency_ns`` (stream -> int ns, tactile 0) - what
:func:`load_latencies` returns and alignment subtracts - and per stream ``latency_ms``,
``ci_ms`` [lo, hi], ``n_events``, ``mad_ms``, ``events_ms`` (every event's lag), ``via``
(the stream its lags were taken against: tactile, or for the camera the pose), plus
``drift_ppm`` (and its standard error ``drift_se_ppm``) per device, the sources and the
configuration.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dexvitac_lib.errors import ConfigError, DexViTacError, RecordingError
from dexvitac_lib.io.streams import ERGONOMICS, FINGERS, STREAMS, Episode
from dexvitac_lib.process.sync import FORMAT

CALIBRATION_FILE = "rig_calibration.json"
REFERENCE = "tactile"
CALIBRATED = ("glove", "pose", "camera")
_KNUCKLE = {f: ERGONOMICS.index(m + "MCPStretch") for f, m in zip(FINGERS, ("Thumb", "Index", "Middle", "Ring", "Pinky"))}
"""The glove channel of each finger's knuckle flexion: a tap moves the finger at the
knuckle; the outer joints buckle a little under the press, so they are left out."""
_MS = 1_000_000


class CalibrationError(DexViTacError):
    """A calibration recording does not support an estimate (too few or too weak events)."""


@dataclass(frozen=True)
class CalibrationConfig:
    """Event detection and estimation settings.

    Attributes:
        onset_n: rise of a pad's force above its recent level that marks a landing, N
            (a tap presses 1-4 N, a little finger's ~1 N; a pad's noise is ~0.03 N).
        quiet_s: before a landing the pad's force must have stayed below its median +
            ``onset_n / 2`` (+ 3 noise sigmas) for this long, s.
        hold_s: after the onset the pad must stay loaded by ``onset_n / 2`` for this
            long, s: the routine rests each landing >= 0.1 s; a ghost touch (a spurious
            blob of up to ~1.5 N) lasts ~50 ms.
        max_latency_ms: largest |latency difference| to tactile searched, ms (a rig's
            devices lag by 0-120 ms each, so +/-150 ms covers any pair).
        fit_before_ms, fit_after_ms: a tap's knee fit window around the coarse knee, ms
            (a fingertip moves steadily for ~70-90 ms before it lands and rests >= 100 ms).
        stop_fit_before_ms, stop_fit_after_ms: the same for a wrist stop (the hand comes
            down steadily for ~200 ms and rests 300 ms): the longer the steady spells in
            the window, the less the sensors' noise moves the knee.
        camera_fit_before_ms, camera_fit_after_ms: the frames a wrist stop's camera lag is
            fitted on, around its pose knee, ms: a stop's whole movement (the rise
            starts ~550 ms before the landing, the hand rests 300 ms and rises back over
            ~75 ms), short of the next segment (~650 ms after the landing).
        camera_min_r2: least share of the image motion's variance at a stop that the
            hand's displacement must explain for its camera lag to count (the
            simulated rig's stops, 32 px camera: 0.74-0.86).
        stop_travel_m: a landing whose wrist travelled more than this (m) in the 400 ms
            around it is a wrist stop (they come down ~4 cm) unless its finger flexed
            (``tap_flex_deg``), else a tap.
        tap_flex_deg: a landing whose finger's knuckle flexion (glove MCP stretch, 5-95
            percentile range in that window) spans more than this (deg) is a tap: a
            tap flexes it by 14-33 deg on the simulated rigs, a wrist stop leaves it
            still (1-1.6 deg, the glove's noise and drift).
        min_events: fewest usable events per stream.
        max_ci_ms: widest accepted confidence interval, ms. A landing's sub-frame
            tactile onset is uncertain by a few ms, so 6-12 events give intervals of
            5-15 ms; wider means the events disagree (a routine not performed as asked).
        bootstrap: bootstrap resamples; ci: interval coverage; seed: bootstrap seed.
    """

    onset_n: float = 0.5
    quiet_s: float = 0.2
    hold_s: float = 0.08
    max_latency_ms: float = 150.0
    fit_before_ms: float = 60.0
    fit_after_ms: float = 90.0
    stop_fit_before_ms: float = 120.0
    stop_fit_after_ms: float = 200.0
    camera_fit_before_ms: float = 560.0
    camera_fit_after_ms: float = 400.0
    camera_min_r2: float = 0.5
    stop_travel_m: float = 0.015
    tap_flex_deg: float = 6.0
    min_events: int = 3
    max_ci_ms: float = 20.0
    bootstrap: int = 2000
    ci: float = 0.95
    seed: int = 0

    def __post_init__(self) -> None:
        if self.onset_n <= 0 or self.quiet_s <= 0 or self.hold_s <= 0 or self.max_latency_ms <= 0:
            raise ConfigError("CalibrationConfig: onset_n, quiet_s, hold_s and max_latency_ms must be positive")
        if not 0.0 <= self.camera_min_r2 < 1.0:
            raise ConfigError(f"CalibrationConfig: camera_min_r2 must be in [0, 1), got {self.camera_min_r2}")
        if min(self.fit_before_ms, self.fit_after_ms, self.stop_fit_before_ms, self.stop_fit_after_ms,
               self.camera_fit_before_ms, self.camera_fit_after_ms, self.stop_travel_m, self.tap_flex_deg) <= 0:
            raise ConfigError("CalibrationConfig: fit windows, stop_travel_m and tap_flex_deg must be positive")
        if self.min_events < 2 or self.bootstrap < 100 or not 0.5 < self.ci < 1.0 or self.max_ci_ms <= 0:
            raise ConfigError("CalibrationConfig: need min_events >= 2, bootstrap >= 100, 0.5 < ci < 1, max_ci_ms > 0")


# --------------------------------------------------------------------------- knees
SETTLE_MS = (0.0, 2.0, 4.0, 8.0, 16.0, 32.0)
"""Time constants tried by :func:`fit_knee` for the motion that is left after the stop
(ms; 0: a steady remainder). A fingertip stopped by the table loses most of its speed
within a millisecond (velocity 3 -> 0.4 rad/s in the simulated taps), then presses on
slowly for tens of ms; a landing hand is decelerated by the pads and the arm's
compliance over a few ms (its speed fades with a time constant of ~4-5 ms)."""
BRAKING_MS = 5.0
"""Time constant with which a landing hand is braked (ms), a property of the pads, the
hand and the arm's compliance, not of the rig's clocks, so measured once on the bench:
on the simulated rig the 1 kHz pad force after a wrist stop's impact peak and the hand's
speed both relax by ~0.65 per 2 ms (4.5-5 ms). The 60 Hz tactile frame means cannot tell
it from a shift of the landing's instant (their summed residuals are flat over 1-6 ms),
so it is not fitted."""
MAX_KEPT = 0.5
"""Largest share of the speed a sudden stop keeps at once (the rest fades over D); a
stop that keeps more is a smooth deceleration, fitted as one."""


def fit_knee(t: np.ndarray, y: np.ndarray, lo: float, hi: float, step: float = 0.1,
             settle_ms: Sequence[float] = (0.0,), kinds: Sequence[str] = ("dead", "sudden", "smooth"),
             gap_ms: float = 0.0) -> tuple[float, float]:
    """When a steadily moving signal y(t) is stopped, by a least-squares fit of one of

        sudden:  y = a + b min(d, 0) + c h_D(max(d, 0)),  0 <= c / b <= MAX_KEPT
        smooth:  y = a + b (min(d, 0) + h_D(max(d, 0))),  D > 0
        h_D(x) = D (1 - e^{-x/D}) (D > 0), x (D = 0);  d = t - tau

    (steady motion at rate b until tau; then either the rate drops at once to c, or to
    0, and what is left fades over D - a fingertip hitting the table - or the whole
    speed fades over D - a hand braked by the pads), with tau on a grid of ``step`` over
    [lo, hi] and D over ``settle_ms`` (``kinds``: which models; "dead" is sudden with
    c = 0). ``tau`` is the instant the motion was first checked (the contact). Samples
    within ``gap_ms`` of a candidate tau are left out of its fit (a signal smoothed
    across the stop, e.g. an integrated velocity, follows the model only outside it).

    Returns:
        (tau, rms residual); (nan, inf) with fewer than 5 points.
    """
    t = np.asarray(t, np.float64)
    y = np.asarray(y, np.float64)
    if t.size < 5 or hi <= lo:
        return float("nan"), float("inf")
    taus = np.arange(lo, hi + step / 2, step)
    d = t[None, :] - taus[:, None]
    pos = np.maximum(d, 0.0)
    before = np.minimum(d, 0.0)
    h = {D: (D * (1.0 - np.exp(-pos / D)) if D > 0 else pos) for D in settle_ms}
    wt = (np.abs(d) >= gap_ms).astype(np.float64)  # (K, n) the samples each knee is fitted on
    models = [("dead", [before])] if "dead" in kinds else []
    models += [("sudden", [before, h[D]]) for D in settle_ms if "sudden" in kinds]
    models += [("smooth", [before + h[D]]) for D in settle_ms if D > 0 and "smooth" in kinds]
    best = (np.inf, float("nan"))
    for kind, cols in models:
        X = np.stack([np.ones_like(d)] + cols, axis=-1)  # (K, n, p)
        XtX = np.einsum("kni,kn,knj->kij", X, wt, X) + 1e-9 * np.eye(X.shape[-1])
        beta = np.linalg.solve(XtX, np.einsum("kni,kn,n->ki", X, wt, y)[..., None])[..., 0]
        sse = (wt * (np.einsum("kni,ki->kn", X, beta) - y[None]) ** 2).sum(axis=1)
        if kind == "sudden":  # the remainder keeps b's sign and at most MAX_KEPT of it
            kept = beta[:, 2] / np.where(beta[:, 1] == 0, np.inf, beta[:, 1])
            sse = np.where((kept >= 0) & (kept <= MAX_KEPT), sse, np.inf)
        k = int(np.argmin(sse))
        if sse[k] < best[0]:
            best = (float(sse[k]), float(taus[k]))
    n_fit = max(float(wt.sum(axis=1).min()), 1.0)
    return best[1], float(np.sqrt(best[0] / n_fit)) if np.isfinite(best[0]) else float("inf")


def _window(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.flatnonzero((t >= lo) & (t <= hi))


def _slopes(t: np.ndarray, y: np.ndarray, tau: float) -> tuple[float, float]:
    """(slope before, slope after) of the continuous two-slope fit with its knee at tau."""
    d = t - tau
    X = np.stack([np.ones_like(d), np.minimum(d, 0.0), np.maximum(d, 0.0)], axis=1)
    beta = np.linalg.lstsq(X, y, rcond=None)[0]
    return float(beta[1]), float(beta[2])


def stop_knee(t_ms: np.ndarray, pos: np.ndarray, around: float, cfg: CalibrationConfig, signed: bool = True,
              window: tuple[float, float] | None = None, settle_ms: Sequence[float] = SETTLE_MS,
              kinds: Sequence[str] = ("dead", "sudden", "smooth"), gap_ms: float = 0.0
              ) -> tuple[float, float] | None:
    """When a "moving steadily, then still" signal stops, near ``around`` (ms).

    Coarse: a window of [tau - fit_before, tau + fit_after] slides over +/- ``max_latency_ms``
    (2 ms steps); the stop is where the two-slope fit inside it moves most before and
    least after (score = slope before - 3 |slope after|; ``signed``: only motion in the
    positive direction counts; ``window``: (before, after) ms, default the taps'). Then
    :func:`fit_knee` (with ``settle_ms``, ``kinds`` and ``gap_ms``) refines it to 0.1 ms.

    Returns: (the knee ms, the fit's residual sum of squares), or None when nothing
    moved clearly (score below 4 noise slopes) or too few samples.
    """
    lo_w, hi_w = window or (cfg.fit_before_ms, cfg.fit_after_ms)
    best, best_tau = -np.inf, None
    for tau in np.arange(around - cfg.max_latency_ms, around + cfg.max_latency_ms, 2.0):
        w = _window(t_ms, tau - lo_w, tau + hi_w)
        if w.size < 6 or t_ms[w[0]] > tau - lo_w / 2 or t_ms[w[-1]] < tau + hi_w / 2:
            continue
        b1, b2 = _slopes(t_ms[w], pos[w], tau)
        score = (b1 if signed else abs(b1)) - 3.0 * abs(b2)
        if score > best:
            best, best_tau = score, tau
    if best_tau is None:
        return None
    w = _window(t_ms, best_tau - lo_w, best_tau + hi_w)
    tau, rms = fit_knee(t_ms[w], pos[w], best_tau - 12.0, best_tau + 12.0, settle_ms=settle_ms, kinds=kinds,
                        gap_ms=gap_ms)
    dt = float(np.median(np.diff(t_ms[w])))
    # a clear stop: the motion before it beats the fit's noise by far
    b1, _ = _slopes(t_ms[w], pos[w], tau)
    if not np.isfinite(tau) or abs(b1) * dt < 4 * rms / np.sqrt(w.size):
        return None
    return tau, rms ** 2 * w.size


ONSET_RAMPS_MS = np.array([0.0, 1.0, 2.0])
"""Durations tried for the pads' first load as the landing is stopped (ms): a pad takes
its load over its loaded compression (a few tenths of a mm) at the landing speed (the
routine lands at 0.15-0.35 m/s), so within ~2 ms. Longer ramps would be free to trade
the landing's instant for its shape, which 60 Hz frame means cannot tell apart."""
ONSET_TAUS_MS = np.arange(1.0, 31.0, 1.0)
"""Time constants tried for the pads' settling after a landing (ms)."""
ONSET_SHAPES = [(r, t) for r in ONSET_RAMPS_MS for t in ONSET_TAUS_MS]
"""Every (ramp, time constant) shape, in the order of :func:`onset_fits`' results."""


def _signed_fit(X: np.ndarray, y: np.ndarray, settling_sign: int) -> np.ndarray:
    """Residual sum of squares of y ~ X beta (X (..., F, 3): baseline, first load S,
    settling F) under the physical signs: the pads are pressed, so S >= 0, and F has
    ``settling_sign`` (+1: a press that builds up, a tap; -1: an impact that relaxes, a
    landing hand). Without them a negative first load and a large settling mimic a step
    at another instant: a fit that cannot happen. Solved by trying every active set
    (S, F free or held at 0) and keeping the best feasible one. Returns (...,) SSE."""
    best = np.full(X.shape[:-2], np.inf)
    for cols in ((0, 1, 2), (0, 2), (0, 1), (0,)):
        Xs = X[..., list(cols)]
        XtX = np.einsum("...fi,...fj->...ij", Xs, Xs) + 1e-9 * np.eye(len(cols))
        beta = np.linalg.solve(XtX, np.einsum("...fi,f->...i", Xs, y)[..., None])[..., 0]
        sse = ((np.einsum("...fi,...i->...f", Xs, beta) - y) ** 2).sum(axis=-1)
        ok = np.ones(sse.shape, bool)
        for j, c in enumerate(cols):
            if c == 1:
                ok &= beta[..., j] >= 0
            elif c == 2:
                ok &= settling_sign * beta[..., j] >= 0
        best = np.where(ok & (sse < best), sse, best)
    return best


def onset_fits(t_end_ms: np.ndarray, n_samples: np.ndarray, mean: np.ndarray, k: int, step_ms: float = 1.0,
               after: int = 5, settling_sign: int = 1) -> tuple[np.ndarray, np.ndarray] | None:
    """Sub-frame landing instants from 60 Hz frame means around the first loaded frame
    ``k``, one per loading time constant of ``ONSET_TAUS_MS``.

    A frame's value is the mean of the board's samples (``n_samples`` of them, 1 ms apart,
    the last at the frame stamp ``t_end_ms``). The total force after the landing at t0 is
    modelled, on a constant baseline, as ``S min((t - t0)/R, 1) + F (1 - e^{-(t - t0)/T})``
    for t > t0: the pads' first load S, taken over R ms as the landing is stopped, then a
    settling by F (> 0: the press builds up; < 0: an impact relaxes) with time constant
    T. Linear in (baseline, S, F); t0 is searched in 0.1 ms steps over frames k-1 and k
    (the detection may miss a frame loaded for its last ms only), on frames k-3 .. k+after. The shape (R, T) is not free per landing: it is a property of the
    pads and the motion, shared by all landings of a kind (:func:`find_events` picks it
    by the summed residual), which pins the shape and so the instant.

    Returns:
        (t0 per shape of ``ONSET_SHAPES`` (KS,) ms on the clock of ``t_end_ms``, residual
        sum of squares per shape (KS,)), or None at the recording's edges.
    """
    lo, hi = k - 3, k + after + 1
    if lo < 0 or hi > t_end_ms.size:
        return None
    n_fr = hi - lo
    s = np.concatenate([t_end_ms[i] - step_ms * np.arange(int(n_samples[i]))[::-1] for i in range(lo, hi)])
    fr = np.concatenate([np.full(int(n_samples[i]), i - lo) for i in range(lo, hi)])
    avg = (fr[:, None] == np.arange(n_fr)[None, :]) / np.bincount(fr, minlength=n_fr)[None, :].astype(np.float64)
    t0s = np.arange(t_end_ms[k - 2], t_end_ms[k] + 0.05, 0.1)
    d = s[None, :] - t0s[:, None]  # (K0, n)
    pos = np.maximum(d, 0.0)
    on = (d > 0).astype(np.float64)
    R = ONSET_RAMPS_MS[:, None, None]
    ramp = np.where(R > 0, np.minimum(pos[None] / np.maximum(R, 1e-9), 1.0), on[None])  # (KR, K0, n)
    ramp_f = np.einsum("rcn,nf->rcf", ramp, avg)  # (KR, K0, F)
    u = pos[:, None, :] / ONSET_TAUS_MS[None, :, None]  # (K0, KT, n)
    rise_f = np.einsum("ctn,nf->ctf", (1 - np.exp(-u)) * on[:, None, :], avg)  # (K0, KT, F)
    shape = (ONSET_RAMPS_MS.size, t0s.size, ONSET_TAUS_MS.size, n_fr)
    X = np.stack([np.ones(shape), np.broadcast_to(ramp_f[:, :, None, :], shape),
                  np.broadcast_to(rise_f[None], shape)], axis=-1)  # (KR, K0, KT, F, 3)
    sse = _signed_fit(X, mean[lo:hi], settling_sign)  # (KR, K0, KT)
    best = np.argmin(sse, axis=1)  # (KR, KT)
    t0 = t0s[best]
    sse_best = np.take_along_axis(sse, best[:, None, :], axis=1)[:, 0, :]
    return t0.reshape(-1), sse_best.reshape(-1)


def image_motion(jpeg: Sequence[bytes]) -> np.ndarray:
    """(M,) median optical-flow magnitude (px) from frame k-1 to frame k (NaN for the
    first frame and where a frame or its predecessor does not decode). Dense flow
    (Farneback) grows in proportion to the image displacement, unlike a frame
    difference, which saturates: a frame interval cut short by the stop counts for its
    true share of the motion. The median over the pixels follows the background (the
    mat): the fingers in view move on their own (taps, the pads settling after a
    landing), but cover less than half the image."""
    import cv2

    out = np.full(len(jpeg), np.nan)
    prev = None
    for k, data in enumerate(jpeg):  # one decode per frame is the unavoidable cost
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) if data is not None and len(data) else None
        if img is not None and prev is not None and prev.shape == img.shape:
            flow = cv2.calcOpticalFlowFarneback(prev, img, None, 0.5, 2, 9, 3, 5, 1.1, 0)
            out[k] = float(np.median(np.linalg.norm(flow, axis=2)))
        prev = img
    return out


def pose_track(t_ms: np.ndarray, position: np.ndarray, velocity: np.ndarray | None) -> np.ndarray:
    """(N, 3) m: the T265's path, integrated from its reported velocity (trapezoids over
    the stamps, ms) when it has one, else its position. The VIO reports a smooth
    velocity from its filter, while its position carries ~0.5 mm of white noise per
    sample (more in low-confidence bursts): as much as the hand moves in 2-3 ms. The
    track's slow drift (the velocity's noise, integrated) is negligible over the ~1 s
    the knees and the camera lag are fitted in. The velocity is taken as time-aligned
    with the position (the simulated T265's is the exact derivative of its noise-free pose
    estimate; a real T265's filtered velocity has noise and lag of its own, so it should be
    checked against its position once).

    Args:
        t_ms: (N,) stamps, ms, increasing; position: (N, 3) m; velocity: (N, 3) m/s or None.
    """
    if velocity is None or velocity.shape != position.shape or not np.all(np.isfinite(velocity)):
        return position
    dt_s = np.diff(t_ms)[:, None] / 1e3
    return np.concatenate([position[:1], position[0] + np.cumsum((velocity[1:] + velocity[:-1]) / 2 * dt_s, axis=0)])


_POSE_GAP_MS = STREAMS["pose"].period_ns / 1e6
"""A velocity at a T265 sample spans its neighbours (+/- one period), so the track's
samples within one period of a stop are smoothed across it: the pose knee is fitted on
the samples at least this far (ms) from it, where the track follows the motion."""


def _lag_sse(t_cam: np.ndarray, motion: np.ndarray, frames: np.ndarray, t_pose: np.ndarray, track: np.ndarray,
             lags: np.ndarray) -> np.ndarray:
    """(L,) residual sum of squares of ``motion[k] ~ a + b |track(t_k - lag) - track(t_{k-1} - lag)|``
    over ``frames``, per lag of ``lags`` (ms); inf where the fit has b <= 0 (the image
    would move less the more the hand does)."""
    y = motion[frames]
    out = np.full(lags.size, np.inf)
    for i, lag in enumerate(lags):
        ends = [np.stack([np.interp(t_cam[f] - lag, t_pose, track[:, j]) for j in range(3)], axis=-1)
                for f in (frames, frames - 1)]
        d = np.linalg.norm(ends[0] - ends[1], axis=1)
        X = np.stack([np.ones_like(d), d], axis=1)
        beta = np.linalg.lstsq(X, y, rcond=None)[0]
        if beta[1] > 0:
            out[i] = float(((X @ beta - y) ** 2).sum())
    return out


def camera_lag(t_cam: np.ndarray, motion: np.ndarray, t_pose: np.ndarray, track: np.ndarray, knee_ms: float,
               cfg: CalibrationConfig) -> float | None:
    """How far the camera's frames lag the pose's samples of the same instants (ms), at
    one wrist stop whose pose knee is at ``knee_ms``.

    A frame is a snapshot: the image motion from frame k-1 to frame k is the camera's
    displacement between the two instants, which the T265 on the same hand measured.
    So ``motion`` (:func:`image_motion`) is regressed on the displacement of ``track``
    (:func:`pose_track`) between the frames' stamps shifted by a candidate lag (a scale
    per stop, for the mat's distance, and an offset, the flow's noise floor), and the lag
    with the least residual wins: 1 ms steps over +/- ``max_latency_ms``, then 0.1 ms.
    Every frame interval of the stop's whole movement (the lift, the steady descent, the
    landing, the rise back; ``camera_fit_before_ms`` / ``camera_fit_after_ms`` around the
    knee) contributes, and the intervals cut by a start or a stop place it within the
    16.7 ms frame.

    Args:
        t_cam: (M,) frame stamps, ms (de-jittered host clock); motion: (M,) px, NaN where
            unknown; t_pose: (N,) pose stamps, ms (same clock); track: (N, 3) m.
    Returns:
        the lag (camera stamp minus pose stamp of the same instant, ms), or None when the
        image motion does not follow the hand's (fewer than 10 frames, or the
        displacement explains less than ``camera_min_r2`` of the motion's variance) or
        the best lag lies at the edge of the search (it may lie beyond it).
    """
    lags = np.arange(-cfg.max_latency_ms, cfg.max_latency_ms + 0.5, 1.0)
    best = None
    for centre in (0.0, None):  # the window around the knee, then around the knee shifted by the coarse lag
        shift = centre if centre is not None else best
        frames = np.flatnonzero((t_cam >= knee_ms + shift - cfg.camera_fit_before_ms)
                                & (t_cam <= knee_ms + shift + cfg.camera_fit_after_ms))
        frames = frames[(frames > 0) & np.isfinite(motion[frames])]
        frames = frames[(t_cam[frames - 1] - lags.max() >= t_pose[0]) & (t_cam[frames] - lags.min() <= t_pose[-1])]
        if frames.size < 10:
            return None
        if centre is None:
            lags = np.arange(best - 2.0, best + 2.05, 0.1)
        sse = _lag_sse(t_cam, motion, frames, t_pose, track, lags)
        if not np.isfinite(sse).any():
            return None
        best = float(lags[int(np.argmin(sse))])
        if centre is not None and abs(best) >= cfg.max_latency_ms - 1.0:
            return None  # at the search's edge: the true lag may lie beyond it
    y = motion[frames]
    if 1.0 - float(sse.min()) / max(float(((y - y.mean()) ** 2).sum()), 1e-12) < cfg.camera_min_r2:
        return None
    return best


# --------------------------------------------------------------------------- events
@dataclass
class Event:
    """One landing of the hand: its kind ("tap" / "stop"), the finger (taps), and the
    knee time of every stream that saw it (ms on the de-jittered host clock, relative
    to the episode's first tactile stamp)."""

    kind: str
    finger: str
    knees_ms: dict[str, float]


def _stamps(episode: Episode) -> dict[str, np.ndarray]:
    from dexvitac_lib.process.sync import fit_clock

    return {s: fit_clock(a.host_ns, a.device_ns, STREAMS[s].period_ns)
            for s, a in episode.streams.items() if s in STREAMS and len(a)}


def drift_ppm(episode: Episode) -> dict[str, tuple[float, float]]:
    """Per stream with device stamps: how fast its device clock runs against the host
    clock, ppm (+ = fast), from the slope a of the clock line host = a * device + b
    (drift = 1/a - 1), and its standard error (ppm; host jitter over a short recording
    leaves a few ppm).

    Returns: stream -> (drift ppm, standard error ppm).
    """
    out = {}
    for s, a in episode.streams.items():
        if s in STREAMS and a.device_ns is not None and len(a) >= 10:
            dev = (np.asarray(a.device_ns, np.int64) - int(a.device_ns[0])).astype(np.float64)
            host = (np.asarray(a.host_ns, np.int64) - int(a.host_ns[0])).astype(np.float64)
            if np.ptp(dev) > 0:
                (slope, _), cov = np.polyfit(dev, host, 1, cov=True)
                out[s] = (round(float((1.0 / slope - 1.0) * 1e6), 3), round(float(np.sqrt(cov[0, 0]) * 1e6), 3))
    return out


def landings(per_pad: np.ndarray, quiet_n: int, hold_n: int, onset_n: float, merge_n: int = 3
             ) -> list[tuple[int, np.ndarray]]:
    """The landings in a tactile recording: per pad, a rise by ``onset_n`` above the level
    of a quiet spell of ``quiet_n`` frames that stays above half of it for the next
    ``hold_n`` frames (a tap or a landing hand rests; a ghost touch - a spurious blob of
    up to ~1.5 N, ~50 ms - mostly does not), taken back to the first frame above that
    level's noise. Onsets of several pads within ``merge_n`` frames are one landing.

    Args:
        per_pad: (M, P) force per pad per frame, N, in time order.
    Returns:
        [(first loaded frame, (n,) indices of the pads that landed)], in time order.
    """
    found = []
    M = per_pad.shape[0]
    for p in range(per_pad.shape[1]):
        x = per_pad[:, p]
        k = quiet_n
        while k < M - hold_n:
            prev = x[k - quiet_n:k]
            base = float(np.median(prev))
            noise = 1.4826 * float(np.median(np.abs(prev - base))) + 1e-3
            if (x[k] - base > onset_n and prev.max() - base < 0.5 * onset_n + 3 * noise
                    and x[k + 1:k + 1 + hold_n].min() - base > 0.5 * onset_n):
                first = k
                while first > k - 3 and x[first - 1] - base > 4 * noise:
                    first -= 1
                found.append((first, p))
                k += quiet_n  # one landing, one onset; the pad's baseline may come back shifted
            k += 1
    found.sort()
    out: list[tuple[int, list[int]]] = []
    for first, p in found:
        if out and first - out[-1][0] <= merge_n:
            out[-1][1].append(p)
        else:
            out.append((first, [p]))
    return [(k, np.array(sorted(set(ps)))) for k, ps in out]


def find_events(episode: Episode, config: CalibrationConfig | None = None) -> tuple[list[Event], dict[str, Any]]:
    """Every landing in a calibration recording, with each stream's knee time.

    Returns:
        (events, diagnostics {"onsets": n, "reasons": [...], "onset_shapes": the pads'
        loading shape per kind, "t0_ns": the host time the knees count from}): events
        whose tactile onset could not be fitted are left out (reasons say why).
    """
    cfg = config or CalibrationConfig()
    tac = episode.streams.get(REFERENCE)
    if tac is None or len(tac) < 10 or "force" not in tac.fields:
        raise RecordingError(episode.path, "no tactile force frames: the calibration needs the tactile stream", REFERENCE)
    fitted = _stamps(episode)
    t0 = int(fitted[REFERENCE].min())
    ms = {s: (v - t0) / _MS for s, v in fitted.items()}
    order = np.argsort(ms[REFERENCE], kind="stable")
    t_tac = ms[REFERENCE][order]
    force = np.asarray(tac.fields["force"], np.float64)[order]
    per_finger = force.reshape(force.shape[0], force.shape[1], -1).sum(axis=2)  # (M, 5) N
    n_samp = (np.asarray(tac.fields["n_samples"], np.float64)[order] if "n_samples" in tac.fields
              else np.full(per_finger.shape[0], 1e3 / STREAMS[REFERENCE].rate_hz))
    seq = np.asarray(tac.fields["seq"], np.int64)[order] if "seq" in tac.fields else np.arange(per_finger.shape[0])

    quiet_n = max(1, int(round(cfg.quiet_s * STREAMS[REFERENCE].rate_hz)))
    hold_n = max(1, int(round(cfg.hold_s * STREAMS[REFERENCE].rate_hz)))
    onsets = landings(per_finger, quiet_n, hold_n, cfg.onset_n)
    reasons: list[str] = []
    events: list[Event] = []
    onset_by_event: list[tuple[np.ndarray, np.ndarray]] = []
    pose = episode.streams.get("pose")
    glove = episode.streams.get("glove")
    cam = episode.streams.get("camera")
    cam_motion = None
    if cam is not None and "camera" in ms and "jpeg" in cam.fields and len(cam) > 10:
        co = np.argsort(ms["camera"], kind="stable")
        cam_motion = (ms["camera"][co], image_motion(np.asarray(cam.fields["jpeg"], object)[co]))
    if pose is not None and "pose" in ms:
        po = np.argsort(ms["pose"], kind="stable")
        t_pose = ms["pose"][po]
        p_pos = np.asarray(pose.fields["position"], np.float64)[po]
        p_track = pose_track(t_pose, p_pos, np.asarray(pose.fields["linear_velocity"], np.float64)[po]
                             if "linear_velocity" in pose.fields else None)
    if glove is not None and "glove" in ms:
        go = np.argsort(ms["glove"], kind="stable")
        t_glove = ms["glove"][go]
        ergo = np.asarray(glove.fields["ergonomics"], np.float64)[go]

    stop_window = (cfg.stop_fit_before_ms, cfg.stop_fit_after_ms)
    stop_signals: list[tuple[int, float, np.ndarray]] = []  # (event, around, pose along its motion)
    for k, pads in onsets:
        around = float(t_tac[k])
        if k < 3 or k + 4 > per_finger.shape[0] or np.any(np.diff(seq[k - 3:k + 4]) != 1):
            reasons.append(f"landing at {around / 1e3:.2f} s: a tactile frame is lost next to it")
            continue
        if k + 6 > per_finger.shape[0]:
            continue
        rise = per_finger[k:k + 3].mean(axis=0) - per_finger[k - 3:k].mean(axis=0)
        finger = FINGERS[int(pads[np.argmax(rise[pads])])]
        kind = "tap"
        knees: dict[str, float] = {}
        if pose is not None and "pose" in ms:
            w = _window(t_pose, around - cfg.max_latency_ms - 100, around + cfg.max_latency_ms)
            if w.size > 20:  # the wrist travelled (medians: robust to T265 low-confidence noise)
                q = max(2, w.size // 8)
                travel = np.linalg.norm(np.median(p_pos[w[:q]], axis=0) - np.median(p_pos[w[-q:]], axis=0))
                kind = "stop" if travel > cfg.stop_travel_m else "tap"
        if kind == "stop" and glove is not None and "glove" in ms:
            # The wrist's travel window (wide: the pose's latency is not known yet) can
            # catch the hand rising back after the previous stop when a tap follows it
            # closely (a quick operator); the landing finger's knuckle tells: it flexes
            # in a tap and stays still in a stop.
            w = _window(t_glove, around - cfg.max_latency_ms - 100, around + cfg.max_latency_ms)
            if w.size > 10 and np.ptp(np.percentile(ergo[w, _KNUCKLE[finger]], [5, 95])) > cfg.tap_flex_deg:
                kind = "tap"
        if kind == "tap" and glove is not None and "glove" in ms:
            # deg, rises as the finger goes down; the table stops the fingertip at once
            fit = stop_knee(t_glove, ergo[:, _KNUCKLE[finger]], around, cfg, kinds=("dead", "sudden"))
            if fit is not None:
                knees["glove"] = fit[0]
        if kind == "stop":  # its knees after the loop
            w = _window(t_pose, around - cfg.max_latency_ms - 100, around + cfg.max_latency_ms)
            axis = np.linalg.svd(p_pos[w] - p_pos[w].mean(axis=0), full_matrices=False)[2][0]
            along = p_track @ axis
        # only the pads that land carry the onset: their own force is the cleaner signal
        # (every other pad adds only its noise and its ghosts; a tap loads one pad, the
        # pitched hand's stop one or two)
        landed = [FINGERS.index(finger)] if kind == "tap" else pads
        signal = per_finger[:, landed].sum(axis=1)
        # a tap's press builds up after the landing; a landing hand's impact relaxes
        fits = onset_fits(t_tac, n_samp, signal, k, settling_sign=1 if kind == "tap" else -1)
        if fits is None:
            continue
        if kind == "stop":
            stop_signals.append((len(events), around, along))
        events.append(Event(kind, finger, knees))
        onset_by_event.append(fits)
    # The knees of the wrist stops: the pose (200 Hz) with any stop model; the camera's
    # is the pose's knee plus the camera's lag behind the pose over the stop's movement
    # (a knee fitted to 60 Hz image motion alone is pulled late by the fingers, which
    # keep moving in view after the wrist stops).
    for j, around, y in stop_signals:
        fit = stop_knee(t_pose, y, around, cfg, signed=False, window=stop_window, gap_ms=_POSE_GAP_MS)
        if fit is None:
            continue
        events[j].knees_ms["pose"] = fit[0]
        if cam_motion is not None:
            lag = camera_lag(cam_motion[0], cam_motion[1], t_pose, p_track, fit[0], cfg)
            if lag is not None:
                events[j].knees_ms["camera"] = fit[0] + lag
    # The pads' loading shape is shared by all landings of a kind: picked by the summed
    # residual. A frame mean cannot tell a landing's instant from its shape within the
    # frame; for a tap (the press builds up) the signs settle it, for a wrist stop the
    # braking does: the impact relaxes as the hand is braked (the braking force is the
    # hand's deceleration), so its time constant is BRAKING_MS.
    shapes = {}
    for kind in ("tap", "stop"):
        idx = [i for i, e in enumerate(events) if e.kind == kind]
        if idx:
            sse = sum(onset_by_event[i][1] for i in idx)
            if kind == "stop":
                sse = np.where([t == BRAKING_MS for _, t in ONSET_SHAPES], sse, np.inf)
            j = int(np.argmin(sse))
            shapes[kind] = {"ramp_ms": float(ONSET_SHAPES[j][0]), "tau_ms": float(ONSET_SHAPES[j][1])}
            for i in idx:
                events[i].knees_ms[REFERENCE] = float(onset_by_event[i][0][j])
    return events, {"onsets": len(onsets), "reasons": reasons, "onset_shapes": shapes, "t0_ns": t0}


# --------------------------------------------------------------------------- estimate
def _bootstrap_median(x: np.ndarray, cfg: CalibrationConfig) -> tuple[float, float]:
    rng = np.random.default_rng(cfg.seed)
    med = np.median(x[rng.integers(0, x.size, (cfg.bootstrap, x.size))], axis=1)
    a = (1.0 - cfg.ci) / 2
    return float(np.quantile(med, a)), float(np.quantile(med, 1.0 - a))


def estimate(episodes: Sequence[Episode], config: CalibrationConfig | None = None) -> dict[str, Any]:
    """Latency of each stream relative to tactile from one or more calibration recordings.

    Args:
        episodes: calibration recordings of one rig (their events are pooled).
    Returns:
        the ``rig_calibration.json`` document (see the module doc).
    Raises:
        CalibrationError: no landings at all, or a stream with too few / too
            inconsistent events (the message names the stream and the counts).
    """
    cfg = config or CalibrationConfig()
    events: list[Event] = []
    reasons: list[str] = []
    drift: dict[str, list[tuple[float, float]]] = {}
    present: set[str] = set()
    for ep in episodes:
        ev, diag = find_events(ep, cfg)
        events += ev
        reasons += diag["reasons"]
        present |= {s for s in CALIBRATED if s in ep.streams and len(ep.streams[s])}
        for s, v in drift_ppm(ep).items():
            drift.setdefault(s, []).append(v)
    where = ", ".join(str(ep.path) for ep in episodes)
    if not events:
        raise CalibrationError(f"{where}: no landings found (no pad's force rose by "
                               f"{cfg.onset_n} N after a quiet spell and stayed): not a calibration routine")
    streams: dict[str, Any] = {}
    latency_ns = {REFERENCE: 0}
    problems = []
    for s in CALIBRATED:
        if s not in present:
            continue
        # The camera's knees are far less noisy than a wrist stop's tactile onset (its
        # frames all see the same stop, ~0.2 ms apart), so it is chained through the pose:
        # its lag behind the pose at the same stop, plus the pose's latency.
        via_pose = s == "camera" and "pose" in streams
        ref = "pose" if via_pose else REFERENCE
        shift = streams["pose"]["latency_ms"] if via_pose else 0.0
        lags = np.array([e.knees_ms[s] - e.knees_ms[ref] + shift for e in events if s in e.knees_ms and ref in e.knees_ms])
        kind = "taps" if s == "glove" else "wrist stops"
        n_kind = sum(e.kind == ("tap" if s == "glove" else "stop") for e in events)
        if lags.size < cfg.min_events:
            problems.append(f"{s}: {lags.size} usable events in {n_kind} {kind} (need >= {cfg.min_events})")
            continue
        med = float(np.median(lags))
        lo, hi = _bootstrap_median(lags, cfg)
        if via_pose:  # the pose's own uncertainty adds
            lo, hi = lo + streams["pose"]["ci_ms"][0] - shift, hi + streams["pose"]["ci_ms"][1] - shift
        mad = float(1.4826 * np.median(np.abs(lags - med)))
        if hi - lo > cfg.max_ci_ms:
            problems.append(f"{s}: events too inconsistent ({cfg.ci:.0%} interval {lo:.1f}..{hi:.1f} ms, "
                            f"wider than {cfg.max_ci_ms} ms, from {lags.size} events)")
            continue
        latency_ns[s] = int(round(med * _MS))
        streams[s] = {"latency_ms": round(med, 3), "ci_ms": [round(lo, 3), round(hi, 3)], "n_events": int(lags.size),
                      "mad_ms": round(mad, 3), "events_ms": [round(float(v), 3) for v in lags], "via": ref}
    if problems:
        raise CalibrationError(f"{where}: calibration refused - " + "; ".join(problems)
                               + f" ({len(events)} landings found: {sum(e.kind == 'tap' for e in events)} taps, "
                                 f"{sum(e.kind == 'stop' for e in events)} wrist stops)")
    return {
        "format": FORMAT,
        "reference": REFERENCE,
        "latency_ns": latency_ns,
        "streams": streams,
        "drift_ppm": {s: round(float(np.median([d for d, _ in v])), 3) for s, v in drift.items()},
        "drift_se_ppm": {s: round(float(np.median([e for _, e in v])), 3) for s, v in drift.items()},
        "events": {"taps": sum(e.kind == "tap" for e in events), "wrist_stops": sum(e.kind == "stop" for e in events),
                   "skipped": reasons},
        "sources": [str(ep.path) for ep in episodes],
        "config": asdict(cfg),
    }


def calibration_episodes(path: str | Path) -> list[Path]:
    """The calibration recordings at ``path``: an episode bag directory, or every
    episode of task "calibration" in a session folder (every episode if none is)."""
    from dexvitac_lib.io.session import load_session

    path = Path(path)
    if not (path / "session.json").exists():
        return [path]
    sess = load_session(path)
    recs = [r for r in sess.episodes if r.task == "calibration"] or list(sess.episodes)
    if not recs:
        raise RecordingError(path, "session has no episodes")
    return [sess.episode_dir(r) for r in recs]


def calibrate(path: str | Path, out: str | Path | None = None, config: CalibrationConfig | None = None
              ) -> dict[str, Any]:
    """Estimate the rig's latencies from the calibration recording(s) at ``path`` and,
    with ``out``, write them there (``rig_calibration.json``). Returns the document."""
    from dexvitac_lib.io.bag import read_episode

    doc = estimate([read_episode(d) for d in calibration_episodes(path)], config)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


def true_latencies(bag_dir: str | Path) -> dict[str, int] | None:
    """A simulated episode's true latencies relative to tactile (ns), from its
    ``sim_episode.json``; None for a real recording."""
    side = Path(bag_dir) / "sim_episode.json"
    if not side.exists():
        return None
    clocks = json.loads(side.read_text())["clocks"]
    ref = clocks[REFERENCE]["latency_ns"]
    return {s: int(c["latency_ns"] - ref) for s, c in clocks.items()}


def format_calibration(doc: dict[str, Any]) -> str:
    """A few lines: per stream the latency, its interval and the events it rests on."""
    lines = [f"latency relative to tactile ({doc['events']['taps']} taps, {doc['events']['wrist_stops']} wrist stops):"]
    for s, st in doc["streams"].items():
        lo, hi = st["ci_ms"]
        lines.append(f"  {s:7s} {st['latency_ms']:8.2f} ms  [{lo:.2f}, {hi:.2f}]  from {st['n_events']} events")
    if doc["drift_ppm"]:
        lines.append("clock drift vs host (ppm): " + ", ".join(f"{s} {v:+.1f}" for s, v in doc["drift_ppm"].items()))
    return "\n".join(lines)


def compare_alignment(bag_dir: str | Path, latency_ns: dict[str, int]):
    """Alignment error of one (held-out, simulated) episode against its ground truth,
    without and with a rig calibration.

    Methods: ``paper`` (the paper's rule on host stamps), ``paper+calibration`` (the
    rule on stamps minus the calibrated latencies) and ``offset+calibration`` (clock-line
    de-jittered stamps minus the calibrated latencies, nearest match).

    Returns:
        (table: one row per method x stream with mean / p95 / max |error| ms and
        unmatched anchors, {method: {stream: (N,) signed errors ms}} for histograms).
    """
    import pandas as pd

    from dexvitac_lib.process import sync
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.truth import read_truth

    ep, tr = read_episode(bag_dir), read_truth(bag_dir)
    if tr is None:
        raise RecordingError(bag_dir, "no ground truth (truth.parquet): only a simulated episode can be scored")
    cfg = sync.SyncConfig(latency_ns=dict(latency_ns))
    results = {"paper": sync.align(ep, "paper", truth=tr), "paper+calibration": sync.align(ep, "paper", cfg, tr),
               "offset+calibration": sync.align(ep, "offset", cfg, tr)}
    rows, errors = [], {}
    for name, res in results.items():
        errors[name] = {s: e / 1e6 for s, e in sync.match_errors(res, ep, tr).items()}
        for s in sync.MATCHED:
            st = res.report["streams"][s]
            e = st.get("abs_error_ms")
            if e:
                rows.append({"method": name, "stream": s, "mean_ms": e["mean"], "p95_ms": e["p95"], "max_ms": e["max"],
                             "unmatched": st["unmatched"]})
    return pd.DataFrame(rows).set_index(["method", "stream"]), errors
