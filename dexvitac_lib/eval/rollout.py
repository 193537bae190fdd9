"""One closed-loop rollout of a policy in the robot environment, and the policy interface.

A policy is anything with ``reset()`` and ``select_action(obs) -> action`` (:class:`Policy`)
whose observations are the dataset's features as :class:`~dexvitac_lib.sim.env.RobotEnv`
names them, plus a :class:`PolicySpec` that says what it was made for (robot, action
layout, state size, tasks, training seeds); the evaluator checks the spec against the
environment before the first step. Two optional members:

- ``joint_space = True``: the actions are arm joint targets then hand actuators (rad),
  applied with :meth:`RobotEnv.step_joints` (no IK) - the open-loop replay of a
  retargeted trajectory, whose joints are an IK solution already.
- ``reset_options(trial) -> dict | None``: the env's reset options (start joints).

Built in: :class:`HoldPolicy` (does nothing: holds the start pose, hand open) and
:class:`OraclePolicy` (replays a retargeted human demonstration in the scene it was
recorded in). Both are references that show the evaluator can tell success from
failure; neither learns anything.

A rollout runs from ``env.reset`` until the env truncates (the task's scripted duration
x 1.5, or ``max_duration_s``) and is judged once at the end by the task's physical check
(``info["success"]``, ``info["reason"]``); :func:`failure_mode` turns the reason and the
task's statistics into one label per failed trial.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dexvitac_lib.errors import ConfigError

DEFAULT_ROBOT = "inspire_xarm6"


@dataclass(frozen=True)
class PolicySpec:
    """What a policy was made for; checked against the environment before a rollout.

    Attributes:
        name: a label for reports ("hold", "oracle", "act/full", ...).
        robot: the embodiment (``retarget.robots`` name).
        layout: the action layout ("position" / "force_target", or "joints" for a
            ``joint_space`` policy: arm joints + hand actuators, rad).
        action_dim: length of one action (None: not checked).
        state_dim: length of ``observation.state`` it reads (None: not checked).
        tasks: the tasks it was trained on (None: any task).
        train_seeds: {task: scene seeds of its training demonstrations}; the evaluator
            refuses to evaluate on any of them.
        camera_size: (width, height) px of the fisheye it reads, or None (no image).
    """

    name: str
    robot: str = DEFAULT_ROBOT
    layout: str = "position"
    action_dim: int | None = None
    state_dim: int | None = None
    tasks: tuple[str, ...] | None = None
    train_seeds: dict[str, tuple[int, ...]] = field(default_factory=dict)
    camera_size: tuple[int, int] | None = None


@runtime_checkable
class Policy(Protocol):
    """A closed-loop policy: ``reset()`` before each rollout, then one
    ``select_action(obs)`` per env step (obs: the env's observation dict)."""

    spec: PolicySpec

    def reset(self) -> None: ...

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass(frozen=True)
class Trial:
    """One evaluation trial: a task scene drawn from ``seed`` (as the rig draws it).

    ``operator`` (a session operator name or style) and ``expect_hidden`` (the recorded
    hidden parameters, checked at reset) are set only to rebuild a recorded episode's
    scene (the oracle); ``demo`` names that episode."""

    index: int
    task: str
    seed: int
    operator: str | None = None
    expect_hidden: dict[str, Any] | None = None
    demo: str | None = None


@dataclass(frozen=True)
class RolloutConfig:
    """How rollouts run.

    Attributes:
        robot: embodiment (must match the policy's).
        layout: the environment's action layout, "position" (the paper's) or
            "force_target" (must match the policy's, unless it acts in joint space).
        camera_size: (width, height) px of the fisheye, None = no rendering (the
            policy's own size wins when it reads images).
        max_duration_s: cut a rollout after this long (None: the env's, 1.5 x the task's
            scripted duration).
        record_frames: keep every frame's image and tactile for a video.
    """

    robot: str = DEFAULT_ROBOT
    layout: str = "position"
    camera_size: tuple[int, int] | None = None
    max_duration_s: float | None = None
    record_frames: bool = False

    def __post_init__(self) -> None:
        if self.layout not in ("position", "force_target"):
            raise ConfigError(f"RolloutConfig.layout must be position or force_target, got {self.layout!r}")
        if self.max_duration_s is not None and self.max_duration_s <= 0:
            raise ConfigError(f"RolloutConfig.max_duration_s must be > 0, got {self.max_duration_s}")
        if self.camera_size is not None and (len(self.camera_size) != 2 or min(self.camera_size) < 16):
            raise ConfigError(f"RolloutConfig.camera_size must be (width, height) >= 16 px, got {self.camera_size}")


# ----------------------------------------------------------------- built-in policies ----
class HoldPolicy:
    """Does nothing: commands the joints it observes at the first step for the whole
    rollout (the env's start pose, hand open). A reference that must fail every task."""

    joint_space = True

    def __init__(self, robot: str = DEFAULT_ROBOT):
        self.spec = PolicySpec("hold", robot=robot, layout="joints")
        self._hold: np.ndarray | None = None

    def reset(self) -> None:
        self._hold = None

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._hold is None:
            self._hold = np.asarray(obs["observation.state"], np.float64).copy()
        return self._hold


class OraclePolicy:
    """Replays one retargeted human demonstration in the scene it was recorded in, open
    loop: step k commands anchor k's arm joints and hand actuators (the same trajectory
    :func:`~dexvitac_lib.sim.replay.replay_episode` plays), then holds the last anchor.

    Args:
        retargeted: the episode's retarget dir (``retargeted.parquet``) or the file.
        bag_dir: the episode's bag dir (``sim_episode.json``: task, seed, operator).
        robot: embodiment of the retargeted trajectory.
    """

    joint_space = True

    def __init__(self, retargeted: str | Path, bag_dir: str | Path, robot: str = DEFAULT_ROBOT):
        from dexvitac_lib.sim.replay import _read_retargeted, _trajectory, load_sim_episode

        df, f = _read_retargeted(retargeted)
        self.meta = load_sim_episode(bag_dir)
        self.arm = _trajectory(df, "arm_j", f)
        self.hand = _trajectory(df, "hand_", f)
        self.episode_id = Path(bag_dir).name
        self.spec = PolicySpec("oracle", robot=robot, layout="joints", tasks=(self.meta["task"],))
        self._k = 0

    def trial(self, index: int) -> Trial:
        """The trial that rebuilds this demonstration's scene."""
        m = self.meta
        return Trial(index, m["task"], int(m["seed"]), operator=m["operator"], expect_hidden=m["hidden"],
                     demo=self.episode_id)

    def reset_options(self, trial: Trial) -> dict[str, np.ndarray]:
        return {"q_arm": self.arm[0], "hand": self.hand[0]}

    def reset(self) -> None:
        self._k = 0

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self._k = min(self._k + 1, len(self.arm) - 1)
        return np.concatenate([self.arm[self._k], self.hand[self._k]])


# ----------------------------------------------------------------------- checks ----
def check_compatible(spec: PolicySpec, env, task: str) -> None:
    """Refuse a policy made for another robot, action layout, state size or task,
    naming the difference."""
    cfg = env.config
    if spec.robot != cfg.robot:
        raise ConfigError(f"policy '{spec.name}' is for robot {spec.robot!r}, the environment is {cfg.robot!r}")
    if spec.tasks is not None and task not in spec.tasks:
        raise ConfigError(f"policy '{spec.name}' was not trained on task {task!r} (its tasks: {list(spec.tasks)})")
    n_state = env.observation_space["observation.state"].shape[0]
    if spec.state_dim is not None and spec.state_dim != n_state:
        raise ConfigError(f"policy '{spec.name}' reads observation.state of {spec.state_dim} values, the "
                          f"{cfg.robot} environment gives {n_state} ({', '.join(env.state_names)})")
    if spec.layout == "joints":
        n_act = n_state
    else:
        if spec.layout != cfg.layout:
            raise ConfigError(f"policy '{spec.name}' has action layout {spec.layout!r}, the environment {cfg.layout!r}")
        n_act = env.action_space.shape[0]
    if spec.action_dim is not None and spec.action_dim != n_act:
        raise ConfigError(f"policy '{spec.name}' outputs {spec.action_dim} action values, the environment's "
                          f"{spec.layout} layout takes {n_act}")


_FAILURE_MODES: dict[str, tuple[tuple[str, str], ...]] = {
    # (a phrase of the task's outcome reason, the failure mode); first match wins
    "pipetting": (("spilled", "over-squeezed"), ("nothing drawn", "under-squeezed")),
    "erasing": (("pressed too hard", "over-pressed"), ("not erased", "coverage")),
    "insertion": (("missed the hole", "missed"), ("not inserted", "not inserted")),
    "fruit": (("crushed", "crushed"), ("dropped", "dropped"), ("in the basket", "not collected")),
}


def failure_mode(task: str, success: bool, reason: str, stats: dict[str, Any],
                 hidden: dict[str, Any] | None = None) -> str:
    """One label per trial: "" for a success, else the task's failure mode read from its
    outcome and statistics (pipetting: "over-squeezed", "under-squeezed" when the peak
    squeeze never reached the lower force bound, "held too short" when it did; erasing:
    "over-pressed", "coverage"; insertion: "missed", "not inserted"; fruit: "crushed",
    "dropped", "not collected"); "other" for a reason none of these matches."""
    if success:
        return ""
    for phrase, mode in _FAILURE_MODES.get(task, ()):
        if phrase in reason:
            if mode == "under-squeezed" and hidden and stats.get("peak_n", 0.0) >= hidden.get("f_lo_n", np.inf):
                return "held too short"
            return mode
    return "other"


# ----------------------------------------------------------------------- rollout ----
def make_env(spec: PolicySpec, trial: Trial, cfg: RolloutConfig):
    """The RobotEnv of one trial (the camera at the size the policy reads, if it does)."""
    from dexvitac_lib.sim.env import EnvConfig, RobotEnv

    camera = spec.camera_size or cfg.camera_size
    env_cfg = EnvConfig(task=trial.task, robot=cfg.robot, layout=cfg.layout, seed=int(trial.seed), operator=trial.operator,
                        camera_size=None if camera is None else tuple(camera), max_duration_s=cfg.max_duration_s,
                        expect_hidden=trial.expect_hidden)
    return RobotEnv(env_cfg)


def run_rollout(policy: Policy, trial: Trial, cfg: RolloutConfig = RolloutConfig()) -> dict[str, Any]:
    """One closed-loop rollout, judged by the task's physical check at the end.

    Returns:
        {"trial", "task", "seed", "demo", "status" ("ok"), "success", "reason",
        "failure_mode", "steps" (env steps = 60 Hz frames), "sim_s", "wall_s",
        "policy_s" (wall time in select_action), "stats" (the task's statistics),
        "peak_pad_n" (5,) N} and, with ``cfg.record_frames``, "frames": {"image"
        (T, H, W, 3) uint8 or None, "tactile" (T, 5, 8, 16) N}.
    """
    wall0 = time.perf_counter()
    env = make_env(policy.spec, trial, cfg)
    try:
        check_compatible(policy.spec, env, trial.task)
        if trial.demo is None and int(trial.seed) in set(policy.spec.train_seeds.get(trial.task, ())):
            raise ConfigError(f"policy '{policy.spec.name}' was trained on the {trial.task} scene of seed {trial.seed}")
        if hasattr(policy, "set_task"):  # a multi-task policy's task token
            policy.set_task(trial.task)
        opts = policy.reset_options(trial) if hasattr(policy, "reset_options") else None
        obs, info = env.reset(seed=int(trial.seed), options=opts)
        policy.reset()
        joint_space = bool(getattr(policy, "joint_space", False))
        n_arm = env.observation_space["observation.state"].shape[0] - len(env.actuators)
        images, tactile = [], []
        policy_s, steps, peak = 0.0, 0, np.zeros(5)
        truncated = False
        while not truncated:
            if cfg.record_frames:
                images.append(obs.get("observation.images.fisheye"))
                tactile.append(obs["observation.tactile"])
            t0 = time.perf_counter()
            action = np.asarray(policy.select_action(obs), np.float64).reshape(-1)
            policy_s += time.perf_counter() - t0
            if joint_space:
                obs, _, _, truncated, info = env.step_joints(action[:n_arm], action[n_arm:])
            else:
                obs, _, _, truncated, info = env.step(action)
            peak = np.maximum(peak, info["pad_force_n"])
            steps += 1
        success, reason = bool(info["success"]), str(info["reason"])
        hidden = dict(env.task.hidden)
        rec = {"trial": trial.index, "task": trial.task, "seed": int(trial.seed), "demo": trial.demo or "",
               "status": "ok", "success": success, "reason": reason,
               "failure_mode": failure_mode(trial.task, success, reason, info["stats"], hidden),
               "steps": steps, "sim_s": round(float(info["t_s"]), 4), "wall_s": round(time.perf_counter() - wall0, 3),
               "policy_s": round(policy_s, 4), "stats": info["stats"], "peak_pad_n": np.round(peak, 3).tolist()}
        if cfg.record_frames:
            rec["frames"] = {"image": None if images[0] is None else np.stack(images), "tactile": np.stack(tactile)}
        return rec
    finally:
        env.close()
