"""Does a task need touch? The same scripted demonstrator with and without it, and how
much of the pre-contact camera view the hidden quantities change.

* :func:`demo_episode` plays one task's demonstrator on one seed - the same scene, hand
  and operator as :func:`dexvitac_lib.sim.rig.run_episode` draws for that seed, felt
  forces as the rig computes them (k x penetration per pad), no sensor models - either
  with touch or blind (``Task(blind=True)``: touch replaced by the forces the
  demonstrator's model predicts from what the camera shows, with the camera's errors,
  and the prior means of what it cannot show).
* :func:`pixel_change` renders the first fisheye frame (the hand at its start pose, before
  any contact) with a task's invisible quantities at the low and at the high ends of
  their ranges, and counts the pixels that differ.
* :func:`touch_necessity` runs both over seeds, one row per task.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pybullet as p

from dexvitac_lib.errors import ConfigError

CONTACT_TOLERANCE_S = 0.04
"""How closely a replayed demonstration's first contacts must match the recording's: the
recorded contact flags are per 60 Hz tactile frame (flagged when any 1 kHz sample in it
touched, stamped at the frame's end), so a first contact is known to one frame (16.7 ms);
a dropped frame can hide one more; 40 ms covers two frames and a step."""
PIXEL_TOLERANCE = 8
"""A pixel counts as changed when a channel differs by more than this (0-255): above the
renderer's anti-aliasing and shading jitter of an unchanged scene."""


@dataclass
class DemoResult:
    """One demonstrator episode: success, reason, simulated and wall seconds, and when
    each finger's pad first touched anything ((5,) s, NaN: never)."""

    task: str
    seed: int
    blind: bool
    success: bool
    reason: str
    sim_s: float
    wall_s: float
    first_contact_s: np.ndarray


def _task(name: str, seed: int, *, blind: bool, operator: str | None = None):
    from dexvitac_lib.sim.rig import _rng, operator_style
    from dexvitac_lib.sim.tasks import TASKS

    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name](_rng(seed, "task"), operator=None if operator is None else operator_style(operator),
                       blind=blind)


def demo_episode(name: str, seed: int, *, blind: bool = False, operator: str | None = None) -> DemoResult:
    """Play task ``name``'s demonstrator for ``seed`` to its end (see the module doc)."""
    return _play(_task(name, seed, blind=blind, operator=operator), seed)


def replay_demonstration(sim_episode, *, blind: bool = False, duration_s: float | None = None) -> DemoResult:
    """Play a recorded episode's demonstrator again in its scene rebuilt from the sidecar
    alone (``rig.rebuild_scene``: recorded placements, hidden parameters and the
    demonstrator's generators, no seed), without sensor models. With the same physics
    this is the same person's same motions: the outcome and the contacts should repeat.
    ``DemoResult.first_contact_s`` gives, per finger, when its pad first touched.
    ``duration_s``: stop there (as ``run_episode(duration_s=...)``); None: to the end."""
    from dexvitac_lib.sim.rig import scene_from_episode
    from dexvitac_lib.sim.tasks.base import Task

    scene = sim_episode if isinstance(sim_episode, dict) and "objects" in sim_episode \
        else scene_from_episode(sim_episode)
    return _play(Task.from_scene(scene, blind=blind), -1, duration_s)


def recorded_first_contact(bag_dir) -> np.ndarray:
    """(5,) s: per finger, the true time of the episode's first recorded tactile frame
    flagged in contact (``tactile_truth.npz`` + ``truth.parquet``); NaN: never."""
    from dexvitac_lib.io import truth

    tt = truth.read_tactile_truth(bag_dir)
    rows = truth.read_truth(bag_dir)
    if tt is None or rows is None:
        raise ConfigError(f"{bag_dir}: no tactile_truth.npz / truth.parquet (not a simulated episode)")
    t = rows[rows["stream"] == "tactile"].sort_values("index")["t_true_ns"].to_numpy() / 1e9
    out = np.full(tt["contact"].shape[1], np.nan)
    for i in range(out.size):
        hit = np.nonzero(tt["contact"][:, i])[0]
        if hit.size:
            out[i] = t[hit[0]]
    return out


def _play(task, seed: int, duration_s: float | None = None) -> DemoResult:
    from dexvitac_lib.sim import world
    from dexvitac_lib.bodies.human_hand import HandParams, HumanHand
    from dexvitac_lib.sim.tactile import hand_touch

    wall0 = time.perf_counter()
    name, blind = task.name, task.blind
    first = np.full(5, np.nan)
    client = world.connect()
    try:
        hand = HumanHand(client, HandParams())
        task.build(client, hand)
        dt_ns = int(round(world.timestep(client) * 1e9))
        limit_s = task.duration_s * 1.5 if duration_s is None else float(duration_s)  # as the rig
        n_max = int(np.ceil(limit_s * 1e9 / dt_ns))
        touch = np.zeros(5)
        t = 0.0
        for k in range(1, n_max + 1):
            cmd = task.command((k - 1) * dt_ns / 1e9, hand, touch)  # times computed as the rig does
            hand.set_wrist_pose(cmd.wrist_pos, cmd.wrist_quat)
            hand.set_joint_targets(cmd.joints)
            p.stepSimulation(physicsClientId=client)
            t = k * dt_ns / 1e9
            task.on_step(client, t)
            touch = hand_touch(client, hand)
            first[np.isnan(first) & (touch > 0)] = t
            if task.done(t):
                break
        ok, why = task.outcome()
    finally:
        world.disconnect(client)
    return DemoResult(name, int(seed), bool(blind), bool(ok), str(why), t, time.perf_counter() - wall0, first)


def _first_frame(name: str, seed: int, hidden: dict, size: int) -> np.ndarray:
    from dexvitac_lib.io.streams import FisheyeIntrinsics
    from dexvitac_lib.sim import world
    from dexvitac_lib.sim.fisheye import FisheyeCamera
    from dexvitac_lib.bodies.human_hand import HandParams, HumanHand

    task = _task(name, seed, blind=False)
    task.hidden.update(hidden)
    client = world.connect()
    try:
        hand = HumanHand(client, HandParams())
        task.build(client, hand)
        cam = FisheyeCamera(FisheyeIntrinsics.equidistant(size, size))
        return cam.render(client, *hand.camera_mount_pose())
    finally:
        world.disconnect(client)


def _extreme(value, end: float):
    return [end] * len(value) if isinstance(value, list) else end


def pixel_change(name: str, seed: int, *, which: str = "invisible", size: int = 224) -> tuple[int, int]:
    """(changed, total) pixels of the pre-contact fisheye frame between the task's
    ``which`` ("invisible" or "seen") hidden quantities all at their low and all at their
    high ends; (0, total) when the task has none."""
    from dexvitac_lib.sim.tasks import TASKS

    ranges = getattr(TASKS[name], which)
    base = _task(name, seed, blind=False).hidden
    lo = {k: _extreme(base[k], r[0]) for k, r in ranges.items()}
    hi = {k: _extreme(base[k], r[1]) for k, r in ranges.items()}
    if not ranges:
        return 0, size * size
    a, b = _first_frame(name, seed, lo, size), _first_frame(name, seed, hi, size)
    diff = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > PIXEL_TOLERANCE
    return int(diff.sum()), size * size


@dataclass
class NecessityRow:
    """Per task: demonstrator successes with touch and blind over ``seeds``, and the
    pixel change of the pre-contact view (invisible quantities; seen ones for reference)."""

    task: str
    seeds: list[int]
    touch: list[DemoResult]
    blind: list[DemoResult]
    pixels_invisible: tuple[int, int]
    pixels_seen: tuple[int, int]

    @property
    def touch_rate(self) -> float:
        return float(np.mean([r.success for r in self.touch]))

    @property
    def blind_rate(self) -> float:
        return float(np.mean([r.success for r in self.blind]))


def _demo_job(job: tuple) -> DemoResult:
    """One (task, seed, blind) episode (module level: it runs in a worker process)."""
    name, seed, blind = job
    return demo_episode(name, seed, blind=blind)


def touch_necessity(tasks: Sequence[str], seeds: Sequence[int], *, pixel_size: int = 224,
                    progress: bool = True, workers: int = 1) -> list[NecessityRow]:
    """Run every task's demonstrator with touch and blind on ``seeds``, and measure the
    pixel change (on the first seed). ``workers``: episodes run at once, in that many
    processes (each episode depends on its task, seed and mode alone: the same rows for
    any number)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    if int(workers) < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    jobs = [(name, int(s), blind) for name in tasks for s in seeds for blind in (False, True)]
    pool = ProcessPoolExecutor(max_workers=int(workers)) if int(workers) > 1 and len(jobs) > 1 else None
    try:
        results = pool.map(_demo_job, jobs) if pool is not None else map(_demo_job, jobs)
        done = dict(zip(jobs, tqdm(results, total=len(jobs), desc="touch necessity", unit="ep",
                                   disable=not progress)))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    rows = []
    for name in tasks:
        rows.append(NecessityRow(name, [int(s) for s in seeds],
                                 [done[(name, int(s), False)] for s in seeds],
                                 [done[(name, int(s), True)] for s in seeds],
                                 pixel_change(name, seeds[0], size=pixel_size),
                                 pixel_change(name, seeds[0], which="seen", size=pixel_size)))
    return rows


def format_table(rows: Sequence[NecessityRow]) -> str:
    """The rows as a markdown table."""
    out = ["| task | touch | blind | pixels changed (invisible) | pixels changed (seen) | seeds |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        n = len(r.seeds)
        pi, ps = r.pixels_invisible, r.pixels_seen
        out.append(f"| {r.task} | {sum(x.success for x in r.touch)}/{n} | {sum(x.success for x in r.blind)}/{n} | "
                   f"{pi[0]} of {pi[1]} ({pi[0] / pi[1]:.3%}) | {ps[0]} of {ps[1]} ({ps[0] / ps[1]:.2%}) | "
                   f"{r.seeds[0]}..{r.seeds[-1]} |")
    return "\n".join(out)
