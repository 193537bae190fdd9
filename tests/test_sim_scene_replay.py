"""Scenes rebuilt exactly: every episode of data/sample, rebuilt from its
``sim_episode.json`` alone (recorded object placements, hidden parameters, operator and
the demonstrator's generators - no seed, no re-drawing), replays the human's demonstration
and reproduces the recorded outcome and contact events.

Contact events within ``necessity.CONTACT_TOLERANCE_S``. Slow (one demonstration per
episode, ~15-30 s each)."""
import numpy as np
import pytest

from dexvitac_lib.paths import sample_session
from dexvitac_lib.io.session import load_session
from dexvitac_lib.sim.rig import scene_from_episode
from dexvitac_lib.sim.tasks.necessity import CONTACT_TOLERANCE_S, recorded_first_contact, replay_demonstration


def _episodes():
    root = sample_session()
    if not (root / "session.json").exists():
        return []
    s = load_session(root)
    return [(e.episode_id, s.episode_dir(e)) for e in s.episodes]


@pytest.mark.slow
@pytest.mark.parametrize("episode_id, bag_dir", _episodes() or [pytest.param("none", None, marks=pytest.mark.skip(
    reason="no data/sample"))])
def test_sample_episode_scene_reproduces(episode_id, bag_dir):
    import json

    side = json.loads((bag_dir / "sim_episode.json").read_text())
    scene = scene_from_episode(bag_dir)
    assert scene["hidden"] == side["hidden"] and scene["task"] == side["task"]
    replay = replay_demonstration(scene)
    assert replay.success == side["success"], (episode_id, replay.reason, side["reason"])
    assert replay.sim_s == pytest.approx(side["duration_s"], abs=2e-3)
    rec = recorded_first_contact(bag_dir)
    np.testing.assert_array_equal(np.isnan(replay.first_contact_s), np.isnan(rec))  # the same fingers touched
    both = ~np.isnan(rec)
    # the frame flag comes at the frame's end, after the first touching sample
    lag = rec[both] - replay.first_contact_s[both]
    assert np.all(lag >= -1e-3) and np.all(lag <= CONTACT_TOLERANCE_S), (episode_id, lag)
