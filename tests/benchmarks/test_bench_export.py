"""The export with its per-episode preparation in this process vs on a local pool of 2.

Run: ``nice -n 10 pytest tests/benchmarks/test_bench_export.py -m benchmarks -s``.
The processed folder: ``DEXVITAC_EXPORT_PROCESSED`` (e.g. the output of
``python -m dexvitac_lib process data/sample --out PROC``), else ``EPISODES`` episodes of
data/sample processed here first (untimed). In one run, after one untimed export (file
caches warm), the export is timed with ``workers=1`` (in this process) and with a local
pool of 2 processes, taking turns ``ROUNDS`` times; it prints each time and the best,
and checks that every export is the same byte for byte.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmarks

ROOT = Path(__file__).resolve().parents[2]
EPISODES = int(os.environ.get("DEXVITAC_EXPORT_EPISODES", "4"))
ROUNDS = int(os.environ.get("DEXVITAC_EXPORT_ROUNDS", "2"))


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_export_in_process_vs_a_pool_of_two(tmp_path):
    from dexvitac_lib import pipeline
    from dexvitac_lib.dataset.export import export_lerobot
    from dexvitac_lib.io.session import load_session, subset_session
    from dexvitac_lib.parallel import Executor

    proc = os.environ.get("DEXVITAC_EXPORT_PROCESSED")
    if proc is None:
        sample = ROOT / "data" / "sample"
        ids = [e.episode_id for e in load_session(sample).episodes][:EPISODES]
        subset_session(sample, tmp_path / "session", ids)
        proc = tmp_path / "processed"
        pipeline.process(tmp_path / "session", proc, progress=False)
    proc = Path(proc)
    out = tmp_path / "exports"
    out.mkdir()
    ref = export_lerobot(proc, out / "warm-up", workers=1)
    times: dict[str, list[float]] = {"workers=1 (in process)": [], "local pool, 2 processes": []}
    for r in range(ROUNDS):
        for name, workers in zip(times, (1, Executor(workers=2))):
            t0 = time.perf_counter()
            export_lerobot(proc, out / f"{r}-{len(times[name])}-{name[:5]}", workers=workers)
            times[name].append(time.perf_counter() - t0)
    first = _files(out / "warm-up")
    for ds in out.iterdir():
        assert _files(ds) == first, f"{ds.name} differs from the in-process export"
    print(f"\nexport of {proc} ({ref['total_episodes']} episodes, {ref['total_frames']} frames), "
          f"load average {os.getloadavg()[0]:.1f}:")
    for name, ts in times.items():
        print(f"  {name:26s} best {min(ts):6.1f} s  ({', '.join(f'{t:.1f}' for t in ts)})  "
              f"{ref['total_frames'] / min(ts):6.0f} frames/s")
    print(f"  speed-up of the pool: {min(times['workers=1 (in process)']) / min(times['local pool, 2 processes']):.2f}x")
