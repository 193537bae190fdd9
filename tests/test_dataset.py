"""LeRobotDataset v3.0 export and the chunk loader: layout, round trip, stats, safety."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch

from dataset_fixtures import arm_joints, make_processed
from dexvitac_lib.io import bag
from dexvitac_lib.dataset import export as dx, loader as dl
from dexvitac_lib.process import sync
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.bodies.robots import robot_names
from dexvitac_lib.retarget.stage import hand_columns
from dexvitac_lib.io.session import load_session
from dexvitac_lib.io.streams import stretch_spread
from dexvitac_lib.process import aligned
from dexvitac_lib.process.layout import POINTER_FILE, processed_layout


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(processed folder, dataset folder): 3 synthetic episodes of 1.5 s."""
    root = tmp_path_factory.mktemp("export")
    proc = make_processed(root, episodes=3, duration_s=1.5, seed=3)
    ds = root / "dataset"
    dx.export_lerobot(proc, ds)
    return proc, ds


def _inputs(proc: Path) -> list[dx.EpisodeFrames]:
    return list(dx.iter_export_episodes(processed_layout(proc)))


def test_layout_and_metadata_follow_v30(exported):
    proc, ds = exported
    info = json.loads((ds / dx.INFO_PATH).read_text())
    for key in ("codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "splits"):
        assert key in info, key
    assert info["codebase_version"] == "v3.0" and info["fps"] == 60
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert f["observation.tactile"]["shape"] == [5, 8, 16] and f["observation.tactile"]["dtype"] == "float32"
    assert f["observation.glove"]["shape"] == [19]
    assert f["action"]["shape"] == [13] and f["action"]["names"][:7] == list(dx.EE_COLUMNS)
    hand = list(hand_columns("inspire_xarm6"))
    assert len(hand) == 6 and f["action"]["names"][7:] == hand
    assert f["observation.state"]["names"] == [f"arm_j{j}" for j in range(1, 7)] + hand
    assert f[dx.IMAGE_KEY]["dtype"] == "video" and f[dx.IMAGE_KEY]["shape"] == [48, 64, 3]
    assert (ds / "videos" / dx.IMAGE_KEY / "chunk-000" / "file-000.mp4").exists()
    assert not (ds / dx.IN_PROGRESS_FILE).exists()

    data = pq.read_table(ds / "data/chunk-000/file-000.parquet").to_pandas()
    frames = _inputs(proc)
    assert info["total_episodes"] == len(frames) == 3 and info["total_frames"] == len(data) == sum(map(len, frames))
    assert np.array_equal(data["index"], np.arange(len(data)))
    # timestamps on the fps grid within 1e-4 s, restarting at every episode
    assert np.abs(data["timestamp"] - data["frame_index"] / 60.0).max() < 1e-4
    eps = pd.read_parquet(ds / "meta/episodes/chunk-000/file-000.parquet")
    for col in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", f"videos/{dx.IMAGE_KEY}/chunk_index", f"videos/{dx.IMAGE_KEY}/file_index",
                f"videos/{dx.IMAGE_KEY}/from_timestamp", f"videos/{dx.IMAGE_KEY}/to_timestamp"):
        assert col in eps.columns, col
    assert eps["dataset_from_index"].iloc[1:].tolist() == eps["dataset_to_index"].iloc[:-1].tolist()
    assert np.allclose(eps[f"videos/{dx.IMAGE_KEY}/from_timestamp"], eps["dataset_from_index"] / 60.0)
    tasks = pd.read_parquet(ds / dx.TASKS_PATH)
    assert tasks.index.tolist() == ["pipetting"] and tasks["task_index"].tolist() == [0]
    assert list(eps["tasks"].iloc[0]) == ["pipetting"]


@pytest.mark.parametrize("robot", robot_names())
def test_every_registry_robot_exports_and_loads(robot, tmp_path):
    """One episode per robot of the registry: the hand columns and the action width come
    from the robot's definition (the Allegro hands have 16 actuators, the Inspire 6)."""
    proc = make_processed(tmp_path, episodes=1, duration_s=1.2, seed=1, robot=robot)
    ds = tmp_path / "dataset"
    info = dx.export_lerobot(proc, ds)
    hand = list(hand_columns(robot))
    n_arm = arm_joints(robot)
    assert info["robot_type"] == robot and info["total_episodes"] == 1
    assert info["features"]["action"]["names"] == [*dx.EE_COLUMNS, *hand]
    assert info["features"]["action"]["shape"] == [7 + len(hand)]
    assert info["features"]["observation.state"]["shape"] == [n_arm + len(hand)]
    item = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="all"))[0]
    assert tuple(item["action"].shape) == (4, 7 + len(hand))
    assert tuple(item["observation.state"].shape) == (n_arm + len(hand),)
    rt = pd.read_parquet(proc / "retargeted" / sorted(p.name for p in (proc / "retargeted").iterdir())[0] / dx.RETARGETED_FILE)
    np.testing.assert_array_equal(item["action"][0].numpy(), rt[[*dx.EE_COLUMNS, *hand]].iloc[0].to_numpy(np.float32))


def test_export_refuses_a_table_lacking_the_robots_columns(tmp_path):
    proc = make_processed(tmp_path, episodes=1, duration_s=1.2, seed=1, robot="inspire_xarm6")
    pointer = json.loads((proc / POINTER_FILE).read_text())
    (proc / POINTER_FILE).write_text(json.dumps({**pointer, "robot": "allegro_xarm6"}))
    with pytest.raises(RecordingError, match="lacks columns.*allegro_xarm6"):
        dx.export_lerobot(proc, tmp_path / "dataset")


def test_round_trip_equals_input(exported):
    proc, ds = exported
    frames = _inputs(proc)
    loader = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=1, split="all", normalize=False))
    arrays = dl.read_frames(ds)
    layout = processed_layout(proc)
    session = load_session(layout.session_dir)
    assert [int(loader[i]["index"]) for i in range(0, len(loader), 7)] == list(range(0, len(loader), 7))
    start = 0
    for e, fr in enumerate(frames):
        sl = slice(start, start + len(fr))
        assert np.array_equal(arrays["observation.tactile"][sl], fr.tactile)
        assert np.array_equal(arrays["observation.glove"][sl], fr.glove)
        assert np.array_equal(arrays["observation.state"][sl], fr.state)
        assert np.array_equal(arrays["action"][sl], fr.action)
        assert (arrays["episode_index"][sl] == e).all()
        # ... and the inputs themselves are what the stages wrote
        den = np.load(proc / "denoised" / fr.episode_id / "denoised.npz")["force"]
        assert np.array_equal(fr.tactile, den)
        rt = pd.read_parquet(proc / "retargeted" / fr.episode_id / dx.RETARGETED_FILE)
        assert np.allclose(fr.action[:, 0], rt["ee_x"]) and np.allclose(fr.state[:, -1], rt["hand_little"])
        table, _ = aligned.read_aligned(proc / "aligned" / fr.episode_id)
        ep = bag.read_episode(session.episode_dir(session.episodes[e]), ["camera", "glove"])
        ok = table["glove_index"].notna().to_numpy()
        gi = table["glove_index"].to_numpy(dtype=float)[ok].astype(int)
        assert np.allclose(fr.glove[ok], stretch_spread(ep["glove"].fields["ergonomics"][gi]))
        # images: within video codec tolerance of the recorded JPEG frames
        src = np.stack([bag.decode_jpeg(bytes(j)) for j in fr.jpeg]).astype(np.float32)
        got = np.stack([loader.raw(i)[dx.IMAGE_KEY] for i in range(sl.start, sl.stop)]).astype(np.float32)
        assert got.shape == src.shape
        assert np.abs(got - src).mean() < 6.0, np.abs(got - src).mean()
        start += len(fr)


def test_stats_match_direct_computation(exported):
    proc, ds = exported
    frames = _inputs(proc)
    stats = dl.read_stats(ds)
    for key in ("observation.tactile", "observation.glove", "observation.state", "action"):
        x = np.concatenate([f.features()[key] for f in frames]).astype(np.float64)
        st = stats[key]
        assert st["min"].shape == x.shape[1:]
        assert np.allclose(st["mean"], x.mean(0), atol=1e-6) and np.allclose(st["std"], x.std(0), atol=1e-6)
        assert np.array_equal(st["min"], x.min(0)) and np.array_equal(st["max"], x.max(0))
        assert st["count"].tolist() == [len(x)]
    px = np.concatenate([np.stack([bag.decode_jpeg(bytes(j)) for j in f.jpeg]) for f in frames]).reshape(-1, 3) / 255.0
    img = stats[dx.IMAGE_KEY]
    assert img["mean"].shape == (3, 1, 1)
    assert np.allclose(img["mean"].ravel(), px.mean(0), atol=1e-9) and np.allclose(img["std"].ravel(), px.std(0), atol=1e-6)
    assert np.allclose(img["max"].ravel(), px.max(0)) and np.allclose(img["min"].ravel(), px.min(0))
    assert np.allclose(stats["timestamp"]["max"], max(len(f) for f in frames) / 60 - 1 / 60, atol=1e-6)


def test_loader_chunks_padding_and_normalisation(exported):
    _, ds = exported
    H = 8
    raw = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=H, split="all", normalize=False, images=False))
    norm = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=H, split="all", normalize=True, images=False))
    eps = dl.read_episodes(ds)
    end = eps[0]["dataset_to_index"]
    last = raw[end - 3]  # 3 real frames left in the episode, then padding
    assert last["action"].shape == (H, 13)
    assert last["action_is_pad"].tolist() == [False] * 3 + [True] * (H - 3)
    acts = dl.read_frames(ds)["action"]
    assert torch.equal(last["action"][:3], torch.from_numpy(acts[end - 3:end]))
    assert torch.equal(last["action"][3:], torch.from_numpy(acts[end - 1]).expand(H - 3, 13))  # repeats the last
    mid = raw[5]
    assert torch.equal(mid["action"], torch.from_numpy(acts[5:5 + H])) and not mid["action_is_pad"].any()
    st = dl.read_stats(ds)["observation.state"]
    expect = (raw[5]["observation.state"].numpy() - st["mean"]) / (st["std"] + dl.NORM_EPS)
    assert np.allclose(norm[5]["observation.state"].numpy(), expect, atol=1e-5)
    assert torch.allclose(norm.unnormalize("action", norm[5]["action"]), raw[5]["action"], atol=1e-5)
    with pytest.raises(IndexError):
        raw[len(raw)]


def test_split_is_episode_level_and_seeded(exported):
    _, ds = exported
    train, val = dl.split_episodes(range(10), 0.2, seed=1)
    assert len(val) == 2 and sorted(train + val) == list(range(10))
    assert (train, val) == dl.split_episodes(range(10), 0.2, seed=1)
    assert any(dl.split_episodes(range(10), 0.2, seed=s)[1] != val for s in range(2, 6))
    tr = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="train", val_fraction=0.34, seed=0, images=False))
    va = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="val", val_fraction=0.34, seed=0, images=False))
    tr_eps = {int(tr[i]["episode_index"]) for i in range(len(tr))}
    va_eps = {int(va[i]["episode_index"]) for i in range(len(va))}
    assert tr_eps and va_eps and not tr_eps & va_eps and len(tr) + len(va) == dl.read_info(ds)["total_frames"]
    # an action chunk never crosses into another episode
    end = {e["episode_index"]: e["dataset_to_index"] for e in dl.read_episodes(ds)}
    for i in range(len(va)):
        g, e = int(va[i]["index"]), int(va[i]["episode_index"])
        assert va[i]["action_is_pad"].sum() == max(0, 4 - (end[e] - g))


class CountingEncoder(torch.nn.Module):
    """A frozen 'encoder' that counts the frames it is run on."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += x.shape[0]
        return x.mean(dim=(2, 3))  # (B, 3)


def test_feature_cache_runs_encoder_once_per_frame(exported, tmp_path):
    _, ds = exported
    enc = CountingEncoder()
    cache = dl.FeatureCache(enc, name="count", batch_size=16, device="cpu", path=tmp_path / "feat.pt")
    data = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="all"), feature_cache=cache)
    plain = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="all"))
    loader = torch.utils.data.DataLoader(data, batch_size=32, shuffle=True, generator=torch.Generator().manual_seed(0))
    for _epoch in range(3):
        for batch in loader:
            assert batch[f"{dx.IMAGE_KEY}.features"].shape[1] == 3 and dx.IMAGE_KEY not in batch
    assert enc.calls == len(data) == len(cache)  # once per frame, not once per epoch
    i = 17
    assert torch.allclose(data[i][f"{dx.IMAGE_KEY}.features"], plain[i][dx.IMAGE_KEY].mean(dim=(1, 2)), atol=1e-6)
    cache.save()
    enc2 = CountingEncoder()
    again = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="all"),
                            feature_cache=dl.FeatureCache(enc2, name="count", device="cpu", path=tmp_path / "feat.pt"))
    assert again.warm_cache() == 0 and enc2.calls == 0
    assert torch.equal(again[i][f"{dx.IMAGE_KEY}.features"], data[i][f"{dx.IMAGE_KEY}.features"])
    with pytest.raises(ConfigError, match="belongs to encoder"):
        dl.FeatureCache(enc2, name="other", device="cpu", path=tmp_path / "feat.pt")
    warm = dl.FeatureCache(CountingEncoder(), name="w", device="cpu")
    d3 = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=4, split="train", val_fraction=0.34), feature_cache=warm)
    assert d3.warm_cache() == len(d3) == warm.encoder.calls and d3.warm_cache() == 0


# --------------------------------------------------------------------------- safety
def _copy(proc: Path, tmp_path: Path) -> Path:
    """A copy of the processed folder and its session (the pointer is absolute)."""
    dst = tmp_path / "copy"
    shutil.copytree(proc.parent, dst, symlinks=True)
    p = dst / proc.name
    (p / POINTER_FILE).write_text(json.dumps({"session_dir": "../session", "robot": "inspire_xarm6"}))
    return p


def test_refuses_targets_inside_the_input_or_existing(exported, tmp_path):
    proc, ds = exported
    layout = processed_layout(proc)
    for bad in (proc / "aligned" / "ds", layout.session_dir / "ds", proc.parent):
        with pytest.raises(ConfigError):
            dx.export_lerobot(proc, bad)
    with pytest.raises(ConfigError, match="exists"):
        dx.export_lerobot(proc, ds)
    for name in ("..", "a/b", "x..y", "a\\b", ""):
        with pytest.raises(ConfigError):
            dx.check_name(name, "task name")
    assert dx.check_name("pipetting_0001", "episode id") == "pipetting_0001"


def test_refuses_unsafe_task_and_episode_names(exported, tmp_path):
    """The session index refuses the entry alone (issue #10): the others are exported and
    the refused one is listed with its reason."""
    proc = _copy(exported[0], tmp_path)
    sess = proc.parent / "session" / "session.json"
    doc = json.loads(sess.read_text())
    doc["episodes"][0]["task"] = "../../etc"
    bad = doc["episodes"][0]["episode_id"]
    sess.write_text(json.dumps(doc))
    info = dx.export_lerobot(proc, tmp_path / "out")
    assert info["total_episodes"] == len(doc["episodes"]) - 1
    prov = json.loads((tmp_path / "out" / dx.PROVENANCE_PATH).read_text())
    assert "not a safe name" in prov["excluded"][bad]
    assert bad not in [e["episode_id"] for e in prov["episodes"]] and not list(tmp_path.glob(".out.partial-*"))


def test_nan_feature_is_refused_naming_episode_and_frame(exported, tmp_path):
    proc = _copy(exported[0], tmp_path)
    ep = sorted(p.name for p in (proc / "retargeted").iterdir())[1]
    path = proc / "retargeted" / ep / dx.RETARGETED_FILE
    rt = pd.read_parquet(path)
    rt.loc[7, "arm_j3"] = np.nan
    rt.to_parquet(path, index=False)
    with pytest.raises(RecordingError, match=rf"{ep}.*observation.state.*frame 7"):
        dx.export_lerobot(proc, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.partial-*"))


def test_only_gate_passing_episodes_are_exported(exported, tmp_path):
    proc = _copy(exported[0], tmp_path)
    rep_path = proc / "aligned" / sync.SESSION_REPORT_FILE
    rep = json.loads(rep_path.read_text())
    dropped = rep["done"].pop(1)
    rep["failed"][dropped] = "glove: dropout"
    rep_path.write_text(json.dumps(rep))
    info = dx.export_lerobot(proc, tmp_path / "out")
    prov = json.loads((tmp_path / "out" / dx.PROVENANCE_PATH).read_text())
    assert info["total_episodes"] == 2 and dropped not in [e["episode_id"] for e in prov["episodes"]]
    recorded = {r.episode_id: r.outcome for r in load_session(tmp_path / "out" / prov["session_dir"]).episodes}
    assert [e["outcome"] for e in prov["episodes"]] == [recorded[e["episode_id"]] for e in prov["episodes"]]


_SLOW_EXPORT = """
import sys, time
sys.path.insert(0, {tests!r})
from dexvitac_lib.dataset import export as dx
add = dx._VideoWriter.add
def slow(self, rgb):
    add(self, rgb)
    if self.frames == 20:
        print("writing", flush=True)
        time.sleep(60)
dx._VideoWriter.add = slow
dx.export_lerobot({proc!r}, {out!r})
"""


def test_interrupted_export_is_detected(exported, tmp_path):
    proc, _ = exported
    out = tmp_path / "killed"
    code = _SLOW_EXPORT.format(tests=str(Path(__file__).parent), proc=str(proc), out=str(out))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "writing"
        os.kill(child.pid, signal.SIGKILL)  # mid-export, as a crash or an OOM kill would
    finally:
        child.wait(timeout=30)
    partial = list(tmp_path.glob(".killed.partial-*"))
    assert not out.exists() and len(partial) == 1 and (partial[0] / dx.IN_PROGRESS_FILE).exists()
    with pytest.raises(RecordingError, match="interrupted"):
        dl.read_info(out)
    with pytest.raises(RecordingError, match="incomplete export"):
        dl.ChunkDataset(partial[0])
    # a complete export whose marker is still there (killed just before the rename) is refused too
    (partial[0] / dx.INFO_PATH).parent.mkdir(parents=True, exist_ok=True)
    (partial[0] / dx.INFO_PATH).write_text(json.dumps({"codebase_version": "v3.0"}))
    with pytest.raises(RecordingError, match="incomplete export"):
        dx.check_complete(partial[0])
    # exporting again succeeds beside the leftover
    t0 = time.perf_counter()
    info = dx.export_lerobot(proc, out)
    assert dl.read_info(out)["total_frames"] == info["total_frames"] and time.perf_counter() - t0 < 60


def test_overwrite_replaces_only_when_complete(exported, tmp_path):
    proc, _ = exported
    out = tmp_path / "ds"
    dx.export_lerobot(proc, out)
    (out / "stale.txt").write_text("old")
    dx.export_lerobot(proc, out, overwrite=True)
    assert not (out / "stale.txt").exists() and dl.read_info(out)["total_episodes"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_export_cli(exported, tmp_path, capsys):
    from dexvitac_lib.__main__ import main

    proc, _ = exported
    assert main(["export", str(proc), "--format", "lerobot", "--out", str(tmp_path / "cli")]) == 0
    assert "exported 3 episodes" in capsys.readouterr().out
    assert main(["export", str(proc), "--out", str(proc / "aligned" / "x")]) == 2
    assert "inside the input" in capsys.readouterr().err


def test_viewer_writes_every_stream(exported, tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from dexvitac_lib.__main__ import main

    proc, _ = exported
    ep = sorted(p.name for p in (proc / "aligned").iterdir() if p.is_dir())[0]
    out = tmp_path / "ep.rrd"
    assert main(["view", ep, "--processed", str(proc), "--out", str(out)]) == 0
    paths = set(RrdReader(out).store().schema().entity_paths())
    for p in ("/camera/fisheye", "/tactile/raw", "/tactile/denoised", "/tactile/total/thumb", "/glove/IndexMCPStretch",
              "/world/t265/wrist", "/world/robot_base/ee", "/robot/joints/arm_j1", "/robot/joints/hand_index"):
        assert p in paths, p
    assert main(["view", "no_such_episode", "--processed", str(proc), "--out", str(out)]) == 2


def test_export_is_deterministic(exported):
    proc, ds = exported
    again = ds.parent / "dataset_again"
    dx.export_lerobot(proc, again)
    files = sorted(p.relative_to(ds) for p in ds.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (ds / f).read_bytes() == (again / f).read_bytes(), f
    shutil.rmtree(again)
