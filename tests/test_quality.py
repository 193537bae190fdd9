"""The data-quality gate (issue #4): every injected fault is caught with a clear reason."""
from __future__ import annotations

import numpy as np
import pytest

from dexvitac_lib.process import quality, sync
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.streams import StreamArrays
from dexvitac_lib.testing import synthetic


def clean(seed: int = 0, duration_s: float = 6.0):
    ep, _, _ = synthetic.synthetic_episode(duration_s, seed=seed)
    return ep


def take(arr: StreamArrays, keep: np.ndarray) -> StreamArrays:
    """The messages ``keep`` (indices) of a stream."""
    dev = None if arr.device_ns is None else arr.device_ns[keep]
    return StreamArrays(arr.name, arr.host_ns[keep], dev, {k: v[keep] for k, v in arr.fields.items()})


def duplicate_messages(ep):
    g = ep["glove"]
    ep.streams["glove"] = take(g, np.sort(np.concatenate([np.arange(len(g)), [100, 200]])))


def stamps_backwards(ep):
    p = ep["pose"]
    p.host_ns = p.host_ns.copy()
    p.host_ns[300:] -= 50_000_000  # the host clock stepped back 50 ms (NTP)


def stops_halfway(ep):
    c = ep["camera"]
    ep.streams["camera"] = take(c, np.arange(len(c) // 2))


def empty_stream(ep):
    ep.streams["pose"] = take(ep["pose"], np.arange(0))


def nan_taxels(ep):
    f = ep["tactile"].fields["force"]
    f[50:60, 1, 2:4, 5] = np.nan


def shorter_than_one_anchor_period(ep):
    for name, arr in list(ep.streams.items()):
        t0 = ep["tactile"].host_ns[0]
        ep.streams[name] = take(arr, np.flatnonzero(arr.host_ns <= t0 + 5_000_000))


def glove_dropout(ep):
    e = ep["glove"].fields["ergonomics"]
    e[100:400] = e[99]  # 2.5 s of the last value held


def glove_nan(ep):
    ep["glove"].fields["ergonomics"][10:12, 3] = np.nan


def confidence_drop(ep):
    ep["pose"].fields["confidence"][:400] = 0


def saturation(ep):
    ep["tactile"].fields["force"][:, 0, :, :] = 20.0


FAULTS = {
    duplicate_messages: ("glove:", "duplicate"),
    stamps_backwards: ("pose:", "backwards"),
    stops_halfway: ("camera:", "stops"),
    empty_stream: ("pose:", "empty stream"),
    nan_taxels: ("tactile:", "NaN taxels"),
    shorter_than_one_anchor_period: ("tactile:", "too short"),
    glove_dropout: ("glove:", "dropouts"),
    glove_nan: ("glove:", "NaN"),
    confidence_drop: ("pose:", "confidence"),
    saturation: ("tactile:", "saturated"),
}


def test_clean_episodes_pass():
    for seed in range(4):
        q = quality.check_episode(clean(seed))
        assert q.passed, q.reasons
        assert q.stats["glove"]["messages"] > 0 and q.stats["episode"]["duration_s"] > 5


@pytest.mark.parametrize("fault", list(FAULTS), ids=lambda f: f.__name__)
def test_each_fault_is_caught_with_a_clear_reason(fault):
    ep = clean(1)
    fault(ep)
    q = quality.check_episode(ep, name="ep_bad")
    stream, words = FAULTS[fault]
    assert not q.passed
    assert any(r.startswith(stream) and words in r for r in q.reasons), q.reasons
    # the alignment still processes what is there
    res = sync.align(ep, "paper")
    assert len(res.to_frame()) == len(ep["tactile"])


def test_a_batch_with_faults_processes_the_rest():
    """One verdict per episode; the clean ones pass, each faulty one names its fault."""
    episodes = {}
    for k, fault in enumerate(FAULTS):
        ep = clean(10 + k, 3.0)
        fault(ep)
        episodes[fault.__name__] = ep
    episodes["ok_a"], episodes["ok_b"] = clean(30, 3.0), clean(31, 3.0)
    verdicts = {n: quality.check_episode(ep, name=n) for n, ep in episodes.items()}
    assert {n for n, v in verdicts.items() if v.passed} == {"ok_a", "ok_b"}
    assert all(verdicts[f.__name__].reasons for f in FAULTS)


def test_burst_delivery_is_not_a_duplicate():
    """FIFO transport delivers two samples with one receive stamp: distinct device
    stamps, so not a duplicated message."""
    ep = clean(2)
    g = ep["glove"]
    g.host_ns = g.host_ns.copy()
    g.host_ns[50] = g.host_ns[49]
    q = quality.check_episode(ep)
    assert q.stats["glove"]["duplicates"] == 0 and q.passed, q.reasons


def test_min_duration_and_missing_stream():
    ep = clean(3, 0.5)
    q = quality.check_episode(ep)
    assert any("too short (0.4" in r or "too short (0.5" in r for r in q.reasons), q.reasons
    assert quality.check_episode(ep, quality.QualityConfig(min_duration_s=0.2)).passed
    del ep.streams["camera"]
    q = quality.check_episode(ep, quality.QualityConfig(min_duration_s=0.2))
    assert q.reasons == ["camera: stream missing from the recording"]
    required = quality.QualityConfig(min_duration_s=0.2, required_streams=("tactile", "glove", "pose"))
    assert quality.check_episode(ep, required).passed


def test_config_validation():
    with pytest.raises(ConfigError):
        quality.QualityConfig(required_streams=("sonar",))
    with pytest.raises(ConfigError):
        quality.QualityConfig(max_drop_fraction=2.0)


def test_estimated_drops_is_unbiased_under_jitter():
    rng = np.random.default_rng(0)
    period = 1e9 / 120
    t = np.rint(np.arange(5000) * period + rng.normal(0, 0.3 * period, 5000)).astype(np.int64)
    kept = np.sort(rng.choice(5000, 4950, replace=False))
    kept[0], kept[-1] = 0, 4999
    assert abs(quality.estimated_drops(np.sort(t[kept]), period) - 50) <= 2
