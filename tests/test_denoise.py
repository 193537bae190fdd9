"""Tactile denoising, Eq. 4 (issue #4): never negative or NaN, keeps a 0.05 N press."""
from __future__ import annotations

import numpy as np
import pytest

from dexvitac_lib.process import denoise
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import NEWTONS_PER_COUNT, TACTILE_SHAPE
from dexvitac_lib.testing import synthetic

HZ = 60


def quiet(n: int, seed: int = 0, noise_n: float = 0.004, drift_n_per_s: float = 0.0) -> np.ndarray:
    """(n,5,8,16) unloaded frames: per-taxel bias + noise (+ linear drift), 12-bit counts."""
    rng = np.random.default_rng(seed)
    bias = rng.normal(0.03, 0.01, TACTILE_SHAPE)
    t = (np.arange(n) / HZ)[:, None, None, None]
    x = bias + drift_n_per_s * t * rng.uniform(0.5, 1.5, TACTILE_SHAPE) + rng.normal(0, noise_n, (n, *TACTILE_SHAPE))
    return (np.clip(np.rint(x / NEWTONS_PER_COUNT), 0, 4095) * NEWTONS_PER_COUNT).astype(np.float32)


@pytest.mark.parametrize("variant", denoise.VARIANTS)
def test_never_negative_or_nan(variant):
    rng = np.random.default_rng(1)
    raw = quiet(300).astype(np.float64)
    raw += rng.normal(0, 0.5, raw.shape) * (rng.random(raw.shape) < 0.01)  # wild values, some negative
    raw[rng.random(raw.shape) < 0.002] = np.nan
    raw[:, 3] = np.nan  # a dead pad
    raw[100:140, 0, 0, 0] = -5.0
    res = denoise.denoise_episode(raw, variant=variant)
    assert res.force.dtype == np.float32 and res.force.shape == raw.shape
    assert np.isfinite(res.force).all() and (res.force >= 0).all()
    assert np.isfinite(res.baseline).all()
    np.testing.assert_array_equal(res.nan_mask, np.isnan(raw))
    assert (res.force[res.nan_mask] == 0).all()


@pytest.mark.parametrize("variant", denoise.VARIANTS)
@pytest.mark.parametrize("taxels", [[(1, 4, 7)], [(2, 3, 3), (2, 3, 4), (2, 4, 3), (2, 4, 4)]], ids=["one", "patch"])
def test_keeps_a_005_newton_press(variant, taxels):
    raw = quiet(8 * HZ, seed=2, drift_n_per_s=0.002)
    press = slice(3 * HZ, 5 * HZ)  # a 2 s press of 0.05 N on each listed taxel
    for f, r, c in taxels:
        raw[press, f, r, c] += 0.05
    res = denoise.denoise_episode(raw, variant=variant)
    for f, r, c in taxels:
        kept = res.force[press, f, r, c]
        assert (kept > 0).mean() > 0.95, (variant, kept.min())
        assert abs(np.median(kept) - (0.05 - res.eps[f, r, c])) < 0.01
    if variant == "static":
        return  # the static baseline cannot follow the drift (next test)
    # and nothing appears elsewhere but the odd noise taxel
    other = np.ones(TACTILE_SHAPE, bool)
    for t in taxels:
        other[t] = False
    assert (res.force[:, other] > 0).mean() < 0.005


def test_dynamic_baseline_follows_drift_static_does_not():
    raw = quiet(20 * HZ, seed=3, drift_n_per_s=0.003)  # 0.06 N of thermal drift in 20 s
    truth = np.zeros_like(raw)
    dyn = denoise.metrics(denoise.denoise_episode(raw).force, truth)
    sta = denoise.metrics(denoise.denoise_episode(raw, variant="static").force, truth)
    assert dyn["ghost_fpr"] < 0.01 < sta["ghost_fpr"], (dyn, sta)
    assert dyn["force_mae_n"] < 0.2 * sta["force_mae_n"]


def test_metrics_on_the_synthetic_rig():
    """Measured against the noise-free truth: raw vs static vs dynamic."""
    ep, _, tt = synthetic.synthetic_episode(30.0, seed=4)
    m = denoise.compare(ep["tactile"].fields["force"], tt["force"], tt["contact"])
    assert m["raw"]["ghost_fpr"] > 0.9  # the bias alone lights every taxel
    assert m["dynamic"]["ghost_fpr"] < 0.02 and m["dynamic"]["ghost_fpr"] <= m["static"]["ghost_fpr"]
    assert m["dynamic"]["contact_recall"] > 0.95
    assert m["dynamic"]["force_mae_n"] < 0.1 * m["raw"]["force_mae_n"]
    assert m["dynamic"]["pad_total_mae_n"] < m["static"]["pad_total_mae_n"] < m["raw"]["pad_total_mae_n"]


def test_bad_input_and_config():
    with pytest.raises(ValueError, match="shape"):
        denoise.denoise_episode(np.zeros((4, 5, 8, 15)))
    with pytest.raises(ConfigError):
        denoise.DenoiseConfig(on_sigma=1.0, off_sigma=2.0)
    with pytest.raises(ConfigError):
        denoise.denoise_episode(np.zeros((2, *TACTILE_SHAPE)), variant="magic")
    empty = denoise.denoise_episode(np.zeros((0, *TACTILE_SHAPE)))
    assert empty.force.shape == (0, *TACTILE_SHAPE)
    one = denoise.denoise_episode(np.full((1, *TACTILE_SHAPE), 0.2))
    assert (one.force == 0).all()


def test_deterministic():
    raw = quiet(200, seed=5)
    a, b = denoise.denoise_episode(raw), denoise.denoise_episode(raw.copy())
    np.testing.assert_array_equal(a.force, b.force)


def test_neighbour_mask_matches_a_loop():
    rng = np.random.default_rng(6)
    for _ in range(5):
        m = rng.random(TACTILE_SHAPE) < 0.1
        ref = np.zeros_like(m)
        for f, r, c in np.ndindex(*TACTILE_SHAPE):
            ref[f, r, c] = any(m[f, rr, cc] for rr in range(max(0, r - 1), min(8, r + 2))
                               for cc in range(max(0, c - 1), min(16, c + 2)) if (rr, cc) != (r, c))
        np.testing.assert_array_equal(denoise._neighbour_any(m), ref)


def test_pad_wide_drift_is_followed_during_a_long_contact():
    """Thermal drift moves a whole pad; a 6 s touch must neither freeze the pad's
    baseline (ghosts after release) nor be absorbed into it."""
    n = 14 * HZ
    raw = quiet(n, seed=7).astype(np.float64)
    raw[:, 1] += 0.004 * (np.arange(n) / HZ)[:, None, None]  # pad 1 warms: 0.056 N in 14 s
    touch = slice(4 * HZ, 10 * HZ)
    raw[touch, 1, 2:6, 4:10] += 0.5
    res = denoise.denoise_episode(raw)
    inside = res.force[touch, 1, 2:6, 4:10]
    assert abs(inside.mean() - 0.5) < 0.05
    after = res.force[11 * HZ :, 1]
    assert (after > 0).mean() < 0.01


def test_min_active_drops_brief_ghosts_keeps_touches():
    raw = quiet(6 * HZ, seed=8)
    raw[100:102, 0, 2:5, 2:5] += 0.4  # a 2-frame ghost blob
    raw[200:230, 4, 3:5, 8:10] += 0.1  # a 0.5 s touch
    plain = denoise.denoise_episode(raw)
    filt = denoise.denoise_episode(raw, denoise.DenoiseConfig(min_active_s=0.1))
    assert (plain.force[100:102, 0, 2:5, 2:5] > 0).all()  # Eq. 4 alone keeps the ghost
    assert (filt.force[100:102, 0] == 0).all()
    np.testing.assert_array_equal(filt.force[200:230, 4, 3:5, 8:10], plain.force[200:230, 4, 3:5, 8:10])
    assert (filt.force[200:230, 4, 3:5, 8:10] > 0).all()
