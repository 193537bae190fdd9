"""The task scenes: per-step cost of the success checks, and the scripted demonstrator's
success rate with the real HumanHand (prints figures; run with
``python -m pytest tests/benchmarks/test_bench_sim_tasks.py -m benchmarks -s``;
``DEXVITAC_DEMO_SEEDS=200:210`` picks the seeds)."""
from __future__ import annotations

import os
import time

import numpy as np
import pybullet as p
import pytest

from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import HumanHand
from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.sim.tasks.base import true_touch


@pytest.mark.benchmarks
@pytest.mark.parametrize("name", sorted(TASKS))
def test_task_on_step_cost(name):
    c = world.connect()
    hand = HumanHand(c)
    task = TASKS[name](np.random.default_rng(0))
    task.build(c, hand)
    n = 2000
    t_check = 0.0
    t0 = time.perf_counter()
    for i in range(n):
        p.stepSimulation(physicsClientId=c)
        a = time.perf_counter()
        task.on_step(c, i * 1e-3)
        t_check += time.perf_counter() - a
    total = (time.perf_counter() - t0) / n * 1e6
    print(f"\n{name}: on_step {t_check / n * 1e6:.0f} us of {total:.0f} us per 1 kHz step (idle scene)")
    world.disconnect(c)


def _episode(name: str, seed: int) -> tuple[bool, str, float, float]:
    c = world.connect()
    try:
        task = TASKS[name](np.random.default_rng(seed))
        hand = HumanHand(c)
        task.build(c, hand)
        touch, i, t = np.zeros(5), 0, 0.0
        t0 = time.perf_counter()
        while not task.done(t):
            cmd = task.command(t, hand, touch)
            hand.set_wrist_pose(cmd.wrist_pos, cmd.wrist_quat)
            hand.set_joint_targets(cmd.joints)
            p.stepSimulation(physicsClientId=c)
            task.on_step(c, t)
            touch = true_touch(c, hand)
            i += 1
            t = i * 1e-3
        ok, why = task.outcome()
        return ok, why, t, time.perf_counter() - t0
    finally:
        world.disconnect(c)


@pytest.mark.benchmarks
@pytest.mark.parametrize("name", sorted(TASKS))
def test_demonstrator_success_rate(name):
    lo, hi = (int(v) for v in os.environ.get("DEXVITAC_DEMO_SEEDS", "200:210").split(":"))
    results = [_episode(name, s) for s in range(lo, hi)]
    for s, (ok, why, sim_s, wall_s) in zip(range(lo, hi), results):
        print(f"\n{name} seed {s}: {'success' if ok else 'FAILURE'} - {why} ({sim_s:.1f} s simulated, {wall_s:.1f} s wall)")
    rate = np.mean([r[0] for r in results])
    print(f"\n{name}: demonstrator success {rate:.0%} over seeds {lo}..{hi - 1} "
          f"(mean demo {np.mean([r[2] for r in results]):.1f} s)")
