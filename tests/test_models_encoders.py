"""Touch encoder (Eq. 5) and safetensors checkpoints."""
import pytest
import torch

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.encoders import TouchEncoder, TouchEncoderConfig, load_touch_encoder, save_touch_encoder


def test_shapes_and_kinematics_switch():
    x = torch.rand(3, 5, 8, 16)
    full = TouchEncoder(TouchEncoderConfig(hand_dim=6, embed_dim=64))
    assert full(x, torch.rand(3, 6)).shape == (3, 64)
    assert full.finger_tokens(x).shape == (3, 5, full.cfg.pad_dim)
    with pytest.raises(ConfigError, match="hand state"):
        full(x)
    b3 = TouchEncoder(TouchEncoderConfig(use_kinematics=False, embed_dim=64))
    assert b3(x).shape == (3, 64)
    with pytest.raises(ConfigError, match=r"\(B, 5, 8, 16\)"):
        b3(torch.rand(3, 5, 16, 8))


def test_finger_identity_matters():
    """The same press on two different fingers gives different embeddings (finger embedding)."""
    torch.manual_seed(0)
    enc = TouchEncoder(TouchEncoderConfig(use_kinematics=False))
    with torch.no_grad():
        enc.finger_embed.normal_(0, 1.0)
    a, b = torch.zeros(1, 5, 8, 16), torch.zeros(1, 5, 8, 16)
    a[0, 0, 3:5, 6:9], b[0, 1, 3:5, 6:9] = 2.0, 2.0
    assert not torch.allclose(enc(a), enc(b))


def test_checkpoint_round_trip_and_refusals(tmp_path):
    enc = TouchEncoder(TouchEncoderConfig(hand_dim=16))
    save_touch_encoder(enc, tmp_path / "ck", {"step": 3})
    back = load_touch_encoder(tmp_path / "ck")
    x, h = torch.rand(2, 5, 8, 16), torch.rand(2, 16)
    assert torch.equal(enc(x, h), back(x, h))
    assert not list((tmp_path / "ck").glob("*.pt")) and not list((tmp_path / "ck").glob("*.pkl"))
    with pytest.raises(ConfigError, match="not found"):
        load_touch_encoder(tmp_path / "nothing")
    (tmp_path / "ck" / "touch_encoder.safetensors").write_bytes(b"garbage")
    with pytest.raises(ConfigError, match="touch_encoder.safetensors"):
        load_touch_encoder(tmp_path / "ck")
