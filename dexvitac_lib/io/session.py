"""A session folder: episode bag directories plus the index ``session.json``.

``session.json``::

    {"episodes": [{"episode_id", "task", "environment", "operator", "start_ns", "end_ns",
                   "duration_s", "outcome", "path"}, ...],
     ...any other keys, kept as they are}

``path`` is the episode's bag directory relative to the session folder; ``start_ns`` /
``end_ns`` are shared-clock stamps (int ns); ``outcome`` is "success", "failure", or
another label ("unlabelled").

The index is validated entry by entry before anything reads it (:func:`load_session`):
an episode id must match ``EPISODE_ID_PATTERN`` and be unique, the path must stay inside
the session folder once resolved (symlinks followed), task / operator / environment
must be safe names (no path separators, no ``..``, no control characters), the stamps
ordered and the duration finite. A bad entry is refused alone - it goes into
``Session.rejected`` with its reason - and the other episodes go on.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Iterator

from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import Episode

SESSION_FILE = "session.json"
EPISODE_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
"""An episode id: names a folder of every stage and a dataset row, so a plain file name."""
_UNSAFE = re.compile(r"[/\\\x00-\x1f\x7f]")


def check_episode_id(episode_id: str) -> str | None:
    """Why ``episode_id`` is not a safe id, or None."""
    if not isinstance(episode_id, str) or not EPISODE_ID_PATTERN.fullmatch(episode_id) or ".." in episode_id:
        return (f"episode id {episode_id!r} is not a safe id (letters, digits, '_', '.', '-'; "
                "starting with a letter or digit; no '..'; at most 128 characters)")
    return None


def check_label(value: str, what: str) -> str | None:
    """Why a task / operator / environment label is unsafe, or None (spaces are fine)."""
    if not value or not value.strip() or _UNSAFE.search(value) or ".." in value or len(value) > 256:
        return f"{what} {value!r} is not a safe name (no path separators, '..' or control characters; 1..256 characters)"
    return None


@dataclass
class EpisodeRecord:
    """One episode's row in ``session.json`` (see the module docstring for units)."""

    episode_id: str
    task: str
    environment: str
    operator: str
    start_ns: int
    end_ns: int
    duration_s: float
    outcome: str
    path: str

    def __post_init__(self) -> None:
        problem = self.problem()
        if problem:
            raise ConfigError(problem)

    def problem(self) -> str | None:
        """What is wrong with the record on its own (not against a session folder), or None."""
        for why in (check_episode_id(self.episode_id), check_label(self.task, "task"),
                    check_label(self.operator, "operator"), check_label(self.environment, "environment")):
            if why:
                return why
        if self.end_ns < self.start_ns:
            return f"episode {self.episode_id}: end_ns {self.end_ns} before start_ns {self.start_ns}"
        if not math.isfinite(self.duration_s) or self.duration_s < 0:
            return f"episode {self.episode_id}: duration_s {self.duration_s} is not a finite number >= 0"
        if not self.path or Path(self.path).is_absolute():
            return f"episode {self.episode_id}: path must be relative to the session folder, got {self.path!r}"
        if "\0" in self.path:
            return f"episode {self.episode_id}: path contains NUL"
        return None


_KEYS = tuple(f.name for f in fields(EpisodeRecord))
_TYPES = {"start_ns": int, "end_ns": int, "duration_s": float}


@dataclass
class Session:
    """A session folder and its episode index.

    Attributes:
        root: the session folder.
        episodes: the episode records, in recording order.
        extra: other top-level keys of ``session.json``, kept as they are.
        rejected: index entries refused by :func:`load_session`: key (the episode id, or
            ``episodes[i]`` when the id itself is unusable) -> reason.
    """

    root: Path
    episodes: list[EpisodeRecord] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    rejected: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    @classmethod
    def create(cls, root: str | Path, extra: dict[str, Any] | None = None) -> "Session":
        """A new, empty session in ``root`` (created); refuses a folder holding one."""
        root = Path(root)
        if (root / SESSION_FILE).exists():
            raise RecordingError(root / SESSION_FILE, "a session already exists here; choose a new folder")
        root.mkdir(parents=True, exist_ok=True)
        return cls(root, [], dict(extra or {}))

    def add(self, record: EpisodeRecord) -> None:
        if any(e.episode_id == record.episode_id for e in self.episodes):
            raise ConfigError(f"episode_id '{record.episode_id}' is already in the session")
        self.episodes.append(record)

    def episode_dir(self, record: EpisodeRecord) -> Path:
        return self.root / record.path

    def save(self) -> Path:
        """Write ``session.json`` (atomically: a crash never leaves half a file)."""
        doc = {"episodes": [asdict(e) for e in self.episodes], **self.extra}
        out = self.root / SESSION_FILE
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
        tmp.replace(out)
        return out


def load_session(path: str | Path) -> Session:
    """Read a session folder (or its ``session.json``), validating every entry (see the
    module docstring): a bad entry goes into ``Session.rejected`` with its reason, the
    others load.

    Raises:
        RecordingError: ``session.json`` missing, not a regular file, or not an object
        with an "episodes" list.
    """
    from dexvitac_lib.io.bag import regular_file_problem

    path = Path(path)
    file = path if path.name == SESSION_FILE else path / SESSION_FILE
    problem = regular_file_problem(file)
    if problem == "does not exist":
        raise RecordingError(file, "no session.json (not a session folder)")
    if problem:
        raise RecordingError(file, f"session.json {problem}")
    try:
        doc = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(file, f"session.json unreadable: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise RecordingError(file, 'session.json must be an object with an "episodes" list')
    root = file.parent
    records: list[EpisodeRecord] = []
    rejected: dict[str, str] = {}
    ids = [e.get("episode_id") if isinstance(e, dict) else None for e in doc["episodes"]]
    for i, entry in enumerate(doc["episodes"]):
        eid = ids[i]
        key = eid if isinstance(eid, str) and check_episode_id(eid) is None and ids.count(eid) == 1 else f"episodes[{i}]"
        record, why = _record(entry, i, root, ids)
        if why:
            rejected[key] = why
        else:
            records.append(record)
    bags: dict[Path, str] = {}
    for r in list(records):  # two entries naming one bag: neither is trusted
        b = (root / r.path).resolve()
        if b in bags:
            other = bags[b]
            for rec in [x for x in records if x.episode_id in (other, r.episode_id)]:
                records.remove(rec)
                rejected[rec.episode_id] = f"episode {rec.episode_id}: path {rec.path!r} names the same bag as another entry"
        bags.setdefault(b, r.episode_id)
    extra = {k: v for k, v in doc.items() if k != "episodes"}
    return Session(root, records, extra, rejected)


def subset_session(source: str | Path, out_dir: str | Path, episode_ids: Iterable[str]) -> Session:
    """A session in ``out_dir`` with copies of some episodes of ``source``: their bag
    folders with every sidecar (file times kept), in the source's order, and the index's
    other keys. A quick look at a few episodes runs the stages on it.

    An ``out_dir`` already holding exactly these episodes is returned as it is, nothing
    rewritten, so the stages' fingerprints of an earlier run still match.

    Raises:
        ConfigError: an id not in ``source``; ``out_dir`` inside ``source``, or holding a
        session of other episodes.
    """
    import shutil

    from dexvitac_lib.safety import check_disjoint

    src, out = load_session(source), Path(out_dir)
    check_disjoint([src.root], out, input_what="session")
    want = set(episode_ids)
    missing = sorted(want - {r.episode_id for r in src.episodes})
    if missing:
        raise ConfigError(f"{src.root}: no episode {missing} in the session")
    records = [r for r in src.episodes if r.episode_id in want]
    if (out / SESSION_FILE).exists():
        have = load_session(out)
        if have.episodes == records:
            return have
        raise ConfigError(f"{out} holds a session of other episodes: choose another folder")
    sess = Session.create(out, src.extra)
    for r in records:  # session.json last: a copy cut short is no session, and is redone
        shutil.copytree(src.episode_dir(r), sess.episode_dir(r), dirs_exist_ok=True)
        sess.add(r)
    sess.save()
    return sess


def _record(entry: Any, i: int, root: Path, ids: list[Any]) -> tuple[EpisodeRecord | None, str | None]:
    """One index entry as a record, or why it is refused."""
    if not isinstance(entry, dict):
        return None, f"episodes[{i}] is not an object"
    missing = [k for k in _KEYS if k not in entry]
    if missing:
        return None, f"episodes[{i}] lacks {missing}"
    eid = entry["episode_id"]
    if ids.count(eid) > 1:
        return None, f"episodes[{i}]: episode id {eid!r} is used by {ids.count(eid)} entries"
    try:
        values = {k: _TYPES.get(k, str)(entry[k]) for k in _KEYS}
        if any(not isinstance(entry[k], str) for k in _KEYS if k not in _TYPES):
            raise TypeError("text fields must be strings")
        if any(isinstance(entry[k], bool) for k in _TYPES):
            raise TypeError("stamps and duration must be numbers")
        record = EpisodeRecord(**values)
    except (TypeError, ValueError, OverflowError, ConfigError) as exc:
        return None, f"episodes[{i}] ({eid!r}): {exc}"
    try:
        bag = (root / record.path).resolve()
    except (OSError, RuntimeError) as exc:  # a name too long, a symlink loop
        return None, f"episode {record.episode_id}: path {record.path!r} cannot be resolved ({exc})"
    if not bag.is_relative_to(root.resolve()) or bag == root.resolve():
        return None, f"episode {record.episode_id}: path {record.path!r} leads outside the session folder ({bag})"
    return record, None


def iter_episodes(
    session: Session, streams: Iterable[str] | None = None
) -> Iterator[tuple[EpisodeRecord, Episode | RecordingError]]:
    """Load the session's episodes one by one.

    Yields (record, Episode) or (record, RecordingError) for an episode that is missing
    or unreadable, so one bad episode never stops the others. Each Episode's
    ``metadata`` gets the record's fields (task, operator, outcome, ...).
    """
    from dexvitac_lib.io.bag import read_episode

    streams = None if streams is None else list(streams)
    for record in session.episodes:
        bag_dir = session.episode_dir(record)
        if not bag_dir.exists():
            yield record, RecordingError(bag_dir, f"episode '{record.episode_id}' is listed in session.json but its bag directory is missing")
            continue
        try:
            episode = read_episode(bag_dir, streams)
        except RecordingError as exc:
            yield record, exc
            continue
        episode.metadata.update(asdict(record))
        yield record, episode


def demos_per_hour(session: Session) -> dict[str, Any]:
    """Collection throughput from the index.

    ``overall``: episodes / (first start to last end, resets included) * 3600. Per task:
    episodes, demos/hour over that task's own span, mean episode duration (s) and the
    success rate (of episodes labelled "success" or "failure"; NaN if none is).
    ``demo_time_per_hour`` (overall and per task) is the paper's Fig. 7 figure,
    3600 / mean demo duration: demonstration time only, resets not counted.
    """

    def rate(records: list[EpisodeRecord]) -> dict[str, Any]:
        span_s = (max(r.end_ns for r in records) - min(r.start_ns for r in records)) / 1e9
        labelled = [r for r in records if r.outcome in ("success", "failure")]
        return {
            "episodes": len(records),
            "wall_s": span_s,
            "demos_per_hour": len(records) / span_s * 3600.0 if span_s > 0 else math.nan,
            "mean_duration_s": (mean := sum(r.duration_s for r in records) / len(records)),
            "demo_time_per_hour": 3600.0 / mean if mean > 0 else math.nan,
            "success_rate": sum(r.outcome == "success" for r in labelled) / len(labelled) if labelled else math.nan,
        }

    if not session.episodes:
        return {"overall": math.nan, "episodes": 0, "wall_s": 0.0, "per_task": {}}
    total = rate(session.episodes)
    tasks: dict[str, list[EpisodeRecord]] = {}
    for r in session.episodes:
        tasks.setdefault(r.task, []).append(r)
    return {
        "overall": total["demos_per_hour"],
        "episodes": total["episodes"],
        "wall_s": total["wall_s"],
        "mean_duration_s": total["mean_duration_s"],
        "demo_time_per_hour": total["demo_time_per_hour"],
        "per_task": {t: rate(rs) for t, rs in tasks.items()},
    }
