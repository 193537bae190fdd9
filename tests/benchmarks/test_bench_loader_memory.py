"""Loader memory and speed, before and after streaming, side by side in one run.

Run: pytest tests/benchmarks/test_bench_loader_memory.py -m benchmarks -s

The dataset is the processed sample (``process data/sample``; set DEXVITAC_BENCH_DATASET
to an existing export, else it is processed into out/bench_loader/, which a rerun reuses)
and that dataset tiled 4x (episodes repeated, the video remuxed without re-encoding).
Each (loader, size) runs in a fresh process that builds a ChunkDataset (horizon 50,
images, raw values) and reads ITEMS random items; it prints the build time, items/s and
the peak resident memory above the process's baseline after imports, sampled every 5 ms:
all of it (VmRSS; memory-mapped pages read count here too) and the anonymous part alone
(RssAnon: what cannot be given back to the page cache). Old and new alternate, REPEATS
times, on a shared machine: the best rate and the largest memory of the repeats are shown.

"Old" is the loader as it was before streaming (DEXVITAC_BENCH_OLD_REF, default commit
5a11f9a), extracted with ``git archive`` into a temporary folder and imported from there.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.benchmarks
REPO = Path(__file__).resolve().parents[2]
OLD_REF = os.environ.get("DEXVITAC_BENCH_OLD_REF", "5a11f9a")
ITEMS = 2000
SCALES = (1, 4)

_MEASURE = r"""
import json, random, sys, threading, time

def status_kb():
    out = {}
    for line in open("/proc/self/status"):
        if line.startswith(("VmRSS:", "RssAnon:")):
            out[line.split(":")[0]] = int(line.split()[1])
    return out

import torch
from dexvitac_lib.dataset import loader as dl
torch.set_num_threads(1)
base = status_kb()
peak = dict(base)
stop = False
def sample():
    while not stop:
        for k, v in status_kb().items():
            peak[k] = max(peak[k], v)
        time.sleep(0.005)
threading.Thread(target=sample, daemon=True).start()
root, items, cache = sys.argv[1], int(sys.argv[2]), sys.argv[3]
kw = dict(horizon=50, split="all", normalize=False)
if "cache_dir" in dl.LoaderConfig.__dataclass_fields__:
    kw.update(cache_dir=cache, progress=False)
t0 = time.perf_counter()
ds = dl.ChunkDataset(root, dl.LoaderConfig(**kw))
build = time.perf_counter() - t0
order = random.Random(0).sample(range(len(ds)), min(items, len(ds)))
t0 = time.perf_counter()
for i in order:
    ds[i]
rate = len(order) / (time.perf_counter() - t0)
stop = True
time.sleep(0.02)
for k, v in status_kb().items():
    peak[k] = max(peak[k], v)
print(json.dumps({"frames": len(ds), "build_s": build, "items_per_s": rate,
                  "peak_rss_mb": (peak["VmRSS"] - base["VmRSS"]) / 1024,
                  "peak_anon_mb": (peak["RssAnon"] - base["RssAnon"]) / 1024}))
"""
REPEATS = 2  # alternating old / new; the best rate and the largest memory are reported (a shared machine)


def _dataset(tmp: Path) -> Path:
    env = os.environ.get("DEXVITAC_BENCH_DATASET")
    if env:
        return Path(env)
    from dexvitac_lib.pipeline import process

    return Path(process(REPO / "data" / "sample", REPO / "out" / "bench_loader", progress=True)["dataset"])


def tile_dataset(src: Path, k: int, dst: Path) -> Path:
    """``src`` with its episodes repeated ``k`` times (indices shifted; the video's packets
    copied k times with shifted timestamps, no re-encoding)."""
    import shutil

    import av
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dexvitac_lib.dataset import export as dx

    info = json.loads((src / dx.INFO_PATH).read_text())
    n, e = info["total_frames"], info["total_episodes"]
    shutil.copytree(src / "meta", dst / "meta")
    data = pq.read_table(src / dx.DATA_PATH.format(chunk_index=0, file_index=0))
    parts = []
    for c in range(k):
        t = data
        for col, shift in (("index", c * n), ("episode_index", c * e)):
            t = t.set_column(t.schema.get_field_index(col), col, pa.array(t.column(col).to_numpy() + shift))
        parts.append(t)
    out = dst / dx.DATA_PATH.format(chunk_index=0, file_index=0)
    out.parent.mkdir(parents=True)
    pq.write_table(pa.concat_tables(parts), out)
    eps_path = dst / dx.EPISODES_PATH.format(chunk_index=0, file_index=0)
    eps = pd.read_parquet(eps_path)
    tiled = []
    for c in range(k):
        x = eps.copy()
        x["episode_index"] += c * e
        x["dataset_from_index"] += c * n
        x["dataset_to_index"] += c * n
        for col in (f"videos/{dx.IMAGE_KEY}/from_timestamp", f"videos/{dx.IMAGE_KEY}/to_timestamp"):
            x[col] += c * n / info["fps"]
        tiled.append(x)
    pd.concat(tiled, ignore_index=True).to_parquet(eps_path, index=False)
    vsrc = src / dx.VIDEO_PATH.format(video_key=dx.IMAGE_KEY, chunk_index=0, file_index=0)
    vdst = dst / dx.VIDEO_PATH.format(video_key=dx.IMAGE_KEY, chunk_index=0, file_index=0)
    vdst.parent.mkdir(parents=True)
    with av.open(str(vdst), "w") as o:
        with av.open(str(vsrc)) as i0:
            s_in = i0.streams.video[0]
            s_out = o.add_stream_from_template(s_in)
            step = int(round(n / info["fps"] / s_in.time_base))
        for c in range(k):
            with av.open(str(vsrc)) as i:
                for pkt in i.demux(i.streams.video[0]):
                    if pkt.dts is None:
                        continue
                    pkt.pts += c * step
                    pkt.dts += c * step
                    pkt.stream = s_out
                    o.mux(pkt)
    info.update(total_frames=n * k, total_episodes=e * k, splits={"train": f"0:{e * k}"})
    (dst / dx.INFO_PATH).write_text(json.dumps(info, indent=4))
    return dst


def _measure(pythonpath: Path, root: Path, cache: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    res = subprocess.run([sys.executable, "-c", _MEASURE, str(root), str(ITEMS), str(cache)], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_bench_loader_memory_old_vs_new(tmp_path):
    src = _dataset(tmp_path)
    sets = {1: src, 4: tile_dataset(src, 4, tmp_path / "x4" / "lerobot")}
    old = tmp_path / "old"
    old.mkdir()
    archive = subprocess.run(["git", "-C", str(REPO), "archive", OLD_REF, "dexvitac_lib"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive.stdout, check=True)
    rows = []
    for scale, root in sets.items():
        cache = tmp_path / f"cache_{scale}"
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for _ in range(REPEATS):
            for name, path in (("old", old), ("new", REPO)):
                runs[name].append(_measure(path, root, cache))  # new: the first run builds the arrays
        for name, rs in runs.items():
            r = {"frames": rs[0]["frames"], "build_s": rs[0]["build_s"], "items_per_s": max(x["items_per_s"] for x in rs),
                 "peak_rss_mb": max(x["peak_rss_mb"] for x in rs), "peak_anon_mb": max(x["peak_anon_mb"] for x in rs)}
            if name == "new":
                r["rebuild_s"] = min(x["build_s"] for x in rs[1:])
            rows.append((name, scale, r))
    print(f"\nloader, horizon 50, images, {ITEMS} random items, one process per row (peaks above the baseline after imports)")
    print(f"{'loader':6s} {'size':>4s} {'frames':>7s} {'build s':>8s} {'2nd build s':>11s} {'items/s':>8s} "
          f"{'peak RSS MB':>11s} {'peak anon MB':>12s}")
    for name, scale, r in rows:
        second = f"{r['rebuild_s']:.2f}" if "rebuild_s" in r else "-"
        print(f"{name:6s} {scale:>3d}x {r['frames']:7d} {r['build_s']:8.2f} {second:>11s} {r['items_per_s']:8.0f} "
              f"{r['peak_rss_mb']:11.0f} {r['peak_anon_mb']:12.0f}")
    new = {s: r for n, s, r in rows if n == "new"}
    assert new[4]["frames"] == 4 * new[1]["frames"]
    assert np.isfinite([r["items_per_s"] for _, _, r in rows]).all()
