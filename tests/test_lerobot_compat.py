"""Our export read by LeRobot itself (skipped unless lerobot is importable).

lerobot pins torch / torchvision versions of its own, so it is kept out of the main
environment. Run this test from a separate virtual environment (see the README):

    python -m venv .venv-lerobot && .venv-lerobot/bin/pip install lerobot==0.4.4 pytest
    .venv-lerobot/bin/pip install -e . --no-deps
    .venv-lerobot/bin/pip install rosbags==0.11.9 mcap==1.6.* mcap-ros2-support==0.6.* scipy tqdm
    .venv-lerobot/bin/python -m pytest tests/test_lerobot_compat.py -p no:nbval -o addopts="" -q
"""
from __future__ import annotations

import numpy as np
import pytest

lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")

from dataset_fixtures import make_processed  # noqa: E402
from dexvitac_lib.dataset import export as dx, loader as dl  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("compat")
    proc = make_processed(root, episodes=2, duration_s=1.5, seed=11)
    out = root / "dataset"
    dx.export_lerobot(proc, out)
    return out


def _backend() -> str:
    """torchcodec when it loads (it needs FFmpeg's shared libraries), else PyAV."""
    try:
        import torchcodec.decoders  # noqa: F401

        return "torchcodec"
    except Exception:
        return "pyav"


def test_lerobot_loads_our_export(dataset):
    ds = lerobot_dataset.LeRobotDataset("local/dexvitac", root=dataset, video_backend=_backend())
    info = dl.read_info(dataset)
    assert len(ds) == info["total_frames"] and ds.num_episodes == info["total_episodes"] == 2
    assert ds.fps == 60 and ds.meta.video_keys == [dx.IMAGE_KEY]
    ours = dl.ChunkDataset(dataset, dl.LoaderConfig(horizon=1, split="all", normalize=False))
    for i in (0, 37, len(ds) - 1):
        item = ds[i]
        mine = ours[i]
        assert item["observation.tactile"].shape == (5, 8, 16)
        for key in ("observation.tactile", "observation.glove", "observation.state"):
            assert np.array_equal(item[key].numpy(), mine[key].numpy()), key
        assert np.array_equal(item["action"].numpy(), mine["action"][0].numpy())
        assert item["task"] == "pipetting"
        img = item[dx.IMAGE_KEY].numpy()  # (3, H, W) float in [0, 1]
        assert img.shape == (3, 48, 64)
        assert np.abs(img - mine[dx.IMAGE_KEY].numpy()).mean() * 255 < 2.0  # ours: raw, also in [0, 1]


def test_lerobot_action_chunks_match_ours(dataset):
    h = 10
    ds = lerobot_dataset.LeRobotDataset("local/dexvitac", root=dataset, video_backend=_backend(),
                                        delta_timestamps={"action": [k / 60 for k in range(h)]})
    ours = dl.ChunkDataset(dataset, dl.LoaderConfig(horizon=h, split="all", normalize=False, images=False))
    end = dl.read_episodes(dataset)[0]["dataset_to_index"]
    for i in (3, end - 4):
        a, b = ds[i], ours[i]
        assert np.array_equal(a["action"].numpy(), b["action"].numpy())
        assert np.array_equal(a["action_is_pad"].numpy(), b["action_is_pad"].numpy())
