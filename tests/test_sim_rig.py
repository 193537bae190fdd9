"""The simulated rig end to end: one short episode recorded, read back, compared with its
ground truth; determinism; the collection session."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dexvitac_lib.io import bag, truth
from dexvitac_lib.errors import ConfigError, RecordingError
from dexvitac_lib.io.session import load_session
from dexvitac_lib.sim import world
from dexvitac_lib.sim.collect import TASK_SWITCH_S, collect_session, episode_seed, task_list
from dexvitac_lib.bodies.human_hand import HumanHand
from dexvitac_lib.sim.rig import SIDECAR_FILE, RigConfig, run_episode
from dexvitac_lib.sim.sensors import T265Config, T265Model
from dexvitac_lib.sim.tactile import TactileSensorConfig
from dexvitac_lib.sim.tasks import TASKS
from dexvitac_lib.io.streams import (ERGONOMICS, ERGONOMICS_RANGE_DEG, FORCE_RANGE_N, NEWTONS_PER_COUNT, STREAM_NAMES, TACTILE_SHAPE)

TASK = "pipetting"
SEED = 11
SHORT = dict(camera=True, camera_size=(48, 48), duration_s=1.2)


def files(d):
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """The same short episode twice (camera on) and once without the camera."""
    root = tmp_path_factory.mktemp("rig")
    a = run_episode(TASK, SEED, root / "a" / "ep", **SHORT)
    b = run_episode(TASK, SEED, root / "b" / "ep", **SHORT)
    c = run_episode(TASK, SEED, root / "c" / "ep", **{**SHORT, "camera": False})
    return a, b, c


def test_same_seed_gives_byte_identical_episode(episodes):
    a, b, _ = episodes
    fa, fb = files(a.bag_dir), files(b.bag_dir)
    assert set(fa) >= {"metadata.yaml", "ep.mcap", "truth.parquet", "tactile_truth.npz", SIDECAR_FILE}
    assert fa.keys() == fb.keys()
    assert all(fa[k] == fb[k] for k in fa), [k for k in fa if fa[k] != fb[k]]


def test_truth_indices_match_the_bag(episodes):
    a, _, _ = episodes
    ep = bag.read_episode(a.bag_dir)
    tr = truth.read_truth(a.bag_dir)
    assert set(ep.streams) == set(STREAM_NAMES) == set(tr.stream.unique())
    for name, arr in ep.streams.items():
        rows = tr[tr.stream == name].sort_values("index")
        assert np.array_equal(rows["index"].to_numpy(), np.arange(len(arr)))
        assert np.array_equal(rows.t_stamp_ns.to_numpy(), arr.host_ns), name
        assert len(arr) == a.counts[name]
        assert arr.device_ns is not None, name
    # Host stamps = epoch + true time + a positive latency of the expected size per stream.
    side = json.loads((a.bag_dir / SIDECAR_FILE).read_text())
    for name in STREAM_NAMES:
        rows = tr[tr.stream == name]
        delay = rows.t_stamp_ns - rows.t_true_ns - side["clocks"][name]["host_epoch_ns"]
        assert delay.min() > 0
        assert abs(np.median(delay) - side["clocks"][name]["latency_ns"]) < 3 * side["clocks"][name]["jitter_ns"] + 1e6
    # Every message's true time lies within the simulated episode.
    assert tr.t_true_ns.min() > 0 and tr.t_true_ns.max() <= a.duration_s * 1e9


def test_tactile_frames_and_their_truth(episodes):
    a, _, _ = episodes
    tac = bag.read_episode(a.bag_dir, ["tactile"])["tactile"]
    tt = truth.read_tactile_truth(a.bag_dir)
    n = len(tac)
    assert tt["force"].shape == (n, *TACTILE_SHAPE) and tt["contact"].shape == (n, 5)
    seq = tac.fields["seq"].astype(int)
    assert np.all(np.diff(seq) >= 1)  # a dropped frame leaves a gap in seq, never a repeat
    assert (seq[-1] - seq[0] + 1) - n <= a.dropped["tactile"]  # the gaps are the dropped frames
    ns = tac.fields["n_samples"].astype(int)
    assert set(np.unique(ns[1:])) <= {16, 17}  # 1 kHz into 60 Hz frames
    # A frame's contact flag agrees with its noise-free force.
    assert np.array_equal(tt["contact"].any(axis=0), (tt["force"].sum(axis=(2, 3)) > 0).any(axis=0))


def test_glove_in_manus_ranges(episodes):
    ergo = bag.read_episode(episodes[0].bag_dir, ["glove"])["glove"].fields["ergonomics"]
    lo = np.array([ERGONOMICS_RANGE_DEG[c][0] for c in ERGONOMICS], np.float32)
    hi = np.array([ERGONOMICS_RANGE_DEG[c][1] for c in ERGONOMICS], np.float32)
    assert ergo.shape[1] == 20 and np.all(ergo >= lo) and np.all(ergo <= hi)


def test_without_camera_other_streams_are_unchanged(episodes):
    a, _, c = episodes
    ea, ec = bag.read_episode(a.bag_dir), bag.read_episode(c.bag_dir)
    assert "camera" not in ec.streams and "camera" not in set(truth.read_truth(c.bag_dir).stream)
    for name in ("tactile", "glove", "pose"):
        assert np.array_equal(ea[name].host_ns, ec[name].host_ns), name
        for f, v in ea[name].fields.items():
            assert np.array_equal(v, ec[name].fields[f]), (name, f)
    img = bag.decode_jpeg(ea["camera"].fields["jpeg"][-1])
    assert img.shape == (48, 48, 3) and img.std() > 1  # a rendered scene, not a blank frame
    assert ea.intrinsics is not None and ea.intrinsics.width == 48


def test_t265_axes_with_the_hand_mount():
    """Moving the real hand model forward (wrist +x, along the fingers) reads as T265 -Z,
    dorsal (+z) as +Y, ulnar (-y, to the right of a right hand, palm down) as +X."""
    client = world.connect()
    try:
        hand = HumanHand(client)
        q0 = Rotation.from_euler("z", 35, degrees=True).as_quat()
        ideal = T265Model(T265Config(pos_noise_m=0, rot_noise_rad=0, drift_m_per_sqrt_s=0, drift_per_m=0,
                                     yaw_drift_rad_per_sqrt_s=0, vel_noise_mps=0, gyro_noise_radps=0,
                                     burst_rate_hz=0), np.random.default_rng(0))
        r_wrist = Rotation.from_quat(q0)
        for wrist_axis, t265_axis in (((1, 0, 0), (0, 0, -1)), ((0, 0, 1), (0, 1, 0)), ((0, -1, 0), (1, 0, 0))):
            poses = []
            for s in (0.0, 0.05):
                hand.reset(pos=np.array([0.1, 0.0, 0.3]) + s * r_wrist.apply(wrist_axis), quat=q0)
                poses.append(hand.t265_mount_pose())
            odo = ideal.measure(np.array([p for p, _ in poses]), np.array([q for _, q in poses]),
                                np.array([0, 10**8]))
            np.testing.assert_allclose(odo.position[1], 0.05 * np.array(t265_axis), atol=1e-6)
    finally:
        world.disconnect(client)


def test_bad_inputs_name_the_problem(tmp_path, episodes):
    with pytest.raises(ConfigError, match="unknown task"):
        run_episode("juggling", 0, tmp_path / "x", camera=False, duration_s=0.1)
    with pytest.raises(RecordingError, match="already exists"):
        run_episode(TASK, 0, episodes[0].bag_dir, camera=False, duration_s=0.1)


def test_collect_session_index_and_timing(tmp_path):
    out = tmp_path / "session"
    s = collect_session(TASK, 2, 5, out, camera=False, duration_s=0.4, progress=False)
    loaded = load_session(out)
    assert [e.episode_id for e in loaded.episodes] == [f"{TASK}_0000", f"{TASK}_0001"]
    assert [e.operator for e in loaded.episodes] == ["op1", "op2"]
    assert all(e.outcome in ("success", "failure") for e in loaded.episodes)  # short demos fail, and are kept
    e0, e1 = loaded.episodes
    reset_s = (e1.start_ns - e0.end_ns) / 1e9
    assert 1.5 <= reset_s <= 20.0
    assert e0.duration_s == pytest.approx((e0.end_ns - e0.start_ns) / 1e9, abs=1e-6)
    for e in loaded.episodes:
        ep = bag.read_episode(loaded.episode_dir(e), ["glove"])
        # The bag's stamps sit on the session clock, just after the episode's start.
        assert 0 < ep["glove"].host_ns[0] - e.start_ns < 0.1e9
        side = json.loads((loaded.episode_dir(e) / SIDECAR_FILE).read_text())
        assert side["seed"] == episode_seed(5, TASK, int(e.episode_id[-4:]))
    assert s.extra["simulated"] is True and loaded.extra["seed"] == 5
    with pytest.raises(RecordingError):  # never overwrites a session
        collect_session(TASK, 1, 5, out, camera=False, duration_s=0.2, progress=False)


def test_recorded_tactile_follows_true_contact(tmp_path):
    """Frame i of the noise-free sidecar is frame i of the bag: with an ideal pad model
    the recorded frames equal the true ones to the ADC step plus the sidecar's rounding
    (it keeps forces to 0.01 N), contact frames included."""
    cfg = RigConfig(tactile=TactileSensorConfig.ideal())
    r = run_episode("fruit", 2, tmp_path / "ep", camera=False, duration_s=4.0, operator="average", config=cfg)
    force = bag.read_episode(r.bag_dir, ["tactile"])["tactile"].fields["force"]
    tt = truth.read_tactile_truth(r.bag_dir)
    true_total = tt["force"].sum(axis=(2, 3))
    pressed = tt["contact"] & (true_total > 1.0)
    assert pressed.sum() > 10, "the demonstrator should be grasping within 4 s"
    unsaturated = true_total < 0.95 * FORCE_RANGE_N
    err = np.abs(force - tt["force"])[unsaturated]  # (k, 8, 16) per taxel
    assert err.max() <= 1.01 * NEWTONS_PER_COUNT + 0.5 * truth.TACTILE_TRUTH_STEP_N
    assert np.all(force[~tt["contact"]] == 0)  # nothing touches: an ideal pad reads 0


def test_collect_several_tasks_task_by_task(tmp_path):
    s = collect_session(["fruit", "pipetting"], 1, 3, tmp_path / "s", camera=False, duration_s=0.3, progress=False)
    assert [(e.task, e.episode_id) for e in s.episodes] == [("fruit", "fruit_0000"), ("pipetting", "pipetting_0000")]
    switch_s = (s.episodes[1].start_ns - s.episodes[0].end_ns) / 1e9
    assert TASK_SWITCH_S[0] <= switch_s <= TASK_SWITCH_S[1]  # the scene is swapped between tasks
    assert task_list("all") == list(TASKS)
    with pytest.raises(ConfigError, match="unknown task"):
        task_list(["fruit", "juggling"])
    with pytest.raises(ConfigError, match="episodes"):
        collect_session("fruit", 0, 0, tmp_path / "t", progress=False)


def test_collect_with_two_workers_writes_the_same_session(tmp_path):
    """Episodes are simulated in worker processes and written in plan order: the session
    is byte for byte the one a single process writes."""
    kw = dict(camera=False, duration_s=0.3, progress=False)
    collect_session(TASK, 2, 4, tmp_path / "one", **kw)
    collect_session(TASK, 2, 4, tmp_path / "two", workers=2, **kw)
    assert files(tmp_path / "one") == files(tmp_path / "two")
    with pytest.raises(ConfigError, match="workers"):
        collect_session(TASK, 1, 4, tmp_path / "bad", workers=0, **kw)


def test_sidecar_scene_rebuilds_the_episode_without_redrawing(episodes):
    """The sidecar's scene alone (no seed) gives the same task: hidden parameters, object
    placements, hand start pose."""
    from dexvitac_lib.sim.rig import rebuild_scene, scene_from_episode

    a = episodes[0]
    scene = scene_from_episode(a.bag_dir)
    assert scene["task"] == TASK and scene["library_version"] and scene["start"]["t265"]["pos"]
    c = world.connect()
    try:
        hand = HumanHand(c)
        task = rebuild_scene(a.bag_dir, c, hand)
        assert task.hidden == a.hidden
        drawn = TASKS[TASK](np.random.default_rng(0))  # another seed's scene differs...
        assert not np.allclose(drawn.bulb_pos, task.bulb_pos)
        assert np.allclose(task.bulb_pos, scene["objects"]["bulb_pos"])  # ...the rebuilt one is the recorded one
        assert np.allclose(hand.wrist_pose()[0], scene["start"]["hand"]["wrist_pos"], atol=1e-9)
    finally:
        world.disconnect(c)
    with pytest.raises(RecordingError, match="scene"):
        scene_from_episode({"task": TASK})


def test_rebuilt_scene_replays_the_recorded_demonstration(tmp_path):
    """The sidecar's scene alone replays the same demonstration: same contacts, to the
    tactile frame that flagged them."""
    from dexvitac_lib.sim.tasks.necessity import CONTACT_TOLERANCE_S, recorded_first_contact, replay_demonstration

    r = run_episode("fruit", 2, tmp_path / "ep", camera=False, duration_s=4.0, operator="average")
    replay = replay_demonstration(r.bag_dir, duration_s=4.0)
    rec = recorded_first_contact(r.bag_dir)
    assert (~np.isnan(rec)).sum() >= 2, "thumb and index should have touched the fruit"
    np.testing.assert_array_equal(np.isnan(replay.first_contact_s), np.isnan(rec))
    lag = (rec - replay.first_contact_s)[~np.isnan(rec)]
    assert np.all(lag >= -1e-3) and np.all(lag <= CONTACT_TOLERANCE_S), lag
    assert replay.success == r.success
