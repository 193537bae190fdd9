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
