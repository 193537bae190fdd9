"""Benchmarks of issue #4 (print figures; run: pytest tests/benchmarks/test_bench_sync.py -m benchmarks -s).

1. Aligning one hour of synthetic four-stream stamps: ours vs pandas.merge_asof(direction=
   "nearest") vs a naive Python loop, side by side, with the agreement between them.
2. End to end, bag -> aligned + denoised episode, in recorded seconds per wall second,
   and where the time goes (camera images are not decoded by the paper method).
"""
from __future__ import annotations

import time

import numpy as np
import pandas as pd
import pytest

from dexvitac_lib.process import denoise, sync
from dexvitac_lib.io.streams import STREAMS
from dexvitac_lib.testing import synthetic

pytestmark = pytest.mark.benchmarks
TOL = sync.SyncConfig().default_tolerance_ns


def naive_nearest(anchors: list[int], stamps: list[int], tol: int) -> list[int]:
    """The loop one writes first: walk a pointer along the sorted stamps (same rule as
    ours: ties to the earlier stamp, duplicates to the first message)."""
    out, j, m = [], 0, len(stamps)
    for a in anchors:
        while j < m and stamps[j] < a:
            j += 1
        left = j - 1
        while left > 0 and stamps[left - 1] == stamps[left]:
            left -= 1
        best, d = -1, tol + 1
        for k in (left, j):
            if 0 <= k < m and abs(stamps[k] - a) < d:
                best, d = k, abs(stamps[k] - a)
        out.append(best)
    return out


def merge_asof_nearest(anchors: np.ndarray, stamps: np.ndarray, tol: int) -> np.ndarray:
    left = pd.DataFrame({"t": anchors})
    right = pd.DataFrame({"t": stamps, "idx": np.arange(stamps.size)})
    m = pd.merge_asof(left, right, on="t", direction="nearest", tolerance=tol)
    return m["idx"].fillna(-1).to_numpy(np.int64)


def _best(fn, repeat=3):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def test_bench_one_hour_of_stamps():
    ep, _, _ = synthetic.synthetic_episode(3600.0, seed=0, fields=False)
    anchors = np.sort(ep["tactile"].host_ns)
    n_msgs = sum(len(a) for a in ep.streams.values())
    print(f"\none hour synthetic: {anchors.size} anchors, {n_msgs} messages in 4 streams")
    rows = []
    for s in sync.MATCHED:
        st = ep[s].host_ns
        t_ours, ours = _best(lambda: sync.match_nearest(anchors, st, TOL), repeat=7)
        t_asof, asof = _best(lambda: merge_asof_nearest(anchors, st, TOL), repeat=7)
        t_naive, naive = _best(lambda: naive_nearest(anchors.tolist(), st.tolist(), TOL), repeat=1)
        differ = ours != asof
        # where they differ, is it only the choice among messages with one stamp?
        both = differ & (ours >= 0) & (asof >= 0)
        ties = bool((st[ours[both]] == st[asof[both]]).all()) and (ours[differ] >= 0).sum() == both.sum()
        agree_asof = f"{1 - differ.mean():.4f}" + (" (ties)" if differ.any() and ties else "")
        agree_naive = float((ours == np.asarray(naive)).mean())
        rows.append((s, t_ours, t_asof, t_naive, agree_asof, agree_naive))
    t_slots, _ = _best(lambda: sync.match_slots(anchors, ep["glove"].host_ns, STREAMS["glove"].period_ns, TOL))
    t_sorted = _best(lambda: np.sort(ep["pose"].host_ns))[0]
    t_paper, _ = _best(lambda: sync.align_paper(ep), repeat=2)
    t_offset, _ = _best(lambda: sync.align_offset(ep, sync.SyncConfig(estimate_latency=False)), repeat=2)
    print(f"{'stream':8s} {'ours ms':>9s} {'merge_asof ms':>14s} {'python loop ms':>15s} {'asof/ours':>10s} "
          f"{'loop/ours':>10s} {'same as asof':>13s} {'same as loop':>13s}")
    for s, a, b, c, g1, g2 in rows:
        print(f"{s:8s} {a * 1e3:9.1f} {b * 1e3:14.1f} {c * 1e3:15.1f} {b / a:10.1f} {c / a:10.1f} {g1:>13s} {g2:13.4f}")
    tot = [sum(r[i] for r in rows) for i in (1, 2, 3)]
    print(f"{'3 streams':8s} {tot[0] * 1e3:9.1f} {tot[1] * 1e3:14.1f} {tot[2] * 1e3:15.1f} {tot[1] / tot[0]:10.1f} {tot[2] / tot[0]:10.1f}")
    print(f"glove integer downsampling (match_slots): {t_slots * 1e3:.1f} ms; "
          f"(for scale: np.sort of the pose stamps {t_sorted * 1e3:.1f} ms)")
    print(f"align_paper, whole hour incl. report: {t_paper * 1e3:.1f} ms = {3600 / t_paper:.0f}x real time")
    print(f"align_offset (clock fits + matching, no latency estimate): {t_offset * 1e3:.1f} ms")
    assert all(r[5] == 1.0 for r in rows)  # the loop is the same rule: it must agree exactly


def _bag_of(ep, bag_dir):
    from dexvitac_lib.io import bag
    from dexvitac_lib.io.streams import Sample

    samples = []
    for name, arr in ep.streams.items():
        for i in range(len(arr)):
            data = {k: v[i] for k, v in arr.fields.items()}
            samples.append(Sample(name, int(arr.host_ns[i]), int(arr.device_ns[i]), data))
    samples.sort(key=lambda s: (s.host_ns, s.stream))
    with bag.EpisodeWriter(bag_dir) as w:
        for s in samples:
            w.write(s)


def test_bench_end_to_end_episode(tmp_path):
    bag = pytest.importorskip("dexvitac_lib.io.bag")
    duration = 20.0
    ep, truth, _ = synthetic.synthetic_episode(duration, seed=1, images=True)
    _bag_of(ep, tmp_path / "ep")
    from dexvitac_lib.process import quality

    t = {}
    t0 = time.perf_counter()
    loaded = bag.read_episode(tmp_path / "ep")
    t["read bag"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    quality.check_episode(loaded)
    t["quality gate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = sync.align(loaded, "paper")
    t["align paper"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res.to_frame().to_parquet(tmp_path / "aligned.parquet")
    t["write parquet"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    clean = denoise.denoise_episode(loaded["tactile"].fields["force"][res.tactile_index])
    t["denoise"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    np.savez_compressed(tmp_path / "denoised.npz", force=clean.force, baseline=clean.baseline[::denoise.BASELINE_STRIDE],
                        nan_mask=clean.nan_mask)
    t["write npz"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sync.align(loaded, "offset")
    t_offset = time.perf_counter() - t0
    t0 = time.perf_counter()
    sync._camera_motion(loaded["camera"].fields["jpeg"])
    t_jpeg = time.perf_counter() - t0
    total = sum(t.values())
    print(f"\nend to end, one {duration:.0f} s episode (paper method): {total:.3f} s wall = "
          f"{duration / total:.0f} recorded s per wall s")
    for k, v in t.items():
        print(f"  {k:14s} {v * 1e3:8.1f} ms  {100 * v / total:5.1f} %")
    print(f"  (align offset instead of paper: {t_offset * 1e3:.1f} ms, of which {t_jpeg * 1e3:.1f} ms decode "
          f"{len(loaded['camera'])} JPEGs for the camera's image motion)")
