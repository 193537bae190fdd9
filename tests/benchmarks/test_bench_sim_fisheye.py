"""Render time of the simulated fisheye per frame (prints figures; run with
``python -m pytest tests/benchmarks/test_bench_sim_fisheye.py -m benchmarks -s``)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from dexvitac_lib.sim import world
from dexvitac_lib.sim.fisheye import FisheyeCamera
from dexvitac_lib.bodies.human_hand import HumanHand
from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.io.streams import FisheyeIntrinsics


@pytest.mark.benchmarks
@pytest.mark.parametrize("size", [(224, 224), (320, 240), (640, 480)])
def test_fisheye_render_time(size):
    c = world.connect()
    hand = HumanHand(c)
    task = TASKS["fruit"](np.random.default_rng(0))
    task.build(c, hand)
    t0 = time.perf_counter()
    cam = FisheyeCamera(FisheyeIntrinsics.equidistant(*size))
    setup_ms = (time.perf_counter() - t0) * 1e3
    pos, quat = hand.camera_mount_pose()
    cam.render(c, pos, quat)
    n = 30
    t0 = time.perf_counter()
    for _ in range(n):
        cam.render(c, pos, quat)
    ms = (time.perf_counter() - t0) / n * 1e3
    print(f"\nfisheye {size[0]}x{size[1]}: face {cam.face_size} px, faces {cam.faces_rendered}, "
          f"{cam.rendered_pixels} face px/frame, {ms:.1f} ms/frame (maps built once in {setup_ms:.0f} ms)")
    world.disconnect(c)


@pytest.mark.benchmarks
@pytest.mark.parametrize("task", sorted(TASKS))
def test_robot_camera_arm_culling(task, size=(80, 80), frames=40):
    """The robot's wrist camera with and without culling the arm's meshes per face, side by side
    in one process on the same postures (the env's start, then the arm moved along a random walk
    around it): CPU ms per frame and the share of (tile, link) pairs culled; the images are equal."""
    import pybullet as p

    from dexvitac_lib.sim import fisheye
    from dexvitac_lib.sim.env import EnvConfig, RobotEnv

    env = RobotEnv(EnvConfig(task=task, camera_size=size))
    try:
        env.reset(seed=1_000_000)
        plat, c = env.platform, env.client
        cam, culled = plat._camera, list(plat._camera._culled)
        q = np.array([p.getJointState(plat.arm, j, physicsClientId=c)[0] for j in plat.joints])
        rng = np.random.default_rng(0)
        cpu = {"culled": 0.0, "all": 0.0}
        share = 0.0
        for _ in range(frames):
            q = np.clip(q + rng.normal(0.0, 0.03, q.shape), plat.lower, plat.upper)
            for j, v in zip(plat.joints, q):
                p.resetJointState(plat.arm, j, v, physicsClientId=c)
            pos, quat = plat.camera_pose()
            out = {}
            for mode in ("culled", "all"):
                cam._culled = culled if mode == "culled" else []
                t0 = time.process_time()
                out[mode] = cam.render(c, pos, quat)
                cpu[mode] += time.process_time() - t0
            cam._culled = culled
            share += cam._out_of_view(culled, np.asarray(pos, float), fisheye._quat_to_matrix(np.asarray(quat))).mean()
            assert np.array_equal(out["culled"], out["all"])
        print(f"\n{task} {size[0]}x{size[1]}: {cpu['culled'] / frames * 1e3:.1f} ms culled vs "
              f"{cpu['all'] / frames * 1e3:.1f} ms all (x{cpu['all'] / max(cpu['culled'], 1e-9):.2f}), "
              f"{100 * share / frames:.0f} % of (face, link) pairs culled, images equal")
    finally:
        env.close()
