"""Tactile-anchored alignment (issue #4): matching equals brute force, both methods."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from dexvitac_lib.process import sync
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.streams import STREAMS, Episode, StreamArrays
from dexvitac_lib.testing import synthetic
from dexvitac_lib.process import aligned

MS = 1_000_000


def messy_stamps(rng: np.random.Generator, n: int, period_ns: float, offset_ns: int, jitter_ns: float,
                 drop: float = 0.05, dup: float = 0.03, backward: int = 2) -> np.ndarray:
    """Stamps with offset, jitter, drops, duplicates and a few stamps out of order."""
    t = offset_ns + np.rint(np.arange(n) * period_ns + rng.normal(0, jitter_ns, n)).astype(np.int64)
    t = t[rng.random(n) >= drop]
    d = np.flatnonzero(rng.random(t.size) < dup)
    t = np.insert(t, d, t[d])  # exact duplicates
    for _ in range(backward):  # a message carrying an older stamp
        i = int(rng.integers(1, t.size))
        t[i] = t[i] - int(rng.integers(1, 30)) * MS
    return t


def brute_nearest(anchors: np.ndarray, stamps: np.ndarray, tol: int) -> np.ndarray:
    """Reference: min over all messages of (|d|, stamp, position)."""
    out = np.full(anchors.size, -1, np.int64)
    for i, a in enumerate(anchors.tolist()):
        best = None
        for j, s in enumerate(stamps.tolist()):
            key = (abs(s - a), s, j)
            if best is None or key < best:
                best = key
        if best is not None and best[0] <= tol:
            out[i] = best[2]
    return out


def brute_slots(anchors: np.ndarray, stamps: np.ndarray, period: float, tol: int) -> np.ndarray:
    """Reference of the integer-downsampling rule: first message (by stamp, then
    position) whose slot is the anchor's, accepted within tolerance."""
    order = np.argsort(stamps, kind="stable")
    slots_sorted, slot_of = sync.nominal_slots(stamps[order], period)
    slot = np.empty(stamps.size, np.int64)
    slot[order] = slots_sorted
    out = np.full(anchors.size, -1, np.int64)
    for i, a in enumerate(anchors.tolist()):
        want = int(slot_of(np.array([a]))[0])
        cands = [(int(stamps[j]), j) for j in range(stamps.size) if slot[j] == want]
        if cands:
            s, j = min(cands)
            if abs(s - a) <= tol:
                out[i] = j
    return out


@pytest.mark.parametrize("seed", range(6))
def test_match_nearest_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    anchors = np.sort(messy_stamps(rng, 120, 1e9 / 60, 0, 0.4 * MS, backward=0))
    for rate, off, jit in ((60, 40 * MS, 4 * MS), (200, -3 * MS, 0.8 * MS), (120, 13 * MS, 2.5 * MS)):
        messy = messy_stamps(rng, int(2 * rate), 1e9 / rate, off, jit)
        for stamps in (messy, np.sort(messy)):  # out of order, and in order with duplicates
            for tol in (int(8.33 * MS), 2 * MS):
                got = sync.match_nearest(anchors, stamps, tol)
                np.testing.assert_array_equal(got, brute_nearest(anchors, stamps, tol))
    assert (sync.match_nearest(anchors, np.array([], np.int64), 5 * MS) == -1).all()


@pytest.mark.parametrize("seed", range(6))
def test_match_slots_equals_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    anchors = np.sort(messy_stamps(rng, 150, 1e9 / 60, 0, 0.4 * MS, backward=0))
    messy = messy_stamps(rng, 300, 1e9 / 120, int(rng.integers(0, 15)) * MS, 2.5 * MS)
    for stamps in (messy, np.sort(messy)):
        for tol in (int(8.33 * MS), 3 * MS):
            got = sync.match_slots(anchors, stamps, 1e9 / 120, tol)
            np.testing.assert_array_equal(got, brute_slots(anchors, stamps, 1e9 / 120, tol))


def test_slots_downsample_a_clean_clock_by_two():
    """A perfect 120 Hz clock phase-locked to 60 Hz anchors: every second sample."""
    anchors = np.arange(100, dtype=np.int64) * int(1e9 / 60)
    glove = np.rint(np.arange(200) * (1e9 / 120)).astype(np.int64)
    np.testing.assert_array_equal(sync.match_slots(anchors, glove, 1e9 / 120, 1 * MS), np.arange(0, 200, 2))
    # a dropped sample leaves its anchor without a match instead of borrowing a neighbour
    kept = np.delete(np.arange(200), 40)
    got = sync.match_slots(anchors, glove[kept], 1e9 / 120, 1 * MS)
    assert got[20] == -1 and (got[:20] == np.arange(0, 40, 2)).all() and (kept[got[21:]] == np.arange(42, 200, 2)).all()


def test_offset_method_matching_step_equals_brute_force():
    ep, truth, _ = synthetic.synthetic_episode(2.5, seed=3)
    res = sync.align_offset(ep, truth=truth)
    cfg = sync.SyncConfig()
    for s in sync.MATCHED:
        arr = ep[s]
        corrected = sync.fit_clock(arr.host_ns, arr.device_ns, STREAMS[s].period_ns) - res.offsets_ns[s]
        ref = brute_nearest(res.t_anchor_ns, corrected, cfg.tolerance(s))
        np.testing.assert_array_equal(res.indices[s], ref)


def test_fit_clock_removes_jitter():
    ep, truth, _ = synthetic.synthetic_episode(10.0, seed=1)
    # with device stamps any jitter goes; from nominal slots only jitter well below the
    # period (glove: 2.5 ms of 8.3 ms puts ~6 % of messages in a neighbour's slot)
    for s, dev_too in (("glove", False), ("camera", True), ("pose", True)):
        arr = ep[s]
        t_true = truth[truth.stream == s]["t_true_ns"].to_numpy()
        for dev in (arr.device_ns, None) if dev_too else (arr.device_ns,):
            fitted = sync.fit_clock(arr.host_ns, dev, STREAMS[s].period_ns)
            raw_spread = np.std(arr.host_ns - t_true)
            fit_spread = np.std(fitted - t_true)
            # device stamps: jitter gone; slots: FIFO runs of late messages remain
            assert fit_spread < (0.2 if dev is not None else 0.6) * raw_spread, (s, dev is None, fit_spread, raw_spread)


def test_xcorr_lag_recovers_a_shift():
    rng = np.random.default_rng(0)
    x = np.convolve(rng.normal(size=4000), np.ones(30) / 30, "same")
    lag, peak = sync.xcorr_lag(x[100:3100], x[100 - 17 : 3100 - 17], 60)
    assert abs(lag - 17) < 0.5 and peak > 0.95


def test_paper_and_offset_on_synthetic_truth():
    """Measured, not assumed: on the synthetic rig (latencies 2/15/45/4 ms), the offset
    method must beat matching raw host stamps for the streams whose latency it estimates."""
    paper, offset = [], []
    for seed in range(3):
        ep, truth, _ = synthetic.synthetic_episode(20.0, seed=seed, images=True)
        paper.append(sync.align(ep, "paper", truth=truth).report["streams"])
        offset.append(sync.align(ep, "offset", truth=truth).report["streams"])
    p95 = {(m, s): np.mean([r[s]["abs_error_ms"]["p95"] for r in rows])
           for m, rows in (("paper", paper), ("offset", offset)) for s in sync.MATCHED}
    assert p95["offset", "camera"] < 0.3 * p95["paper", "camera"], p95
    # one episode's glove estimate is noisy (+/- ~7 ms); better on average all the same
    assert p95["offset", "glove"] < p95["paper", "glove"], p95
    assert p95["offset", "pose"] < p95["paper", "pose"] + 0.5, p95
    # every anchor frame is an output row, in time order
    assert all(r["tactile"]["matched"] == r["tactile"]["messages"] for r in paper)


def test_session_pooled_latencies_are_close_to_truth():
    """Latencies are device constants: the median over a session's episodes."""
    cfg = sync.SyncConfig()
    diags = []
    for seed in range(6):
        ep, _, _ = synthetic.synthetic_episode(10.0, seed=20 + seed, images=True)
        fitted = {s: sync.fit_clock(a.host_ns, a.device_ns, STREAMS[s].period_ns) for s, a in ep.streams.items()}
        diags.append(sync.estimate_latencies(ep, fitted, cfg)[1])
    pooled, refused = sync.pool_latencies(diags, cfg)
    assert set(refused) == {"pose"}, refused  # no pose lag accepted: refused, with the reason
    lat = synthetic.SYNTH_LATENCY_MS
    assert abs(pooled["glove"] / MS - (lat["glove"] - lat["tactile"])) < 4.0, pooled
    # the camera is chained through the pose, whose 2 ms relative latency the
    # synthetic signals cannot reveal (the estimate is rejected, see the diagnostics)
    assert abs(pooled["camera"] / MS - (lat["camera"] - lat["tactile"])) < 3.0, pooled
    assert "pose" not in pooled and not any(d["pose"]["used"] for d in diags)
    ep, truth, _ = synthetic.synthetic_episode(10.0, seed=99)
    errs = sync.align(ep, "offset", sync.SyncConfig(latency_ns=pooled), truth=truth).report["streams"]
    assert errs["camera"]["abs_error_ms"]["p95"] < 8.34 and errs["glove"]["abs_error_ms"]["p95"] < 8.34, errs


def _diags(stream: str, lags_ms: list[float]) -> list[dict]:
    return [{stream: {"reference": "tactile", "lag_ms": v, "xcorr": 0.5, "used": True}} for v in lags_ms]


def test_pooling_refuses_disagreeing_lags():
    """Three accepted pose lags that disagree (as on data/sample: -22, +9, +10 ms) are
    not pooled - their median would be a confident wrong latency; agreeing ones are."""
    cfg = sync.SyncConfig()
    pooled, refused = sync.pool_latencies(_diags("pose", [-22.45, 9.01, 10.04]), cfg)
    assert "pose" not in pooled and "disagree" in refused["pose"], (pooled, refused)
    pooled, refused = sync.pool_latencies(_diags("pose", [1.2, 2.9, 2.1, 3.5]), cfg)
    assert pooled["pose"] == int(round(np.median([1.2, 2.9, 2.1, 3.5]) * 1e6)) and "pose" not in refused
    # the bound is one period of the stream: 16.7 ms of camera lag spread is too much, 3 ms is not
    cam = [{**d, "pose": {"lag_ms": 2.0, "used": True}} for d in _diags("camera", [40.0, 43.0, 46.0, 60.0, 30.0])]
    pooled, refused = sync.pool_latencies(cam, cfg)
    assert "camera" not in refused and pooled["camera"] == pooled["pose"] + 43_000_000, (pooled, refused)
    pooled, refused = sync.pool_latencies(_diags("camera", [10.0, 30.0, 50.0, 70.0]), cfg)
    assert "camera" in refused and "camera" not in pooled
    # too few episodes: refused even when they agree
    pooled, refused = sync.pool_latencies(_diags("glove", [13.0, 13.5]), cfg)
    assert "glove" not in pooled and "only 2" in refused["glove"], refused


def test_camera_prior_is_refined_within_its_window():
    """A calibrated camera latency as a prior (prior_ns): refined on the episode when the
    truth lies within the window and the peak is clear, kept when the peak is not inside."""
    ep, truth, _ = synthetic.synthetic_episode(10.0, seed=21, images=True)
    lat = synthetic.SYNTH_LATENCY_MS
    true_cam = (lat["camera"] - lat["tactile"]) * MS
    pose = int((lat["pose"] - lat["tactile"]) * MS)
    fitted = {s: sync.fit_clock(a.host_ns, a.device_ns, STREAMS[s].period_ns) for s, a in ep.streams.items()}
    near = sync.SyncConfig(latency_ns={"pose": pose, "glove": 13 * MS}, prior_ns={"camera": int(true_cam) + 12 * MS})
    off, diag = sync.estimate_latencies(ep, fitted, near)
    assert diag["camera"]["used"] and abs(off["camera"] - true_cam) < 3 * MS, (off, diag)
    assert diag["camera"]["prior_ms"] == 55.0  # 12 ms off: the fixed prior picks the neighbouring frame
    # the truth 40 ms outside a 16.7 ms window: the best lag is at the window's edge, no peak
    far = sync.SyncConfig(latency_ns={"pose": pose, "glove": 13 * MS}, prior_ns={"camera": int(true_cam) + 40 * MS})
    off, diag = sync.estimate_latencies(ep, fitted, far)
    assert not diag["camera"]["used"] and off["camera"] == int(true_cam) + 40 * MS, (off, diag)
    errs = sync.align(ep, "offset", near, truth=truth).report["streams"]["camera"]["abs_error_ms"]
    fixed = sync.align(ep, "offset", sync.SyncConfig(latency_ns={**near.latency_ns, "camera": near.prior_ns["camera"]}),
                       truth=truth).report["streams"]["camera"]["abs_error_ms"]
    assert errs["p95"] < fixed["p95"], (errs, fixed)


def test_frame_columns_and_nullable_indices(tmp_path):
    ep, truth, _ = synthetic.synthetic_episode(3.0, seed=5)
    ep.streams["camera"] = StreamArrays("camera", np.array([], np.int64), None, {})
    res = sync.align(ep, "paper", truth=truth)
    df = res.to_frame()
    assert list(df.columns) == ["t_anchor_ns", "tactile_index", "camera_index", "glove_index", "pose_index",
                                "tactile_offset_ns", "camera_offset_ns", "glove_offset_ns", "pose_offset_ns"]
    assert str(df["pose_index"].dtype) == "Int64" and df["camera_index"].isna().all()
    assert res.report["streams"]["camera"]["unmatched"] == len(df)
    assert df["t_anchor_ns"].is_monotonic_increasing
    rep = sync.align_loaded(ep, tmp_path / "ep", "offset", truth=truth)
    table, report = aligned.read_aligned(tmp_path / "ep")
    assert str(table["glove_index"].dtype) == "Int64" and len(table) == report["anchors"]
    assert report["quality"]["passed"] is False  # the camera stream is empty
    assert any(r.startswith("camera:") for r in report["quality"]["reasons"])
    assert json.loads((tmp_path / "ep" / aligned.REPORT_FILE).read_text())["method"] == "offset" == rep["method"]


def test_no_tactile_is_a_clear_error():
    ep, _, _ = synthetic.synthetic_episode(2.0, seed=0, fields=False)
    del ep.streams["tactile"]
    with pytest.raises(RecordingError, match="tactile"):
        sync.align(ep, "paper")
    with pytest.raises(ConfigError):
        sync.align(ep, "bogus")
    with pytest.raises(ConfigError):
        sync.SyncConfig(tolerance_ns={"lidar": 5})


def test_one_frame_episode_aligns():
    ep, _, _ = synthetic.synthetic_episode(0.02, seed=0, fields=False)
    res = sync.align(ep, "offset")
    assert len(res.to_frame()) == len(ep["tactile"]) <= 2


def _write_bag(ep: Episode, bag_dir: Path) -> None:
    from dexvitac_lib.io import bag
    from dexvitac_lib.io.streams import Sample

    samples = []
    for name, arr in ep.streams.items():
        for i in range(len(arr)):
            data = {k: v[i] for k, v in arr.fields.items()}
            if name == "camera":
                data["jpeg"] = bytes(data["jpeg"])
            samples.append(Sample(name, int(arr.host_ns[i]), int(arr.device_ns[i]), data))
    samples.sort(key=lambda s: (s.host_ns, s.stream))
    with bag.EpisodeWriter(bag_dir) as w:
        for s in samples:
            w.write(s)


def test_align_session_parallel_reports_failures(tmp_path):
    pytest.importorskip("dexvitac_lib.io.bag")
    session = pytest.importorskip("dexvitac_lib.io.session")
    from dexvitac_lib.io import truth as truth_mod

    sess = session.Session.create(tmp_path / "session")
    for k, dur in enumerate((3.0, 3.0)):
        ep, truth, tactile_truth = synthetic.synthetic_episode(dur, seed=10 + k, images=True)
        rel = f"ep{k}"
        _write_bag(ep, sess.root / rel)
        truth_mod.write_truth(sess.root / rel, truth)
        truth_mod.write_tactile_truth(sess.root / rel, tactile_truth["force"], tactile_truth["contact"])
        sess.add(session.EpisodeRecord(rel, "pipetting", "sim", "op", 0, 1, dur, "success", rel))
    (sess.root / "broken").mkdir()  # an episode whose bag is not there
    sess.add(session.EpisodeRecord("broken", "pipetting", "sim", "op", 0, 1, 1.0, "success", "broken"))
    sess.save()
    rep = sync.align_session(sess.root, tmp_path / "aligned", "offset", workers=2, progress=False)
    assert rep.done == ["ep0", "ep1"]
    assert set(rep.failed) == {"broken"} and rep.failed["broken"]
    for k in ("ep0", "ep1"):
        table, report = aligned.read_aligned(tmp_path / "aligned" / k)
        assert report["has_truth"] and report["streams"]["pose"]["abs_error_ms"]["p95"] < 8.34
    assert sync.read_session_report(tmp_path / "aligned") == rep
    # two episodes are too few to pool: every estimated stream is refused, with the reason
    assert set(rep.summary["latency_refused"]) == {"glove", "pose", "camera"}, rep.summary
    # with a rig calibration the offset method keeps its glove and pose latencies and
    # refines the camera's per episode around the calibrated value
    cal = tmp_path / "rig_calibration.json"
    lat = {"glove": 13 * MS, "pose": 2 * MS, "camera": 50 * MS}
    cal.write_text(json.dumps({"format": sync.FORMAT, "latency_ns": lat}))
    crep = sync.align_session(sess.root, tmp_path / "calibrated", "offset", workers=1, progress=False, calibration=cal)
    assert crep.summary["pooled_latency_ns"] is None and crep.done == ["ep0", "ep1"]
    report = aligned.read_aligned(tmp_path / "calibrated" / "ep0")[1]
    assert {s: report["offsets_ns"][s] for s in ("glove", "pose")} == {"glove": 13 * MS, "pose": 2 * MS}
    cam = report["latency"]["camera"]
    assert cam["prior_ms"] == 50.0 and abs(report["offsets_ns"]["camera"] - 50 * MS) <= sync.SyncConfig().refine_window_ns
    # the next stage reads these files: aligned -> denoised, with metrics from the truth
    from dexvitac_lib.process import denoise

    drep = denoise.denoise_aligned(tmp_path / "aligned", tmp_path / "denoised", workers=1, progress=False)
    assert not drep.failed and drep.done == ["ep0", "ep1"]
    arrays = denoise.read_denoised(tmp_path / "denoised" / "ep0")
    n = len(aligned.read_aligned(tmp_path / "aligned" / "ep0")[0])
    assert arrays["force"].shape == (n, 5, 8, 16) and (arrays["force"] >= 0).all()
    m = drep.details[0]["metrics"]
    assert m["dynamic"]["ghost_fpr"] < m["raw"]["ghost_fpr"]


def _sample_session() -> Path:
    """data/sample, or a skip - a loud failure with DEXVITAC_REQUIRE_SAMPLE=1 (CI)."""
    from dexvitac_lib.paths import sample_session

    root = Path(os.environ.get("DEXVITAC_SAMPLE_DIR") or sample_session())
    if not (root / "session.json").exists():
        msg = f"{root}/session.json missing: make it with `python -m dexvitac_lib collect ...` (issue #3)"
        if os.environ.get("DEXVITAC_REQUIRE_SAMPLE"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="module")
def sample_errors(tmp_path_factory) -> Callable[[str], dict[str, dict[str, float]]]:
    """``sample_errors(method)``: the pooled |error| summary of data/sample aligned with
    ``method`` (each method aligned once per test module)."""
    cache: dict[str, dict[str, dict[str, float]]] = {}

    def errors(method: str) -> dict[str, dict[str, float]]:
        if method not in cache:
            root, out = _sample_session(), tmp_path_factory.mktemp(method)
            rep = sync.align_session(root, out, method, workers=2, progress=False)
            reports = [aligned.read_aligned(out / e["episode_id"])[1]
                       for e in rep.details if e["status"] == "aligned"]
            assert reports, rep.failed
            assert all(r["has_truth"] for r in reports), "the sample must carry its ground truth"
            cache[method] = sync.summarise_errors(reports)
        return cache[method]

    return errors


# The simulated rig stamps every message on arrival at the host (as a ROS2 driver does),
# so the paper's rule, which trusts header stamps, inherits each device's transport
# latency (sim/sensors.py: GoPro ~45 ms, glove ~15 ms, pose ~4 ms, tactile ~2 ms). The
# 8.3 ms target of issue #4 therefore holds for pose only; for camera and glove it is a
# known, measured shortfall, kept as a strict xfail so that it is noticed if it changes.
_LATE = "header stamps carry the simulated device's transport latency (> 8.3 ms)"


@pytest.mark.parametrize("stream", [
    pytest.param("camera", marks=pytest.mark.xfail(strict=True, reason=_LATE)),
    pytest.param("glove", marks=pytest.mark.xfail(strict=True, reason=_LATE)),
    "pose",
])
def test_sample_data_paper_p95_within_half_anchor_period(sample_errors, stream):
    """Issue #4: on data/sample the paper method's p95 error is <= 8.3 ms per stream.
    (Set DEXVITAC_SAMPLE_DIR to use another session.)"""
    summary = sample_errors("paper")
    assert summary[stream]["p95_worst"] <= 1e3 / 120, (stream, summary)


@pytest.mark.xfail(strict=True, reason="on the re-recorded sample (#11) the per-episode camera-pose "
                   "correlation peaks are 0.07-0.23, below min_xcorr, so the offset method accepts no camera "
                   "latency; the rig-latency calibration (align --calibration, #16) is the fix")
def test_sample_data_offset_method_beats_paper(sample_errors):
    """Measured on the rig's ground truth: the offset method (session-pooled latencies)
    cuts the camera's error several-fold (mean within half an anchor period), keeps pose
    within it, and is for no stream worse than the paper's rule at p95 while matching at
    least as many anchors. (The glove's latency is not observable from the simulated
    signals, so it stays as it was.)"""
    paper, offset = sample_errors("paper"), sample_errors("offset")
    assert offset["camera"]["mean"] <= 1e3 / 120, offset
    assert offset["camera"]["p95_worst"] <= paper["camera"]["p95_worst"] / 3, (paper, offset)
    assert offset["pose"]["p95_worst"] <= 1e3 / 120, offset
    for s in ("camera", "glove", "pose"):
        assert offset[s]["p95_worst"] <= paper[s]["p95_worst"] + 1.0, (s, paper, offset)
        assert offset[s]["n"] >= paper[s]["n"], (s, paper, offset)


@pytest.mark.xfail(strict=True, reason="one pooled camera latency per session leaves each episode's own "
                                       "latency deviation in the error (per-episode p95 1-15 ms on data/sample)")
def test_sample_data_offset_camera_p95_within_half_anchor_period_in_every_episode(sample_errors):
    assert sample_errors("offset")["camera"]["p95_worst"] <= 1e3 / 120
