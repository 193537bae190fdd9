"""The main job: session -> align -> denoise -> retarget -> export, in one call.

:func:`process` runs the four stages through their own entry points
(:func:`sync.align_session`, :func:`denoise.denoise_aligned`, the retargeting stage,
:func:`dataset_export.export_lerobot`) into one *processed* folder::

    OUT/process.json     the pointer to the session (relative path) and the robot
    OUT/aligned/         OUT/denoised/   OUT/retargeted/   OUT/lerobot/  (the dataset)

Each stage returns a :class:`~dexvitac_lib.reports.StageReport` (``failed``: episode id ->
one-line reason, the same shape for every stage). Each stage folder gets a completion
marker, ``_COMPLETE.json``, written last, holding that report (without its per-episode
details) and the fingerprint of what the stage read and what ran: the stat of every input file (path,
size, mtime), the stage's full settings (its config dataclass, every field) and a hash of
the stage's code (the source of its entry module and of every ``dexvitac_lib`` module it
imports, transitively). A stage whose marker matches is skipped; a stage
without a marker (interrupted) or with a stale one (inputs or settings changed) is
removed and redone. A redone stage rewrites its files, which changes the fingerprint
of the stages reading them, so exactly the stages downstream of a change are redone.

Safety (``safety.py``): the session may neither contain nor lie inside ``OUT``; every
stage folder carries an ownership marker written before the stage puts anything in it,
and only a marked folder is ever removed (anything else in its place is refused); one
run at a time holds ``OUT``'s lock; the partial folders an export killed half-way left
are removed by the next run.
"""
from __future__ import annotations

import ast
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from dexvitac_lib import __version__
from dexvitac_lib.process.layout import POINTER_FILE, STAGE_DIRS
from dexvitac_lib.dataset.export import VideoConfig, export_lerobot, export_report, is_export
from dexvitac_lib.process.denoise import DenoiseConfig
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.process.quality import QualityConfig
from dexvitac_lib.parallel import is_lost
from dexvitac_lib.reports import StageReport
from dexvitac_lib.safety import (OutputLock, check_disjoint, check_owned, claim_folder, clean_partials, json_field_is, remove_owned)
from dexvitac_lib.process.sync import SyncConfig, read_session_report

STAGES = ("align", "denoise", "retarget", "export")
MARKER_FILE = "_COMPLETE.json"
STAGE_MODULES = {"align": "dexvitac_lib.process.sync", "denoise": "dexvitac_lib.process.denoise",
                 "retarget": "dexvitac_lib.retarget.stage", "export": "dexvitac_lib.dataset.export"}
"""The entry module of each stage; its code hash covers what it imports from the package."""
_PACKAGE_DIR = Path(__file__).resolve().parent


def _retarget_config():
    from dexvitac_lib.retarget.stage import RetargetConfig  # loads the hand models: only when a config is built

    return RetargetConfig()


@dataclass(frozen=True)
class ProcessConfig:
    """Settings of the main job.

    robot: embodiment name (``retarget.robot_names()``). method: alignment method
    ("paper" / "offset"). variant: denoising baseline ("dynamic" / "static").
    workers: episodes processed in parallel, or a ``parallel.Executor`` (backend, address,
    retries; it changes where episodes run, never what they give). video: export encoder settings.
    sync / quality / denoise / retarget: the stages' own configs (every field goes into
    the stage's fingerprint; the gate's ``allow_*`` options let recovered, truncated or
    index-mismatched episodes into training).
    """

    robot: str = "inspire_xarm6"
    method: str = "paper"
    variant: str = "dynamic"
    workers: Any = 2  # int | parallel.Executor
    video: VideoConfig = field(default_factory=VideoConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    denoise: DenoiseConfig = field(default_factory=DenoiseConfig)
    retarget: Any = field(default_factory=_retarget_config)  # retarget.stage.RetargetConfig

    def __post_init__(self) -> None:
        from dexvitac_lib.process.denoise import VARIANTS
        from dexvitac_lib.retarget import get_robot
        from dexvitac_lib.process.sync import METHODS

        get_robot(self.robot)  # ConfigError listing the valid robots
        if self.method not in METHODS:
            raise ConfigError(f"ProcessConfig: unknown alignment method {self.method!r} (choose from {sorted(METHODS)})")
        if self.variant not in VARIANTS:
            raise ConfigError(f"ProcessConfig: unknown denoising variant {self.variant!r} (choose from {VARIANTS})")
        from dexvitac_lib.parallel import as_executor

        as_executor(self.workers)  # ConfigError naming a bad count


# --------------------------------------------------------------------------- markers
def files_fingerprint(*folders: Path) -> list[list[Any]]:
    """[relative path, size, mtime_ns] of every file under the folders (sorted), markers
    of the folders' own stages excluded."""
    rows: list[list[Any]] = []
    for folder in folders:
        folder = Path(folder)
        for p in sorted(folder.rglob("*")):
            if p.is_file() and p.name != MARKER_FILE:
                st = p.stat()
                rows.append([f"{folder.name}/{p.relative_to(folder).as_posix()}", st.st_size, st.st_mtime_ns])
    return rows


def _module_file(name: str, package_dir: Path) -> Path | None:
    """The source file of module ``dexvitac_lib.<...>`` (a package's ``__init__.py``), if any."""
    parts = name.split(".")[1:]
    base = package_dir.joinpath(*parts)
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _imported_modules(f: Path, name: str, package: str) -> set[str]:
    """Package modules that the source ``f`` (module ``name``) imports, anywhere in it."""
    out: set[str] = set()
    is_pkg = f.name == "__init__.py"
    for node in ast.walk(ast.parse(f.read_text(), str(f))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == package)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parent = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                base = ".".join(parent + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base.split(".")[0] != package:
                continue
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # `from . import sync` names modules
    return out


@lru_cache(maxsize=None)
def code_hash(module: str, package_dir: Path = _PACKAGE_DIR) -> str:
    """sha256 over the source of ``module`` and of every module of its package it imports
    (transitively, imports inside functions included), so an edit to any code a stage
    runs changes the stage's fingerprint."""
    package = module.split(".")[0]
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        f = _module_file(name, package_dir)
        if name in seen or f is None:
            continue
        seen[name] = f
        todo.extend(_imported_modules(f, name, package) - set(seen))
    h = hashlib.sha256()
    for name in sorted(seen):
        h.update(name.encode() + b"\0" + seen[name].read_bytes() + b"\0")
    return h.hexdigest()


def fingerprint(stage: str, settings: dict[str, Any], *inputs: Path) -> str:
    """sha256 of the stage name, its settings, the library version, the stage's code hash
    (:func:`code_hash` of ``STAGE_MODULES[stage]``) and its input files."""
    doc = {"stage": stage, "settings": settings, "version": __version__, "code": code_hash(STAGE_MODULES[stage]),
           "files": files_fingerprint(*inputs)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def is_complete(stage_dir: Path, fp: str) -> bool:
    """True when the stage folder's marker exists, carries fingerprint ``fp`` and records no
    episode whose worker was lost (:func:`~dexvitac_lib.parallel.is_lost`): a rerun redoes a
    stage that gave up on a killed worker, and skips one whose failures are the episodes' own."""
    marker = Path(stage_dir) / MARKER_FILE
    try:
        if json.loads(marker.read_text()).get("fingerprint") != fp:
            return False
    except (OSError, ValueError):
        return False
    try:
        return not any(is_lost(why) for why in read_marker(stage_dir).failed.values())
    except RecordingError:
        return False


def write_marker(stage_dir: Path, fp: str, report: StageReport) -> None:
    """The completion marker: the fingerprint and the stage's report without its
    per-episode details (atomically: written to a temporary name, then renamed)."""
    marker = Path(stage_dir) / MARKER_FILE
    tmp = marker.with_suffix(".tmp")
    doc = {"stage": report.stage, "fingerprint": fp, "report": report.to_dict(details=False)}
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True, default=str))
    tmp.replace(marker)


def read_marker(stage_dir: Path) -> StageReport:
    """The report a completed stage's marker holds (also a marker of before
    :class:`StageReport`, whose ``summary`` held the report's fields).

    Raises:
        RecordingError: no readable marker (the stage is not complete).
    """
    try:
        doc = json.loads((Path(stage_dir) / MARKER_FILE).read_text())
        return StageReport.from_dict(doc["report"] if "report" in doc else doc.get("summary", {}), doc.get("stage"))
    except (OSError, ValueError, KeyError, AttributeError, ConfigError):
        raise RecordingError(stage_dir, "stage not complete (no readable marker)") from None


# --------------------------------------------------------------------------- stages
def run_retarget(aligned: Path, out: Path, robot: str, workers: Any, progress: bool, config=None,
                 denoised: Path | None = None) -> StageReport:
    """The retargeting stage (``retarget/stage.py``) over every aligned episode (contact-aware
    where ``denoised`` holds the episode's denoised tactile)."""
    from dexvitac_lib.retarget import stage

    kw = {} if config is None else {"config": config}
    from dexvitac_lib.sim.replay import sim_glove_calibration, sim_mount_calibration

    return stage.retarget_aligned(aligned, out, robot=robot, workers=workers, progress=progress,
                                  calibration=sim_mount_calibration, denoised_root=denoised,
                                  glove_calibration=sim_glove_calibration, **kw)


def process(session_dir: str | Path, out_dir: str | Path, robot: str = "inspire_xarm6", progress: bool = True, *,
            config: ProcessConfig | None = None, force: bool = False) -> dict[str, Any]:
    """Align, denoise, retarget and export a session into ``out_dir`` (see the module doc).

    Args:
        session_dir: the session folder (session.json + episode bags).
        out_dir: the processed folder (created; may hold an earlier run's stages).
        robot: embodiment (overridden by ``config.robot`` when a config is given).
        progress: tqdm bars (over the stages, and inside each stage).
        config: full settings. force: redo every stage.
    Returns:
        {"stages": {stage: "ran" | "skipped"}, "dataset": path, "episodes": exported
        count, "frames": exported frames, "excluded": {episode_id: reason},
        "reports": {stage: StageReport} (a skipped stage's from its marker, without details)}.
    """
    from dexvitac_lib.io.session import load_session

    cfg = config or ProcessConfig(robot=robot)
    session_dir, out = Path(session_dir), Path(out_dir)
    check_disjoint([session_dir], out, input_what="session")
    sess = load_session(session_dir)  # a clear error before anything is written
    if not sess.episodes:
        raise RecordingError(session_dir, "no valid episode in session.json: "
                             + "; ".join(f"{k}: {v}" for k, v in sess.rejected.items()))
    with OutputLock(out, "process"):
        return _process_locked(session_dir, out, cfg, progress, force, dict(sess.rejected))


def _process_locked(session_dir: Path, out: Path, cfg: ProcessConfig, progress: bool, force: bool,
                    excluded: dict[str, str]) -> dict[str, Any]:
    """:func:`process` once ``out`` is locked (``excluded``: the refused index entries)."""
    from tqdm.auto import tqdm

    from dexvitac_lib.process.denoise import denoise_aligned
    from dexvitac_lib.process.sync import align_session

    pointer = {"session_dir": os.path.relpath(session_dir.resolve(), out.resolve()), "robot": cfg.robot}
    text = json.dumps(pointer, indent=2) + "\n"
    if (out / POINTER_FILE).is_file():
        try:
            ours = "session_dir" in json.loads((out / POINTER_FILE).read_text())
        except (OSError, ValueError, TypeError):
            ours = False
        if not ours:
            raise ConfigError(f"{out / POINTER_FILE} exists and is not a process pointer: refusing to overwrite it")
    elif (out / POINTER_FILE).exists() or (out / POINTER_FILE).is_symlink():
        raise ConfigError(f"{out / POINTER_FILE} is not a regular file: refusing to overwrite it")
    if not (out / POINTER_FILE).exists() or (out / POINTER_FILE).read_text() != text:
        (out / POINTER_FILE).write_text(text)
    d = {s: out / STAGE_DIRS[s] for s in STAGES}
    clean_partials(out, STAGE_DIRS["export"])

    def align() -> StageReport:
        return align_session(session_dir, d["align"], method=cfg.method, workers=cfg.workers, progress=progress,
                             config=cfg.sync, quality_config=cfg.quality)

    def denoise_() -> StageReport:
        return denoise_aligned(d["align"], d["denoise"], config=cfg.denoise, variant=cfg.variant, workers=cfg.workers,
                               progress=progress)

    def retarget() -> StageReport:
        return run_retarget(d["align"], d["retarget"], cfg.robot, cfg.workers, progress, cfg.retarget, d["denoise"])

    def export() -> StageReport:
        skip = {k: f"{STAGE_DIRS[s]}: {v}" for s in ("denoise", "retarget") for k, v in read_marker(d[s]).failed.items()}
        export_lerobot(out, d["export"], video=cfg.video, overwrite=True, progress=progress, robot_type=cfg.robot,
                       exclude=skip, workers=cfg.workers)
        return export_report(d["export"])

    plan: list[tuple[str, Callable[[], StageReport], dict[str, Any], tuple[Path, ...]]] = [
        ("align", align, {"method": cfg.method, "sync": asdict(cfg.sync), "quality": asdict(cfg.quality)}, (session_dir,)),
        ("denoise", denoise_, {"variant": cfg.variant, "denoise": asdict(cfg.denoise)}, (d["align"],)),
        ("retarget", retarget, {"robot": cfg.robot, "retarget": asdict(cfg.retarget),
                                "glove_calibration": "prompted poses (simulated operators)"}, (d["align"], d["denoise"])),
        ("export", export, {"video": asdict(cfg.video)}, (d["align"], d["denoise"], d["retarget"])),
    ]
    status: dict[str, str] = {}
    reports: dict[str, StageReport] = {}
    with tqdm(total=len(plan), desc="process", unit="stage", disable=not progress) as bar:
        for name, run, settings, inputs in plan:
            bar.set_postfix_str(name)
            fp = fingerprint(name, settings, *inputs)
            if not force and is_complete(d[name], fp):
                status[name] = "skipped"
                reports[name] = read_marker(d[name])
            else:
                legacy = json_field_is(MARKER_FILE, "stage", name)  # folders of runs before ownership markers
                if name != "export":  # the export replaces its folder atomically itself
                    remove_owned(d[name], name, legacy)
                    claim_folder(d[name], name)
                else:
                    check_owned(d[name], name, lambda f: legacy(f) or is_export(f))
                reports[name] = run()
                write_marker(d[name], fp, reports[name])
                status[name] = "ran"
            bar.update()
    # the first stage to fail an episode gives its reason (the export's exclusions carry the
    # denoise / retarget failures; a later stage failing on an already-excluded episode
    # only repeats the consequence)
    for name in ("align", "export"):
        for k, v in reports[name].failed.items():
            excluded.setdefault(k, v)
    summary = reports["export"].summary
    return {"stages": status, "dataset": str(d["export"]), "episodes": summary["total_episodes"],
            "frames": summary["total_frames"], "excluded": excluded, "reports": reports}
