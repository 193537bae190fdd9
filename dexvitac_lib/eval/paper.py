"""The paper's reported numbers that our simulated results are drawn beside (DexViTac,
Sec. IV; ``seed/DexViTac.tex``). Real-rig, real-robot figures: references, never targets."""
from __future__ import annotations

TABLE1_PCT: dict[str, dict[str, float]] = {
    # Table I, success rate (%) over 30 trials per task
    "b1": {"pipetting": 6.7, "erasing": 16.7, "insertion": 13.3, "fruit": 33.3},
    "b2": {"pipetting": 43.3, "erasing": 56.7, "insertion": 40.0, "fruit": 53.3},
    "b3": {"pipetting": 70.0, "erasing": 46.7, "insertion": 36.7, "fruit": 80.0},
    "full": {"pipetting": 83.3, "erasing": 86.7, "insertion": 80.0, "fruit": 93.3},
}
TABLE1_AVG_PCT = {"b1": 17.5, "b2": 48.3, "b3": 58.4, "full": 85.8}
TABLE1_TRIALS = 30

FIG7_S_PER_DEMO = {"pipetting": 12.5, "erasing": 14.0, "insertion": 11.5, "fruit": 19.8}
"""Fig. 7: mean collection time per demonstration with DexViTac, by task (s)."""
FIG7_MEAN_S = 14.5
FIG7_DEMOS_PER_HOUR = 248.0  # "exceeds 248 demos/hour" (= 3600 / 14.5)
FIG7_HUMAN = {"s_per_demo": 13.1, "demos_per_hour": 275.0}      # natural human demonstration
FIG7_TELEOP = {"s_per_demo": 112.3, "demos_per_hour": 84.0}     # teleoperation, as the paper states both
