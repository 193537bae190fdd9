"""The closed-loop evaluator: intervals, held-out seeds, determinism, crashes, references."""
from __future__ import annotations

import csv
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.eval.evaluate import (EvalConfig, Job, PolicySource, check_held_out, evaluate, plan_trials, run_jobs, session_seeds, summarize, wilson_interval)
from dexvitac_lib.eval.checkpoint_policy import dataset_seeds
from dexvitac_lib.eval.rollout import (HoldPolicy, PolicySpec, RolloutConfig, Trial, check_compatible, failure_mode, make_env, run_rollout)

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
SHORT = RolloutConfig(max_duration_s=0.3)  # 18 env steps: every code path, a few seconds of wall time


# ------------------------------------------------------------------ statistics
@pytest.mark.parametrize("k, n, lo, hi", [
    (5, 10, 0.2366, 0.7634),   # Newcombe (1998), Stat. Med. 17:857, Table I (method 3)
    (0, 10, 0.0, 0.2775),      # the same table: 0/10
    (10, 10, 0.7225, 1.0),     # by symmetry with 0/10
])
def test_wilson_interval_known_values(k, n, lo, hi):
    assert wilson_interval(k, n) == pytest.approx((lo, hi), abs=1e-4)


@pytest.mark.parametrize("k, n", [(25, 30), (2, 30), (1, 3), (47, 50)])
def test_wilson_interval_bounds_are_the_roots_of_the_score_equation(k, n):
    """Wilson's bounds solve (k/n - p)^2 = z^2 p (1 - p) / n: an independent computation."""
    z2 = 1.959963984540054 ** 2
    ph = k / n
    roots = np.sort(np.roots([1 + z2 / n, -(2 * ph + z2 / n), ph * ph]).real)
    assert wilson_interval(k, n) == pytest.approx(tuple(roots), abs=1e-12)


def test_wilson_interval_bad_input_and_no_trials():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ConfigError, match="successes <= n"):
        wilson_interval(4, 3)


def test_summary_counts_errors_as_failures_and_averages_task_rates():
    recs = [{"task": "erasing", "success": True, "status": "ok", "failure_mode": ""},
            {"task": "erasing", "success": False, "status": "error", "failure_mode": "error"},
            {"task": "fruit", "success": False, "status": "ok", "failure_mode": "crushed"},
            {"task": "fruit", "success": False, "status": "ok", "failure_mode": "crushed"}]
    s = summarize(recs)
    assert s["per_task"]["erasing"] == {"trials": 2, "successes": 1, "errors": 1, "rate": 0.5,
                                        "ci95": list(wilson_interval(1, 2)), "failure_modes": {"error": 1}}
    assert s["per_task"]["fruit"]["failure_modes"] == {"crushed": 2}
    assert s["mean_rate"] == pytest.approx(0.25)
    assert s["pooled"]["trials"] == 4 and s["pooled"]["successes"] == 1


# ------------------------------------------------------------------ held-out seeds
def test_training_seeds_come_from_the_session_sidecars_and_overlap_is_refused():
    seeds = session_seeds(SAMPLE)
    assert sorted(seeds) == ["erasing", "fruit", "insertion", "pipetting"]
    assert all(len(s) == 5 for s in seeds.values())
    meta = json.loads((SAMPLE / "fruit_0000" / "sim_episode.json").read_text())
    assert meta["seed"] in seeds["fruit"]
    with pytest.raises(ConfigError, match=f"fruit seed {meta['seed']}"):
        check_held_out([Trial(0, "fruit", 3), Trial(1, "fruit", int(meta["seed"]))], seeds)
    check_held_out([Trial(0, "erasing", int(meta["seed"]))], seeds)  # another task's scene: a different scene
    trials = plan_trials(["fruit", "erasing"], 30, 1_000_000)
    check_held_out(trials, seeds)
    assert [t.seed for t in trials[:3]] == [1_000_000, 1_000_001, 1_000_002] and len({t.index for t in trials}) == 60


def test_dataset_provenance_gives_the_seeds_of_the_exported_episodes_only(tmp_path):
    ds = tmp_path / "lerobot"
    (ds / "meta").mkdir(parents=True)
    prov = {"session_dir": os.path.relpath(SAMPLE, ds), "episodes": [{"episode_id": "fruit_0001"},
                                                                    {"episode_id": "erasing_0002"}]}
    (ds / "meta" / "dexvitac.json").write_text(json.dumps(prov))
    seeds = dataset_seeds(ds)
    want = {t: {json.loads((SAMPLE / e / "sim_episode.json").read_text())["seed"]}
            for t, e in (("fruit", "fruit_0001"), ("erasing", "erasing_0002"))}
    assert seeds == want
    (ds / "meta" / "dexvitac.json").write_text("{")
    with pytest.raises(Exception, match="provenance"):
        dataset_seeds(ds)


def test_a_policy_trained_on_a_scene_refuses_it_in_the_rollout():
    policy = HoldPolicy()
    policy.spec = PolicySpec("hold", layout="joints", train_seeds={"fruit": (7,)})
    with pytest.raises(ConfigError, match="trained on the fruit scene of seed 7"):
        run_rollout(policy, Trial(0, "fruit", 7), SHORT)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("spec, match", [
    (PolicySpec("p", robot="allegro_xarm6"), "is for robot 'allegro_xarm6'"),
    (PolicySpec("p", layout="force_target"), "action layout 'force_target'"),
    (PolicySpec("p", action_dim=18), "outputs 18 action values"),
    (PolicySpec("p", state_dim=19), "reads observation.state of 19 values"),
    (PolicySpec("p", tasks=("fruit",)), "not trained on task 'erasing'"),
])
def test_a_policy_for_another_robot_layout_or_task_is_refused_naming_the_difference(spec, match):
    env = make_env(PolicySpec("env"), Trial(0, "erasing", 1), SHORT)
    try:
        with pytest.raises(ConfigError, match=match):
            check_compatible(spec, env, "erasing")
        check_compatible(PolicySpec("ok", action_dim=13, state_dim=12, tasks=("erasing",)), env, "erasing")
    finally:
        env.close()


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="unknown task"):
        plan_trials(["juggling"], 3, 0)
    with pytest.raises(ConfigError, match="--demos"):
        PolicySource("oracle")
    with pytest.raises(ConfigError, match="neither"):
        PolicySource("no/such/checkpoint")


def test_failure_modes_are_read_from_the_outcome():
    assert failure_mode("fruit", False, "fruit 1 crushed (9.1 N > 6.0 N)", {}) == "crushed"
    assert failure_mode("fruit", False, "2 of 3 fruits in the basket", {}) == "not collected"
    assert failure_mode("erasing", False, "not erased: coverage 10% < 90%", {}) == "coverage"
    hidden = {"f_lo_n": 1.8}
    assert failure_mode("pipetting", False, "nothing drawn: ...", {"peak_n": 0.4}, hidden) == "under-squeezed"
    assert failure_mode("pipetting", False, "nothing drawn: ...", {"peak_n": 2.5}, hidden) == "held too short"
    assert failure_mode("insertion", True, "inserted", {}) == ""


# ------------------------------------------------------------------ rollouts
class _Wobble:
    """A test policy: the start joints plus a seeded wobble of the hand (deterministic
    only if the evaluator seeds numpy per trial)."""

    joint_space = True

    def __init__(self, trial=None, crash_at: int | None = None, kill: bool = False):
        self.spec = PolicySpec("wobble", layout="joints")
        self.crash_at, self.kill = crash_at, kill

    def reset(self):
        self._q, self._k = None, 0

    def select_action(self, obs):
        self._k += 1
        if self.kill and self._k == 3:
            os.kill(os.getpid(), signal.SIGKILL)
        if self.crash_at is not None and self._k == self.crash_at:
            raise RuntimeError("policy blew up")
        if self._q is None:
            self._q = np.asarray(obs["observation.state"], float).copy()
        q = self._q.copy()
        q[6:] += np.random.uniform(0.0, 0.3, 6)
        return q


def wobble(trial):
    return _Wobble(trial)


def crash_or_die(trial):
    """Seed 13 kills its worker process, seed 12 raises, the others run."""
    return _Wobble(trial, crash_at=2 if trial.seed == 12 else None, kill=trial.seed == 13)


def test_same_seed_and_policy_give_the_same_rollout():
    source = PolicySource(f"{__name__}:wobble")
    cfg = RolloutConfig(max_duration_s=0.3, record_frames=True)
    from dexvitac_lib.eval.evaluate import run_job

    a, b = (run_job(Job(source, Trial(0, "pipetting", 21), cfg)) for _ in range(2))
    assert a["status"] == b["status"] == "ok", a.get("error")
    for key in ("success", "reason", "steps", "sim_s", "stats", "peak_pad_n"):
        assert a[key] == b[key], key
    assert np.array_equal(a["frames"]["tactile"], b["frames"]["tactile"])
    c = run_job(Job(source, Trial(0, "pipetting", 22), cfg))
    assert c["stats"]["bulb_pos"] != a["stats"]["bulb_pos"]  # another seed, another scene


def test_a_crashed_rollout_and_a_killed_worker_are_error_records_and_the_others_complete():
    source = PolicySource(f"{__name__}:crash_or_die")
    jobs = [Job(source, t, SHORT) for t in (Trial(0, "erasing", 11), Trial(1, "erasing", 12), Trial(2, "erasing", 13),
                                            Trial(3, "erasing", 14))]
    recs = run_jobs(jobs, workers=2, progress=False)
    assert [r["seed"] for r in recs] == [11, 12, 13, 14]
    assert [r["status"] for r in recs] == ["ok", "error", "error", "ok"]
    assert "RuntimeError: policy blew up" in recs[1]["error"]
    assert "died (killed by SIGKILL" in recs[2]["error"] and "gave up after 2 attempts" in recs[2]["error"]
    assert not recs[1]["success"] and recs[0]["failure_mode"] == "coverage"


def test_evaluate_writes_the_trial_table_and_a_summary_with_provenance(tmp_path):
    out = tmp_path / "ev"
    cfg = EvalConfig(tasks=("insertion",), trials=2, seed_start=40, rollout=SHORT, video=True)
    s = evaluate(PolicySource("hold"), out, cfg, command="pytest")
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [(r["task"], r["seed"], r["status"], r["success"]) for r in rows] == [
        ("insertion", "40", "ok", "False"), ("insertion", "41", "ok", "False")]
    saved = json.loads((out / "summary.json").read_text())
    assert saved["per_task"]["insertion"]["ci95"] == pytest.approx(list(wilson_interval(0, 2)))
    assert saved["command"] == "pytest" and saved["git_commit"] and saved["simulated"] is True
    assert saved["config"]["trials"] == 2 and saved["wall_s"] > 0 and s["mean_rate"] == 0.0
    import av

    with av.open(str(out / saved["videos"]["insertion"])) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == int(rows[0]["steps"])
    assert frames[0].height > frames[0].width  # the tactile strip below the fisheye


# ------------------------------------------------------------------ the references
ORACLE_TASKS = ("erasing",)
"""The tasks whose open-loop replay of a human demonstration succeeds on the simulated
robot today (data/sample, inspire_xarm6: erasing_0003 erases; the pipetting,
insertion and fruit replays fail - the embodiment gap of sim/replay.py), so the only
tasks where an oracle can show success."""


@pytest.mark.slow
@pytest.mark.parametrize("task, episode", [("erasing", "erasing_0003")])
def test_the_oracle_succeeds_and_doing_nothing_fails_in_the_same_scene(tmp_path, task, episode):
    from dexvitac_lib.eval.evaluate import oracle_trials
    from dexvitac_lib.retarget.stage import retarget_episode
    from dexvitac_lib.sim.replay import sim_mount_calibration
    from dexvitac_lib.process.sync import align_episode_dir

    proc = tmp_path / "proc"
    align_episode_dir(SAMPLE / episode, proc / "aligned" / episode)
    retarget_episode(proc / "aligned" / episode, SAMPLE / episode, "inspire_xarm6", proc / "retargeted" / episode, calibration=sim_mount_calibration)
    (proc / "process.json").write_text(json.dumps({"session_dir": os.path.relpath(SAMPLE, proc), "robot": "inspire_xarm6"}))
    oracle = PolicySource("oracle", demos=str(proc))
    trial = oracle_trials(proc, [task], 1)[0]
    assert trial.demo == episode and trial.seed == json.loads((SAMPLE / episode / "sim_episode.json").read_text())["seed"]
    full = RolloutConfig()
    rec_oracle, rec_hold = run_jobs([Job(oracle, trial, full), Job(PolicySource("hold"), trial, full)], workers=2,
                                    progress=False)
    assert rec_oracle["status"] == rec_hold["status"] == "ok"
    assert rec_oracle["sim_s"] == rec_hold["sim_s"]  # both judged after the same time in the same scene
    assert rec_oracle["success"], rec_oracle["reason"]
    assert not rec_hold["success"] and rec_hold["failure_mode"] == "coverage"


# ------------------------------------------------------------------ checkpoints
def _act_checkpoint(tmp_path, robot: str, action_keys=("action",), action_dim=13, tasks=("erasing",)):
    """A tiny untrained ACT checkpoint and a stand-in training export (info + provenance)."""
    from dexvitac_lib.models.act import ACTPolicy, save_policy, tiny_config

    ds = tmp_path / "lerobot"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "info.json").write_text(json.dumps({"robot_type": robot, "features": {
        "observation.images.fisheye": {"shape": [48, 64, 3]}}}))
    (ds / "meta" / "dexvitac.json").write_text(json.dumps({"session_dir": os.path.relpath(SAMPLE, ds),
                                                          "episodes": [{"episode_id": "erasing_0001"}]}))
    cfg = tiny_config(variant="b1", action_keys=tuple(action_keys), action_dim=action_dim, visual_dim=8)
    ckpt = save_policy(ACTPolicy(cfg), tmp_path / "ckpt", {"dataset": "lerobot", "tasks": list(tasks)})
    return ckpt, ds


def test_a_checkpoint_spec_comes_from_its_config_and_training_export(tmp_path):
    from dexvitac_lib.eval.checkpoint_policy import checkpoint_spec

    ckpt, ds = _act_checkpoint(tmp_path, "inspire_xarm6")
    spec, _ = checkpoint_spec(ckpt, ds)
    seed = json.loads((SAMPLE / "erasing_0001" / "sim_episode.json").read_text())["seed"]
    assert (spec.robot, spec.layout, spec.action_dim, spec.state_dim) == ("inspire_xarm6", "position", 13, 12)
    assert spec.tasks == ("erasing",) and spec.train_seeds == {"erasing": (seed,)} and spec.camera_size == (64, 48)
    with pytest.raises(ConfigError, match="pass --dataset"):
        checkpoint_spec(ckpt, None)
    with pytest.raises(ConfigError, match="trial.*training scenes"):
        evaluate(PolicySource(str(ckpt), dataset=str(ds)), tmp_path / "ev",
                 EvalConfig(tasks=("erasing",), trials=2, seed_start=seed - 1, rollout=SHORT))
    with pytest.raises(ConfigError, match=r"not trained on \['fruit'\]"):
        evaluate(PolicySource(str(ckpt), dataset=str(ds)), tmp_path / "ev", EvalConfig(tasks=("fruit",), trials=1))


@pytest.mark.parametrize("robot, keys, dim, match", [
    ("allegro_xarm6", ("action",), 13, "for robot 'allegro_xarm6', evaluation on 'inspire_xarm6'"),
    ("inspire_xarm6", ("action", "action.force_target"), 18, "action layout 'force_target'"),
])
def test_a_checkpoint_for_another_robot_or_action_layout_is_refused_before_any_rollout(tmp_path, robot, keys, dim,
                                                                                       match):
    ckpt, ds = _act_checkpoint(tmp_path, robot, keys, dim)
    with pytest.raises(ConfigError, match=match):
        evaluate(PolicySource(str(ckpt), dataset=str(ds)), tmp_path / "ev",
                 EvalConfig(tasks=("erasing",), trials=1, rollout=SHORT))
    assert not (tmp_path / "ev" / "trials.csv").exists()


# ------------------------------------------------------------------ figures
def test_fig7_table_is_the_session_index_throughput():
    from dexvitac_lib.eval.figures import efficiency_table, fig7_efficiency
    from dexvitac_lib.io.session import demos_per_hour, load_session

    sess = load_session(SAMPLE)
    table = efficiency_table(sess)
    rates = demos_per_hour(sess)
    assert list(table) == ["pipetting", "erasing", "insertion", "fruit", "all"]
    durations = [r.duration_s for r in sess.episodes if r.task == "fruit"]
    assert table["fruit"]["s_per_demo"] == pytest.approx(np.mean(durations))
    assert table["fruit"]["demos_per_hour"] == pytest.approx(3600 / np.mean(durations))
    assert table["all"]["demos_per_hour_with_resets"] == pytest.approx(rates["overall"])
    assert len(fig7_efficiency(table).axes) == 2


def test_fig9_flexion_and_the_tracker_error_model(tmp_path):
    from dexvitac_lib.eval.occlusion import (SIGMA_OCCLUDED_M, SIGMA_VISIBLE_M, flexion, load_study, save_study, tracker_standin)

    a, b = np.zeros(3), np.array([0.03, 0.0, 0.0])
    assert flexion(a, b, np.array([0.06, 0.0, 0.0])) == pytest.approx(0.0, abs=1e-7)
    assert flexion(a, b, np.array([0.03, 0.02, 0.0])) == pytest.approx(np.pi / 2)
    kp = np.zeros((6000, 5, 4, 3))
    vis = np.zeros((6000, 5, 4), bool)
    vis[:, :2] = True
    err = tracker_standin(kp, vis, seed=1) - kp
    assert err[:, :2].std() == pytest.approx(SIGMA_VISIBLE_M, rel=0.05)
    assert err[:, 2:].std() > 1.2 * SIGMA_OCCLUDED_M  # jitter plus the step-like offsets
    steps = np.abs(np.diff(err[:, 2:], axis=0))
    assert (steps > 5 * SIGMA_OCCLUDED_M).any() and not (np.abs(np.diff(err[:, :2], axis=0)) > 10 * SIGMA_VISIBLE_M).any()
    t = np.arange(10) / 60
    fingers = {f: {"joint": f"{f}_pip", "truth": t, "glove": t + 0.01, "tracker": t + 0.1, "occluded": t > 0.05,
                   "errors": {"glove": {"rms_deg": 0.6}, "tracker": {"rms_deg": 5.7}}} for f in ("index", "ring")}
    save_study({"t_s": t, "episode": "fruit_x", "viewpoint": "fisheye", "occluded_share": {}, "fingers": fingers},
               tmp_path)
    back = load_study(tmp_path)
    assert back["episode"] == "fruit_x" and np.allclose(back["fingers"]["ring"]["tracker"], t + 0.1)
    assert back["fingers"]["index"]["occluded"].tolist() == (t > 0.05).tolist()
