"""The streaming loader (memory-mapped arrays, chunked video decoding with a bounded
cache) and the stats-based Normalizer the policy uses."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from dataset_fixtures import make_processed
from dexvitac_lib.dataset import export as dx, loader as dl
from dexvitac_lib.dataset.normalize import NORM_EPS, Normalizer
from dexvitac_lib.errors import RecordingError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("stream")
    proc = make_processed(root, episodes=2, duration_s=1.5, seed=4)
    ds = root / "dataset"
    dx.export_lerobot(proc, ds)
    return proc, ds


def _all_frames(path) -> np.ndarray:
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])])


def test_video_frames_match_a_full_decode_and_the_cache_stays_bounded(dataset):
    _, ds = dataset
    path = ds / dx.VIDEO_PATH.format(video_key=dx.IMAGE_KEY, chunk_index=0, file_index=0)
    full = _all_frames(path)
    video = dl.VideoFrames(path, chunk_frames=4, max_chunks=3)
    order = np.random.default_rng(0).permutation(len(full))
    for k in order:
        assert np.array_equal(video.frame(int(k)), full[k]), k
        assert len(video._chunks) <= 3
    assert video.decoded >= len(full)  # random order: chunks are decoded again after eviction
    with pytest.raises(RecordingError, match="missing"):
        video.frame(len(full) + 10)
    again = pickle.loads(pickle.dumps(video))  # a DataLoader worker: own container, empty cache
    assert not again._chunks and np.array_equal(again.frame(5), full[5])


def test_items_equal_the_exported_frames_and_images(dataset):
    _, ds = dataset
    data = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=6, split="all", video_chunk_frames=5, video_cache_chunks=2))
    arrays = dl.read_frames(ds)
    full = _all_frames(ds / dx.VIDEO_PATH.format(video_key=dx.IMAGE_KEY, chunk_index=0, file_index=0))
    for i in np.random.default_rng(1).permutation(len(data))[:40]:
        item = data[int(i)]
        g = int(item["index"])
        assert torch.equal(item["observation.tactile"], torch.from_numpy(arrays["observation.tactile"][g]))
        assert torch.equal(item["observation.state"], torch.from_numpy(arrays["observation.state"][g]))
        expect = torch.from_numpy(full[g]).permute(2, 0, 1).float() / 255.0  # raw: images in [0, 1]
        assert torch.equal(item[dx.IMAGE_KEY], expect)
        assert all(len(v._chunks) <= 2 for v in data._videos[dx.IMAGE_KEY].values())


def test_frame_arrays_are_built_once_and_rebuilt_when_the_dataset_changes(dataset, tmp_path):
    proc, ds = dataset
    cache = tmp_path / "cache"
    dl.ChunkDataset(ds, dl.LoaderConfig(split="all", images=False, cache_dir=str(cache), progress=False))
    built = sorted(cache.glob("*/*.npy"))
    stamps = [p.stat().st_mtime_ns for p in built]
    assert built and all(isinstance(a, np.memmap) for a in dl.frame_arrays(ds, cache_dir=cache).values())
    dl.ChunkDataset(ds, dl.LoaderConfig(split="all", images=False, cache_dir=str(cache), progress=False))
    assert [p.stat().st_mtime_ns for p in sorted(cache.glob("*/*.npy"))] == stamps  # reused
    other = tmp_path / "again"
    dx.export_lerobot(proc, other)
    copy = dl.ChunkDataset(other, dl.LoaderConfig(split="all", images=False, cache_dir=str(cache), progress=False))
    assert len(list(cache.glob("*"))) == 2 and len(copy) == len(dl.read_frames(ds)["index"])
    # a DataLoader worker receives paths, not the arrays
    assert len(pickle.dumps(copy)) < 200_000


def test_normalizer_from_stats_round_trips_and_matches_the_loader_option(dataset):
    _, ds = dataset
    norm = Normalizer.from_stats(ds)  # the dataset folder, meta/stats.json or a dict
    assert norm.keys == ("observation.images.fisheye", "observation.tactile", "observation.glove",
                         "observation.state", "action")
    assert Normalizer.from_stats(ds / dx.STATS_PATH).mean["action"].shape == (13,)
    raw = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=5, split="all"))
    normed = dl.ChunkDataset(ds, dl.LoaderConfig(horizon=5, split="all", normalize=True))
    batch = torch.utils.data.default_collate([raw[i] for i in range(4)])
    out = norm.normalize(batch)
    st = dl.read_stats(ds)
    expect = (batch["action"].numpy() - st["action"]["mean"]) / (st["action"]["std"] + NORM_EPS)
    np.testing.assert_allclose(out["action"].numpy(), expect, rtol=1e-5, atol=1e-5)  # (B, H, A) on (A,)
    img = (batch[dx.IMAGE_KEY].numpy() - st[dx.IMAGE_KEY]["mean"]) / (st[dx.IMAGE_KEY]["std"] + NORM_EPS)
    np.testing.assert_allclose(out[dx.IMAGE_KEY].numpy(), img, rtol=1e-5, atol=1e-5)  # (B, 3, H, W) on (3, 1, 1)
    assert torch.equal(out["action_is_pad"], batch["action_is_pad"]) and torch.equal(out["index"], batch["index"])
    torch.testing.assert_close(norm.unnormalize("action", out["action"]), batch["action"], rtol=1e-5, atol=1e-5)
    for k in norm.keys:  # the loader's option is the same transform
        torch.testing.assert_close(normed[2][k], norm.normalize(raw[2])[k])
    with pytest.raises(RecordingError, match="no mean/std"):
        Normalizer.from_stats({"action": {"min": [0.0]}}, keys=("action",))
