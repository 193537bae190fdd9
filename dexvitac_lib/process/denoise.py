"""Tactile denoising: soft threshold on a dynamic no-load baseline (paper Eq. 4).

    T_clean = max(0, T_raw - T_bias - eps)

* ``T_bias`` (per taxel) is a *dynamic* baseline: initialised as the median of the first
  ``init_frames`` frames (the hand starts free), then tracked at two levels: per pad, a
  common-mode offset (thermal drift moves a whole pad) from the clipped mean residual of
  its free taxels, followed even during contact; per taxel, an alpha-beta filter (level and
  drift rate; time constant ``tau_s``) updated only where the taxel is unloaded, so it
  follows slow drift - without the lag of a moving average - but not contact. A taxel
  is loaded when its residual exceeds ``on_sigma`` noise sigmas, and stays loaded until
  it falls below ``off_sigma`` (hysteresis). The baseline is frozen on loaded taxels and on their 8 neighbours,
  because the weak rim of a contact lies below the thresholds and would otherwise leak
  into the baseline. (Freezing whole pads instead is fragile: drift accumulating on a
  frozen pad pushes quiet taxels over the threshold, which keeps the pad frozen.) A
  taxel loaded for ``max_isolated_s`` without a loaded neighbour is re-zeroed: a touch
  covers several ~1 mm taxels, a lone one is drift or a ghost touch.
* ``eps`` (per taxel) = ``k_sigma`` x the taxel's noise sigma (RMS of the initial
  frames' residuals, outliers excluded; at least ``sigma_floor_n``).
* The ``static`` variant keeps the initial baseline for the whole episode.
* Optional, beyond Eq. 4: ``min_active_s`` zeroes activity shorter than that (brief
  ghost touches); off by default.

Measured on 5 simulated-rig episodes (H3's pad model): ghost-touch false-positive rate
(active taxel readings where the truth has no force) raw 100 %, static 0.35-16 %,
dynamic 0.01-0.39 %; contact-taxel recall (truth >= 0.05 N) 100 % for both; pads
without contact lit in 1.4-3.8 % of frames (dynamic) vs 7-66 % (static), 0-1.8 % with
``min_active_s=0.1`` at >= 99 % recall. Limit: on synthetic ramps the tracker holds to
0.006 N/s of drift per taxel; at 0.02 N/s it loses the baseline within seconds.

NaN readings (a broken taxel, a corrupt frame) give 0 N, leave the baseline untouched and
are flagged in ``nan_mask``. The output is float32, never negative, never NaN.

Files (:func:`denoise_aligned_dir`): ``DIR/<episode_id>/denoised.npz`` with
    ``force``        (N,5,8,16) float32 N, the clean frames in anchor order;
    ``baseline``     (M,5,8,16) float32 N, the baseline used at frames ``baseline_index``
                     (every ``BASELINE_STRIDE``-th frame: it moves slowly, and per-frame
                     copies would triple the file);
    ``baseline_index`` (M,) int64 frame positions of ``baseline``;
    ``eps``          (5,8,16) float32 N, the per-taxel tolerance;
    ``sigma``        (5,8,16) float32 N, the per-taxel noise sigma;
    ``nan_mask``     (N,5,8,16) bool, NaN inputs (output 0 there);
    ``tactile_index`` (N,) int64 tactile message positions (from aligned.parquet);
    ``t_anchor_ns``  (N,) int64 anchor times;
and ``DIR/<episode_id>/denoise_report.json``: config, NaN count and, with tactile ground
truth, :func:`metrics` for ``raw``, ``static`` and ``dynamic``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.parallel import Executor, map_episodes
from dexvitac_lib.reports import StageReport
from dexvitac_lib.safety import check_disjoint
from dexvitac_lib.io.streams import NEWTONS_PER_COUNT, TACTILE_FRAME_HZ, TACTILE_SHAPE
from dexvitac_lib.process import aligned

DENOISED_FILE = "denoised.npz"
DENOISE_REPORT_FILE = "denoise_report.json"
VARIANTS = ("dynamic", "static")
BASELINE_STRIDE = 30
"""Frames between the stored baseline snapshots (0.5 s at 60 Hz)."""


@dataclass(frozen=True)
class DenoiseConfig:
    """Denoising settings (forces in N, times in s).

    Attributes:
        k_sigma: eps = k_sigma * noise sigma, per taxel. 4: with 128 taxels a pad, a
            Gaussian noise floor then lights a quiet pad in < 1 % of frames (3: ~16 %).
        init_frames: frames used for the initial baseline and noise estimate.
        tau_s: time constant of the baseline's moving average on unloaded frames.
        on_sigma / off_sigma: hysteresis thresholds (in sigmas) of the loaded state.
        sigma_floor_n: smallest noise sigma (one ADC count over sqrt(12) by default).
        tau_common_s: time constant of each pad's common-mode offset.
        min_active_s: beyond Eq. 4 (0 = off): a taxel active for less than this is
            zeroed (ghost touches are brief; touches last longer). Offline only: it
            looks ahead.
        max_isolated_s: a taxel loaded this long with no loaded neighbour is re-zeroed
            (a touch covers several ~1 mm taxels; a lone one is drift or a ghost).
        frame_hz: frame rate of the input.
    """

    k_sigma: float = 4.0
    init_frames: int = 30
    tau_s: float = 2.0
    on_sigma: float = 4.0
    off_sigma: float = 2.0
    sigma_floor_n: float = NEWTONS_PER_COUNT / np.sqrt(12.0)
    max_isolated_s: float = 3.0
    min_active_s: float = 0.0
    tau_common_s: float = 0.25
    frame_hz: float = TACTILE_FRAME_HZ

    def __post_init__(self) -> None:
        if self.k_sigma < 0 or self.init_frames < 1 or self.frame_hz <= 0 or self.tau_s <= 0 or self.tau_common_s <= 0:
            raise ConfigError("DenoiseConfig: k_sigma >= 0, init_frames >= 1, frame_hz, tau_s, tau_common_s > 0 required")
        if not 0 <= self.off_sigma <= self.on_sigma:
            raise ConfigError(f"DenoiseConfig: need 0 <= off_sigma ({self.off_sigma}) <= on_sigma ({self.on_sigma})")
        if self.min_active_s < 0:
            raise ConfigError("DenoiseConfig: min_active_s must be >= 0")
        if self.sigma_floor_n <= 0 or self.max_isolated_s <= 0:
            raise ConfigError("DenoiseConfig: sigma_floor_n and max_isolated_s must be positive")


@dataclass
class DenoiseResult:
    """Output of :func:`denoise_episode` (shapes: N frames x TACTILE_SHAPE).

    Attributes: force (N,5,8,16) float32 clean N; baseline (N,5,8,16) float32;
    eps, sigma (5,8,16) float32; nan_mask (N,5,8,16) bool; variant.
    """

    force: np.ndarray
    baseline: np.ndarray
    eps: np.ndarray
    sigma: np.ndarray
    nan_mask: np.ndarray
    variant: str


def _initial(raw: np.ndarray, cfg: DenoiseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Initial baseline (median) and noise sigma per taxel, NaN-aware.

    sigma is the standard deviation of the residuals within 4 robust scales of the
    median (a ghost spike in the window must not inflate it); the robust scale is
    1.4826 MAD plus one ADC count, because on 12-bit readings the MAD of a quiet taxel
    is often 0 counts and would call every count of noise a touch."""
    import warnings

    head = raw[: cfg.init_frames]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN taxels, 1-frame windows
        base = np.nanmedian(head, axis=0)
        dev = head - base
        scale = 1.4826 * np.nanmedian(np.abs(dev), axis=0) + NEWTONS_PER_COUNT
        inlier = np.where(np.abs(dev) <= 4.0 * scale, dev, np.nan)
        sigma = np.sqrt(np.nanmean(inlier**2, axis=0))
    base = np.where(np.isfinite(base), base, 0.0)
    sigma = np.where(np.isfinite(sigma), np.maximum(sigma, cfg.sigma_floor_n), cfg.sigma_floor_n)
    return base, sigma


def _neighbour_table() -> np.ndarray:
    """(640, 8) flat indices of each taxel's 8 neighbours within its pad; 640 (a
    sentinel, always False) where the neighbour falls off the pad."""
    f, r, c = np.indices(TACTILE_SHAPE).reshape(3, -1)
    table = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                rr, cc = r + dr, c + dc
                inside = (rr >= 0) & (rr < TACTILE_SHAPE[1]) & (cc >= 0) & (cc < TACTILE_SHAPE[2])
                flat = np.ravel_multi_index((f, np.clip(rr, 0, TACTILE_SHAPE[1] - 1), np.clip(cc, 0, TACTILE_SHAPE[2] - 1)), TACTILE_SHAPE)
                table.append(np.where(inside, flat, np.prod(TACTILE_SHAPE)))
    return np.stack(table, axis=1)


_NEIGHBOURS = _neighbour_table()


def _neighbour_any(mask: np.ndarray) -> np.ndarray:
    """(5,8,16) bool: any of the 8 neighbours (within the same pad) is set."""
    ext = np.append(mask.reshape(-1), False)
    return ext[_NEIGHBOURS].any(axis=1).reshape(TACTILE_SHAPE)


_PAD_OF = np.repeat(np.arange(TACTILE_SHAPE[0]), TACTILE_SHAPE[1] * TACTILE_SHAPE[2])


class _Tracker:
    """The dynamic baseline of flat (640,) taxels, one frame at a time (see module doc).

    Per pad, a common-mode offset (the pad's temperature moves all its taxels): the
    clipped mean residual of its free taxels, followed with time constant tau_common_s;
    it goes on during contacts, which cover a minority of the pad. Per taxel, an
    alpha-beta tracker of level and drift rate (critically damped, Benedict-Bordner
    gains): a linear drift is followed without lag; a frozen taxel goes on at its rate.
    Offline (:func:`denoise_episode`) and online (:class:`StreamingDenoiser`) denoising
    share this one recursion, so their outputs are identical.
    """

    def __init__(self, base: np.ndarray, sigma: np.ndarray, cfg: DenoiseConfig):
        k = base.size
        self.alpha = 1.0 - np.exp(-1.0 / (cfg.tau_s * cfg.frame_hz))
        self.beta = self.alpha**2 / (2.0 - self.alpha)
        self.alpha_c = 1.0 - np.exp(-1.0 / (cfg.tau_common_s * cfg.frame_hz))
        self.min_free = k // TACTILE_SHAPE[0] // 4
        self.on, self.off, self.clip = cfg.on_sigma * sigma, cfg.off_sigma * sigma, 3.0 * sigma
        self.max_iso = max(int(round(cfg.max_isolated_s * cfg.frame_hz)), 1)
        self.loaded = np.zeros(k, bool)
        self._nobody = np.zeros(k, bool)  # never written in place
        self.near = self._nobody
        self.iso = np.zeros(k, np.int64)
        self.b, self.v = base.astype(np.float64).copy(), np.zeros(k)

    def step(self, raw: np.ndarray, nan: np.ndarray, frame_has_nan: bool) -> np.ndarray:
        """The baseline (640,) for one raw frame (640,) with its NaN mask."""
        pads = TACTILE_SHAPE[0]
        ok = ~nan if frame_has_nan else None
        bp = self.b + self.v
        e = raw - bp
        free = ~(self.loaded | self.near)
        if ok is not None:
            e[~ok] = 0.0
            free &= ok
        # clipped mean: a ghost or the rim of a touch must not drag the pad along
        count = free.reshape(pads, -1).sum(axis=1)
        cm = (np.clip(e, -self.clip, self.clip) * free).reshape(pads, -1).sum(axis=1) / np.maximum(count, 1)
        shift = (self.alpha_c * cm * (count >= self.min_free))[_PAD_OF]
        bp += shift
        e -= shift
        loaded = (e > self.on) | (self.loaded & (e > self.off))
        if ok is not None:
            e[~ok] = 0.0
            loaded &= ok
        near = _neighbour_any(loaded.reshape(TACTILE_SHAPE)).reshape(-1) if loaded.any() else self._nobody
        # a lone taxel loaded for long is drift or a ghost, not a touch: re-zero it
        self.iso = (self.iso + 1) * (loaded & ~near)
        snap = self.iso > self.max_iso
        if snap.any():
            self.v[snap] += e[snap] / self.max_iso  # the residual built up while frozen: the missed rate
            bp[snap] = raw[snap]
            e[snap] = 0.0
            loaded &= ~snap
            self.iso[snap] = 0
        out = bp.copy()
        upd = ~(loaded | near)
        if ok is not None:
            upd &= ok
        ae = e * upd
        self.b = bp + self.alpha * ae
        self.v += self.beta * ae
        self.loaded, self.near = loaded, near
        return out


def _track(raw: np.ndarray, nan: np.ndarray, base: np.ndarray, sigma: np.ndarray, cfg: DenoiseConfig) -> np.ndarray:
    """The dynamic baseline of (N, 640) flat taxel frames (:class:`_Tracker` over time)."""
    tracker = _Tracker(base, sigma, cfg)
    frame_has_nan = nan.any(axis=1)
    out = np.empty(raw.shape)
    for t in range(raw.shape[0]):  # a recursion over time; vectorised over the 640 taxels
        out[t] = tracker.step(raw[t], nan[t], bool(frame_has_nan[t]))
    return out


def _short_runs(active: np.ndarray, min_len: int) -> np.ndarray:
    """(N, K) bool: the frames of each column's True runs shorter than ``min_len``."""
    n, k = active.shape
    col = np.concatenate([active.T, np.zeros((k, 1), bool)], axis=1).reshape(-1)  # a False between columns
    d = np.diff(np.concatenate([[False], col]).astype(np.int8))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    short = (ends - starts) < min_len
    mark = np.zeros(col.size + 1, np.int64)
    np.add.at(mark, starts[short], 1)
    np.add.at(mark, ends[short], -1)
    return (np.cumsum(mark[:-1]) > 0).reshape(k, n + 1)[:, :n].T


def denoise_episode(force: np.ndarray, config: DenoiseConfig | None = None, variant: str = "dynamic") -> DenoiseResult:
    """Denoise one episode's tactile frames with Eq. 4.

    Args:
        force: (N,5,8,16) raw force frames (N), in time order; NaN allowed.
        config: settings; variant: "dynamic" (moving baseline) or "static".
    Returns:
        DenoiseResult (see class doc); ``force`` never negative or NaN.
    """
    cfg = config or DenoiseConfig()
    if variant not in VARIANTS:
        raise ConfigError(f"unknown denoising variant '{variant}' (choose from {VARIANTS})")
    raw = np.asarray(force, np.float64)
    if raw.ndim != 4 or raw.shape[1:] != TACTILE_SHAPE:
        raise ValueError(f"expected tactile frames of shape (N, {TACTILE_SHAPE}), got {raw.shape}")
    n = raw.shape[0]
    nan_mask = ~np.isfinite(raw)
    if n == 0:
        z = np.zeros((0, *TACTILE_SHAPE), np.float32)
        s = np.full(TACTILE_SHAPE, cfg.sigma_floor_n, np.float32)
        return DenoiseResult(z, z.copy(), cfg.k_sigma * s, s, nan_mask, variant)
    base, sigma = _initial(raw, cfg)
    eps = cfg.k_sigma * sigma
    baseline = np.empty_like(raw)
    if variant == "static":
        baseline[:] = base
    else:
        baseline[:] = _track(raw.reshape(n, -1), nan_mask.reshape(n, -1), base.reshape(-1),
                             sigma.reshape(-1), cfg).reshape(raw.shape)
    clean = np.maximum(0.0, np.where(nan_mask, 0.0, raw - baseline - eps))
    min_run = int(round(cfg.min_active_s * cfg.frame_hz))
    if min_run > 1:
        clean[_short_runs(clean.reshape(n, -1) > 0, min_run).reshape(clean.shape)] = 0.0
    return DenoiseResult(clean.astype(np.float32), baseline.astype(np.float32), eps.astype(np.float32),
                         sigma.astype(np.float32), nan_mask, variant)


class StreamingDenoiser:
    """Eq. 4 online, frame by frame, with the offline parameters: its output equals
    :func:`denoise_episode` (``min_active_s`` must be 0: that option looks ahead).

    The initial baseline and noise sigma need ``init_frames`` frames (the hand starts
    free, as a real system tares its sensors at start-up), so :meth:`push` returns no
    frame until then, all of them at once when the window is full, and one per frame
    afterwards. :meth:`flush` denoises a window left incomplete (a short episode).

    Args:
        config: the offline settings (DenoiseConfig); variant: "dynamic" or "static".
    """

    def __init__(self, config: DenoiseConfig | None = None, variant: str = "dynamic"):
        self.cfg = config or DenoiseConfig()
        if variant not in VARIANTS:
            raise ConfigError(f"unknown denoising variant '{variant}' (choose from {VARIANTS})")
        if self.cfg.min_active_s > 0:
            raise ConfigError("StreamingDenoiser: min_active_s > 0 needs future frames; use denoise_episode")
        self.variant = variant
        self._head: list[np.ndarray] = []
        self._tracker: _Tracker | None = None
        self.base = self.sigma = self.eps = None
        self.frames = 0

    @property
    def ready(self) -> bool:
        """True once the initial window is in (each push then returns its own frame)."""
        return self.eps is not None

    def _start(self) -> np.ndarray:
        head = np.stack(self._head)
        self._head = []
        base, sigma = _initial(head, self.cfg)
        self.base, self.sigma, self.eps = base, sigma, self.cfg.k_sigma * sigma
        self._tracker = _Tracker(base.reshape(-1), sigma.reshape(-1), self.cfg)
        return np.concatenate([self._clean(f) for f in head])

    def _clean(self, raw: np.ndarray) -> np.ndarray:
        nan = ~np.isfinite(raw)
        if self.variant == "static":
            base = self.base
        else:
            base = self._tracker.step(raw.reshape(-1), nan.reshape(-1), bool(nan.any())).reshape(TACTILE_SHAPE)
        return np.maximum(0.0, np.where(nan, 0.0, raw - base - self.eps)).astype(np.float32)[None]

    def push(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame (5,8,16) N -> the frames cleaned by it, (k,5,8,16) float32 N
        (k = 0 while the initial window fills, init_frames when it is full, else 1)."""
        raw = np.asarray(frame, np.float64)
        if raw.shape != TACTILE_SHAPE:
            raise ValueError(f"expected a tactile frame of shape {TACTILE_SHAPE}, got {raw.shape}")
        self.frames += 1
        if self.ready:
            return self._clean(raw)
        self._head.append(raw)
        if len(self._head) < self.cfg.init_frames:
            return np.zeros((0, *TACTILE_SHAPE), np.float32)
        return self._start()

    def flush(self) -> np.ndarray:
        """The frames of an incomplete initial window, denoised on what there is."""
        if self.ready or not self._head:
            return np.zeros((0, *TACTILE_SHAPE), np.float32)
        return self._start()


def metrics(pred: np.ndarray, truth_force: np.ndarray, truth_contact: np.ndarray | None = None,
            contact_n: float = 0.05, free_n: float = 1e-4, active_n: float = 0.0) -> dict[str, float]:
    """Quality of tactile frames against the noise-free truth.

    Args:
        pred: (N,5,8,16) N (raw or denoised); truth_force: (N,5,8,16) N;
        truth_contact: (N,5) bool per-pad contact flags (for the pad-level ghost rate);
        contact_n: a taxel with truth >= this is a contact taxel; free_n: truth <= this
        is force-free; active_n: a reading > this is "active".
    Returns:
        ghost_fpr (active among force-free taxel readings), contact_recall (active among
        contact taxels), force_mae_n (mean |pred - truth| over all readings),
        contact_force_mae_n (over contact taxels), pad_total_mae_n (per pad and frame,
        |sum pred - sum truth|), ghost_pad_rate (pads without contact showing any
        active taxel; needs truth_contact).
    """
    p = np.nan_to_num(np.asarray(pred, np.float64), nan=0.0)
    t = np.asarray(truth_force, np.float64)
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and truth {t.shape} differ in shape")
    active = p > active_n
    free, contact = t <= free_n, t >= contact_n
    out = {
        "ghost_fpr": float(active[free].mean()) if free.any() else float("nan"),
        "contact_recall": float(active[contact].mean()) if contact.any() else float("nan"),
        "force_mae_n": float(np.abs(p - t).mean()),
        "contact_force_mae_n": float(np.abs(p - t)[contact].mean()) if contact.any() else float("nan"),
        "pad_total_mae_n": float(np.abs(p.sum(axis=(2, 3)) - t.sum(axis=(2, 3))).mean()),
    }
    if truth_contact is not None:
        c = np.asarray(truth_contact, bool)
        no_touch = ~c
        out["ghost_pad_rate"] = float(active.any(axis=(2, 3))[no_touch].mean()) if no_touch.any() else float("nan")
    return {k: round(v, 6) for k, v in out.items()}


def compare(raw: np.ndarray, truth_force: np.ndarray, truth_contact: np.ndarray | None = None,
            config: DenoiseConfig | None = None) -> dict[str, dict[str, float]]:
    """:func:`metrics` for the raw frames, the static and the dynamic baseline."""
    out = {"raw": metrics(raw, truth_force, truth_contact)}
    for v in VARIANTS[::-1]:
        out[v] = metrics(denoise_episode(raw, config, v).force, truth_force, truth_contact)
    return out


def denoise_aligned_dir(aligned_dir: str | Path, out_dir: str | Path, config: DenoiseConfig | None = None,
                        variant: str = "dynamic") -> dict[str, Any]:
    """Denoise one aligned episode (``aligned.parquet`` + ``sync_report.json``, whose
    ``bag_dir`` names the bag) into ``out_dir/denoised.npz`` + ``denoise_report.json``.

    Returns the report. Raises RecordingError when the bag or the aligned files are bad.
    """
    from dexvitac_lib.io import bag, truth as truth_mod

    cfg = config or DenoiseConfig()
    table, rep = aligned.read_aligned(aligned_dir)
    bag_dir = rep.get("bag_dir")
    if not bag_dir:
        raise RecordingError(Path(aligned_dir) / aligned.REPORT_FILE, "no bag_dir: cannot find the tactile frames")
    ep = bag.read_episode(bag_dir, streams=["tactile"])
    tac = ep.streams.get("tactile")
    if tac is None or "force" not in tac.fields:
        raise RecordingError(bag_dir, "no tactile force frames", stream="tactile")
    idx = table["tactile_index"].to_numpy(np.int64)
    raw = np.asarray(tac.fields["force"], np.float32)[idx]
    res = denoise_episode(raw, cfg, variant)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    keep = np.arange(0, len(idx), BASELINE_STRIDE)
    np.savez_compressed(out / DENOISED_FILE, force=res.force, baseline=res.baseline[keep], baseline_index=keep,
                        eps=res.eps, sigma=res.sigma, nan_mask=res.nan_mask, tactile_index=idx,
                        t_anchor_ns=table["t_anchor_ns"].to_numpy(np.int64))
    report: dict[str, Any] = {"episode_id": rep.get("episode_id"), "bag_dir": bag_dir, "variant": variant,
                              "config": asdict(cfg), "frames": int(len(idx)), "nan_readings": int(res.nan_mask.sum())}
    tt = truth_mod.read_tactile_truth(bag_dir)
    if tt is not None:
        report["metrics"] = compare(raw, tt["force"][idx], tt["contact"][idx], cfg)
    (out / DENOISE_REPORT_FILE).write_text(json.dumps(report, indent=2, sort_keys=True))
    return report


def _job(args: tuple) -> dict[str, Any]:
    episode_id, aligned_dir, out_dir, config, variant = args
    try:
        return {"episode_id": episode_id, "status": "denoised",
                **denoise_aligned_dir(aligned_dir, out_dir, config, variant)}
    except Exception as exc:  # reported, never dropped
        return {"episode_id": episode_id, "status": "error", "error": f"{exc.__class__.__name__}: {exc}"}


class DenoiseSummary(TypedDict):
    """The denoising stage's :class:`~dexvitac_lib.reports.StageReport` summary."""

    variant: str  # "dynamic" / "static"


def denoise_aligned(aligned_root: str | Path, out_root: str | Path, config: DenoiseConfig | None = None,
                    variant: str = "dynamic", workers: int | Executor = 2,
                    progress: bool = True) -> StageReport[DenoiseSummary]:
    """Denoise every ``aligned_root/<episode_id>/`` into ``out_root/<episode_id>/``.

    Returns the stage's :class:`~dexvitac_lib.reports.StageReport` (``details``: the
    per-episode reports / errors; ``failed``: {id: error}; ``summary``: variant) and
    writes it as ``out_root/denoise_report.json``.
    """
    root, out = Path(aligned_root), Path(out_root)
    check_disjoint([root], out, input_what="aligned folder")  # never write into what is read
    dirs = sorted(p.parent for p in root.glob("*/aligned.parquet"))
    jobs = [(d.name, str(d), str(out / d.name), config, variant) for d in dirs]
    results = map_episodes(_job, jobs, workers, "denoise", progress, inputs=lambda j: [j[1]], outputs=[out],
                           lost=lambda j, why: {"episode_id": j[0], "status": "error", "error": why})
    report = StageReport("denoise", done=[r["episode_id"] for r in results if r["status"] == "denoised"],
                         failed={r["episode_id"]: r["error"] for r in results if r["status"] == "error"},
                         summary=DenoiseSummary(variant=variant), details=results)
    out.mkdir(parents=True, exist_ok=True)
    (out / DENOISE_REPORT_FILE).write_text(report.to_json())
    return report


def read_denoised(episode_dir: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one ``denoised.npz`` (see module doc)."""
    path = Path(episode_dir) / DENOISED_FILE
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise RecordingError(path, f"denoised tactile file unreadable ({exc})") from None
