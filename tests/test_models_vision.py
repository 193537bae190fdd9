"""The frozen visual anchor: CLIP ViT-B/16 with the official key names, and fisheye_cnn."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.vision import ClipViT, ClipVisionConfig, build_visual_encoder, save_visual_encoder

SMALL = ClipVisionConfig(image_size=32, patch_size=16, width=64, layers=2, heads=2, output_dim=24)


def _images(n: int = 3, hw: int = 40, seed: int = 0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (n, hw, hw, 3), dtype=np.uint8))


def test_clip_vit_b16_has_the_official_names_and_shapes():
    enc = build_visual_encoder("clip_vit_b16")
    sd = enc.state_dict()
    expected = {
        "visual.conv1.weight": (768, 3, 16, 16), "visual.class_embedding": (768,),
        "visual.positional_embedding": (197, 768), "visual.ln_pre.weight": (768,), "visual.ln_pre.bias": (768,),
        "visual.transformer.resblocks.0.attn.in_proj_weight": (2304, 768),
        "visual.transformer.resblocks.0.attn.in_proj_bias": (2304,),
        "visual.transformer.resblocks.0.attn.out_proj.weight": (768, 768),
        "visual.transformer.resblocks.0.ln_1.weight": (768,), "visual.transformer.resblocks.0.ln_2.bias": (768,),
        "visual.transformer.resblocks.11.mlp.c_fc.weight": (3072, 768),
        "visual.transformer.resblocks.11.mlp.c_proj.weight": (768, 3072),
        "visual.ln_post.weight": (768,), "visual.proj": (768, 512),
    }
    for k, shape in expected.items():
        assert tuple(sd[k].shape) == shape, k
    assert not any(".12." in k for k in sd) and all(k.startswith("visual.") for k in sd)
    assert sum(v.numel() for v in sd.values()) == pytest.approx(85.8e6, rel=0.01)  # ViT-B/16 image tower
    assert enc.dim == 512 and not any(p.requires_grad for p in enc.parameters())


def test_clip_round_trip_from_a_full_clip_state_dict(tmp_path):
    torch.manual_seed(1)
    src = ClipViT(SMALL).eval()
    full = {**src.state_dict(), "token_embedding.weight": torch.zeros(10, 8), "logit_scale": torch.tensor(4.6)}
    path = tmp_path / "clip_vit_b16.safetensors"
    save_file({k: v.contiguous() for k, v in full.items()}, str(path))
    (tmp_path / "clip_vit_b16.json").write_text('{"visual_encoder": ' + __import__("json").dumps(SMALL.__dict__) + "}")
    enc = build_visual_encoder("clip_vit_b16", path)
    x = _images()
    out = enc.encode(x)
    assert out.shape == (3, 24) and out.dtype == torch.float32
    with torch.no_grad():
        ref = src(src.preprocess(x))
    torch.testing.assert_close(out, ref)
    assert enc.fingerprint == src.fingerprint
    other = build_visual_encoder("clip_vit_b16", path, seed=5)  # seed only affects a random init
    assert other.fingerprint == enc.fingerprint


def test_clip_weights_of_the_wrong_architecture_are_refused_naming_the_file(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "w.safetensors"
    save_file({k: v.contiguous() for k, v in ClipViT(SMALL).state_dict().items()}, str(path))
    with pytest.raises(ConfigError, match=r"w\.safetensors.*does not match"):
        build_visual_encoder("clip_vit_b16", path)  # no config beside it: ViT-B/16 expected


def test_missing_or_pickled_weights_are_one_clear_line(tmp_path):
    with pytest.raises(ConfigError, match="visual encoder weights not found: .*nothere.safetensors"):
        build_visual_encoder("clip_vit_b16", tmp_path / "nothere.safetensors")
    (tmp_path / "w.pt").write_bytes(b"\x80\x04")
    with pytest.raises(ConfigError, match="must be a .safetensors file"):
        build_visual_encoder("fisheye_cnn", tmp_path / "w.pt")
    (tmp_path / "bad.safetensors").write_bytes(b"not a file")
    with pytest.raises(ConfigError, match="bad.safetensors: not a readable"):
        build_visual_encoder("fisheye_cnn", tmp_path / "bad.safetensors")
    with pytest.raises(ConfigError, match="unknown visual encoder"):
        build_visual_encoder("resnet")


def test_fisheye_cnn_save_load_fingerprint_and_eval_mode(tmp_path):
    a = build_visual_encoder("fisheye_cnn", seed=0)
    b = build_visual_encoder("fisheye_cnn", seed=1)
    assert a.fingerprint != b.fingerprint  # weights change the fingerprint
    save_visual_encoder(a, tmp_path)
    c = build_visual_encoder("fisheye_cnn", tmp_path)
    assert c.fingerprint == a.fingerprint
    x = _images(5, 80)
    torch.testing.assert_close(c.encode(x, batch_size=2), a.encode(x))
    assert a.encode(x).shape == (5, a.dim) and not a.encode(x).requires_grad
    with pytest.raises(ConfigError, match="uint8"):
        a.encode(x.float())
