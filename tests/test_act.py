"""The ACT policy (models/act) and its training (train/train.py), on tiny configs and exports."""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from dataset_fixtures import make_processed
from dexvitac_lib.dataset import export as dx
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.act import ACTPolicy, TemporalEnsembler, load_policy, save_policy, tiny_config
from dexvitac_lib.models.act.configuration import VISUAL_FEATURES_KEY, config_diff
from dexvitac_lib.models.act.modeling import masked_chunk_loss
from dexvitac_lib.models.encoders import TouchEncoder, save_touch_encoder
from dexvitac_lib.train.train import FrameTable, TrainConfig, build_policy, config_for_dataset, train

VIS_DIM = 16


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A 2-episode export (1.5 s each, 90 frames at 60 Hz) and seeded random visual features."""
    root = tmp_path_factory.mktemp("act")
    proc = make_processed(root, episodes=2, duration_s=1.5, seed=5)
    ds = root / "lerobot"
    info = dx.export_lerobot(proc, ds)
    feats = torch.from_numpy(np.random.default_rng(0).standard_normal((info["total_frames"], VIS_DIM)).astype(np.float32))
    return ds, feats


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the shared CI machine: no thread oversubscription
    yield
    torch.set_num_threads(n)


def _batch(cfg, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(b, cfg.state_dim, generator=g),
            "observation.tactile": torch.rand(b, 5, 8, 16, generator=g) * 3,
            VISUAL_FEATURES_KEY: torch.randn(b, cfg.visual_dim, generator=g),
            "action": torch.randn(b, cfg.chunk_size, cfg.action_dim, generator=g),
            "action_is_pad": torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
            "latent_noise": torch.randn(b, cfg.latent_dim, generator=g)}


# =========================================================================== model
def test_padded_steps_do_not_count():
    torch.manual_seed(0)
    cfg = tiny_config(variant="b2")
    policy = ACTPolicy(cfg)
    b = _batch(cfg)
    b["action_is_pad"][:, 6:] = True
    loss, _ = policy(b)
    garbage = dict(b, action=b["action"].clone())
    garbage["action"][:, 6:] = 1e3  # padded steps: any value
    loss_g, _ = policy(garbage)
    assert torch.allclose(loss, loss_g)  # neither the CVAE encoder nor the loss sees padded steps
    changed = dict(b, action=b["action"].clone())
    changed["action"][:, 2] += 5.0
    assert not torch.allclose(policy(changed)[0], loss)
    pred, target = torch.zeros(2, 4, 3), torch.ones(2, 4, 3)
    pad = torch.tensor([[False, False, True, True], [True, True, True, True]])
    assert masked_chunk_loss(pred, target, pad, "mse").item() == pytest.approx(0.5)  # sample 2 all padded: 0


def test_every_decoder_layer_is_used():
    torch.manual_seed(0)
    cfg = tiny_config(variant="b2", n_decoder_layers=3)
    policy = ACTPolicy(cfg).eval()
    b = _batch(cfg)
    ref = policy.predict_action_chunk(b)
    for i, layer in enumerate(policy.decoder.layers):
        saved = {k: v.clone() for k, v in layer.state_dict().items()}
        with torch.no_grad():
            layer.linear2.weight.add_(0.5)
        assert not torch.allclose(policy.predict_action_chunk(b), ref), f"decoder layer {i} does not reach the output"
        layer.load_state_dict(saved)
    policy.train()
    policy(b)[0].backward()
    for i, layer in enumerate(policy.decoder.layers):
        assert layer.linear2.weight.grad.abs().sum() > 0, f"decoder layer {i} gets no gradient"


def test_temporal_ensembling_matches_offline_weighted_average():
    h, a, steps, m = 6, 2, 20, 0.3
    chunks = torch.randn(steps, 1, h, a, generator=torch.Generator().manual_seed(1))
    # offline: every chunk predicted at t0 <= t < t0 + h covers step t; weights exp(-m j), j = 0 the oldest
    expected = []
    for t in range(steps):
        t0s = [t0 for t0 in range(steps) if t0 <= t < t0 + h]
        w = np.exp(-m * np.arange(len(t0s)))
        expected.append(sum(wi * chunks[t0, 0, t - t0].numpy() for wi, t0 in zip(w, t0s)) / w.sum())
    torch.manual_seed(0)
    policy = ACTPolicy(tiny_config(variant="b1", chunk_size=h, action_dim=a, temporal_ensemble_coeff=m))
    calls = iter(chunks)
    policy.predict_action_chunk = lambda obs: next(calls)
    for t in range(steps):
        got = policy.select_action({})
        np.testing.assert_allclose(got[0].numpy(), expected[t], rtol=1e-5, atol=1e-6)
    ens = TemporalEnsembler(0.0, h)  # m = 0: a plain mean
    for t in range(3):
        out = ens.update(chunks[t])
    np.testing.assert_allclose(out[0].numpy(), torch.stack([chunks[k, 0, 2 - k] for k in range(3)]).mean(0).numpy(),
                               rtol=1e-6)
    policy.reset()
    calls = iter(chunks)
    assert torch.allclose(policy.select_action({}), chunks[0, :, 0])


def test_plain_chunk_execution():
    torch.manual_seed(0)
    policy = ACTPolicy(tiny_config(variant="b1", temporal_ensemble_coeff=None, n_action_steps=3))
    chunks = torch.randn(4, 1, policy.cfg.chunk_size, policy.cfg.action_dim)
    calls = []
    policy.predict_action_chunk = lambda obs: (calls.append(1), chunks[len(calls) - 1])[1]
    got = [policy.select_action({}) for _ in range(7)]
    assert len(calls) == 3  # a chunk every 3 steps
    assert torch.equal(got[4], chunks[1, :, 1]) and torch.equal(got[6], chunks[2, :, 0])


def test_save_load_identity_and_config_refusal(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(variant="b2", tactile_tokens="fingers")
    policy = ACTPolicy(cfg)
    policy.normalizer.set_stats(torch.rand(cfg.state_dim), torch.rand(cfg.state_dim) + 0.5,
                                torch.rand(cfg.action_dim), torch.rand(cfg.action_dim) + 0.5)
    save_policy(policy, tmp_path / "p")
    again = load_policy(tmp_path / "p", expect=cfg)
    b = _batch(cfg)
    assert torch.equal(policy.eval().predict_action_chunk(b), again.eval().predict_action_chunk(b))
    with pytest.raises(ConfigError, match=r"chunk_size: 10 -> 12"):
        load_policy(tmp_path / "p", expect=cfg.replace(chunk_size=12))
    assert config_diff({"a": 1, "t": {"x": 2}}, {"a": 1, "t": {"x": 3}}) == ["t.x: 2 -> 3"]


def test_config_validation():
    with pytest.raises(ConfigError, match="variant"):
        tiny_config(variant="b4")
    with pytest.raises(ConfigError, match="b3"):
        tiny_config(variant="b3")  # b3's encoder has no kinematic branch
    with pytest.raises(ConfigError, match="freeze_touch"):
        tiny_config(variant="b2", freeze_touch=True)
    with pytest.raises(ConfigError, match="n_action_steps"):
        tiny_config(n_action_steps=2)  # ensembling needs a query every step


# =========================================================================== training
def _cfg(variant="b2", **kw):
    return tiny_config(variant=variant, **kw)


def test_select_action_on_dataset_observations(dataset):
    ds, feats = dataset
    table = FrameTable(ds)
    cfg = config_for_dataset(table, _cfg("b2"), VIS_DIM, 1)
    assert cfg.hand_indices == (6, 7, 8, 9, 10, 11) and cfg.action_dim == 13
    policy = ACTPolicy(cfg)
    b = table.batch(np.array([5]), cfg.chunk_size, feats)
    obs = {k: b[k][0].numpy() for k in ("observation.state", "observation.tactile", VISUAL_FEATURES_KEY)}
    assert policy.select_action(obs).shape == (1, 13)


def test_bad_inputs(dataset, tmp_path):
    ds, feats = dataset
    with pytest.raises(ConfigError, match=r"chunk_size 500 is longer than every episode"):
        train(ds, tmp_path / "a", feats, _cfg(chunk_size=500), train_config=TrainConfig(steps=1), progress=False)
    no_force = tmp_path / "no_force"
    shutil.copytree(ds, no_force)
    info = json.loads((no_force / "meta/info.json").read_text())
    del info["features"]["action.force_target"]
    (no_force / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ConfigError, match=r"action\.force_target"):
        train(no_force, tmp_path / "b", feats, _cfg(action_keys=("action", "action.force_target")),
              train_config=TrainConfig(steps=1), progress=False)
    no_touch = tmp_path / "no_touch"
    shutil.copytree(ds, no_touch)
    info = json.loads((no_touch / "meta/info.json").read_text())
    del info["features"]["observation.tactile"]
    (no_touch / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ConfigError, match=r"lacks feature 'observation\.tactile', which variant b2 needs"):
        train(no_touch, tmp_path / "c", feats, _cfg("b2"), train_config=TrainConfig(steps=1), progress=False)
    train(no_touch, tmp_path / "d", feats, _cfg("b1"), train_config=TrainConfig(steps=1), progress=False)  # b1 needs none
    with pytest.raises(ConfigError, match="needs --pretrained"):
        train(ds, tmp_path / "e", feats, _cfg("full"), train_config=TrainConfig(steps=1), progress=False)


def test_export_environment_state(dataset, tmp_path):
    from dexvitac_lib.dataset.loader import read_frames, read_stats

    ds, _ = dataset
    proc = Path(ds).parent / "processed"
    out = tmp_path / "env"
    info = dx.export_lerobot(proc, out, environment_state=True)
    feat = info["features"][dx.ENV_STATE_KEY]
    assert feat["shape"] == [5 * 8 * 16 + 6] and feat["names"][-6:] == ["hand_thumb_yaw", "hand_thumb_pitch", "hand_index", "hand_middle", "hand_ring", "hand_little"]
    frames = read_frames(out)
    env = frames[dx.ENV_STATE_KEY]
    n = len(env)
    np.testing.assert_array_equal(env[:, :640], frames["observation.tactile"].reshape(n, -1))
    np.testing.assert_array_equal(env[:, 640:], frames["observation.state"][:, 6:])
    stats = read_stats(out)[dx.ENV_STATE_KEY]
    np.testing.assert_allclose(stats["mean"], env.mean(0), rtol=1e-5, atol=1e-6)
    assert dx.ENV_STATE_KEY not in json.loads((Path(ds) / "meta/info.json").read_text())["features"]  # optional


def _tensors(folder):
    return load_file(str(Path(folder) / "policy.safetensors"))


def test_bit_exact_resume(dataset, tmp_path):
    ds, feats = dataset
    cfg = _cfg("b2", dropout=0.1)  # dropout on: its RNG must resume too
    tc = dict(batch_size=4, eval_every=3, seed=2)
    train(ds, tmp_path / "full", feats, cfg, train_config=TrainConfig(steps=6, **tc), progress=False)
    train(ds, tmp_path / "half", feats, cfg, train_config=TrainConfig(steps=3, **tc), progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        train(ds, tmp_path / "half", feats, cfg, train_config=TrainConfig(steps=6, **tc), progress=False)
    with pytest.raises(ConfigError, match=r"lr: 0\.0001 -> 0\.001"):
        train(ds, tmp_path / "half", feats, cfg.replace(lr=1e-3), train_config=TrainConfig(steps=6, **tc),
              resume=True, progress=False)
    hist = train(ds, tmp_path / "half", feats, cfg, train_config=TrainConfig(steps=6, **tc), resume=True, progress=False)
    a, b = _tensors(tmp_path / "full/last"), _tensors(tmp_path / "half/last")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["step"] for h in hist["train"]] == list(range(6))


def test_variants_and_frozen_encoder(dataset, tmp_path):
    ds, feats = dataset
    torch.manual_seed(3)
    tiny_touch = _cfg("b2").touch
    full_enc = tmp_path / "full_enc"
    save_touch_encoder(TouchEncoder(tiny_touch), full_enc, {"stand_in": "random init"})
    b3_touch = type(tiny_touch).from_dict({**tiny_touch.to_dict(), "use_kinematics": False})
    save_touch_encoder(TouchEncoder(b3_touch), tmp_path / "b3_enc")
    tc = TrainConfig(steps=2, batch_size=4, eval_every=2)
    for name, cfg, pre in [("b1", _cfg("b1"), None), ("b3", _cfg("b3", touch=b3_touch), tmp_path / "b3_enc"),
                           ("full", _cfg("full"), full_enc), ("frozen", _cfg("full", freeze_touch=True), full_enc)]:
        hist = train(ds, tmp_path / name, feats, cfg, train_config=tc, pretrained=pre, progress=False)
        assert np.isfinite(hist["train"][-1]["loss"])
    enc = load_file(str(full_enc / "touch_encoder.safetensors"))
    frozen, tuned = _tensors(tmp_path / "frozen/last"), _tensors(tmp_path / "full/last")
    assert all(torch.equal(frozen[f"touch.{k}"], v) for k, v in enc.items())  # frozen: unchanged
    assert any(not torch.equal(tuned[f"touch.{k}"], v) for k, v in enc.items())  # fine-tuned: changed
    assert not any(k.startswith("touch.") for k in _tensors(tmp_path / "b1/last"))


# Bounds with a margin of 2-5x over what 150 steps reach (0.004, 0.013 rad, 0.5 mm on this fixture)
OVERFIT_LOSS = 0.02      # normalised MSE per action element (1.0 = predicting the mean)
OVERFIT_HAND_RAD = 0.03  # mean |error| of the hand actuators (their curves swing 0.1..0.9 rad)
OVERFIT_POS_M = 0.002    # mean |error| of the end-effector position (curves swing +-0.05 m)


@pytest.mark.slow
def test_overfits_two_episodes(dataset, tmp_path):
    ds, feats = dataset
    cfg = _cfg("b2", lr=1e-3, chunk_size=10, dim_model=64, dim_feedforward=128)
    tcfg = TrainConfig(steps=150, batch_size=16, val_fraction=0.0, eval_every=150)
    hist = train(ds, tmp_path / "fit", feats, cfg, train_config=tcfg, progress=False)
    assert hist["train"][0]["recon"] > 10 * OVERFIT_LOSS  # the untrained policy is far from the bound
    recon = np.mean([h["recon"] for h in hist["train"][-20:]])
    assert recon < OVERFIT_LOSS, f"training loss {recon:.4f} not below {OVERFIT_LOSS}"
    policy = load_policy(tmp_path / "fit/last").eval()
    table = FrameTable(ds)
    idx = np.arange(0, table.info["total_frames"], 7)
    b = table.batch(idx, policy.cfg.chunk_size, feats)
    pred = policy.predict_action_chunk(b)
    err = (pred - b["action"]).abs()[~b["action_is_pad"]]
    hand, pos = float(err[:, 7:].mean()), float(err[:, :3].mean())
    assert hand < OVERFIT_HAND_RAD and pos < OVERFIT_POS_M, f"chunk errors: hand {hand:.4f} rad, position {pos:.4f} m"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_processes_equal_one_process(dataset, tmp_path):
    ds, feats = dataset
    vis = tmp_path / "vis.safetensors"
    save_file({"features": feats}, str(vis))
    common = [str(ds), "--policy", "b2", "--size", "tiny", "--steps", "3", "--batch-size", "4", "--eval-every", "3",
              "--visual-features", str(vis)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
           "DEXVITAC_DEVICE": "cpu"}
    one = subprocess.run([sys.executable, "-m", "dexvitac_lib", "train", *common, "--out", str(tmp_path / "one")],
                         env=env, capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_port", str(_free_port()), "-m", "dexvitac_lib", "train", *common,
                          "--out", str(tmp_path / "two")], env=env, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = _tensors(tmp_path / "one/last"), _tensors(tmp_path / "two/last")
    init = build_policy(config_for_dataset(FrameTable(ds), tiny_config(variant="b2"), VIS_DIM, 1), None, 0).state_dict()
    assert not torch.equal(init["decoder.layers.0.linear1.weight"], a["decoder.layers.0.linear1.weight"])  # trained
    d = tiny_config().dim_model
    for k in a:
        x, y = a[k], b[k]
        if k.endswith("in_proj_bias"):
            # the key bias of attention has an exactly-zero gradient (softmax ignores a shift of
            # every logit), so Adam turns float round-off into +-lr steps: compare q and v parts only
            x, y = torch.cat([x[:d], x[2 * d:]]), torch.cat([y[:d], y[2 * d:]])
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=f"parameter {k} differs between 1 and 2 processes")


def test_cls_readout_equals_a_full_encoder_layer():
    """The CVAE's last layer computed for CLS alone gives the CLS output of the full layer."""
    from dexvitac_lib.models.act.modeling import ClsReadout, _encoder

    torch.manual_seed(0)
    cfg = tiny_config()
    full, cls = _encoder(cfg, 1).eval(), ClsReadout(cfg).eval()
    layer = full.layers[0]
    cls.norm1.load_state_dict(layer.norm1.state_dict())
    cls.norm2.load_state_dict(layer.norm2.state_dict())
    cls.attn.load_state_dict(layer.self_attn.state_dict())
    cls.ff[0].load_state_dict(layer.linear1.state_dict())
    cls.ff[3].load_state_dict(layer.linear2.state_dict())
    cls.norm_out.load_state_dict(full.norm.state_dict())
    x = torch.randn(3, 12, cfg.dim_model)
    mask = torch.zeros(3, 12, dtype=torch.bool)
    mask[1, 7:] = True
    with torch.no_grad():
        torch.testing.assert_close(cls(x, mask), full(x, src_key_padding_mask=mask)[:, 0], rtol=1e-5, atol=1e-5)


def test_position_plus_force_target_action_layout(dataset, tmp_path):
    """Both action layouts of the export: ``action`` (13 wide), and ``action`` followed by
    ``action.force_target`` (a target normal force per pad, N): 18 wide."""
    from dexvitac_lib.dataset.loader import read_frames

    ds, feats = dataset
    cfg = _cfg("b2", action_keys=("action", "action.force_target"))
    train(ds, tmp_path / "run", feats, cfg, train_config=TrainConfig(steps=2, batch_size=4, eval_every=2), progress=False)
    policy = load_policy(tmp_path / "run/last")
    assert policy.cfg.action_dim == 18
    frames = read_frames(ds)
    table = FrameTable(ds, policy.cfg.action_keys)
    b = table.batch(np.array([3]), policy.cfg.chunk_size, feats)
    np.testing.assert_array_equal(b["action"][0, 0, :13].numpy(), frames["action"][3])
    np.testing.assert_array_equal(b["action"][0, 0, 13:].numpy(), frames["action.force_target"][3])
    assert policy.select_action({k: b[k][0] for k in ("observation.state", "observation.tactile", VISUAL_FEATURES_KEY)}).shape == (1, 18)
