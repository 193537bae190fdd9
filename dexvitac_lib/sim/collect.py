"""A simulated collection session: many episodes of one or more tasks, one session folder.

``collect_session`` runs :func:`~dexvitac_lib.sim.rig.run_episode` for each planned
episode, writes each under ``out_dir/<episode_id>/`` and indexes them in
``session.json`` (:mod:`dexvitac_lib.io.session`), failures included.

Session timing (for demos/hour, as in the paper's Fig. 7): episodes follow each other on
one session clock. After each demonstration the operator resets the scene (puts the
bulb back, returns the fruit, re-seats the marker) and restarts the recording; that reset
takes a few seconds, drawn from a log-normal with a median of ``RESET_MEDIAN_S`` and a
log-spread of ``RESET_SIGMA`` (90 % between ~2.5 and ~8 s: a right-skewed human task
time, with an occasional fumble), clipped to ``RESET_RANGE_S``. When the session moves on
to another task the scene is swapped, drawn uniformly from ``TASK_SWITCH_S``. The
episode's host stamps start at its session-clock start, so the bags and the index agree.

The paper's 248 demos/hour equals 3600 / 14.5 s, its mean demo time alone; a session's
``session.demos_per_hour`` counts the resets too, so it comes out lower for the same
demo times (3600 / mean duration is the paper's figure).
"""
from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Sequence

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.session import EpisodeRecord, Session
from dexvitac_lib.parallel import Executor, as_executor, iter_episodes
from dexvitac_lib.sim.rig import SIM_EPOCH_NS, RigConfig, SimulatedEpisode, simulate_episode, write_episode

RESET_MEDIAN_S = 4.5
RESET_SIGMA = 0.35
RESET_RANGE_S = (1.5, 20.0)
TASK_SWITCH_S = (60.0, 180.0)
_NS = 1_000_000_000


def task_list(task: str | Sequence[str]) -> list[str]:
    """The tasks a session covers: one name (of ``RECORDABLE``), "all" (the paper's four
    tasks, ``TASKS``) or a list."""
    from dexvitac_lib.sim.tasks import RECORDABLE, TASKS

    names = list(TASKS) if task == "all" else [task] if isinstance(task, str) else list(task)
    unknown = [t for t in names if t not in RECORDABLE]
    if unknown or not names:
        raise ConfigError(f"unknown task(s) {unknown or names}; known: {sorted(RECORDABLE)} or 'all'")
    if len(set(names)) != len(names):
        raise ConfigError(f"task list repeats a task: {names}")
    return names


def episode_seed(seed: int, task: str, index: int) -> int:
    """The seed of episode ``index`` of ``task`` in a session with master ``seed``: the
    same episode whatever other tasks the session holds."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(task.encode()), int(index)]).generate_state(1)[0])


def reset_time_s(rng: np.random.Generator) -> float:
    """One scene reset between demonstrations, s (see the module docstring)."""
    return float(np.clip(RESET_MEDIAN_S * math.exp(RESET_SIGMA * rng.standard_normal()), *RESET_RANGE_S))


def collect_session(task: str | Sequence[str], episodes: int, seed: int, out_dir: str | Path, *,
                    camera: bool = True, camera_size: tuple[int, int] = (224, 224),
                    operators: Sequence[str] = ("op1", "op2"), environment: str = "sim_lab",
                    progress: bool = True, duration_s: float | None = None,
                    config: RigConfig | None = None, workers: int | Executor = 1) -> Session:
    """Record a session of simulated demonstrations.

    Args:
        task: a task name, "all" or a list of names; ``episodes`` are recorded per task,
            task by task.
        episodes: episodes per task (>= 1).
        seed: master seed; each episode's seed is :func:`episode_seed`.
        out_dir: the new session folder (must not hold a session).
        camera, camera_size: as :func:`run_episode`.
        operators: who demonstrates, in turn (episode i of a task: ``operators[i % n]``).
        environment: label written to each episode record.
        progress: show a tqdm progress bar.
        duration_s: cut every episode at this many simulated seconds (None: full demos).
        config: sensor models for every episode.
        workers: episodes simulated at once, in that many processes (1: in this one), or an
            Executor (a Ray cluster). Each episode depends on its seed alone and the session
            writes them in plan order, so the session is the same for any number of workers
            and either backend. The driver writes the bags (episodes follow each other on one
            session clock), so simulated episodes travel back to it.
    Returns:
        the saved :class:`~dexvitac_lib.io.session.Session` (``session.json`` is rewritten
        after every episode, so an interrupted session keeps what it recorded).
    """
    from tqdm import tqdm

    names = task_list(task)
    workers = as_executor(workers)
    if int(episodes) < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    operators = list(operators)
    if not operators or not all(isinstance(o, str) and o for o in operators):
        raise ConfigError(f"operators must be non-empty names, got {operators}")
    width, height = (int(v) for v in camera_size)
    session = Session.create(out_dir, extra={
        "generator": "dexvitac_lib.sim.collect", "simulated": True, "seed": int(seed),
        "tasks": names, "episodes_per_task": int(episodes), "camera": bool(camera),
        "camera_size": [width, height] if camera else None, "operators": operators,
        "reset_model": {"distribution": "lognormal", "median_s": RESET_MEDIAN_S, "sigma": RESET_SIGMA,
                        "range_s": list(RESET_RANGE_S), "task_switch_s": list(TASK_SWITCH_S)},
    })
    timing = np.random.default_rng([int(seed), zlib.crc32(b"session-timing")])
    clock_ns = SIM_EPOCH_NS
    plan = [(t, i) for t in names for i in range(int(episodes))]
    jobs = [(name, episode_seed(seed, name, i), camera, (width, height), operators[i % len(operators)], duration_s,
             config) for name, i in plan]
    bar = tqdm(plan, desc="collect", unit="ep", disable=not progress)
    n_ok = 0
    sims = iter_episodes(_simulate_job, jobs, workers, outputs=[session.root])
    try:
        for k, ((name, i), sim) in enumerate(zip(plan, sims)):
            if k > 0:
                gap = timing.uniform(*TASK_SWITCH_S) if name != plan[k - 1][0] else reset_time_s(timing)
                clock_ns += int(round(gap * _NS))
            episode_id = f"{name}_{i:04d}"
            result = write_episode(sim, session.root / episode_id, start_ns=clock_ns)
            end_ns = clock_ns + int(round(result.duration_s * _NS))
            session.add(EpisodeRecord(
                episode_id=episode_id, task=name, environment=environment, operator=sim.operator,
                start_ns=clock_ns, end_ns=end_ns, duration_s=result.duration_s,
                outcome="success" if result.success else "failure", path=episode_id))
            session.save()
            n_ok += result.success
            bar.update()
            bar.set_postfix(task=name, success=f"{n_ok}/{k + 1}")
            clock_ns = end_ns
    finally:
        sims.close()
    bar.close()
    return session


def _simulate_job(job: tuple) -> SimulatedEpisode:
    """One planned episode's simulation (a module-level function: it runs in a worker)."""
    name, seed, camera, size, operator, duration_s, config = job
    return simulate_episode(name, seed, camera=camera, camera_size=size, operator=operator, duration_s=duration_s,
                            config=config)
