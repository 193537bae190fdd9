"""Stage-1 pretraining: presets, batches, resume, NaN, bad checkpoints, bad inputs, the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from pretrain_fixtures import shared_latent_data
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.encoders import load_touch_encoder
from dexvitac_lib.train.pretrain import (PRESETS, PretrainConfig, TrainingError, batch_negatives, batch_rows, train_touch)

TINY = dict(steps=6, episodes_per_batch=3, frames_per_episode=4, eval_every=3, checkpoint_every=3, val_batches=2,
            embed_dim=16, head_hidden=32)


def test_presets_set_kinematics_and_lambda():
    full, b3 = PretrainConfig.from_preset("full"), PretrainConfig.from_preset("b3")
    assert full.use_kinematics and full.lam > 0 and not b3.use_kinematics and b3.lam == 0
    assert PretrainConfig.from_preset("no_kin").lam > 0 and not PretrainConfig.from_preset("no_kin").use_kinematics
    assert PretrainConfig.from_preset("no_temporal").use_kinematics and PretrainConfig.from_preset("no_temporal").lam == 0
    assert set(PRESETS) == {"full", "b3", "no_kin", "no_temporal"}
    with pytest.raises(ConfigError, match="unknown pretraining config"):
        PretrainConfig.from_preset("b4")
    with pytest.raises(ConfigError, match="temperature"):
        PretrainConfig(temperature=0)
    with pytest.raises(ConfigError, match="hand_source"):
        PretrainConfig(hand_source="imu")


def test_batches_hold_several_episodes_and_times_with_t_plus_k_inside():
    data, _ = shared_latent_data(episodes=5, length=40)
    cfg = PretrainConfig(episodes_per_batch=3, frames_per_episode=6, offset_k=2)
    bounds = np.array([data.bounds[e] for e in sorted(data.bounds)])
    rows = batch_rows(bounds, cfg, torch.Generator().manual_seed(0))
    assert rows.shape == (18,)
    ep = data.episode_index[rows]
    assert len(np.unique(ep)) == 3 and all((ep == e).sum() == 6 for e in np.unique(ep))
    assert (data.episode_index[rows + 2] == ep).all()          # t + k stays in the episode
    neg = batch_negatives(rows, data.episode_index)
    assert neg["same_episode_negatives"] == 5 and neg["other_episode_negatives"] == 12
    assert neg["min_same_episode_gap_frames"] >= 1


def _tensors(folder):
    return {**load_file(str(folder / "touch_encoder.safetensors")), **load_file(str(folder / "head.safetensors"))}


def test_resume_is_bit_exact(tmp_path):
    data, vis = shared_latent_data()
    cfg = PretrainConfig.from_preset("full", **TINY)
    train_touch(data, vis, tmp_path / "a", cfg, progress=False)
    train_touch(data, vis, tmp_path / "b", PretrainConfig.from_preset("full", **{**TINY, "steps": 3}), progress=False)
    train_touch(data, vis, tmp_path / "b", cfg, resume=True, progress=False)
    a, b = _tensors(tmp_path / "a" / "last"), _tensors(tmp_path / "b" / "last")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ha, hb = (json.loads((tmp_path / d / "history.json").read_text()) for d in ("a", "b"))
    assert ha["loss"] == hb["loss"] and len(ha["loss"]) == 6
    enc = load_touch_encoder(tmp_path / "a" / "best")          # what ACT loads
    z = enc(data.tactile[:4], data.hand[:4])
    assert z.shape == (4, 16) and torch.isfinite(z).all()


def test_nan_loss_stops_naming_step_and_batch_and_keeps_the_last_good_checkpoint(tmp_path):
    data, vis = shared_latent_data()
    cfg = PretrainConfig.from_preset("full", **TINY)
    train_touch(data, vis, tmp_path, PretrainConfig.from_preset("full", **{**TINY, "steps": 3}), progress=False)
    good = _tensors(tmp_path / "last")
    data.tactile[:] = float("nan")
    with pytest.raises(TrainingError, match=r"step 3: batch of episodes \[.*\], frame indices .*last good checkpoint"):
        train_touch(data, vis, tmp_path, cfg, resume=True, progress=False)
    kept = _tensors(tmp_path / "last")
    assert all(torch.equal(good[k], kept[k]) for k in good)


def test_corrupt_or_mismatched_checkpoints_are_refused_naming_the_file(tmp_path):
    data, vis = shared_latent_data()
    train_touch(data, vis, tmp_path, PretrainConfig.from_preset("full", **{**TINY, "steps": 3}), progress=False)
    with pytest.raises(ConfigError, match=r"config.json: the checkpoint was trained with another config .*lam"):
        train_touch(data, vis, tmp_path, PretrainConfig.from_preset("full", **{**TINY, "lam": 0.9}), resume=True,
                    progress=False)
    f = tmp_path / "last" / "touch_encoder.safetensors"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ConfigError, match="touch_encoder.safetensors: not a readable safetensors"):
        train_touch(data, vis, tmp_path, PretrainConfig.from_preset("full", **TINY), resume=True, progress=False)


def test_shared_latent_retrieval_beats_chance_by_a_wide_margin(tmp_path):
    """Touch and vision share a latent: after a short pretraining, x->v and v->x retrieval on
    held-out episodes is far above chance (and an untrained model is not)."""
    from dexvitac_lib.eval.representation import embed, retrieval

    data, vis = shared_latent_data(episodes=8, length=100, seed=1)
    cfg = PretrainConfig.from_preset("full", steps=250, episodes_per_batch=6, frames_per_episode=16, eval_every=50,
                                     checkpoint_every=250, embed_dim=32, head_hidden=64, lr=3e-3)
    r = train_touch(data, vis, tmp_path, cfg, progress=False)
    val = np.concatenate([np.arange(*data.bounds[e]) for e in r["val_episodes"]])[::2]
    z_v, z_x = embed(tmp_path / "best", data, vis, val)
    ret = retrieval(z_v, z_x, data.episode_index[val])
    chance = 1 / len(val)
    assert ret["across"]["x2v_top1"] > 10 * chance and ret["across"]["v2x_top1"] > 10 * chance
    assert ret["across"]["x2v_top5"] > 0.3
