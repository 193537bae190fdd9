"""Benchmark of the ACT policy against LeRobot's ACT, side by side in one run (issue #14;
prints figures, asserts nothing about speed). Run:

    python -m venv ../lerobot_venv && ../lerobot_venv/bin/pip install lerobot==0.4.4   # once, a few GB
    DEXVITAC_LEROBOT_PYTHON=../lerobot_venv/bin/python \\
        pytest tests/benchmarks/test_bench_act.py -m benchmarks -s

- Dataset: ``DEXVITAC_BENCH_ACT_DATASET`` (a LeRobot v3.0 export made with
  ``export --environment-state``), else ``data/sample`` processed and exported that way
  into a temporary folder (minutes). LeRobot reads ``observation.environment_state`` (flat
  denoised tactile + hand state), so both policies see touch.
- Each implementation runs in its own process (``act_side_by_side.py``): ours with this
  python, LeRobot with ``DEXVITAC_LEROBOT_PYTHON`` (a separate environment with
  ``lerobot==0.4.4`` and its own torch; never part of environment.txt). Unset: the LeRobot
  side is skipped, and the figures measured before on this machine are quoted.
- Same batch (8), chunk (100), image size (the export's), frames (same seed), threads
  (``DEXVITAC_BENCH_THREADS``, default 1: a shared 2-core machine). Ours: the default
  CPU sizes with cached visual features; LeRobot: its default sizes (ResNet-18 backbone
  run inside every step).
- Printed per implementation: training s/step (median and best wall, CPU), inference ms
  per chunk at batch 1 (median, best wall, CPU), parameters, peak RSS; then the ratios.
  Goals (issue #14): training >= 10x faster than LeRobot; inference <= 5 ms per chunk.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmarks
ROOT = Path(__file__).resolve().parents[2]
SCRIPT = Path(__file__).with_name("act_side_by_side.py")
BATCH, CHUNK = 8, 100
QUOTED_LEROBOT = {"s_step": 0.99, "ms_chunk": 26.0, "params_m": 52}  # measured before on this machine (issue #14)


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"


def _dataset(tmp_path: Path) -> Path:
    given = os.environ.get("DEXVITAC_BENCH_ACT_DATASET")
    if given:
        return Path(given)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc, ds = tmp_path / "processed", tmp_path / "dataset"
    subprocess.run([sys.executable, "-m", "dexvitac_lib", "process", str(ROOT / "data/sample"), "--out", str(proc)],
                   check=True, env=env, cwd=ROOT)
    subprocess.run([sys.executable, "-m", "dexvitac_lib", "export", str(proc), "--out", str(ds),
                    "--environment-state"], check=True, env=env, cwd=ROOT)
    return ds


def _run(python: str, impl: str, ds: Path, *extra: str) -> dict:
    threads = os.environ.get("DEXVITAC_BENCH_THREADS", "1")
    cmd = [python, str(SCRIPT), impl, str(ds), "--batch", str(BATCH), "--chunk", str(CHUNK), "--threads", threads, *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": threads}
    print(f"  [{impl}] load average {_load()}: {' '.join(cmd[1:])}", flush=True)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if out.returncode:
        raise AssertionError(f"{impl} benchmark failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def _show(r: dict) -> None:
    print(f"  {r['impl']}\n    {r['params'] / 1e6:.2f} M params | train s/step: median {r['s_step_median']:.3f}, "
          f"best {r['s_step_best']:.3f}, CPU {r['s_step_cpu']:.3f} | infer ms/chunk (batch 1): median "
          f"{r['ms_chunk_median']:.2f}, best {r['ms_chunk_best']:.2f}, CPU {r['ms_chunk_cpu']:.2f} | "
          f"peak RSS {r['peak_rss_mb']:.0f} MB (before training {r['rss_before_training_mb']:.0f} MB) | "
          f"loading one batch {r['s_load_batch'] * 1e3:.1f} ms")


def test_bench_act_side_by_side(tmp_path):
    ds = _dataset(tmp_path)
    cache = tmp_path / "feature_cache"
    print(f"\nACT side by side on {ds.name}: batch {BATCH}, chunk {CHUNK}, "
          f"threads {os.environ.get('DEXVITAC_BENCH_THREADS', '1')}")
    ours = _run(sys.executable, "ours", ds, "--steps", "15", "--cache-dir", str(cache))
    extra = [_run(sys.executable, "ours", ds, "--variant", "b1", "--steps", "15", "--cache-dir", str(cache)),
             _run(sys.executable, "ours", ds, "--preset", "paper", "--steps", "3", "--infer", "10", "--cache-dir", str(cache))]
    lerobot_python = os.environ.get("DEXVITAC_LEROBOT_PYTHON")
    lerobot = _run(lerobot_python, "lerobot", ds, "--steps", "10") if lerobot_python else None
    for r in [ours, *extra] + ([lerobot] if lerobot else []):
        _show(r)
    if lerobot is None:
        q = QUOTED_LEROBOT
        print(f"  LeRobot not run (DEXVITAC_LEROBOT_PYTHON unset); quoted from issue #14: {q['params_m']} M params, "
              f"{q['s_step']} s/step, {q['ms_chunk']} ms/chunk; ours vs quoted: {q['s_step'] / ours['s_step_median']:.1f}x")
        pytest.skip("DEXVITAC_LEROBOT_PYTHON unset: the LeRobot side was not run (figures above)")
    for what in ("median", "best", "cpu"):
        print(f"  training, ours (default full) vs LeRobot, {what}: "
              f"{lerobot[f's_step_{what}'] / ours[f's_step_{what}']:.1f}x faster; inference "
              f"{lerobot[f'ms_chunk_{what}'] / ours[f'ms_chunk_{what}']:.1f}x faster")
    print(f"  goals: training >= 10x ({'met' if lerobot['s_step_median'] >= 10 * ours['s_step_median'] else 'NOT met'} "
          f"by median wall, {'met' if lerobot['s_step_cpu'] >= 10 * ours['s_step_cpu'] else 'NOT met'} by CPU); "
          f"inference <= 5 ms ({'met' if ours['ms_chunk_median'] <= 5 else 'NOT met'} by median wall, "
          f"{'met' if ours['ms_chunk_cpu'] <= 5 else 'NOT met'} by CPU)")
