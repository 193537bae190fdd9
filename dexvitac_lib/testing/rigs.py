"""Simulated rigs with random device latencies and drifting clocks, for testing the rig
latency calibration (issue #16)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from dexvitac_lib.sim.rig import RigConfig
from dexvitac_lib.sim.sensors import DEFAULT_CLOCKS


def random_rig(seed: int, max_latency_ms: float = 120.0, max_drift_ppm: float = 50.0) -> RigConfig:
    """A rig whose devices lag 0..``max_latency_ms`` each (uniform) and whose clocks drift
    up to +/-``max_drift_ppm``. A device with almost no latency cannot have ms of jitter
    either (messages never arrive before they were sampled), so jitter and per-episode
    spread shrink with the latency; otherwise they are the defaults of ``DEFAULT_CLOCKS``."""
    rng = np.random.default_rng(seed)
    clocks = {}
    for s, c in DEFAULT_CLOCKS.items():
        lat = int(rng.uniform(0, max_latency_ms * 1e6))
        jitter = min(c.jitter_ns, lat // 4)
        spread = min(c.offset_spread_ns, max(0, lat - 2 * jitter) // 8)
        clocks[s] = replace(c, offset_ns=lat, jitter_ns=jitter, offset_spread_ns=spread,
                            drift_ppm=float(rng.uniform(-max_drift_ppm, max_drift_ppm)))
    return RigConfig(clocks=clocks)
