"""Rig latency calibration over several random rigs (issue #16): per rig and stream the
estimated latency's error against the simulated truth, and the held-out episode's
alignment error (mean / p95 / max |error| ms) with the calibration, fixed and with the
camera refined per episode around it (``SyncConfig.prior_ns``, as ``align --method offset
--calibration`` does). Each held-out row also gives the p95 of the same alignment with the
*true* latencies: the floor that nearest-frame matching and the jitter leave.

Measured (32 px camera; ``DEXVITAC_CAL_RIGS=11:21``, 356 s, with the default routine of 40
taps and 20 wrist stops): |estimate error| median / max over rigs 11-20 glove 0.26 / 1.21, pose
0.28 / 1.31, camera 0.82 / 1.20 ms, so every stream within 2 ms on 10 of 10 rigs (with the
earlier 16 taps and 12 stops the glove reached 2.13 ms on rig 12). Held-out p95 <= 8.3 ms for
glove and pose on every rig, for the camera on 7 of 10: 9.0 ms on rigs 11, 12 and 16, whose
floor with the true latencies is 8.0, 7.7 and 8.0 ms (a camera error of ~1 ms moves a few
matches to the next frame). The per-episode refinement kept the prior on every rig.

Run ``nice -n 10 python -m pytest tests/benchmarks/test_bench_calibration.py -m benchmarks -s``
(``DEXVITAC_CAL_RIGS=11:16`` picks the rig seeds, ``DEXVITAC_CAL_CAMERA=32`` the camera
size in px, 0 for none). Each rig records the whole calibration routine (~50 simulated
s) and a 2.5 s pipetting episode; about half a minute of one core per rig with the camera.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

HALF_FRAME_MS = 1e3 / 120


@pytest.mark.benchmarks
def test_latency_error_over_random_rigs():
    from dexvitac_lib.process import calibration, sync
    from dexvitac_lib.io.bag import read_episode
    from dexvitac_lib.io.truth import read_truth
    from dexvitac_lib.sim.rig import run_episode
    from dexvitac_lib.testing.rigs import random_rig

    a, b = (int(x) for x in os.environ.get("DEXVITAC_CAL_RIGS", "11:16").split(":"))
    size = int(os.environ.get("DEXVITAC_CAL_CAMERA", "32"))
    streams = ("glove", "pose") + (("camera",) if size else ())
    errors = {s: [] for s in streams}
    held = {s: [] for s in streams}
    oracle = {s: [] for s in streams}  # held-out p95 with the true latencies
    refined = []  # camera held-out p95 with the calibration as a prior refined on the episode
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(a, b):
            root = Path(tmp) / f"rig{seed}"
            cfg = random_rig(seed)
            kw = dict(camera=bool(size), camera_size=(size, size), config=cfg)
            run_episode("calibration", seed, root / "cal", **kw)
            run_episode("pipetting", seed, root / "held_out", duration_s=2.5, **kw)
            doc = calibration.calibrate(root / "cal")
            truth = calibration.true_latencies(root / "cal")
            ep, tr = read_episode(root / "held_out"), read_truth(root / "held_out")
            res = sync.align(ep, "offset", sync.SyncConfig(latency_ns=dict(doc["latency_ns"])), tr)
            # the floor: the same alignment given the true latencies (nearest-frame matching and
            # the transport jitter remain; no estimate can do better than this)
            floor = sync.align(ep, "offset", sync.SyncConfig(latency_ns={k: int(v) for k, v in truth.items()
                                                                         if k in streams}), tr).report
            if "camera" in streams:
                lat = dict(doc["latency_ns"])
                prior = sync.SyncConfig(latency_ns={k: v for k, v in lat.items() if k != "camera"},
                                        prior_ns={"camera": lat["camera"]})
                ref = sync.align(ep, "offset", prior, tr).report
                refined.append((ref["streams"]["camera"]["abs_error_ms"]["p95"], ref["latency"]["camera"]))
            line = [f"rig {seed}:"]
            for s in streams:
                st = doc["streams"][s]
                err = st["latency_ms"] - truth[s] / 1e6
                e = res.report["streams"][s]["abs_error_ms"]
                errors[s].append(err)
                held[s].append(e)
                oracle[s].append(floor["streams"][s]["abs_error_ms"]["p95"])
                line.append(f"{s} true {truth[s] / 1e6:6.1f} ms error {err:+5.2f} ms (n {st['n_events']:2d}), "
                            f"held-out mean/p95/max {e['mean']:.1f}/{e['p95']:.1f}/{e['max']:.1f} ms "
                            f"(p95 {oracle[s][-1]:.1f} with the true latencies);")
            if refined:
                p95, d = refined[-1]
                line.append(f"camera refined: peak {d['xcorr']:.2f} at {d['lag_ms']:+.1f} ms behind pose "
                            f"({'used' if d['used'] else 'prior kept'}), held-out p95 {p95:.1f} ms "
                            f"(true {truth['camera'] / 1e6 - truth['pose'] / 1e6:+.1f} rel. to pose in calibration);")
            print(" ".join(line), flush=True)
    print("\nper stream over rigs: |estimate error| ms and held-out p95 ms")
    for s in streams:
        err = np.abs(errors[s])
        p95 = [h["p95"] for h in held[s]]
        print(f"  {s:7s} |error| median {np.median(err):.2f} max {err.max():.2f} "
              f"(within 2 ms on {int((err <= 2.0).sum())} of {err.size} rigs); held-out p95 max {max(p95):.1f} ms "
              f"(<= {HALF_FRAME_MS:.1f} ms on {sum(p <= HALF_FRAME_MS for p in p95)} of {len(p95)} rigs; "
              f"with the true latencies on {sum(p <= HALF_FRAME_MS for p in oracle[s])}, max {max(oracle[s]):.1f} ms)")
    if refined:
        p95 = [p for p, _ in refined]
        print(f"  camera refined per episode: held-out p95 max {max(p95):.1f} ms (<= {HALF_FRAME_MS:.1f} ms on "
              f"{sum(p <= HALF_FRAME_MS for p in p95)} of {len(p95)} rigs; refinement used on "
              f"{sum(d['used'] for _, d in refined)})")
    assert all(len(v) == b - a for v in errors.values())
