"""Benchmark: our F_R vs dex-retargeting's vector optimizer, same URDF, same targets.

Run:  python -m pytest tests/benchmarks/test_bench_retarget.py -m benchmarks -s -o addopts=""
The dex-retargeting half runs only where ``dex_retargeting`` imports (it is not a project
dependency: install it in a separate virtual environment with system site packages, so
it reuses the installed torch, and run the same command with that environment's python).

Targets: the generated Inspire hand driven along smooth random actuator trajectories
(60 Hz, 0.2-0.8 Hz per actuator), pad centres by FK, plus what makes human fingertips
differ from the robot's: a smooth per-finger offset (amplitude 4 mm, 0.1-0.5 Hz) that
takes them off the robot's reachable manifold, and 0.5 mm jitter. Both solvers get the
same targets as wrist->fingertip vectors in the hand base frame (scale 1), both are warm
started from the previous frame; timings on one pinned core, after a warm-up, best of
``REPEATS`` runs, both as wall-clock and as process CPU time (frames per CPU-second: the
figure that does not depend on how busy a shared machine is).
"""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from dexvitac_lib.bodies.allegro import build_allegro_spec
from dexvitac_lib.bodies.handmodel import HandKinematics, write_urdf
from dexvitac_lib.retarget.ik import HandRetargeter
from dexvitac_lib.bodies.inspire import build_inspire_spec

N_FRAMES = 1200
REPEATS = 3


def _targets(kin: HandKinematics, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60.0
    na, nf = len(kin.lower), len(kin.spec.fingers)
    ph, fr = rng.uniform(0, 2 * np.pi, na), rng.uniform(0.2, 0.8, na)
    a = kin.lower + (kin.upper - kin.lower) * (0.5 + 0.5 * np.sin(2 * np.pi * fr * t[:, None] + ph))
    tips = np.array([kin.fingertips(kin.joints_from_actuators(x)) for x in a])
    oph, ofr = rng.uniform(0, 2 * np.pi, (nf, 3)), rng.uniform(0.1, 0.5, (nf, 3))
    offset = 0.004 * np.sin(2 * np.pi * ofr[None] * t[:, None, None] + oph[None])
    return tips + offset + rng.normal(0, 0.0005, tips.shape)


def _pin_one_core():
    if hasattr(os, "sched_setaffinity"):
        before = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(before)})
        return before
    return None


def _best_time(run, repeats=REPEATS):
    """(wall s, cpu s, result) of the fastest of ``repeats`` calls of ``run()``."""
    best = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = run()
        w, c = time.perf_counter() - w0, time.process_time() - c0
        if best is None or c < best[1]:
            best = (w, c, out)
    return best


def _report(name, n, wall, cpu, err_mm):
    print(f"{name:<32s} {n / cpu:7.0f} frames/CPU-s ({n / wall:7.0f} wall)   fingertip error mean "
          f"{err_mm.mean():5.2f} mm, p95 {np.percentile(err_mm, 95):5.2f}, max {err_mm.max():5.2f}")


@pytest.mark.benchmarks
def test_bench_hand_retargeting(tmp_path):
    spec = build_inspire_spec()
    kin = HandKinematics(spec)
    targets = _targets(kin, N_FRAMES)
    before = _pin_one_core()
    try:
        print(f"\nInspire-class hand, {N_FRAMES} frames, targets 4 mm off-manifold + 0.5 mm jitter, one core, "
              f"load average {os.getloadavg()[0]:.1f}")
        ours = HandRetargeter(spec)
        ours.retarget(targets[:100])  # warm-up

        def run_ours():
            ours.reset()
            return ours.retarget(targets)

        wall, cpu, res = _best_time(run_ours)
        _report("ours (DLS, numpy kinematics)", N_FRAMES, wall, cpu, res.tip_err_mm)
        print(f"{'':34s} mean iterations {res.iters.mean():.2f}, frames with a limit hit "
              f"{np.mean(res.limit_hits > 0):.1%}")
        assert np.isfinite(res.tip_err_mm).all()
        # the same solver on the Allegro-like hand (16 actuators, no couplings): only F_R changes
        alg = build_allegro_spec()
        alg_targets = _targets(HandKinematics(alg), N_FRAMES, seed=1)
        r_alg = HandRetargeter(alg)

        def run_alg():
            r_alg.reset()
            return r_alg.retarget(alg_targets)

        wall_a, cpu_a, res_a = _best_time(run_alg)
        _report("ours on Allegro-like (16 act.)", N_FRAMES, wall_a, cpu_a, res_a.tip_err_mm)
        try:
            import torch
            from dex_retargeting.retargeting_config import RetargetingConfig
        except ImportError as e:
            print(f"dex-retargeting: not importable here ({e}); side-by-side skipped")
            return
        torch.set_num_threads(1)
        nf = len(spec.fingers)
        cfg = RetargetingConfig(
            type="vector", urdf_path=str(write_urdf(spec, tmp_path)), target_joint_names=list(spec.actuators),
            wrist_link_name=spec.base, target_origin_link_names=[spec.base] * nf,
            target_task_link_names=[f"{f}_pad" for f in spec.fingers],
            target_link_human_indices=np.stack([np.zeros(nf, int), np.arange(1, nf + 1)]),
            scaling_factor=1.0, low_pass_alpha=-1.0)
        dex = cfg.build()
        order = [dex.joint_names.index(j) for j in spec.movable]
        for x in targets[:100]:  # warm-up
            dex.retarget(x)

        def run_dex():
            dex.reset()
            return np.array([dex.retarget(x)[order] for x in targets])

        wall, cpu, q = _best_time(run_dex, repeats=2)
        err = np.array([1e3 * np.linalg.norm(kin.fingertips(qi) - x, axis=1) for qi, x in zip(q, targets)])
        _report("dex-retargeting 0.5.0 (vector)", N_FRAMES, wall, cpu, err)
        # its output honours the couplings (its mimic adaptor) - so errors are comparable
        C, b = spec.coupling()
        a_dex = q[:, [spec.movable.index(x) for x in spec.actuators]]
        print(f"{'':34s} max coupling deviation of its output {np.abs(q - (a_dex @ C.T + b)).max():.1e} rad")
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
