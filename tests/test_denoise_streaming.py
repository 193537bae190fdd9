"""The streaming (online) Eq. 4 denoiser equals the offline one, frame for frame."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dexvitac_lib.io import bag
from dexvitac_lib.process import denoise
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import TACTILE_SHAPE

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def stream(raw: np.ndarray, variant: str = "dynamic") -> np.ndarray:
    d = denoise.StreamingDenoiser(variant=variant)
    out = [d.push(f) for f in raw] + [d.flush()]
    return np.concatenate(out)


@pytest.mark.parametrize("variant", denoise.VARIANTS)
def test_streaming_equals_offline_on_a_recorded_episode(variant):
    ep = bag.read_episode(SAMPLE / "erasing_0000", streams=["tactile"])
    raw = np.asarray(ep.streams["tactile"].fields["force"])[:900]
    offline = denoise.denoise_episode(raw, variant=variant).force
    assert offline.max() > 0.1  # the episode has real contact in this window
    np.testing.assert_array_equal(stream(raw, variant), offline)


def test_streaming_equals_offline_with_nans_and_a_short_episode():
    rng = np.random.default_rng(3)
    raw = rng.normal(0.03, 0.004, (200, *TACTILE_SHAPE))
    raw[80:120, 2, 3:5, 3:6] += 1.0  # a touch
    raw[rng.random(raw.shape) < 0.003] = np.nan
    np.testing.assert_array_equal(stream(raw), denoise.denoise_episode(raw).force)
    short = raw[:10]  # fewer frames than the initial window: flush() delivers them
    np.testing.assert_array_equal(stream(short), denoise.denoise_episode(short).force)


def test_streaming_warm_up_and_errors():
    d = denoise.StreamingDenoiser()
    cfg = denoise.DenoiseConfig()
    sizes = [len(d.push(np.full(TACTILE_SHAPE, 0.03))) for _ in range(cfg.init_frames + 2)]
    assert sizes == [0] * (cfg.init_frames - 1) + [cfg.init_frames, 1, 1] and d.ready
    with pytest.raises(ValueError, match="shape"):
        d.push(np.zeros((5, 8, 15)))
    with pytest.raises(ConfigError, match="min_active_s"):
        denoise.StreamingDenoiser(denoise.DenoiseConfig(min_active_s=0.1))
