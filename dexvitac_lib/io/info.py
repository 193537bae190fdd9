"""What is in a recording: per stream counts, rates, stamps, gaps and drops.

:func:`summarize` takes an episode bag directory or a session folder and returns a
JSON-able dict; :func:`format_summary` renders it as a plain-text table. Used by
``python -m dexvitac_lib info``.

Drops are estimated three ways, because each catches a different loss:

* ``missing``: nominal rate x stream span + 1 minus the count (any stream);
* ``seq_gaps``: frames missing from the tactile sequence numbers (the board counts them);
* ``samples_short``: 1 kHz tactile samples the frames' ``n_samples`` do not account for,
  against the device clock (or the host clock when there are no device stamps).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from dexvitac_lib.errors import RecordingError
from dexvitac_lib.io.streams import STREAMS, TACTILE, TACTILE_SAMPLE_HZ, Episode, StreamArrays

GAP_PERIODS = 3.0
"""A gap is a step between consecutive host stamps longer than this many nominal periods."""
MAX_GAPS_LISTED = 10


def _stream_summary(s: StreamArrays) -> dict[str, Any]:
    spec = STREAMS[s.name]
    n = len(s)
    host = s.host_ns.astype(np.int64)
    span_ns = int(host[-1] - host[0]) if n else 0
    out: dict[str, Any] = {
        "count": n,
        "nominal_hz": spec.rate_hz,
        "rate_hz": (n - 1) / (span_ns / 1e9) if n > 1 and span_ns > 0 else None,
        "first_ns": int(host[0]) if n else None,
        "last_ns": int(host[-1]) if n else None,
        "duration_s": span_ns / 1e9,
        "device_stamps": s.device_ns is not None,
    }
    steps = np.diff(host)
    big = np.flatnonzero(steps > GAP_PERIODS * spec.period_ns)
    out["gaps"] = {
        "count": int(big.size),
        "longest_s": float(steps[big].max() / 1e9) if big.size else 0.0,
        "first": [{"at_ns": int(host[i]), "length_s": float(steps[i] / 1e9)} for i in big[:MAX_GAPS_LISTED]],
    }
    drops: dict[str, Any] = {"missing": max(0, int(round(span_ns / 1e9 * spec.rate_hz)) + 1 - n) if n else 0}
    if s.name == TACTILE.name and n:
        seq = s.fields["seq"].astype(np.int64)
        step = np.diff(seq) % (1 << 32)  # the board's counter wraps at 2^32
        drops["seq_gaps"] = int(np.clip(step - 1, 0, None).sum())
        stamps = s.device_ns if s.device_ns is not None else host
        expected = int(round((int(stamps[-1]) - int(stamps[0])) / 1e9 * TACTILE_SAMPLE_HZ))
        drops["samples_short"] = max(0, expected - int(s.fields["n_samples"][1:].astype(np.int64).sum()))
        drops["samples_total"] = int(s.fields["n_samples"].astype(np.int64).sum())
    out["drops"] = drops
    return out


def summarize_episode(episode: Episode) -> dict[str, Any]:
    """Summary of a loaded episode (see :func:`summarize`)."""
    streams = {name: _stream_summary(s) for name, s in episode.streams.items()}
    firsts = [v["first_ns"] for v in streams.values() if v["first_ns"] is not None]
    lasts = [v["last_ns"] for v in streams.values() if v["last_ns"] is not None]
    md = episode.metadata
    return {
        "kind": "episode",
        "path": str(episode.path),
        "duration_s": (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0,
        "streams": streams,
        "intrinsics": None if episode.intrinsics is None else {
            "width": episode.intrinsics.width, "height": episode.intrinsics.height,
            "fx": episode.intrinsics.fx, "fy": episode.intrinsics.fy,
            "cx": episode.intrinsics.cx, "cy": episode.intrinsics.cy, "k": list(episode.intrinsics.k),
        },
        "storage": md.get("storage"),
        "ignored_topics": list(md.get("ignored_topics", [])),
        "recovered": bool(md.get("recovered", False)),
        "recovery": list(md.get("recovery", [])),
        "warnings": list(md.get("warnings", [])),
    }


def summarize(path: str | Path) -> dict[str, Any]:
    """Summary of an episode bag directory or a session folder (has ``session.json``).

    Episode: ``{"kind": "episode", "path", "duration_s", "streams": {name: {"count",
    "nominal_hz", "rate_hz", "first_ns", "last_ns", "duration_s", "device_stamps",
    "gaps": {"count", "longest_s", "first": [...]}, "drops": {...}}}, "recovered", ...}``.
    Session: ``{"kind": "session", "path", "episodes": [{"episode_id", "task", "outcome",
    "summary" | "error"}], "demos_per_hour": {...}, "totals": {stream: count}}``.

    Raises:
        RecordingError: the path is neither a readable episode nor a session.
    """
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.session import SESSION_FILE, demos_per_hour, iter_episodes, load_session

    path = Path(path)
    if not path.exists():
        raise RecordingError(path, "is a dangling symlink" if path.is_symlink() else "no such episode or session")
    if (path / SESSION_FILE).exists() or path.name == SESSION_FILE:
        session = load_session(path)
        rows, totals = [], {}
        for record, ep in iter_episodes(session):
            row: dict[str, Any] = {"episode_id": record.episode_id, "task": record.task, "outcome": record.outcome}
            if isinstance(ep, RecordingError):
                row["error"] = str(ep)
            else:
                row["summary"] = summarize_episode(ep)
                for name, st in row["summary"]["streams"].items():
                    totals[name] = totals.get(name, 0) + st["count"]
            rows.append(row)
        for key, why in session.rejected.items():
            rows.append({"episode_id": key, "task": "-", "outcome": "-", "error": f"refused by the session index: {why}"})
        return {
            "kind": "session",
            "path": str(session.root),
            "episodes": rows,
            "demos_per_hour": _jsonable(demos_per_hour(session)),
            "totals": totals,
        }
    return summarize_episode(read_episode(path))


def _jsonable(obj: Any) -> Any:
    """NaN -> None, recursively (JSON has no NaN)."""
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    return obj


def _fmt(v: Any, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def _episode_table(summary: dict[str, Any]) -> list[str]:
    head = f"{'stream':<8} {'count':>7} {'rate Hz':>8} {'nominal':>8} {'first_ns':>20} {'last_ns':>20} {'gaps':>5} {'longest s':>9}  drops"
    lines = [head, "-" * len(head)]
    for name, s in summary["streams"].items():
        drops = ", ".join(f"{k}={v}" for k, v in s["drops"].items() if k != "samples_total")
        lines.append(
            f"{name:<8} {s['count']:>7} {_fmt(s['rate_hz'], '.2f'):>8} {s['nominal_hz']:>8.1f} "
            f"{_fmt(s['first_ns']):>20} {_fmt(s['last_ns']):>20} {s['gaps']['count']:>5} "
            f"{s['gaps']['longest_s']:>9.3f}  {drops}"
        )
    lines.append(f"duration {summary['duration_s']:.3f} s; storage {summary['storage']}")
    if summary["ignored_topics"]:
        lines.append("ignored topics: " + ", ".join(summary["ignored_topics"]))
    if summary["recovered"]:
        lines.append("RECOVERED: " + "; ".join(summary["recovery"]))
    for w in summary["warnings"]:
        lines.append("warning: " + w)
    return lines


def format_summary(summary: dict[str, Any]) -> str:
    """A plain-text table of :func:`summarize`'s result."""
    if summary["kind"] == "episode":
        return "\n".join([f"episode {summary['path']}"] + _episode_table(summary))
    lines = [f"session {summary['path']}: {len(summary['episodes'])} episodes"]
    for row in summary["episodes"]:
        lines.append("")
        lines.append(f"== {row['episode_id']} ({row['task']}, {row['outcome']})")
        lines += [f"ERROR: {row['error']}"] if "error" in row else _episode_table(row["summary"])
    d = summary["demos_per_hour"]
    lines.append("")
    # every figure through _fmt: a NaN became None in _jsonable
    lines.append(f"demos/hour: {_fmt(d['overall'], '.1f')} over {_fmt(d['wall_s'], '.1f')} s wall time ({d['episodes']} episodes)")
    for task, t in d["per_task"].items():
        lines.append(
            f"  {task}: {t['episodes']} episodes, {_fmt(t['demos_per_hour'], '.1f')} demos/hour, "
            f"mean duration {_fmt(t['mean_duration_s'], '.2f')} s, success rate {_fmt(t['success_rate'], '.2f')}"
        )
    lines.append("totals: " + ", ".join(f"{k}={v}" for k, v in summary["totals"].items()))
    return "\n".join(lines)
