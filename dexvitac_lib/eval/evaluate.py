"""The evaluator: N held-out closed-loop trials per task, in parallel, with their uncertainty.

``python -m dexvitac_lib evaluate --policy P --task T --trials N --seed-start S --out DIR``

- Trials: trial i of a task is its scene drawn from seed ``S + i`` exactly as the rig draws
  a demonstration's scene from its episode seed (hidden parameters, object poses). The
  oracle instead runs each recorded demonstration's own scene (its seed).
- Held out: the policy's training seeds (from its checkpoint's metadata, or the seeds of
  the dataset's source session: ``meta/dexvitac.json`` -> session -> each episode's
  ``sim_episode.json``) must not contain any trial's (task, seed); an overlap is refused.
- Parallel: trials run in ``--workers`` processes (each dies with this one, see
  :mod:`dexvitac_lib.parallel`) with a progress bar. An exception inside a rollout and a
  worker killed mid-rollout both give that trial an ``error`` record with its seed; the
  others complete. An errored trial counts as a failure in the success rate and is
  counted separately.
- Outputs in ``DIR``: ``trials.csv`` (one row per trial), ``summary.json`` (per task:
  trials, successes, errors, rate, Wilson 95 % interval, failure modes; the mean over
  tasks as the paper's "Avg."; the command, git commit, config, wall time) and with
  ``--video`` one MP4 per task (its first trial) under ``videos/``.
- Deterministic: a rollout depends only on the policy, the task and the seed (numpy and
  torch are seeded with the trial's seed in the worker; one torch thread per worker).

Policies (``--policy``): ``hold`` (does nothing), ``oracle`` (replays the retargeted
demonstrations of a processed folder, ``--demos``), a checkpoint folder (an ACT policy,
``models/act``, with ``--dataset`` its training export), or ``package.module:function``,
a factory ``function(trial) -> Policy`` (an external policy; it declares its own
training seeds in its spec, checked per trial).
"""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dexvitac_lib.errors import ConfigError, DexViTacError, RecordingError
from dexvitac_lib.parallel import Executor, as_executor, map_episodes
from dexvitac_lib.eval.rollout import (DEFAULT_ROBOT, HoldPolicy, OraclePolicy, Policy, RolloutConfig, Trial, run_rollout)

TASKS = ("pipetting", "erasing", "insertion", "fruit")
TRIALS_FILE = "trials.csv"
SUMMARY_FILE = "summary.json"
Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
BUILTIN = ("hold", "oracle")


# ----------------------------------------------------------------- statistics ----
def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (Wilson 1927), default 95 %.

    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at
    0 or n successes. ``n == 0`` gives (0, 1): nothing is known."""
    if n < 0 or not 0 <= successes <= n:
        raise ConfigError(f"wilson_interval: need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


# ----------------------------------------------------------------- held-out seeds ----
def session_seeds(session_dir: str | Path) -> dict[str, set[int]]:
    """{task: scene seeds} of a simulated session's episodes (their ``sim_episode.json``).

    Raises:
        RecordingError: an episode without a readable sidecar (its seed is unknown, so
            disjointness could not be guaranteed).
    """
    from dexvitac_lib.io.session import load_session
    from dexvitac_lib.sim.replay import load_sim_episode

    sess = load_session(session_dir)
    out: dict[str, set[int]] = {}
    for rec in sess.episodes:
        meta = load_sim_episode(sess.episode_dir(rec))
        out.setdefault(str(meta["task"]), set()).add(int(meta["seed"]))
    return out


def check_held_out(trials: Sequence[Trial], train_seeds: dict[str, Any]) -> None:
    """Refuse trials whose (task, seed) is a training demonstration's scene."""
    clash = sorted((t.task, t.seed) for t in trials if t.seed in set(train_seeds.get(t.task, ())))
    if clash:
        shown = ", ".join(f"{task} seed {seed}" for task, seed in clash[:5])
        raise ConfigError(f"{len(clash)} evaluation trial(s) would run on training scenes ({shown}"
                          f"{', ...' if len(clash) > 5 else ''}); choose another --seed-start")


def plan_trials(tasks: Sequence[str], n: int, seed_start: int) -> list[Trial]:
    """Trial i of each task on seed ``seed_start + i`` (indices run over all tasks)."""
    if n < 1:
        raise ConfigError(f"--trials must be >= 1, got {n}")
    if seed_start < 0:
        raise ConfigError(f"--seed-start must be >= 0, got {seed_start}")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ConfigError(f"unknown task(s) {unknown}; known: {list(TASKS)}")
    return [Trial(k * n + i, task, seed_start + i) for k, task in enumerate(tasks) for i in range(n)]


# ----------------------------------------------------------------- policies ----
@dataclass(frozen=True)
class PolicySource:
    """Where a policy comes from (picklable: each worker builds its own).

    Attributes:
        policy: "hold", "oracle" or a checkpoint folder.
        demos: the oracle's processed folder (``process.json`` naming the session,
            ``retargeted/<episode_id>/``).
        robot: embodiment of the built-in policies.
        dataset: a checkpoint's training export (its seeds are held out, its stats and
            task index read).
        visual_weights: the frozen visual encoder's weights folder (a checkpoint reading
            camera images; default: the one its metadata names).
    """

    policy: str
    demos: str | None = None
    robot: str = DEFAULT_ROBOT
    dataset: str | None = None
    visual_weights: str | None = None

    def __post_init__(self) -> None:
        if self.policy == "oracle" and self.demos is None:
            raise ConfigError("the oracle policy replays recorded demonstrations: pass --demos PROCESSED_DIR")
        if self.policy not in BUILTIN and not Path(self.policy).is_dir() and not _is_factory(self.policy):
            raise ConfigError(f"--policy {self.policy}: neither {', '.join(BUILTIN)}, a checkpoint folder nor "
                              "a factory 'package.module:function'")

    @property
    def builtin(self) -> bool:
        """No training data (hold, oracle, a factory): nothing to hold out."""
        return self.policy in BUILTIN or _is_factory(self.policy)


def _is_factory(policy: str) -> bool:
    mod, sep, fn = policy.partition(":")
    return bool(sep) and mod.replace(".", "").replace("_", "").isalnum() and fn.isidentifier() and not Path(policy).exists()


def _demo_episodes(demos: str | Path) -> list[tuple[str, str, Path, Path]]:
    """(episode_id, task, retargeted dir, bag dir) of a processed folder's successful
    demonstrations, in session order."""
    from dexvitac_lib.process.layout import POINTER_FILE
    from dexvitac_lib.io.session import load_session

    demos = Path(demos)
    try:
        pointer = json.loads((demos / POINTER_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(demos / POINTER_FILE, f"not a processed folder ({exc.__class__.__name__})") from None
    sess = load_session((demos / pointer["session_dir"]).resolve())
    return [(r.episode_id, r.task, demos / "retargeted" / r.episode_id, sess.episode_dir(r))
            for r in sess.episodes if r.outcome == "success" and (demos / "retargeted" / r.episode_id).is_dir()]


def oracle_trials(demos: str | Path, tasks: Sequence[str], n: int) -> list[Trial]:
    """Up to ``n`` trials per task: the scenes of the first successful demonstrations."""
    trials: list[Trial] = []
    for task in tasks:
        eps = [e for e in _demo_episodes(demos) if e[1] == task][:n]
        if not eps:
            raise ConfigError(f"{demos}: no successful, retargeted {task} demonstration for the oracle")
        for eid, _, rt, bag in eps:
            trials.append(OraclePolicy(rt, bag).trial(len(trials)))
    return trials


def build_policy(source: PolicySource, trial: Trial) -> Policy:
    """The policy for one trial (the oracle: the trial's demonstration; a checkpoint:
    loaded once per process)."""
    if source.policy == "hold":
        return HoldPolicy(source.robot)
    if source.policy == "oracle":
        for eid, _, rt, bag in _demo_episodes(source.demos):
            if eid == trial.demo:
                return OraclePolicy(rt, bag, source.robot)
        raise ConfigError(f"{source.demos}: no demonstration {trial.demo!r}")
    if _is_factory(source.policy):  # an external policy: factory(trial) -> Policy
        import importlib

        mod, _, fn = source.policy.partition(":")
        return getattr(importlib.import_module(mod), fn)(trial)
    return _cached_checkpoint(source)


_CHECKPOINTS: dict[PolicySource, Policy] = {}


def _cached_checkpoint(source: PolicySource) -> Policy:
    """A checkpoint policy, loaded once per process."""
    if source not in _CHECKPOINTS:
        from dexvitac_lib.eval.checkpoint_policy import load_checkpoint_policy

        _CHECKPOINTS[source] = load_checkpoint_policy(source.policy, source.dataset, source.visual_weights)
    return _CHECKPOINTS[source]


def policy_train_seeds(source: PolicySource) -> dict[str, Any]:
    """The training seeds a policy must be held out from (built-ins: none)."""
    if source.builtin:
        return {}
    return dict(_cached_checkpoint(source).spec.train_seeds)


# ----------------------------------------------------------------- running trials ----
@dataclass(frozen=True)
class Job:
    source: PolicySource
    trial: Trial
    rollout: RolloutConfig


def _seed_everything(seed: int) -> None:
    np.random.seed(seed % 2**32)
    if "torch" in sys.modules:
        import torch

        torch.manual_seed(seed)


def run_job(job: Job) -> dict[str, Any]:
    """One trial; never raises: an exception becomes an ``error`` record with its seed."""
    t0 = time.perf_counter()
    try:
        _seed_everything(job.trial.seed)
        return run_rollout(build_policy(job.source, job.trial), job.trial, job.rollout)
    except Exception as exc:  # noqa: BLE001 - any crash of a rollout is a recorded trial, never dropped
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" at {Path(last.filename).name}:{last.lineno}" if last and not isinstance(exc, DexViTacError) else ""
        return error_record(job.trial, f"{exc.__class__.__name__}: {exc}{where}", time.perf_counter() - t0)


def error_record(trial: Trial, error: str, wall_s: float = 0.0) -> dict[str, Any]:
    return {"trial": trial.index, "task": trial.task, "seed": int(trial.seed), "demo": trial.demo or "",
            "status": "error", "success": False, "reason": "", "failure_mode": "error", "error": error,
            "wall_s": round(wall_s, 3)}


def run_jobs(jobs: Sequence[Job], workers: "int | Executor" = 1, progress: bool = True,
             out: str | Path | None = None) -> list[dict[str, Any]]:
    """Every job's record, in job order. ``workers`` > 1 (or an Executor): rollout processes
    (spawned, so no simulator state is shared) or Ray tasks, fed one job at a time; a worker
    that dies mid-rollout (killed, out of memory) is replaced and its trial rerun up to the
    executor's ``retries``, then recorded as an error, and the other trials complete.
    ``out``: the output folder (refused while another run locks it)."""
    return map_episodes(run_job, jobs, workers, "evaluate", progress, unit="trial", start="spawn",
                        lost=lambda job, why: error_record(job.trial, why), outputs=[] if out is None else [out],
                        inputs=lambda job: (job.source.demos, job.source.dataset, job.source.visual_weights,
                                            None if job.source.builtin else job.source.policy))


# ----------------------------------------------------------------- summary ----
def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per task: trials, successes, errors, rate, Wilson 95 % interval, failure modes;
    ``mean_rate``: the mean of the task rates (the paper's "Avg."); ``pooled``: all
    trials together with their interval."""
    per_task: dict[str, Any] = {}
    for task in dict.fromkeys(r["task"] for r in records):
        rs = [r for r in records if r["task"] == task]
        k, n = sum(bool(r["success"]) for r in rs), len(rs)
        lo, hi = wilson_interval(k, n)
        per_task[task] = {"trials": n, "successes": k, "errors": sum(r["status"] == "error" for r in rs),
                          "rate": k / n, "ci95": [lo, hi],
                          "failure_modes": dict(Counter(r["failure_mode"] for r in rs if not r["success"]))}
    k = sum(bool(r["success"]) for r in records)
    n = len(records)
    return {"per_task": per_task,
            "mean_rate": float(np.mean([v["rate"] for v in per_task.values()])) if per_task else math.nan,
            "pooled": {"trials": n, "successes": k, "rate": k / n if n else math.nan, "ci95": list(wilson_interval(k, n))}}


_CSV_FIELDS = ("trial", "task", "seed", "demo", "status", "success", "failure_mode", "reason", "error", "steps",
               "sim_s", "wall_s", "policy_s", "peak_pad_n", "stats")


def write_trials_csv(path: str | Path, records: Sequence[dict[str, Any]]) -> Path:
    """One row per trial; ``peak_pad_n`` and ``stats`` as JSON."""
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in records:
            row = {k: r.get(k, "") for k in _CSV_FIELDS}
            for k in ("peak_pad_n", "stats"):
                row[k] = json.dumps(r[k], sort_keys=True) if k in r else ""
            w.writerow(row)
    return path


def git_commit() -> str:
    """The repository's commit (``+dirty`` with uncommitted changes), or "unknown"."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if head.returncode:
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation (see the module docstring).

    Attributes:
        tasks: the tasks; trials: per task; seed_start: the first scene seed; workers:
        rollout processes or an Executor; video: an MP4 of each task's first trial; rollout: how
        rollouts run (camera, duration cap).
    """

    tasks: tuple[str, ...] = TASKS
    trials: int = 30
    seed_start: int = 1_000_000
    workers: "int | Executor" = 1
    video: bool = False
    rollout: RolloutConfig = RolloutConfig()

    def __post_init__(self) -> None:
        as_executor(self.workers)  # ConfigError naming a bad count


def evaluate(source: PolicySource, out_dir: str | Path, cfg: EvalConfig = EvalConfig(), *,
             command: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Run the evaluation and write ``trials.csv``, ``summary.json`` (and videos) in ``out_dir``.

    Raises:
        ConfigError: trials on training seeds, a policy for another robot / layout /
            task (checked before any rollout), bad settings.
    Returns:
        the summary (as written).
    """
    wall0 = time.perf_counter()
    if source.policy == "oracle":
        trials = oracle_trials(source.demos, cfg.tasks, cfg.trials)
    else:
        trials = plan_trials(cfg.tasks, cfg.trials, cfg.seed_start)
        check_held_out(trials, policy_train_seeds(source))
        _check_policy(source, cfg, trials)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    first = {t.task: t.index for t in reversed(trials)}
    jobs = []
    for t in trials:
        rc = cfg.rollout
        if cfg.video and first[t.task] == t.index:
            rc = replace(rc, camera_size=rc.camera_size or (160, 160), record_frames=True)
        jobs.append(Job(source, t, rc))
    records = run_jobs(jobs, cfg.workers, progress, out=out)
    videos = {}
    for r in records:
        frames = r.pop("frames", None)
        if frames is not None:
            path = write_rollout_video_for(out, r, frames)
            videos[r["task"]] = str(path.relative_to(out))
    write_trials_csv(out / TRIALS_FILE, records)
    summary = {"policy": source.policy if source.builtin else os.path.relpath(source.policy, out),
               **summarize(records), "videos": videos,
               "command": command or " ".join(["python -m dexvitac_lib", *sys.argv[1:]]), "git_commit": git_commit(),
               "config": {"source": asdict(source), **asdict(cfg)}, "simulated": True,
               "wall_s": round(time.perf_counter() - wall0, 2)}
    for key in ("policy", "demos", "dataset", "visual_weights"):  # no machine paths in the results
        v = summary["config"]["source"][key]
        if v is not None and (key != "policy" or not source.builtin):
            summary["config"]["source"][key] = os.path.relpath(v, out)
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    return summary


def _check_policy(source: PolicySource, cfg: EvalConfig, trials: Sequence[Trial]) -> None:
    """A checkpoint's robot, action layout, state size and tasks against the evaluation's
    environment, before any rollout (:func:`~.rollout.check_compatible`)."""
    if source.builtin:
        return
    from dexvitac_lib.eval.rollout import check_compatible, make_env

    spec = _cached_checkpoint(source).spec
    if spec.robot != cfg.rollout.robot:
        raise ConfigError(f"{source.policy}: a policy for robot {spec.robot!r}, evaluation on {cfg.rollout.robot!r}")
    if spec.tasks is not None:
        missing = [t for t in cfg.tasks if t not in spec.tasks]
        if missing:
            raise ConfigError(f"{source.policy}: the policy was not trained on {missing} (its tasks: {list(spec.tasks)})")
    env = make_env(spec, trials[0], cfg.rollout)
    try:
        check_compatible(spec, env, trials[0].task)
    except ConfigError as exc:
        raise ConfigError(f"{source.policy}: {exc}") from None
    finally:
        env.close()


def write_rollout_video_for(out: Path, record: dict[str, Any], frames: dict[str, Any]) -> Path:
    from dexvitac_lib.eval.video import write_rollout_video

    return write_rollout_video(out / "videos" / f"{record['task']}_seed{record['seed']}.mp4", frames["image"],
                               frames["tactile"])


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, (tuple, set)):
        return list(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def run_cli(args) -> int:
    """``python -m dexvitac_lib evaluate`` (arguments: see ``__main__``)."""
    tasks = TASKS if args.task == "all" else (args.task,)
    source = PolicySource(str(args.policy), demos=None if args.demos is None else str(args.demos), robot=args.robot,
                          dataset=None if args.dataset is None else str(args.dataset),
                          visual_weights=None if args.visual_weights is None else str(args.visual_weights))
    cfg = EvalConfig(tasks=tasks, trials=args.trials, seed_start=args.seed_start, workers=args.workers,
                     video=args.video, rollout=RolloutConfig(robot=args.robot, layout=args.layout, max_duration_s=args.max_duration))
    summary = evaluate(source, args.out, cfg)
    for task, row in summary["per_task"].items():
        lo, hi = row["ci95"]
        print(f"{task:10s} {row['successes']:3d}/{row['trials']:<3d} = {100 * row['rate']:5.1f} % "
              f"[{100 * lo:.1f}, {100 * hi:.1f}]  errors {row['errors']}  {row['failure_modes']}")
    print(f"mean over tasks {100 * summary['mean_rate']:.1f} %; wall {summary['wall_s']:.0f} s -> {args.out}")
    return 0
