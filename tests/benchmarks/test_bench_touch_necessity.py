"""Touch necessity per task: the scripted demonstrator with touch and blind (touch replaced
by its model's prediction: camera estimates with ``tasks.base.CAMERA_*_ERROR``, prior
means of what the camera cannot see), and the pixels of the pre-contact fisheye view that
the invisible hidden quantities change (the seen ones for reference).

Run ``python -m pytest tests/benchmarks/test_bench_touch_necessity.py -m benchmarks -s``;
``DEXVITAC_NECESSITY_SEEDS=0:20`` and ``DEXVITAC_NECESSITY_TASKS=pipetting,erasing`` pick
what runs (default: every task, seeds 0..9; ~1-2 min of wall time per episode on a loaded
2-core machine); ``DEXVITAC_NECESSITY_WORKERS=2`` runs episodes in that many processes."""
from __future__ import annotations

import os

import pytest

from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.sim.tasks.necessity import format_table, touch_necessity


@pytest.mark.benchmarks
def test_touch_necessity_table():
    lo, hi = (int(v) for v in os.environ.get("DEXVITAC_NECESSITY_SEEDS", "0:10").split(":"))
    tasks = [t for t in os.environ.get("DEXVITAC_NECESSITY_TASKS", ",".join(TASKS)).split(",") if t]
    rows = touch_necessity(tasks, list(range(lo, hi)), workers=int(os.environ.get("DEXVITAC_NECESSITY_WORKERS", "1")))
    for r in rows:
        for a, b in zip(r.touch, r.blind):
            print(f"\n{r.task} seed {a.seed}: touch {'ok' if a.success else 'FAIL'} ({a.reason}); "
                  f"blind {'ok' if b.success else 'FAIL'} ({b.reason})", end="")
    print("\n\n" + format_table(rows))
