"""Closed-loop evaluation speed: rollouts per hour per core and where the wall time goes.

Run: ``pytest tests/benchmarks/test_bench_eval.py -m benchmarks -s``

One process (one core), short rollouts of every task with the camera on (the 80x80 px of
data/sample) and a tiny untrained ACT policy (variant b2: the touch encoder and the
transformer run every step; the visual features are a constant vector, so the visual
encoder's cost is not included). Wall time is split by timing the functions that do each
part: physics (``pybullet.stepSimulation``), tactile simulation (the pads' pressure rays,
the sensor model, the 60 Hz frame and the online Eq. 4 denoiser), rendering (the fisheye
render + JPEG round trip of each observation), policy inference (``select_action``); the
rest (IK, controllers, task statistics, scene setup) is "other". Rollouts per hour per
core extrapolates the measured setup time and wall time per simulated second to
full-length rollouts (1.5 x each task's scripted duration, the env's truncation).
"""
from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import pytest

pytestmark = pytest.mark.benchmarks

SIM_S = 1.0  # per rollout
CAMERA = (80, 80)


class _Timer:
    def __init__(self):
        self.s = defaultdict(float)

    def wrap(self, owner, name, key):
        fn = getattr(owner, name)

        def timed(*a, **kw):
            t0 = time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                self.s[key] += time.process_time() - t0

        setattr(owner, name, timed)
        return fn


class _TinyACT:
    """A tiny untrained ACT b2 behind the evaluator's Policy interface (constant visual features)."""

    def __init__(self):
        import torch

        from dexvitac_lib.eval.rollout import PolicySpec
        from dexvitac_lib.models.act import ACTPolicy, tiny_config

        torch.manual_seed(0)
        self.policy = ACTPolicy(tiny_config(variant="b2", visual_dim=16))
        self.spec = PolicySpec("act-tiny-b2", action_dim=13, state_dim=12, camera_size=CAMERA)
        self._feat = np.zeros(16, np.float32)

    def reset(self):
        self.policy.reset()

    def select_action(self, obs):
        a = self.policy.select_action({**obs, "observation.images.fisheye.features": self._feat})
        return a.numpy().reshape(-1)


def test_rollout_speed_and_time_shares(capsys):
    import pybullet
    import torch

    torch.set_num_threads(1)  # per core

    from dexvitac_lib.process.denoise import StreamingDenoiser
    from dexvitac_lib.eval.rollout import HoldPolicy, RolloutConfig, Trial, run_rollout
    from dexvitac_lib.sim import env as env_mod
    from dexvitac_lib.sim import robot as robot_mod
    from dexvitac_lib.sim.tasks import TASKS

    timer = _Timer()
    originals = [
        (pybullet, "stepSimulation", timer.wrap(pybullet, "stepSimulation", "physics")),
        (robot_mod.RobotPlatform, "pad_forces", timer.wrap(robot_mod.RobotPlatform, "pad_forces", "tactile")),
        (StreamingDenoiser, "push", timer.wrap(StreamingDenoiser, "push", "tactile")),
        (env_mod.RobotEnv, "_observation", timer.wrap(env_mod.RobotEnv, "_observation", "rendering")),
    ]
    board_cls = None
    try:
        from dexvitac_lib.sim.tactile import TactileSensorModel as board_cls

        originals += [(board_cls, "sample", timer.wrap(board_cls, "sample", "tactile")),
                      (board_cls, "frame", timer.wrap(board_cls, "frame", "tactile"))]
    except ImportError:
        pass
    rows = []
    try:
        for name, policy in (("hold", HoldPolicy()), ("act-tiny-b2", _TinyACT())):
            for task in TASKS:
                timer.s.clear()
                t0, c0 = time.perf_counter(), time.process_time()
                timer.wrap(policy, "select_action", "inference")
                try:
                    rec = run_rollout(policy, Trial(0, task, 2_000_000 + len(rows)),
                                      RolloutConfig(camera_size=CAMERA, max_duration_s=SIM_S))
                finally:
                    del policy.select_action  # the instance attribute; the class's method again
                rows.append({"policy": name, "task": task, "wall_s": time.perf_counter() - t0,
                             "cpu_s": time.process_time() - c0, "sim_s": rec["sim_s"], **dict(timer.s)})
    finally:
        for owner, attr, fn in originals:
            setattr(owner, attr, fn)
    with capsys.disabled():
        print(f"\nclosed-loop rollouts, one process (torch 1 thread), camera {CAMERA[0]}x{CAMERA[1]}, {SIM_S:.1f} s "
              "each (+0.5 s tare); CPU time of this process (wall time on a shared machine in brackets):")
        for name in ("hold", "act-tiny-b2"):
            rs = [r for r in rows if r["policy"] == name]
            cpu, wall = sum(r["cpu_s"] for r in rs), sum(r["wall_s"] for r in rs)
            parts = {k: sum(r.get(k, 0.0) for r in rs) for k in ("physics", "tactile", "rendering", "inference")}
            parts["policy inference"] = parts.pop("inference")
            parts["other (IK, controllers, task stats, setup)"] = cpu - sum(parts.values())
            shares = ", ".join(f"{k} {100 * v / cpu:.0f} %" for k, v in parts.items())
            per_sim_s = cpu / sum(r["sim_s"] + 0.5 for r in rs)  # CPU s per simulated s, setup included
            full_s = float(np.mean([1.5 * TASKS[r["task"]].default_duration_s + 0.5 for r in rs]))
            print(f"  {name:12s}: {cpu / len(rs):.1f} CPU s per rollout ({wall / len(rs):.1f} s wall); "
                  f"{per_sim_s:.1f} CPU s per simulated s; ~{3600.0 / (per_sim_s * full_s):.0f} full-length "
                  f"rollouts / hour / core; {shares}")
    assert all(r["sim_s"] == pytest.approx(SIM_S, abs=0.02) for r in rows)
