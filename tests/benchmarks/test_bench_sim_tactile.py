"""Speed of the tactile pipeline per 1 kHz step (prints figures; run with
``python -m pytest tests/benchmarks/test_bench_sim_tactile.py -m benchmarks -s``)."""
from __future__ import annotations

import time

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.sim import world
from dexvitac_lib.bodies.human_hand import HumanHand
from dexvitac_lib.sim.tactile import HandPads, TactileSensorConfig, TactileSensorModel, hand_pressure
from dexvitac_lib.bodies.pads import PadGeometry
from dexvitac_lib.io.streams import FINGERS, TACTILE_SHAPE


def _per_call_us(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def _press_pads(client: int, hand: HumanHand, fingers) -> None:
    """A 5 mm sphere pushed onto each given pad with ~5 N (force-limited constraints)."""
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.005, physicsClientId=client)
    for f in fingers:
        pos, quat = hand.pad_frame(f)
        n = Rotation.from_quat(quat).apply([0, 0, 1.0])
        start = pos + 0.0053 * n
        ball = p.createMultiBody(0.01, shape, -1, start.tolist(), physicsClientId=client)
        cid = p.createConstraint(ball, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0), (0, 0, 0), start.tolist(),
                                 physicsClientId=client)
        p.changeConstraint(cid, (start - 0.02 * n).tolist(), maxForce=5.0, physicsClientId=client)
    for _ in range(300):
        p.stepSimulation(physicsClientId=client)


@pytest.mark.benchmarks
def test_bench_tactile_per_1khz_step():
    n = 1000
    rows = []
    for label, fingers, stride in [("no contact", (), 2), ("1 pad", ("index",), 2), ("5 pads", FINGERS, 2),
                                   ("5 pads, 1 ray/taxel", FINGERS, 1)]:
        client = world.connect()
        hand = HumanHand(client, base_pos=(0, 0, 0.4), base_quat=Rotation.from_euler("x", 40, degrees=True).as_quat())
        _press_pads(client, hand, fingers)
        geometry = PadGeometry(ray_stride=stride)
        loaded = int((hand_pressure(client, hand, geometry).sum(axis=(1, 2)) > 0).sum())
        t_map = _per_call_us(lambda: hand_pressure(client, hand, geometry), n)
        t_phys = _per_call_us(lambda: p.stepSimulation(physicsClientId=client), n)
        rows.append((f"hand_pressure, {label}", loaded, t_map, t_phys))
        if stride == 2:
            pads = HandPads(client, hand, geometry, refresh_every=4)
            rows.append((f"HandPads(refresh 4), {label}", loaded, _per_call_us(pads.pressure, n), None))
        world.disconnect(client)

    for cfg_name, cfg in [("all faults", TactileSensorConfig(ghost_rate_hz=1.0)),
                          ("no faults", TactileSensorConfig.no_faults())]:
        model = TactileSensorModel(cfg, np.random.default_rng(0))
        force = np.random.default_rng(1).uniform(0, 0.05, TACTILE_SHAPE)
        k = iter(range(10**9))
        t_model = _per_call_us(lambda: model.step(force, next(k) * 1_000_000), 5 * n)
        rows.append((f"sensor model ({cfg_name})", None, t_model, None))

    print("\ntactile pipeline, microseconds per 1 kHz step (budget 1000 us for real time):")
    for label, loaded, t, phys in rows:
        extra = f"  [pads loaded: {loaded}; physics step alone {phys:.0f} us]" if phys is not None else ""
        print(f"  {label:40s} {t:8.1f} us{extra}")
    by = {r[0]: r[2] for r in rows}
    model_us = by["sensor model (all faults)"]
    for label in ("hand_pressure, 5 pads", "HandPads(refresh 4), 5 pads"):
        total = by[label] + model_us
        print(f"  {label} + sensor model: {total:.0f} us -> {1000 / total:.1f}x real time")
