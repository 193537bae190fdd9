"""Benchmarks of the retarget stage (print figures; run:
pytest tests/benchmarks/test_bench_retarget_stage.py -m benchmarks -s).

1. F_H: glove ergonomics -> human pad positions, batched numpy FK vs PyBullet's FK
   (reset the 20 joints + read 5 link states per frame), frames/s on one core.
2. The whole stage on a synthetic 20 s episode (1200 anchors): frames/s, and where the
   time goes (F_H, F_R, arm IK).
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from dexvitac_lib.retarget.human import f_h, human_kinematics
from dexvitac_lib.retarget.ik import human_to_robot_targets
from dexvitac_lib.retarget.stage import Retargeter
from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import JOINT_LIMITS_RAD, HandParams, HumanHand
from dexvitac_lib.io.streams import FINGERS

pytestmark = pytest.mark.benchmarks


def _glove(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.degrees(JOINT_LIMITS_RAD).T
    phase = rng.uniform(0, 2 * np.pi, 20)
    t = np.arange(n)[:, None] / 60.0
    return lo + (hi - lo) * (0.5 + 0.4 * np.sin(2 * np.pi * 0.3 * t + phase))


def test_bench_fh_numpy_vs_pybullet():
    ergo = _glove(2000)
    t = time.perf_counter()
    tips = f_h(ergo).tips
    ours = len(ergo) / (time.perf_counter() - t)
    c = world.connect()
    hand = HumanHand(c, HandParams(), base_pos=(0, 0, 0))
    q = np.radians(ergo[:300])
    t = time.perf_counter()
    pb = np.empty((len(q), 5, 3))
    for i, qi in enumerate(q):
        hand.reset(q=qi)
        for k, f in enumerate(FINGERS):
            pb[i, k] = hand.pad_frame(f)[0]
    theirs = len(q) / (time.perf_counter() - t)
    world.disconnect(c)
    err = np.abs(human_kinematics().fingertips(np.clip(q, *JOINT_LIMITS_RAD.T)) - pb).max()
    print(f"\nF_H: numpy batched {ours:,.0f} frames/s, PyBullet per frame {theirs:,.0f} frames/s "
          f"(x{ours / theirs:.0f}); max |difference| {err * 1e6:.2f} um; tips {tips.shape}")


def test_bench_stage_frames_per_second():
    n = 1200
    ergo = _glove(n, 1)
    t = np.arange(n) / 60.0
    pos = 0.05 * np.column_stack([np.sin(t), np.cos(0.7 * t) - 1, 0.3 * np.sin(1.3 * t)])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    with Retargeter("inspire_xarm6") as eng:
        t0 = time.perf_counter()
        human = f_h(ergo)
        t1 = time.perf_counter()
        eng.hand.reset()
        eng.hand.retarget(human_to_robot_targets(human.tips, 0.19, eng.spec))
        t2 = time.perf_counter()
        df, rep = eng.run(ergo, np.zeros(n, bool), pos, quat, np.zeros(n, bool), (t * 1e9).astype(np.int64), None)
        t3 = time.perf_counter()
    print(f"\nstage: {n / (t3 - t2):,.0f} frames/s end to end ({n} anchors = {n / 60:.0f} s of recording); "
          f"F_H {n / (t1 - t0):,.0f} frames/s, F_R {n / (t2 - t1):,.0f} frames/s, the rest is arm IK "
          f"(unreachable {rep['unreachable']})")
