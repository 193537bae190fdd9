"""The data-quality gate: is an episode fit for training?

:func:`check_episode` inspects one :class:`~dexvitac_lib.io.streams.Episode` and returns a
:class:`EpisodeQuality` with ``passed`` and ``reasons`` (failures, each a sentence naming
the stream) plus ``warnings`` (noted, not failing) and ``stats`` (the numbers behind
them). :func:`~dexvitac_lib.process.sync.align_session` gates every episode of a session (its
``session_report.json``); failing episodes are listed with their reasons, never dropped
silently, and its ``done`` episodes are what a training export may use.

Checks, per stream (``host_ns`` stamps in bag order):
    * missing or empty stream;
    * duplicate messages (host stamp repeated - and device stamp too, where there is
      one: a FIFO burst delivers distinct samples with one receive stamp) and backward
      clock jumps (host stamp difference < 0);
    * gaps longer than ``gap_periods`` nominal periods, the estimated number of dropped
      messages (``round(gap / period) - 1`` per gap) and their fraction;
    * a stream that starts late or stops early relative to the anchor (tactile) span;
    * tactile: NaN taxels, saturated taxels (>= ``FORCE_RANGE_N`` or raw = ADC max),
      frame sequence gaps;
    * glove: NaN values and dropouts (runs where all 20 channels repeat exactly);
    * pose: T265 tracker confidence below ``min_confidence``;
    * episode too short: tactile span below one anchor period or ``min_duration_s``.

Checks of the read itself (``bag.read_episode``'s report in ``episode.metadata``), each
an explicit reason that keeps the episode out of training unless the config opts in:
    * "recovered": the bag was damaged or never closed, and was salvaged;
    * "truncated": fewer messages than the file's summary or metadata.yaml declare;
    * "index mismatch": the summary, chunk index or metadata.yaml disagree with the data.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import ADC_MAX, FORCE_RANGE_N, STREAM_NAMES, STREAMS, TACTILE_FRAME_HZ, Episode


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the gate (a value above its threshold fails the episode).

    Attributes:
        required_streams: streams an episode must contain (non-empty).
        max_duplicates: duplicate stamps tolerated per stream.
        max_backward_jumps: backward stamp steps tolerated per stream.
        gap_periods: a stamp difference above this many nominal periods is a gap.
        max_gap_s: longest gap tolerated (s) - also bounds a late start / early stop.
        max_drop_fraction: estimated dropped messages / expected messages.
        min_duration_s: shortest episode (tactile span, s); never below one anchor period.
        max_nan_fraction: NaN taxel-frames (tactile) or NaN values (glove) tolerated.
        max_saturated_fraction: saturated taxel-frames tolerated.
        min_held_samples: a glove run repeating its values this long is a dropout.
        max_dropout_fraction: glove samples inside dropouts tolerated.
        min_confidence: T265 confidence below this is "low" (0 failed .. 3 high).
        max_low_confidence_fraction: low-confidence pose samples tolerated.
        allow_recovered / allow_truncated / allow_index_mismatch: let an episode with that
            read report pass (it is then only a warning).
    """

    required_streams: tuple[str, ...] = STREAM_NAMES
    max_duplicates: int = 0
    max_backward_jumps: int = 0
    gap_periods: float = 2.5
    max_gap_s: float = 0.25
    max_drop_fraction: float = 0.05
    min_duration_s: float = 1.0
    max_nan_fraction: float = 0.0
    max_saturated_fraction: float = 0.01
    min_held_samples: int = 6
    max_dropout_fraction: float = 0.1
    min_confidence: int = 2
    max_low_confidence_fraction: float = 0.1
    allow_recovered: bool = False
    allow_truncated: bool = False
    allow_index_mismatch: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.required_streams) - set(STREAMS)
        if unknown:
            raise ConfigError(f"QualityConfig: unknown streams {sorted(unknown)}")
        if self.gap_periods <= 1 or self.max_gap_s <= 0 or self.min_duration_s < 0 or self.min_held_samples < 2:
            raise ConfigError("QualityConfig: gap_periods > 1, max_gap_s > 0, min_duration_s >= 0, min_held_samples >= 2")
        for name in ("max_drop_fraction", "max_nan_fraction", "max_saturated_fraction", "max_dropout_fraction",
                     "max_low_confidence_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"QualityConfig: {name} must lie in [0, 1]")
        if self.max_duplicates < 0 or self.max_backward_jumps < 0 or not 0 <= self.min_confidence <= 3:
            raise ConfigError("QualityConfig: counts must be >= 0 and min_confidence in 0..3")


@dataclass
class EpisodeQuality:
    """The gate's verdict on one episode.

    Attributes:
        episode: episode id or path; passed: no reason to fail;
        reasons: failures ("<stream>: what"); warnings: noted problems below threshold;
        stats: stream -> figures (counts, fractions, seconds).
    """

    episode: str
    passed: bool
    reasons: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    stats: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def estimated_drops(stamps_ns: np.ndarray, period_ns: float) -> int:
    """Messages estimated lost: the nominal count over the stamp span minus the messages
    (unlike summing rounded gaps, unbiased under jitter)."""
    if len(stamps_ns) < 2:
        return 0
    span = float(np.max(stamps_ns) - np.min(stamps_ns))
    return max(0, int(round(span / period_ns)) + 1 - len(stamps_ns))


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and lengths of the True runs of a 1-D bool mask."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return starts, ends - starts


def _timing(name: str, host: np.ndarray, device: np.ndarray | None, span: tuple[int, int] | None,
            cfg: QualityConfig, fail: list[str], warn: list[str]) -> dict[str, Any]:
    """Stamp checks of one stream; appends failures/warnings; returns its figures."""
    period = STREAMS[name].period_ns
    d = np.diff(host)
    same = d == 0
    if device is not None and len(device) == len(host):
        # equal receive stamps with distinct device stamps are two samples delivered in
        # one burst (FIFO transport), not a duplicated message
        same &= np.diff(np.asarray(device, np.int64)) == 0
    dup, back = int(same.sum()), int((d < 0).sum())
    st: dict[str, Any] = {"messages": int(host.size), "duplicates": dup, "backward_jumps": back}
    if dup > cfg.max_duplicates:
        fail.append(f"{name}: {dup} duplicate stamps")
    if back > cfg.max_backward_jumps:
        fail.append(f"{name}: clock went backwards {back} times (largest step {d.min() / 1e6:.1f} ms)")
    s = np.sort(host)
    ds = np.diff(s).astype(np.float64)
    gaps = ds > cfg.gap_periods * period
    dropped = estimated_drops(s, period)
    expected = max(1, int(round((s[-1] - s[0]) / period)) + 1)
    st.update(gaps=int(gaps.sum()), largest_gap_s=round(float(ds.max(initial=0)) / 1e9, 4),
              dropped=dropped, drop_fraction=round(dropped / expected, 5))
    if st["largest_gap_s"] > cfg.max_gap_s:
        fail.append(f"{name}: gap of {st['largest_gap_s']:.3f} s (more than {cfg.max_gap_s} s without a message)")
    elif gaps.any():
        warn.append(f"{name}: {int(gaps.sum())} gaps (largest {st['largest_gap_s'] * 1e3:.1f} ms)")
    if st["drop_fraction"] > cfg.max_drop_fraction:
        fail.append(f"{name}: {dropped} messages dropped ({100 * st['drop_fraction']:.1f} % of expected)")
    if span is not None:
        late, early = (s[0] - span[0]) / 1e9, (span[1] - s[-1]) / 1e9
        st.update(starts_late_s=round(float(late), 4), stops_early_s=round(float(early), 4))
        if early > cfg.max_gap_s:
            fail.append(f"{name}: stream stops {early:.2f} s before the episode ends")
        if late > cfg.max_gap_s:
            fail.append(f"{name}: stream starts {late:.2f} s after the episode begins")
    return st


def _tactile(arr, cfg: QualityConfig, fail: list[str], warn: list[str]) -> dict[str, Any]:
    st: dict[str, Any] = {}
    if "force" in arr.fields:
        f = np.asarray(arr.fields["force"], np.float64)
        nan = np.isnan(f)
        st["nan_fraction"] = round(float(nan.mean()), 6)
        if st["nan_fraction"] > cfg.max_nan_fraction:
            frames = int(nan.reshape(len(f), -1).any(axis=1).sum())
            fail.append(f"tactile: NaN taxels in {frames} of {len(f)} frames ({100 * st['nan_fraction']:.2f} % of taxel readings)")
        sat = f >= FORCE_RANGE_N
        if "raw" in arr.fields:
            sat |= np.asarray(arr.fields["raw"]) >= ADC_MAX
        st["saturated_fraction"] = round(float(sat.mean()), 6)
        if st["saturated_fraction"] > cfg.max_saturated_fraction:
            fail.append(f"tactile: {100 * st['saturated_fraction']:.2f} % of taxel readings saturated at {FORCE_RANGE_N:g} N")
        elif sat.any():
            warn.append(f"tactile: {int(sat.sum())} saturated taxel readings")
    if "seq" in arr.fields and len(arr) > 1:
        # uint32 arithmetic wraps, so a wrap of the board's counter is not a jump.
        seq = np.asarray(arr.fields["seq"]).astype(np.uint32)
        step = (seq[1:] - seq[:-1]).astype(np.int64)
        st["seq_missing"] = int(np.where(step > 1, step - 1, 0).sum())
        if st["seq_missing"]:
            warn.append(f"tactile: {st['seq_missing']} frames missing by sequence number")
    return st


def _glove(arr, cfg: QualityConfig, fail: list[str], warn: list[str]) -> dict[str, Any]:
    if "ergonomics" not in arr.fields or len(arr) < 2:
        return {}
    e = np.asarray(arr.fields["ergonomics"], np.float64)
    nan = np.isnan(e)
    held = np.concatenate([[False], np.all(e[1:] == e[:-1], axis=1)])
    starts, lengths = _runs(held)
    long_runs = lengths >= cfg.min_held_samples - 1  # a run of k repeats = k+1 equal samples
    in_dropout = int(lengths[long_runs].sum() + long_runs.sum())
    st = {"nan_fraction": round(float(nan.mean()), 6), "dropouts": int(long_runs.sum()),
          "dropout_fraction": round(in_dropout / len(e), 5),
          "longest_dropout_s": round(float((lengths.max(initial=0) + 1) / STREAMS["glove"].rate_hz) if lengths.size else 0.0, 4)}
    if st["nan_fraction"] > cfg.max_nan_fraction:
        fail.append(f"glove: NaN values in {int(nan.any(axis=1).sum())} of {len(e)} samples")
    if st["dropout_fraction"] > cfg.max_dropout_fraction:
        fail.append(f"glove: dropouts (values held constant) cover {100 * st['dropout_fraction']:.1f} % of samples")
    elif st["dropouts"]:
        warn.append(f"glove: {st['dropouts']} dropouts (longest {st['longest_dropout_s']:.2f} s)")
    return st


def _pose(arr, cfg: QualityConfig, fail: list[str], warn: list[str]) -> dict[str, Any]:
    st: dict[str, Any] = {}
    if "confidence" in arr.fields and len(arr):
        c = np.asarray(arr.fields["confidence"]).astype(np.int64)
        low = c < cfg.min_confidence
        _, lengths = _runs(low)
        st = {"low_confidence_fraction": round(float(low.mean()), 5), "confidence_drops": int(lengths.size),
              "min_confidence": int(c.min())}
        if st["low_confidence_fraction"] > cfg.max_low_confidence_fraction:
            fail.append(f"pose: T265 confidence below {cfg.min_confidence} in {100 * st['low_confidence_fraction']:.1f} % of samples")
        elif lengths.size:
            warn.append(f"pose: {lengths.size} T265 confidence drops (lowest {st['min_confidence']})")
    for key in ("position", "orientation"):
        if key in arr.fields and np.isnan(np.asarray(arr.fields[key], np.float64)).any():
            fail.append(f"pose: NaN in {key}")
    return st


def check_episode(episode: Episode, config: QualityConfig | None = None, name: str | None = None) -> EpisodeQuality:
    """Gate one episode (see the module doc for the checks).

    Args:
        episode: the loaded episode; config: thresholds; name: id for the report
        (default: the bag directory's name).
    Returns:
        EpisodeQuality with passed / reasons / warnings / stats.
    """
    cfg = config or QualityConfig()
    fail: list[str] = []
    warn: list[str] = []
    stats: dict[str, dict[str, Any]] = {}
    present = {s: a for s, a in episode.streams.items() if len(a) > 0}
    for s in cfg.required_streams:
        if s not in episode.streams:
            fail.append(f"{s}: stream missing from the recording")
        elif s not in present:
            fail.append(f"{s}: empty stream (0 messages)")
    span = None
    anchor_period_s = 1.0 / TACTILE_FRAME_HZ
    if "tactile" in present:
        h = np.asarray(present["tactile"].host_ns, np.int64)
        span = (int(h.min()), int(h.max()))
        duration = (span[1] - span[0]) / 1e9
        stats["episode"] = {"duration_s": round(duration, 4), "anchors": int(h.size)}
        if duration < anchor_period_s or h.size < 2:
            fail.append(f"tactile: episode too short ({duration * 1e3:.1f} ms, {h.size} frames; "
                        f"less than one anchor period of {anchor_period_s * 1e3:.1f} ms)")
        elif duration < cfg.min_duration_s:
            fail.append(f"tactile: episode too short ({duration:.2f} s < {cfg.min_duration_s} s)")
    for s, arr in present.items():
        if s not in STREAMS:
            continue
        host = np.asarray(arr.host_ns, np.int64)
        st = _timing(s, host, arr.device_ns, span if s != "tactile" else None, cfg, fail, warn)
        extra = {"tactile": _tactile, "glove": _glove, "pose": _pose}.get(s)
        if extra is not None:
            st.update(extra(arr, cfg, fail, warn))
        stats[s] = st
    _read_report(episode.metadata, cfg, fail, warn)
    label = name or Path(str(episode.path)).name
    return EpisodeQuality(label, not fail, fail, warn, stats)


def _read_report(md: dict[str, Any], cfg: QualityConfig, fail: list[str], warn: list[str]) -> None:
    """The reader's verdict on the file (recovered / truncated / index mismatch) as reasons."""
    def note(kind: str, items: list[str], allowed: bool) -> None:
        if not items:
            return
        more = f" (+{len(items) - 1} more)" if len(items) > 1 else ""
        (warn if allowed else fail).append(f"{kind}: {items[0]}{more}")

    note("recovered", list(md.get("recovery", [])) if md.get("recovered") else [], cfg.allow_recovered)
    note("truncated", [m.removeprefix("truncated: ") for m in md.get("truncated", [])], cfg.allow_truncated)
    note("index mismatch", [m.removeprefix("index mismatch: ") for m in md.get("index_mismatch", [])],
         cfg.allow_index_mismatch)

