"""A trained ACT checkpoint (``models/act``, ``train/train.py``) as an evaluator policy.

The checkpoint folder holds ``policy.safetensors`` + ``policy.json`` (the ACTConfig and
the training metadata: ``dataset`` (the export's folder name), ``tasks``,
``visual_features`` (the frozen visual encoder's fingerprint)). What the policy was made
for is read from it and from its training export (``dataset``, required unless the
metadata names ``train_seeds``):

- robot: the export's ``meta/info.json`` ``robot_type``;
- action layout: ``action_keys`` ("action" = "position", + "action.force_target" =
  "force_target"); state size: ``state_dim``; camera size: the export's fisheye shape;
- training seeds: the export's provenance (see :func:`.evaluate.dataset_seeds`);
- a multi-task policy's task index: the export's ``meta/tasks.parquet``.

The visual encoder (``models/vision``: metadata ``visual_encoder``, default fisheye_cnn,
with its weights from ``visual_weights``, a folder relative to the checkpoint) is built
at the first action and must give the fingerprint the policy was trained with.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.eval.rollout import PolicySpec
from dexvitac_lib.errors import RecordingError

POLICY_CKPT = "policy"
_LAYOUTS = {("action",): "position", ("action", "action.force_target"): "force_target"}


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable ({exc.__class__.__name__}: {exc})") from None


def checkpoint_spec(folder: str | Path, dataset: str | Path | None) -> tuple[PolicySpec, dict[str, Any]]:
    """(the policy's spec, its ``policy.json``) from the checkpoint and its training export."""
    from dexvitac_lib.dataset.export import INFO_PATH, IMAGE_KEY

    folder = Path(folder)
    doc = _read_json(folder / f"{POLICY_CKPT}.json")
    if "act" not in doc:
        raise ConfigError(f"{folder / (POLICY_CKPT + '.json')}: not an ACT policy checkpoint (no 'act' config)")
    act, meta = doc["act"], doc.get("metadata", {})
    keys = tuple(act.get("action_keys", ("action",)))
    if keys not in _LAYOUTS:
        raise ConfigError(f"{folder}: action features {list(keys)} match no environment action layout "
                          f"({', '.join(f'{list(k)} = {v}' for k, v in _LAYOUTS.items())})")
    seeds: dict[str, tuple[int, ...]]
    camera = None
    robot = meta.get("robot")
    if dataset is not None:
        from dexvitac_lib.eval.checkpoint_policy import dataset_seeds

        dataset = Path(dataset)
        if meta.get("dataset") not in (None, dataset.name):
            raise ConfigError(f"{folder}: trained on dataset '{meta['dataset']}', --dataset is '{dataset.name}'")
        info = _read_json(dataset / INFO_PATH)
        robot = info.get("robot_type", robot)
        shape = info.get("features", {}).get(IMAGE_KEY, {}).get("shape")
        camera = (int(shape[1]), int(shape[0])) if shape else None
        seeds = {t: tuple(sorted(s)) for t, s in dataset_seeds(dataset).items()}
    elif "train_seeds" in meta:
        seeds = {t: tuple(int(x) for x in s) for t, s in meta["train_seeds"].items()}
    else:
        raise ConfigError(f"{folder}: the checkpoint does not record its training seeds: pass --dataset (its "
                          "training export) so that the evaluation can be held out")
    if robot is None:
        raise ConfigError(f"{folder}: the robot is unknown (no robot_type in the dataset, none in the metadata)")
    tasks = tuple(meta["tasks"]) if meta.get("tasks") else None
    spec = PolicySpec(f"act/{act.get('variant', '?')}", robot=robot, layout=_LAYOUTS[keys],
                      action_dim=int(act["action_dim"]), state_dim=int(act["state_dim"]), tasks=tasks,
                      train_seeds=seeds, camera_size=camera)
    return spec, doc


class ACTCheckpointPolicy:
    """An ACT checkpoint behind the evaluator's Policy interface (see the module doc)."""

    def __init__(self, folder: str | Path, dataset: str | Path | None = None,
                 visual_weights: str | Path | None = None):
        from dexvitac_lib.models.act import load_policy

        self.folder = Path(folder)
        self.spec, self._doc = checkpoint_spec(folder, dataset)
        self.dataset = None if dataset is None else Path(dataset)
        meta = self._doc.get("metadata", {})
        if visual_weights is None and meta.get("visual_weights"):  # recorded relative to the checkpoint
            visual_weights = self.folder / meta["visual_weights"]
        self.visual_weights = visual_weights
        self.policy = load_policy(folder)
        self._task_index: int | None = None
        self._encoder_ready = False

    def set_task(self, task: str) -> None:
        """The task token of a multi-task policy: the export's task_index of ``task``."""
        if self.policy.cfg.n_tasks <= 1:
            return
        if self.dataset is None:
            raise ConfigError(f"{self.folder}: a multi-task policy needs --dataset for its task index")
        import pandas as pd

        from dexvitac_lib.dataset.export import TASKS_PATH

        tasks = pd.read_parquet(self.dataset / TASKS_PATH)
        if task not in tasks.index:
            raise ConfigError(f"{self.folder}: task {task!r} is not in the training export's tasks {list(tasks.index)}")
        self._task_index = int(tasks.loc[task, "task_index"])

    def _ensure_encoder(self) -> None:
        if self._encoder_ready:
            return
        want = self._doc.get("metadata", {}).get("visual_features")
        try:
            from dexvitac_lib.models.vision import build_visual_encoder
        except ImportError:
            raise ConfigError("the visual encoder (dexvitac_lib/models/vision.py) is not in this checkout; "
                              "an ACT policy cannot read camera images without it") from None
        meta = self._doc.get("metadata", {})
        enc = build_visual_encoder(meta.get("visual_encoder", "fisheye_cnn"), self.visual_weights)
        if want is not None and getattr(enc, "fingerprint", want) != want:
            raise ConfigError(f"{self.folder}: trained on visual features '{want}', this checkout's encoder is "
                              f"'{enc.fingerprint}'")
        self.policy.set_visual_encoder(enc)
        self._encoder_ready = True

    def reset(self) -> None:
        self.policy.reset()

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self._ensure_encoder()
        obs = dict(obs)
        if self._task_index is not None:
            obs["task_index"] = np.array([self._task_index])
        return self.policy.select_action(obs).detach().cpu().numpy().reshape(-1)


def load_checkpoint_policy(folder: str | Path, dataset: str | Path | None = None,
                           visual_weights: str | Path | None = None) -> ACTCheckpointPolicy:
    """An ACT checkpoint folder as a Policy (``dataset``: its training export;
    ``visual_weights``: its visual encoder's weights, default from its metadata)."""
    return ACTCheckpointPolicy(folder, dataset, visual_weights)


def dataset_seeds(dataset_dir: str | Path) -> dict[str, set[int]]:
    """{task: scene seeds} of the episodes a LeRobot export was made from: its provenance
    (``meta/dexvitac.json``: the session folder, relative to the dataset, and the exported
    episode ids) -> each episode's ``sim_episode.json``."""
    from dexvitac_lib.dataset.export import PROVENANCE_PATH
    from dexvitac_lib.io.session import load_session
    from dexvitac_lib.sim.replay import load_sim_episode

    dataset_dir = Path(dataset_dir)
    prov_path = dataset_dir / PROVENANCE_PATH
    try:
        prov = json.loads(prov_path.read_text())
        session_dir = (dataset_dir / prov["session_dir"]).resolve()
        ids = {e["episode_id"] for e in prov["episodes"]}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RecordingError(prov_path, f"no readable provenance ({exc.__class__.__name__}: {exc}); the training "
                                        "seeds cannot be checked") from None
    sess = load_session(session_dir)
    out: dict[str, set[int]] = {}
    for rec in sess.episodes:
        if rec.episode_id in ids:
            meta = load_sim_episode(sess.episode_dir(rec))
            out.setdefault(str(meta["task"]), set()).add(int(meta["seed"]))
    return out
