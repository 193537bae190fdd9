"""The closed-loop robot environment (issue #12): gymnasium API, the dataset's feature
names / shapes / dtypes / units, a do-nothing policy fails, the oracle replay succeeds."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dexvitac_lib.dataset.export import VideoConfig, build_features
from dexvitac_lib.errors import ConfigError
from dexvitac_lib.io.features import ACTION_LAYOUTS
from dexvitac_lib.sim.env import EnvConfig, RobotEnv
from dexvitac_lib.sim.tasks import TASKS

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def test_observations_and_actions_match_the_dataset_features():
    env = RobotEnv(EnvConfig.from_episode(SAMPLE / "erasing_0001", max_duration_s=0.01))
    try:
        w, h = env.config.camera_size
        feats = build_features(list(env.state_names), list(env.action_names), (h, w), VideoConfig())
        for key, space in env.observation_space.spaces.items():
            f = feats[key]
            assert list(space.shape) == f["shape"], key
            assert space.dtype == (np.uint8 if f["dtype"] == "video" else np.dtype(f["dtype"])), key
        assert set(env.observation_space.spaces) == {"observation.images.fisheye", "observation.tactile",
                                                     "observation.state"}
        assert list(env.action_space.shape) == feats["action"]["shape"]
        assert list(env.action_names) == feats["action"]["names"]
        obs, info = env.reset()
        assert env.observation_space.contains(obs)
        # units: tactile in N (denoised: >= 0, a free hand reads ~0), state in rad (the start joints)
        assert obs["observation.tactile"].max() < 0.05
        np.testing.assert_allclose(obs["observation.state"][:6], env.platform.arm_angles(), atol=1e-6)
        pos, quat = env.platform.ee_pose()
        action = np.concatenate([pos, quat, env.platform.hand.actuators()]).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs) and truncated and not terminated and reward == 0.0
        assert {"success", "reason", "stats", "t_s", "pad_force_n", "hand_force_units"} <= set(info)
        with pytest.raises(ValueError, match="13 finite values"):
            env.step(action[:12])
    finally:
        env.close()
    ft = RobotEnv(EnvConfig(task="fruit", layout="force_target", camera_size=None))
    layout = [n for k in ACTION_LAYOUTS["force_target"] for n in feats[k]["names"]]  # action, then the forces
    assert list(ft.action_space.shape) == [len(layout)]
    assert list(ft.action_names) == layout
    assert "observation.images.fisheye" not in ft.observation_space.spaces
    ft.close()
    with pytest.raises(ConfigError, match="layout"):
        EnvConfig(layout="torque")


@pytest.mark.parametrize("task", sorted(TASKS))
def test_a_do_nothing_policy_fails(task):
    """Holding the start pose with an open hand for 1 s succeeds at no task."""
    env = RobotEnv(EnvConfig(task=task, seed=7, camera_size=None, max_duration_s=1.0))
    try:
        obs, info = env.reset()
        pos, quat = env.platform.ee_pose()
        still = np.concatenate([pos, quat, env.platform.kin.lower]).astype(np.float32)
        truncated, steps = False, 0
        while not truncated:
            obs, _, _, truncated, info = env.step(still)
            steps += 1
        assert steps == 60 and not info["success"], info["reason"]
    finally:
        env.close()


def test_gymnasium_env_checker_passes():
    """gymnasium's own API check, including that reset(seed=s) twice gives the same observation."""
    from gymnasium.utils.env_checker import check_env

    env = RobotEnv(EnvConfig(task="insertion", camera_size=None, max_duration_s=0.1))
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
