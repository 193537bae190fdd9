"""Figures of a rig calibration (notebook 02b): the events each stream saw, and the
per-event latency samples with the estimate and its interval."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from dexvitac_lib.process.calibration import _KNUCKLE, REFERENCE, Event, _stamps, image_motion
from dexvitac_lib.figures import _plt
from dexvitac_lib.io.streams import Episode

_COLOURS = {"tactile": "C3", "glove": "C0", "pose": "C2", "camera": "C1"}


def event_signals(episode: Episode, events: Sequence[Event], t0_ns: int, window_ms: float = 250.0):
    """One landing of each kind drawn stream by stream around the tactile onset: total
    pad force, the tapping knuckle's flexion, the T265 travel, the accumulated image
    motion, each scaled to 0..1 in the window, with every stream's knee marked (host
    clock, de-jittered; the lags between the marks are the latencies)."""
    plt = _plt()
    fitted = _stamps(episode)
    ms = {s: (v - t0_ns) / 1e6 for s, v in fitted.items()}
    picks = [e for e in (next((e for e in events if e.kind == k), None) for k in ("tap", "stop")) if e is not None]
    fig, axes = plt.subplots(1, len(picks), figsize=(5 * len(picks), 2.8), squeeze=False)
    motion = None
    for ax, ev in zip(axes[0], picks):
        c = ev.knees_ms[REFERENCE]
        series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        tac = episode.streams[REFERENCE]
        series["tactile"] = (ms[REFERENCE], np.asarray(tac.fields["force"], float).reshape(len(tac), -1).sum(1))
        if ev.kind == "tap" and "glove" in ms:
            series["glove"] = (ms["glove"], np.asarray(episode.streams["glove"].fields["ergonomics"], float)[:, _KNUCKLE[ev.finger]])
        if ev.kind == "stop" and "pose" in ms:
            pos = np.asarray(episode.streams["pose"].fields["position"], float)
            series["pose"] = (ms["pose"], -np.linalg.norm(pos - pos[0], axis=1))
        if ev.kind == "stop" and "camera" in ms:
            if motion is None:
                motion = np.nancumsum(image_motion(episode.streams["camera"].fields["jpeg"]))
            series["camera"] = (ms["camera"], motion)
        for s, (t, y) in series.items():
            w = (t > c - window_ms) & (t < c + window_ms)
            if not w.any():
                continue
            yw = y[w]
            span = np.ptp(yw) or 1.0
            ax.plot(t[w] - c, (yw - yw.min()) / span, ".-", ms=3, lw=0.8, color=_COLOURS[s], label=s)
            if s in ev.knees_ms:
                ax.axvline(ev.knees_ms[s] - c, color=_COLOURS[s], ls="--", lw=1)
        ax.set_title(f"{'fingertip tap (' + ev.finger + ')' if ev.kind == 'tap' else 'wrist stop'}", fontsize=9)
        ax.set_xlabel("host time - tactile onset (ms)")
        ax.legend(fontsize=7, loc="best")
    axes[0][0].set_ylabel("scaled signal")
    fig.tight_layout()
    return fig


def latency_samples(doc: dict[str, Any], truth_ms: dict[str, float] | None = None):
    """Per stream, every event's lag behind the tactile onset (dots), the estimate
    (median, line) with its bootstrap interval (band) and, for a simulated rig, the
    true latency (black cross)."""
    plt = _plt()
    streams = list(doc["streams"])
    fig, axes = plt.subplots(1, len(streams), figsize=(3.2 * len(streams), 2.6), squeeze=False)
    for ax, s in zip(axes[0], streams):
        st = doc["streams"][s]
        lags = np.asarray(st["events_ms"])
        ax.plot(np.arange(lags.size), lags, "o", ms=4, color=_COLOURS[s])
        ax.axhline(st["latency_ms"], color=_COLOURS[s], lw=1.5)
        ax.axhspan(*st["ci_ms"], color=_COLOURS[s], alpha=0.2, lw=0)
        if truth_ms and s in truth_ms:
            ax.plot([lags.size / 2], [truth_ms[s]], "kx", ms=9, mew=2, label="true")
            ax.legend(fontsize=7)
        ax.set_title(f"{s}: {st['latency_ms']:.1f} ms [{st['ci_ms'][0]:.1f}, {st['ci_ms'][1]:.1f}]", fontsize=9)
        ax.set_xlabel("event")
    axes[0][0].set_ylabel("lag behind tactile (ms)")
    fig.tight_layout()
    return fig
