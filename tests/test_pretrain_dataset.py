"""Pretraining on a real (tiny) export: the visual feature cache, bad inputs, the CLI end to end."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dataset_fixtures import make_processed
from dexvitac_lib.dataset import export as dx
from dexvitac_lib.dataset.loader import read_episodes, read_info, read_video_frames
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.feature_cache import cache_path, cached_visual_features, dataset_fingerprint
from dexvitac_lib.models.vision import build_visual_encoder
from dexvitac_lib.train.pretrain_data import load_pretrain_data


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain_ds")
    proc = make_processed(root, episodes=3, duration_s=1.5, seed=5)
    ds = root / "lerobot"
    dx.export_lerobot(proc, ds)
    return ds


def test_cache_rows_are_the_frames_features_computed_once(exported, tmp_path):
    enc = build_visual_encoder("fisheye_cnn", seed=0)
    feats = cached_visual_features(exported, enc, progress=False, cache_dir=tmp_path)
    info = read_info(exported)
    frames = read_video_frames(exported, info, read_episodes(exported))
    assert feats.shape == (info["total_frames"], enc.dim)
    torch.testing.assert_close(feats[[0, 7, len(frames) - 1]], enc.encode(frames[[0, 7, len(frames) - 1]]))
    calls = []
    enc.register_forward_hook(lambda *a: calls.append(1))
    again = cached_visual_features(exported, enc, progress=False, cache_dir=tmp_path)
    assert not calls and torch.equal(again, feats)             # read from disk, not re-encoded
    assert cache_path(exported, enc, tmp_path).exists()


def test_stale_or_corrupt_cache_is_refused(exported, tmp_path):
    a, b = build_visual_encoder("fisheye_cnn", seed=0), build_visual_encoder("fisheye_cnn", seed=1)
    cached_visual_features(exported, a, progress=False, cache_dir=tmp_path)
    assert cache_path(exported, a, tmp_path) != cache_path(exported, b, tmp_path)   # keyed by the weights
    shutil.copy(cache_path(exported, a, tmp_path), cache_path(exported, b, tmp_path))  # a's features under b's name
    with pytest.raises(ConfigError, match="stale visual feature cache .*encoder_fingerprint"):
        cached_visual_features(exported, b, progress=False, cache_dir=tmp_path)
    p = cache_path(exported, a, tmp_path)
    p.write_bytes(p.read_bytes()[:64])
    with pytest.raises(ConfigError, match="unreadable visual feature cache"):
        cached_visual_features(exported, a, progress=False, cache_dir=tmp_path)


def _edited(exported, tmp_path, edit):
    ds = tmp_path / "ds"
    shutil.copytree(exported, ds)
    info = json.loads((ds / dx.INFO_PATH).read_text())
    edit(info["features"])
    (ds / dx.INFO_PATH).write_text(json.dumps(info))
    return ds


def test_dataset_fingerprint_changes_with_the_dataset(exported, tmp_path):
    ds = _edited(exported, tmp_path, lambda f: f["observation.glove"].update(names=["x"] * 19))
    assert dataset_fingerprint(ds) != dataset_fingerprint(exported)


def test_bad_tactile_input_names_the_feature(exported, tmp_path):
    ds = _edited(exported, tmp_path, lambda f: f.pop("observation.tactile"))
    with pytest.raises(ConfigError, match="no 'observation.tactile' feature"):
        load_pretrain_data(ds)
    ds2 = tmp_path / "two"
    shutil.copytree(_edited(exported, tmp_path / "x", lambda f: f["observation.tactile"].update(shape=[5, 8, 8])), ds2)
    with pytest.raises(ConfigError, match=r"'observation.tactile' has shape \(5, 8, 8\)"):
        load_pretrain_data(ds2)
    ds3 = _edited(exported, tmp_path / "y", lambda f: f["observation.state"].update(names=[f"j{i}" for i in range(12)]))
    with pytest.raises(ConfigError, match="'observation.state' names no hand actuator"):
        load_pretrain_data(ds3)


def test_cli_pretrain_end_to_end(exported, tmp_path, capsys):
    from dexvitac_lib.__main__ import main
    from dexvitac_lib.eval.representation import evaluate_encoders
    from dexvitac_lib.models.encoders import load_touch_encoder

    out = tmp_path / "run"
    rc = main(["pretrain", str(exported), "--config", "full", "--out", str(out), "--steps", "4", "--visual-steps", "2",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    assert "load_touch_encoder" in capsys.readouterr().out
    enc = load_touch_encoder(out / "best")
    data = load_pretrain_data(exported)
    assert enc(data.tactile[:2], data.hand[:2]).shape == (2, enc.cfg.embed_dim)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["visual_encoder"] == "fisheye_cnn" and cfg["hand_names"][0].startswith("hand_")
    rep = evaluate_encoders(exported, {"full": out}, tmp_path / "eval", cache_dir=tmp_path / "cache", stride=2,
                            probe_stride=2, tsne_points=40, progress=False)
    assert set(rep["encoders"]) == {"full", "random", "raw"}
    assert (tmp_path / "eval" / "representation.png").stat().st_size > 1000
    r = rep["encoders"]["full"]
    assert 0 <= r["native"]["across"]["x2v_top1"] <= 1 and np.isfinite(r["infonce"])
    assert main(["pretrain", str(exported), "--out", str(tmp_path / "r2"), "--visual", "clip_vit_b16", "--steps", "2"]) == 2
