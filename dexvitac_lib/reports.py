"""What every offline stage returns: a :class:`StageReport`, with one ``failed`` shape.

Each stage (align, denoise, retarget, export) reports the episodes it finished
(``done``), the ones it could not do with one line of reason each
(``failed[episode_id] = reason``), a stage-specific ``summary`` of JSON values
(the alignment method, the robot, frame totals ...) and its per-episode detail records.
The same object, without the detail, is what the pipeline's completion markers hold
(:meth:`StageReport.to_dict` / :meth:`StageReport.from_dict`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Generic, Mapping, TypeVar

from dexvitac_lib.errors import ConfigError


def one_line(reason: Any) -> str:
    """A failure reason as one line: a list of reasons joined with "; ", newlines folded."""
    if isinstance(reason, (list, tuple)):
        reason = "; ".join(map(str, reason))
    return " ".join(str(reason).split())


S = TypeVar("S", bound=Mapping[str, Any])
"""A stage's summary type: a ``TypedDict`` of its stage module (``sync.AlignSummary``,
``denoise.DenoiseSummary``, ``retarget.stage.RetargetSummary``, ``export.ExportSummary``)."""


@dataclass
class StageReport(Generic[S]):
    """The outcome of one stage over a session's episodes.

    stage: the stage's name ("align", "denoise", "retarget", "export").
    done: ids of the episodes the stage finished (align: aligned and past the quality gate;
        export: written to the dataset), in order.
    failed: episode id -> one-line reason, for every episode the stage did not finish
        (disjoint from ``done``).
    summary: stage-specific figures and settings (JSON values), typed by each stage (``S``).
    details: per-episode records (the stage's own fields; not kept in markers).
    """

    stage: str
    done: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    summary: S = field(default_factory=dict)  # type: ignore[assignment]  # {} is every total=False summary
    details: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not isinstance(self.stage, str) or not self.stage:
            raise ConfigError(f"StageReport: stage must be a non-empty name, got {self.stage!r}")
        self.done = [str(e) for e in self.done]
        self.failed = {str(k): one_line(v) for k, v in self.failed.items()}
        both = sorted(set(self.done) & set(self.failed))
        if both:
            raise ConfigError(f"StageReport({self.stage}): episodes both done and failed: {both}")

    def to_dict(self, details: bool = True) -> dict[str, Any]:
        """A JSON-ready dict (``details=False``: without the per-episode records)."""
        d = {"stage": self.stage, "done": list(self.done), "failed": dict(self.failed), "summary": dict(self.summary)}
        if details:
            d["details"] = list(self.details)
        return d

    def to_json(self, details: bool = True) -> str:
        return json.dumps(self.to_dict(details), indent=2, sort_keys=True, default=str)

    @classmethod
    def from_dict(cls, d: dict[str, Any], stage: str | None = None) -> "StageReport":
        """Read :meth:`to_dict`'s output back. Also reads the reports written before this
        class (markers' summaries, ``session_report.json``: ``{"failed": {...}, ...}`` whose
        reasons may be lists, the passing episodes in ``training_episodes`` and the
        per-episode records in ``episodes``; ``stage`` names it)."""
        if not isinstance(d, dict):
            raise ConfigError(f"stage report: expected a JSON object, got {type(d).__name__}")
        if "done" in d:
            return cls(d.get("stage", stage or ""), d["done"], d.get("failed", {}), d.get("summary", {}),
                       d.get("details", []))
        rest = {k: v for k, v in d.items() if k not in ("failed", "training_episodes", "passed", "episodes")}
        details = d.get("episodes") if isinstance(d.get("episodes"), list) else []
        return cls(stage or "", d.get("training_episodes", d.get("passed", [])), d.get("failed", {}), rest, details)

    @classmethod
    def from_json(cls, text: str, stage: str | None = None) -> "StageReport":
        try:
            d = json.loads(text)
        except ValueError as exc:
            raise ConfigError(f"stage report: not JSON ({exc})") from None
        return cls.from_dict(d, stage)
