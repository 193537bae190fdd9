"""Rig latency calibration (issue #16): the routine, the estimator, the refusal and the
calibrated alignment, on simulated rigs with random latencies and drift (no camera, to
stay fast; the camera's figures are measured by the notebook 02b)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dexvitac_lib.process import calibration, sync
from dexvitac_lib.__main__ import main
from dexvitac_lib.io.bag import read_episode
from dexvitac_lib.sim.collect import task_list
from dexvitac_lib.sim.rig import run_episode
from dexvitac_lib.sim.tasks import RECORDABLE, TASKS
from dexvitac_lib.io.truth import read_truth
from dexvitac_lib.testing import synthetic
from dexvitac_lib.testing.rigs import random_rig

HALF_FRAME_MS = 1e3 / 120


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """Three random rigs, each with a calibration recording and a held-out task episode.
    Rig 16's operator is quick: each cycle's first tap (the index) lands ~0.6 s after the
    last wrist stop, so the wrist's travel window around it catches that stop's rise
    back (it was taken for a wrist stop until the glove's knuckle flexion told them apart)."""
    out = []
    for seed in (11, 12, 16):
        root = tmp_path_factory.mktemp(f"rig{seed}")
        cfg = random_rig(seed)
        run_episode("calibration", seed, root / "cal", camera=False, config=cfg)  # 20 wrist stops, 40 taps
        run_episode("pipetting", seed, root / "held_out", camera=False, duration_s=3.0, config=cfg)
        out.append((root, cfg))
    return out


def test_all_still_means_the_four_paper_tasks():
    assert task_list("all") == list(TASKS) and "calibration" not in TASKS
    assert task_list("calibration") == ["calibration"] and "calibration" in RECORDABLE


def test_fit_knee_finds_a_stop_between_samples():
    t = np.arange(0.0, 100.0, 5.0)  # 200 Hz
    y = np.where(t < 42.3, 0.2 * (t - 42.3), 0.0) + np.random.default_rng(0).normal(0, 0.05, t.size)
    tau, _ = calibration.fit_knee(t, y, 30, 55)
    assert abs(tau - 42.3) < 1.0


def _stop_movement(t_ms: np.ndarray, land_ms: float) -> np.ndarray:
    """(N, 3) m: a wrist stop's movement (as the routine's): rise 15 mm over 75 ms, wait,
    come down 40 mm at 0.2 m/s, land (braked over 5 ms), rest 300 ms, rise back 15 mm."""
    v = 0.2e-3  # m/ms
    d = t_ms - land_ms
    z = np.where(d < 0, np.clip(-d, 0, 200.0) * v, -v * 5.0 * (1 - np.exp(-np.maximum(d, 0) / 5.0)))
    z += np.clip(d + 550.0, 0, 75.0) * v - 15e-3 + np.clip(d - 300.0, 0, 75.0) * v  # the lifts
    return np.stack([0.1 * z, np.zeros_like(z), z], axis=1)


@pytest.mark.parametrize("lag_ms", [-37.3, 0.0, 61.8])
def test_camera_lag_from_image_motion_against_the_pose(lag_ms):
    """Snapshot frames at 60 Hz (random phase) whose image motion is proportional to the
    hand's displacement since the previous frame, stamped ``lag_ms`` later than the pose
    samples of the same instants: the regression finds the lag to a fraction of a ms,
    though a frame spans 16.7 ms, and a fixed ghost motion (fingers) does not move it."""
    rng = np.random.default_rng(int(abs(lag_ms) * 10))
    cfg = calibration.CalibrationConfig()
    land = 1000.0 + rng.uniform(0, 5)
    t_pose = np.arange(0.0, 2000.0, 5.0) + rng.uniform(0, 5)
    t_true = np.arange(0.0, 2000.0, 1e3 / 60) + rng.uniform(0, 16.7)
    pos = _stop_movement(t_true, land)
    motion = 900.0 * np.r_[np.nan, np.linalg.norm(np.diff(pos, axis=0), axis=1)]  # px, ~3 px per frame descending
    motion += 0.05 * rng.standard_normal(motion.size) + 0.3 * ((t_true > land) & (t_true < land + 200))
    lag = calibration.camera_lag(t_true + lag_ms, motion, t_pose, _stop_movement(t_pose, land), land, cfg)
    assert lag is not None and abs(lag - lag_ms) <= 0.5, lag
    narrow = calibration.CalibrationConfig(max_latency_ms=abs(lag_ms) - 10.0) if lag_ms else None
    if narrow is not None:  # a lag beyond the search: refused, not pinned at the edge
        assert calibration.camera_lag(t_true + lag_ms, motion, t_pose, _stop_movement(t_pose, land), land, narrow) is None


def test_camera_lag_refuses_motion_that_does_not_follow_the_hand():
    rng = np.random.default_rng(0)
    t_pose = np.arange(0.0, 2000.0, 5.0)
    t_cam = np.arange(0.0, 2000.0, 1e3 / 60)
    motion = np.abs(rng.standard_normal(t_cam.size))  # the image moves, but not with the hand
    assert calibration.camera_lag(t_cam, motion, t_pose, _stop_movement(t_pose, 1000.0), 1000.0,
                                  calibration.CalibrationConfig()) is None


def test_pose_track_integrates_the_velocity():
    t = np.arange(0.0, 2000.0, 5.0)
    pos = _stop_movement(t, 1000.0)
    vel = np.gradient(pos, t / 1e3, axis=0)  # m/s
    noisy = pos + np.random.default_rng(0).normal(0, 0.5e-3, pos.shape)
    track = calibration.pose_track(t, noisy, vel)
    assert np.abs(track - track[0] - (pos - pos[0])).max() < 0.3e-3  # smoothed at the corners only
    assert calibration.pose_track(t, noisy, None) is noisy


def _frame_means(t0: float, phase: float, profile, base: float = 8.0, noise: float = 0.03, seed: int = 0):
    """60 Hz tactile frame means (16/17 samples of 1 ms) of a landing at ``t0`` ms whose
    force after landing is ``profile(tau)`` (N), the frames' grid shifted by ``phase`` ms."""
    n = np.tile([17, 17, 16], 6)[:16].astype(float)
    t_end = 200.0 + phase + np.cumsum(n)
    rng = np.random.default_rng(seed)
    mean = np.array([np.mean([base + (profile(s - t0) if s > t0 else 0.0) for s in te - np.arange(int(k))])
                     for te, k in zip(t_end, n)]) + rng.normal(0, noise, n.size)
    return t_end, n, mean


def test_tap_onset_is_found_within_the_frame_from_its_shape():
    """A tap's force steps up as the fingertip lands, then builds up as the finger presses
    on: over landings at random instants within their frames, the shared-shape fit finds
    each instant to ~1 ms, though a frame spans 16.7 ms."""
    profile = lambda tau: 2.0 + 1.3 * (1.0 - np.exp(-tau / 11.0))  # noqa: E731 (N; a tap in the simulated rig)
    rng = np.random.default_rng(3)
    fits, truth = [], []
    for i in range(8):
        t0 = 300.0 + rng.uniform(0, 16.7)
        t_end, n, mean = _frame_means(t0, rng.uniform(0, 16.7), profile, seed=i)
        k = int(np.searchsorted(t_end, t0))  # the first loaded frame
        fits.append(calibration.onset_fits(t_end, n, mean, k, settling_sign=1))
        truth.append(t0)
    j = int(np.argmin(sum(f[1] for f in fits)))  # the shape shared by all taps
    errors = np.array([f[0][j] - t for f, t in zip(fits, truth)])
    assert np.abs(errors).max() <= 1.5 and abs(np.median(errors)) <= 1.0, errors


def test_landings_skip_ghost_touches():
    """A landing rests on its pad; a ghost touch (a short spurious blob) does not count,
    nor does it hide a landing that follows it."""
    per_pad = np.full((200, 5), 7.5) + np.random.default_rng(0).normal(0, 0.02, (200, 5))
    per_pad[50:53, 3] += 0.8  # a ghost: 50 ms on the ring pad
    per_pad[60:75, 1] += 2.5  # the index lands 0.17 s later and rests 0.25 s
    per_pad[150:170, 2] += 1.0  # a light middle-finger tap
    found = calibration.landings(per_pad, quiet_n=12, hold_n=5, onset_n=0.5)
    assert [(k, list(p)) for k, p in found] == [(60, [1]), (150, [2])]


def _errors_ms(rigs) -> list[tuple[str, str, float, dict]]:
    out = []
    for root, _ in rigs:
        doc = calibration.calibrate(root / "cal")
        truth = calibration.true_latencies(root / "cal")
        for s, st in doc["streams"].items():
            out.append((root.name, s, st["latency_ms"] - truth[s] / 1e6, doc))
    return out


@pytest.mark.slow
def test_latencies_near_truth_on_random_rigs(rigs):
    """What the estimator reaches: within 5 ms of the true latency (0-120 ms, drifting
    clocks), inside its interval's reach, with the drift of every device clock."""
    errors = _errors_ms(rigs)
    assert {s for _, s, _, _ in errors} == {"glove", "pose"}  # no camera recorded
    for rig, s, err, doc in errors:
        st = doc["streams"][s]
        assert abs(err) <= 5.0, f"{rig} {s}: {st['latency_ms']} ms, error {err:+.2f} ms"
        lo, hi = st["ci_ms"]
        assert lo <= st["latency_ms"] <= hi and st["n_events"] >= 5
    for root, _ in rigs:  # device clocks drift up to 50 ppm: the clock lines find it, within their error
        doc = calibration.calibrate(root / "cal")
        meta = json.loads((root / "cal" / "sim_episode.json").read_text())["clocks"]
        for s, ppm in doc["drift_ppm"].items():
            assert abs(ppm - meta[s]["drift_ppm"]) <= 4 * doc["drift_se_ppm"][s] + 1.0, s


@pytest.mark.slow
def test_pose_latency_within_2ms_of_truth_on_random_rigs(rigs):
    """Issue #16's 2 ms for the pose (the camera's, chained through the pose, is asserted
    by notebook 02b and measured over rigs 11-20 by the benchmark: at most 1.20 ms)."""
    for rig, s, err, _ in _errors_ms(rigs):
        if s == "pose":
            assert abs(err) <= 2.0, f"{rig} {s}: error {err:+.2f} ms"


@pytest.mark.slow
def test_glove_latency_within_2ms_of_truth_on_random_rigs(rigs):
    """Issue #16's 2 ms for the glove: a tap's knee is uncertain by ~2.5-3 ms (the glove's
    0.4 deg noise at 120 Hz), so it takes the routine's 40 taps (with 16 taps the median
    erred by up to 2.13 ms, rig 12; over rigs 11-20 the benchmark now gives at most 1.21 ms)."""
    for rig, s, err, _ in _errors_ms(rigs):
        if s == "glove":
            assert abs(err) <= 2.0, f"{rig} {s}: error {err:+.2f} ms"


@pytest.mark.slow
def test_recording_without_taps_is_refused(tmp_path):
    # cut after the first two wrist stops: no fingertip tap, so no glove event
    run_episode("calibration", 3, tmp_path / "cal", camera=False, duration_s=0.5 + 2.4)
    with pytest.raises(calibration.CalibrationError, match="glove: 0 usable events"):
        calibration.calibrate(tmp_path / "cal")
    assert main(["calibrate", str(tmp_path / "cal"), "--out", str(tmp_path / "c.json")]) == 2
    assert not (tmp_path / "c.json").exists()


@pytest.mark.slow
def test_held_out_episode_aligns_within_half_a_frame(rigs, tmp_path):
    for root, _ in rigs:
        cal_file = tmp_path / f"{root.name}.json"
        assert main(["calibrate", str(root / "cal"), "--out", str(cal_file)]) == 0
        lat = sync.load_latencies(cal_file)
        ep, tr = read_episode(root / "held_out"), read_truth(root / "held_out")
        base = sync.align(ep, "paper", truth=tr).report["streams"]
        res = sync.align(ep, "offset", sync.SyncConfig(latency_ns=lat), tr)
        for s in ("glove", "pose"):
            e = res.report["streams"][s]["abs_error_ms"]
            assert e["p95"] <= HALF_FRAME_MS, f"{root.name} {s}: p95 {e['p95']} ms (paper rule: {base[s]['abs_error_ms']})"
            assert res.report["streams"][s]["unmatched"] <= 0.02 * res.report["anchors"]


def test_default_alignment_is_unchanged_without_calibration():
    ep, tr, _ = synthetic.synthetic_episode(4.0, seed=1, fields=False)
    a = sync.align_paper(ep, truth=tr)
    assert all(v == 0 for v in a.offsets_ns.values())
    shifted = sync.align_paper(ep, sync.SyncConfig(latency_ns={"camera": 45_000_000}), tr)
    assert shifted.offsets_ns["camera"] == 45_000_000
    assert (shifted.report["streams"]["camera"]["abs_error_ms"]["p95"]
            < a.report["streams"]["camera"]["abs_error_ms"]["p95"])


def test_load_latencies_names_a_bad_file(tmp_path):
    bad = tmp_path / "rig_calibration.json"
    bad.write_text(json.dumps({"format": "something else", "latency_ns": {}}))
    with pytest.raises(Exception, match="not a rig calibration"):
        sync.load_latencies(bad)
