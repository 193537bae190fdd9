"""Figures the notebooks show: small, deterministic matplotlib plots of episodes/sessions.

Every function takes library objects (Episode, Session, arrays) and returns the
matplotlib Figure, so a notebook cell is one call.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dexvitac_lib.io.streams import ERGONOMICS, FINGERS, MANUS_FINGERS, MANUS_JOINTS, Episode

# Where each fingertip pad sits in the five-finger layout (column, row) of a right hand
# seen from the palm: fingers across the top, thumb low on the left.
_LAYOUT = {"thumb": (0.0, 0.9), "index": (0.75, 0.0), "middle": (1.5, -0.15), "ring": (2.25, 0.0), "little": (3.0, 0.3)}


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower().startswith("qt"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def tactile_hand(force: np.ndarray, ax=None, vmax: float | None = None, title: str | None = None):
    """Draw one tactile frame (5, 8, 16) N as five pads in a hand layout on ``ax``.

    Each pad is shown with its 16 taxel rows along the finger (vertical) and 8 across.
    Returns the last image artist (for a colour bar).
    """
    plt = _plt()
    ax = ax or plt.gca()
    force = np.asarray(force, dtype=float)
    vmax = vmax if vmax is not None else max(float(np.nanmax(force)), 1e-3)
    im = None
    for i, finger in enumerate(FINGERS):
        cx, cy = _LAYOUT[finger]
        pad = force[i].T  # (16, 8): along the finger x across it
        w, h = 0.6, 1.2
        im = ax.imshow(pad, extent=(cx - w / 2, cx + w / 2, -cy - h, -cy), origin="upper",
                       cmap="magma", vmin=0.0, vmax=vmax, interpolation="nearest")
        ax.text(cx, -cy - h - 0.06, finger, ha="center", va="top", fontsize=6)
    ax.set_xlim(-0.35, 3.35)
    ax.set_ylim(-2.45, 0.2)
    ax.set_aspect("equal")
    ax.axis("off")
    if title:
        ax.set_title(title, fontsize=8)
    return im


def tactile_over_time(episode: Episode, n_snapshots: int = 6, field: str = "force"):
    """Total force per fingertip over the episode, and hand-layout heat maps at
    ``n_snapshots`` evenly spaced frames (marked on the curve)."""
    plt = _plt()
    tac = episode["tactile"]
    force = np.asarray(tac.fields[field], dtype=float)
    t = (tac.host_ns - tac.host_ns[0]) / 1e9
    fig = plt.figure(figsize=(10, 4.6))
    gs = fig.add_gridspec(2, n_snapshots, height_ratios=[1.0, 1.25], hspace=0.35, wspace=0.05)
    ax = fig.add_subplot(gs[0, :])
    totals = force.sum(axis=(2, 3))
    for i, finger in enumerate(FINGERS):
        ax.plot(t, totals[:, i], lw=1, label=finger)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pad force (N)")
    ax.legend(ncol=5, fontsize=7, loc="upper right")
    idx = np.linspace(0, len(t) - 1, n_snapshots).round().astype(int)
    vmax = max(float(np.percentile(force, 99.9)), 1e-3)
    for k, j in enumerate(idx):
        ax.axvline(t[j], color="0.6", lw=0.6, ls="--")
        im = tactile_hand(force[j], ax=fig.add_subplot(gs[1, k]), vmax=vmax, title=f"t={t[j]:.1f}s")
    fig.colorbar(im, ax=fig.axes[1:], shrink=0.7, label="N per taxel")
    return fig


def glove_curves(episode: Episode):
    """The 20 Manus ergonomics channels (deg) over time, one panel per finger."""
    plt = _plt()
    glove = episode["glove"]
    ergo = np.asarray(glove.fields["ergonomics"], dtype=float)
    t = (glove.host_ns - glove.host_ns[0]) / 1e9
    fig, axes = plt.subplots(1, 5, figsize=(12, 2.4), sharey=True)
    for f, (ax, finger) in enumerate(zip(axes, MANUS_FINGERS)):
        for j, joint in enumerate(MANUS_JOINTS):
            ax.plot(t, ergo[:, ERGONOMICS.index(finger + joint)], lw=1, label=joint)
        ax.set_title(finger, fontsize=9)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("deg")
    axes[-1].legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    return fig


def fisheye_frames(episode: Episode, n: int = 4):
    """``n`` evenly spaced fisheye frames of the episode's camera stream."""
    from dexvitac_lib.io.bag import decode_jpeg

    plt = _plt()
    cam = episode["camera"]
    idx = np.linspace(0, len(cam) - 1, n).round().astype(int)
    t = (cam.host_ns - cam.host_ns[0]) / 1e9
    fig, axes = plt.subplots(1, n, figsize=(2.4 * n, 2.5))
    for ax, j in zip(np.atleast_1d(axes), idx):
        ax.imshow(decode_jpeg(cam.fields["jpeg"][j]))
        ax.set_title(f"t={t[j]:.1f}s", fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    return fig


def pose_trajectory(episode: Episode):
    """The T265 trajectory in 3D (T265 axes), coloured by tracker confidence."""
    plt = _plt()
    pose = episode["pose"]
    p = np.asarray(pose.fields["position"], dtype=float)
    conf = np.asarray(pose.fields["confidence"], dtype=float)
    fig = plt.figure(figsize=(5.2, 4))
    ax = fig.add_subplot(projection="3d")
    sc = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=conf, cmap="RdYlGn", vmin=0, vmax=3, s=2)
    ax.set_xlabel("x right (m)")
    ax.set_ylabel("y up (m)")
    ax.set_zlabel("z back (m)")
    ax.tick_params(labelsize=7)
    # the colour bar sits clear of the z axis' tick labels and label (pad in axes fractions)
    cb = fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.16, ticks=[0, 1, 2, 3])
    cb.set_label("T265 confidence (0 failed .. 3 high)", fontsize=8)
    return fig


def demo_durations(durations_by_task: dict[str, Sequence[float]], demos_per_hour: float | None = None,
                   reference_s: dict[str, float] | None = None):
    """Mean demo duration per task (bars, with individual demos as dots), and the
    paper's figures for comparison when ``reference_s`` is given."""
    plt = _plt()
    tasks = list(durations_by_task)
    fig, ax = plt.subplots(figsize=(5, 3))
    x = np.arange(len(tasks))
    means = [float(np.mean(durations_by_task[k])) for k in tasks]
    ax.bar(x - 0.2 if reference_s else x, means, width=0.4, label="simulated rig")
    for i, k in enumerate(tasks):
        d = np.asarray(durations_by_task[k], dtype=float)
        ax.plot(np.full(d.shape, x[i] - (0.2 if reference_s else 0.0)), d, "k.", ms=3)
    if reference_s:
        ax.bar(x + 0.2, [reference_s.get(k, np.nan) for k in tasks], width=0.4, label="paper (real rig)")
        ax.legend(fontsize=7)
    ax.set_xticks(x, tasks)
    ax.set_ylabel("s per demo")
    if demos_per_hour is not None:
        ax.set_title(f"{demos_per_hour:.0f} demos/hour", fontsize=9)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- alignment
_STREAM_COLOURS = {"tactile": "tab:red", "camera": "tab:blue", "glove": "tab:green", "pose": "tab:purple"}


def stamp_timelines(episode: Episode, window_s: tuple[float, float] = (1.0, 1.1), t0_ns: int | None = None):
    """Host stamps of every stream in a short window (s after ``t0_ns``, default the first
    tactile stamp): one row of ticks per stream, so rates and jitter can be seen."""
    plt = _plt()
    t0 = int(t0_ns if t0_ns is not None else episode["tactile"].host_ns[0])
    fig, ax = plt.subplots(figsize=(9, 2.2))
    names = [s for s in ("tactile", "camera", "glove", "pose") if s in episode.streams]
    for row, s in enumerate(names):
        t = (episode[s].host_ns - t0) / 1e9
        t = t[(t >= window_s[0]) & (t <= window_s[1])]
        ax.vlines(t * 1e3, row - 0.35, row + 0.35, color=_STREAM_COLOURS[s], lw=1.2)
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("host time (ms)")
    ax.set_xlim(window_s[0] * 1e3, window_s[1] * 1e3)
    fig.tight_layout()
    return fig


def matching_window(episode: Episode, aligned, window_s: tuple[float, float] = (1.0, 1.1)):
    """The anchors (tactile frames) of a short window and the message each stream was
    matched to, drawn as lines from anchor to match. ``aligned`` is the aligned table
    (``AlignResult.to_frame()`` or ``aligned.parquet``)."""
    plt = _plt()
    t0 = int(episode["tactile"].host_ns[0])
    tac_t = (episode["tactile"].host_ns - t0) / 1e9
    fig, ax = plt.subplots(figsize=(9, 2.6))
    rows = {"tactile": 0, "camera": 1, "glove": 2, "pose": 3}
    for s, row in rows.items():
        if s not in episode.streams:
            continue
        t = (episode[s].host_ns - t0) / 1e9
        sel = (t >= window_s[0]) & (t <= window_s[1])
        ax.vlines(t[sel] * 1e3, row - 0.3, row + 0.3, color=_STREAM_COLOURS[s], lw=1.0, alpha=0.8)
    tac_idx = aligned["tactile_index"].to_numpy(dtype="int64")
    in_win = (tac_t[tac_idx] >= window_s[0]) & (tac_t[tac_idx] <= window_s[1])
    for s in ("camera", "glove", "pose"):
        if s not in episode.streams:
            continue
        col = aligned[f"{s}_index"]
        t = (episode[s].host_ns - t0) / 1e9
        for i in np.flatnonzero(in_win & col.notna().to_numpy()):
            ta, tm = tac_t[tac_idx[i]] * 1e3, t[int(col.iloc[i])] * 1e3
            ax.plot([ta, tm], [0.3, rows[s] - 0.3], color=_STREAM_COLOURS[s], lw=0.6)
    ax.set_yticks(list(rows.values()), list(rows))
    ax.set_xlim(window_s[0] * 1e3, window_s[1] * 1e3)
    ax.set_xlabel("host time (ms)")
    fig.tight_layout()
    return fig


def error_histograms(errors_ms: dict[str, dict[str, np.ndarray]], band_ms: float = 1e3 / 120):
    """Signed alignment error per stream, one histogram per method: ``errors_ms[method][stream]
    -> (N,) ms``, error = true time of the matched sample - true time of the anchor (< 0: the
    sample was taken before the tactile frame). The grey band is +/- ``band_ms``: 8.33 ms,
    half a tactile-frame (anchor) period - the paper's target - which is one glove period."""
    plt = _plt()
    streams = ("camera", "glove", "pose")
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.0), sharey=False)
    for ax, s in zip(axes, streams):
        for method, per_stream in errors_ms.items():
            e = np.asarray(per_stream.get(s, []), dtype=float)
            e = e[np.isfinite(e)]
            if e.size:
                ax.hist(e, bins=70, range=(-70, 70), histtype="step", lw=1.2, label=method)
        ax.axvspan(-band_ms, band_ms, color="0.9", zorder=-1, label=f"\u00b1{band_ms:.2f} ms (half anchor period)")
        ax.set_title(s, fontsize=9)
        ax.set_xlabel("t(match) \u2212 t(anchor), true times (ms)", fontsize=8)
    axes[0].set_ylabel("matches")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="upper center", ncol=len(labels), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.9))  # the legend above the panels, clear of the bars
    return fig


# --------------------------------------------------------------------------- denoising
def denoise_frames(raw: np.ndarray, clean: np.ndarray, truth: np.ndarray | None = None, title: str = ""):
    """One tactile frame (5,8,16) N: raw, denoised and (when given) the noise-free truth,
    each in the hand layout on a shared colour scale."""
    plt = _plt()
    panels = [("raw", raw), ("denoised", clean)] + ([("truth", truth)] if truth is not None else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.4))
    vmax = max(float(np.nanmax(p)) for _, p in panels) or 1e-3
    for ax, (name, frame) in zip(axes, panels):
        im = tactile_hand(frame, ax=ax, vmax=vmax, title=name)
    fig.colorbar(im, ax=axes, shrink=0.8, label="N per taxel")
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def baseline_tracking(raw: np.ndarray, baseline: np.ndarray, eps: np.ndarray, taxels: Sequence[tuple[int, int, int]],
                      frame_hz: float = 60.0):
    """Raw reading, dynamic baseline and baseline + eps over time for a few taxels
    (finger, row, col): the baseline follows drift but not contact."""
    plt = _plt()
    t = np.arange(raw.shape[0]) / frame_hz
    fig, axes = plt.subplots(1, len(taxels), figsize=(3.3 * len(taxels), 2.4), squeeze=False)
    for ax, (f, r, c) in zip(axes[0], taxels):
        ax.plot(t, raw[:, f, r, c], lw=0.6, color="0.5", label="raw")
        ax.plot(t, baseline[:, f, r, c], lw=1.2, color="tab:blue", label="baseline")
        ax.plot(t, baseline[:, f, r, c] + eps[f, r, c], lw=0.8, ls="--", color="tab:orange", label="baseline + eps")
        ax.set_title(f"{FINGERS[f]} taxel ({r},{c})", fontsize=8)
        ax.set_xlabel("time (s)")
    axes[0][0].set_ylabel("N")
    axes[0][-1].legend(fontsize=6)
    fig.tight_layout()
    return fig


def epsilon_sweep(k_sigma: Sequence[float], ghost_fpr: Sequence[float],
                  recall: Sequence[float] | dict[str, Sequence[float]], n_free: int | None = None,
                  chosen: float | None = None):
    """Ghost-touch false-positive rate (left, log scale) and contact recall (right) against
    eps in noise sigmas: the trade-off in choosing eps.

    recall: one curve, or label -> curve (e.g. light and firm contacts). n_free: the number
    of force-free readings the rate is over; a rate of exactly 0 (no ghost touch at all) is
    drawn as an open marker at half of one reading in n_free (1e-6 without n_free), since a
    log axis has no 0. chosen: the eps in use, marked with a dotted line.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    fpr = np.asarray(ghost_fpr, float)
    k = np.asarray(k_sigma, float)
    floor = 0.5 / n_free if n_free else 1e-6
    ax.semilogy(k, np.maximum(fpr, floor), "o-", color="tab:blue", label="ghost-touch FPR")
    zero = fpr <= 0
    if zero.any():
        ax.plot(k[zero], np.full(zero.sum(), floor), "o", mfc="white", color="tab:blue",
                label="FPR = 0 (drawn at the floor)")
    ax.set_xlabel("eps (noise sigmas)")
    ax.set_ylabel("false-positive rate", color="tab:blue")
    ax2 = ax.twinx()
    curves = recall if isinstance(recall, dict) else {"contact recall": recall}
    for (label, r), m, c in zip(curves.items(), ("s-", "^-", "d-"), ("tab:green", "tab:orange", "tab:red")):
        ax2.plot(k, r, m, color=c, label=label)
    ax2.set_ylabel("recall")
    ax2.set_ylim(0, 1.05)
    if chosen is not None:
        ax.axvline(chosen, color="0.5", ls=":", lw=1)
        ax.text(chosen, ax.get_ylim()[1], f" default {chosen:g}", fontsize=7, va="top", color="0.4")
    handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=2, frameon=False)
    fig.tight_layout(rect=(0, 0.11, 1, 1))
    return fig
