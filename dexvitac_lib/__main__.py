"""The command line: python -m dexvitac_lib <stage> ..., one subcommand per stage.

A stage adds itself with one function decorated ``@subcommand``: it declares its
arguments on the parser it is given and returns the function that runs it. Heavy modules
(the simulator, torch) are imported inside the run functions, so ``info`` stays light.
Any :class:`~dexvitac_lib.errors.DexViTacError` is printed as one line on stderr and the
exit status is 2.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

from dexvitac_lib.errors import DexViTacError
from dexvitac_lib.parallel import add_executor_options, executor_from_args

TASK_NAMES = ("pipetting", "erasing", "insertion", "fruit")
"""The four task scenes (sim/tasks); listed here so the CLI need not import the simulator."""

class _RobotChoices:
    """The robot registry's names as argparse choices, imported only when a command or its
    help needs them (the registry loads the hand models, so ``info`` stays light)."""

    def _names(self) -> tuple[str, ...]:
        from dexvitac_lib.bodies.robots import robot_names

        return robot_names()

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __iter__(self):
        return iter(self._names())


ROBOT_CHOICES = _RobotChoices()


class _HelpFormatter(argparse.HelpFormatter):
    """Shows each option's default (when it has a meaningful one and the help does not say it)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" not in text and action.default not in (None, False, argparse.SUPPRESS) and action.option_strings:
            text += " (default: %(default)s)"
        return text


Runner = Callable[[argparse.Namespace], int | None]
_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], Runner]] = []


def subcommand(add: Callable[[argparse._SubParsersAction], Runner]) -> Callable:
    """Register a stage: ``add(subparsers)`` builds its parser and returns its runner."""
    _SUBCOMMANDS.append(add)
    return add


@subcommand
def _info(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("info", help="per-stream counts, rates, stamps, gaps and drops of an episode or a session")
    p.add_argument("path", type=Path, help="an episode bag directory or a session folder")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_folder
        from dexvitac_lib.io.info import format_summary, summarize

        expect_folder(args.path, "episode", "session")
        summary = summarize(args.path)
        print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _collect(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("collect", help="record a session of episodes (simulated rig, or synthetic sources)")
    p.add_argument("--task", choices=(*TASK_NAMES, "all", "calibration"), required=True,
                   help="a task, all four, or the rig-latency calibration routine (taps and wrist stops)")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes (per task)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the first episode")
    p.add_argument("--out", type=Path, required=True, help="new session folder")
    p.add_argument("--synthetic", action="store_true", help="synthetic sources instead of the simulated rig")
    p.add_argument("--duration", type=float, default=None, help="episode length, s (synthetic: default 5)")
    p.add_argument("--no-camera", action="store_true", help="simulated rig: no fisheye rendering (much faster)")
    p.add_argument("--camera-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                   help="simulated rig: fisheye image size in pixels (default 224 224)")
    p.add_argument("--jpeg-quality", type=int, default=None, help="simulated rig: camera JPEG quality 1-100 (default 90)")
    p.add_argument("--operators", nargs="+", default=None, help="simulated rig: operator names, taking turns")
    p.add_argument("--workers", type=int, default=1, help="simulated rig: episodes simulated in parallel processes")
    add_executor_options(p)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_new_folder
        from dexvitac_lib.io.session import demos_per_hour

        expect_new_folder(args.out)
        if not args.synthetic:
            collect_session = _sim_collect()
            kw = {} if args.duration is None else {"duration_s": args.duration}
            if args.camera_size:
                kw["camera_size"] = tuple(args.camera_size)
            if args.operators:
                kw["operators"] = tuple(args.operators)
            if args.jpeg_quality is not None:
                from dexvitac_lib.sim.rig import RigConfig

                kw["config"] = RigConfig(jpeg_quality=args.jpeg_quality)
            kw["workers"] = args.workers
            session = collect_session(args.task, args.episodes, args.seed, args.out, camera=not args.no_camera, **kw)
        else:
            from dexvitac_lib.testing.synthetic import collect_synthetic

            kw = {} if args.duration is None else {"duration_s": args.duration}
            session = collect_synthetic(args.task, args.episodes, args.seed, args.out, **kw)
        rate = demos_per_hour(session)["overall"]
        print(f"wrote {len(session.episodes)} episodes to {session.root} ({rate:.1f} demos/hour)")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _align(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("align", help="tactile-anchored alignment + quality gate of every episode of a session")
    p.add_argument("session", type=Path, help="session folder (with session.json)")
    p.add_argument("--out", type=Path, required=True, help="output folder: <episode_id>/aligned.parquet, sync_report.json")
    p.add_argument("--method", choices=("paper", "offset"), default=None,
                   help="paper: nearest host stamps (the paper's rule, the default); offset: clock-offset "
                        "corrected (the default with --calibration)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="rig_calibration.json from `calibrate`: subtract the rig's measured latencies")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")
    add_executor_options(p)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_folder
        from dexvitac_lib.process.sync import align_session

        expect_folder(args.session, "session")
        args.method = args.method or ("offset" if args.calibration else "paper")
        report = align_session(args.session, args.out, method=args.method, workers=args.workers,
                               calibration=args.calibration)
        print(f"aligned {len(report.details)} episodes ({args.method}) -> {args.out}: "
              f"{len(report.done)} pass the quality gate, {len(report.failed)} excluded")
        for episode_id, reason in sorted(report.failed.items()):
            print(f"  excluded {episode_id}: {reason}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _calibrate(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("calibrate", help="rig latencies relative to the tactile clock from a calibration recording")
    p.add_argument("recording", type=Path, help="a calibration session (collect --task calibration) or episode bag")
    p.add_argument("--out", type=Path, default=Path("rig_calibration.json"), help="calibration file to write")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.process.calibration import calibrate, format_calibration

        print(format_calibration(calibrate(args.recording, args.out)))
        print(f"wrote {args.out}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _denoise(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("denoise", help="tactile denoising (Eq. 4, dynamic baseline) of aligned episodes")
    p.add_argument("aligned", type=Path, help="the output folder of align")
    p.add_argument("--out", type=Path, required=True, help="output folder: <episode_id>/denoised.npz")
    p.add_argument("--variant", choices=("dynamic", "static"), default="dynamic", help="baseline estimate")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")
    add_executor_options(p)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.process.denoise import denoise_aligned
        from dexvitac_lib.folders import expect_folder

        expect_folder(args.aligned, "aligned")
        report = denoise_aligned(args.aligned, args.out, variant=args.variant, workers=args.workers)
        print(f"denoised {len(report.done)} episodes -> {args.out} ({len(report.failed)} failed)")
        for episode_id, error in sorted(report.failed.items()):
            print(f"  failed {episode_id}: {error}")
        return 0 if not report.failed else 1

    p.set_defaults(run=run)
    return run


@subcommand
def _export(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("export", help="write the processed episodes that passed the quality gate as a training dataset")
    p.add_argument("processed", type=Path, help="the output folder of process (aligned/, denoised/, retargeted/)")
    p.add_argument("--format", choices=("lerobot",), default="lerobot", help="dataset format (LeRobotDataset v3.0)")
    p.add_argument("--out", type=Path, required=True, help="new dataset folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset (once the new one is complete)")
    p.add_argument("--environment-state", action="store_true",
                   help="add a flat observation.environment_state (tactile + hand state) for LeRobot's own policies")
    p.add_argument("--workers", type=int, default=2, help="episodes prepared in parallel (this process writes the video)")
    add_executor_options(p)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.dataset.export import export_lerobot
        from dexvitac_lib.folders import expect_folder

        expect_folder(args.processed, "processed")
        info = export_lerobot(args.processed, args.out, overwrite=args.overwrite, progress=True,
                              environment_state=args.environment_state, workers=args.workers)
        print(f"exported {info['total_episodes']} episodes, {info['total_frames']} frames "
              f"({info['codebase_version']}, {info['fps']} fps) -> {args.out}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _view(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("view", help="a Rerun recording of one episode (video, tactile, glove, poses, joints)")
    p.add_argument("episode", help="an episode bag directory, or an episode id of --processed")
    p.add_argument("--processed", type=Path, default=None, help="processed folder: add denoised tactile, end effector, joints")
    p.add_argument("--out", type=Path, default=None, help="write an .rrd file instead of spawning the viewer")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_folder
        from dexvitac_lib.viewer import view

        if args.processed is not None:
            expect_folder(args.processed, "processed")
        else:
            expect_folder(args.episode, "episode")
        if args.out is None:
            print("streaming to a new Rerun viewer (on a machine without a display none opens: use --out file.rrd)")
        out = view(args.episode, args.out, args.processed)
        if args.out is not None:
            print(f"wrote {out} (open it with: rerun {out})")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _process(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("process", help="align -> denoise -> retarget -> export a session (skips completed stages)")
    p.add_argument("session", type=Path, help="session folder (with session.json)")
    p.add_argument("--out", type=Path, required=True, help="processed folder (stage folders + lerobot/ dataset)")
    p.add_argument("--robot", default="inspire_xarm6", choices=ROBOT_CHOICES, metavar="ROBOT",
                   help="embodiment to retarget to: %(choices)s")
    p.add_argument("--method", choices=("paper", "offset"), default="paper", help="alignment method")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")
    add_executor_options(p)
    p.add_argument("--force", action="store_true", help="redo every stage")
    p.add_argument("--allow", action="append", default=[], choices=("recovered", "truncated", "index_mismatch"),
                   help="let episodes whose bag was recovered / is truncated / disagrees with its index into training")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_folder
        from dexvitac_lib.pipeline import ProcessConfig, process
        from dexvitac_lib.process.quality import QualityConfig

        expect_folder(args.session, "session")
        gate = QualityConfig(**{f"allow_{a}": True for a in args.allow})
        cfg = ProcessConfig(robot=args.robot, method=args.method, workers=args.workers, quality=gate)
        res = process(args.session, args.out, progress=True, config=cfg, force=args.force)
        stages = ", ".join(f"{k} {v}" for k, v in res["stages"].items())
        print(f"{stages}; dataset {res['dataset']}: {res['episodes']} episodes, {res['frames']} frames")
        for episode_id, reason in sorted(res["excluded"].items()):
            print(f"  excluded {episode_id}: {reason}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _retarget(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("retarget", help="aligned episodes -> robot hand + arm trajectories (and an open-loop replay)")
    p.add_argument("aligned", type=Path, help="output root of the alignment stage")
    p.add_argument("--session", type=Path, default=None,
                   help="the recorded session (default: read from the aligned root's session_report.json)")
    p.add_argument("--robot", default="inspire_xarm6", choices=ROBOT_CHOICES, metavar="ROBOT",
                   help="embodiment: %(choices)s")
    p.add_argument("--out", type=Path, required=True, help="output root (<episode_id>/retargeted.parquet)")
    p.add_argument("--calibration", type=Path, default=None, help="R_c2b calibration JSON (default: the simulated rig's exact mount for simulated "
                        "episodes, else the arm's home pose)")
    p.add_argument("--glove-calibration", type=Path, default=None, help="per-operator glove calibrations (JSON of "
                        "bodies.glove.save_glove_calibrations; default: the simulated operators' prompted-pose "
                        "calibration for simulated episodes, else nominal)")
    p.add_argument("--denoised", type=Path, default=None, help="output root of the denoise stage: contact-aware "
                        "retargeting where the human's pads touch and on the approach to a touch (default: plain F_R)")
    p.add_argument("--workers", type=int, default=1, help="episodes retargeted in parallel")
    add_executor_options(p)
    p.add_argument("--replay", action="store_true", help="then replay each episode on the simulated robot (success per task)")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.folders import expect_folder
        from dexvitac_lib.retarget.stage import retarget_session
        from dexvitac_lib.sim.replay import sim_mount_calibration

        expect_folder(args.aligned, "aligned")
        if args.session is not None:
            expect_folder(args.session, "session")
        from dexvitac_lib.sim.replay import sim_glove_calibration

        rep = retarget_session(args.aligned, args.session, args.robot, args.out, progress=True,
                               calibration=args.calibration or sim_mount_calibration, workers=args.workers,
                               denoised_root=args.denoised, glove_calibration=args.glove_calibration or sim_glove_calibration)
        t = rep.summary["totals"]
        print(f"retargeted {len(rep.done)} episodes ({t['frames']} frames) to {args.robot}: "
              f"glove held {t['glove_held']}, pose held {t['pose_held']}, clamped {t['ee_clamped']}, "
              f"unreachable {t['unreachable']} -> {args.out}")
        for episode_id, reason in sorted(rep.failed.items()):
            print(f"  failed {episode_id}: {reason}")
        if args.replay:
            from dexvitac_lib.sim.replay import replay_session

            session = args.session or rep.summary["session_dir"]
            table = replay_session(args.out, session, robot=args.robot, workers=args.workers,
                                   progress=True)["per_task"]
            for task, row in table.items():
                print(f"  replay {task}: robot {row['robot_success']}/{row['episodes']}, "
                      f"human {row['human_success']}/{row['episodes']}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _replay(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("replay", help="open-loop replay of a processed session on the robot: success per task, "
                                      "action layout and low-level mechanism (an ablation)")
    p.add_argument("processed", type=Path, help="processed folder (process.json, retargeted/, denoised/)")
    p.add_argument("--variants", nargs="+", default=None,
                   help="stiff force_limit admittance force_limit+admittance force_target (default: all)")
    p.add_argument("--episodes", nargs="+", default=None, help="episode ids (default: the human's successes)")
    p.add_argument("--out", type=Path, default=None, help="results JSON (rewritten after every episode)")
    p.add_argument("--traces", nargs="+", default=(), help="episode ids whose pad-force traces go into --out")
    p.add_argument("--workers", type=int, default=1, help="replays in parallel")
    add_executor_options(p)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.sim.replay import ablation_table, replay_ablation

        rep = replay_ablation(args.processed, variants=args.variants, episodes=args.episodes, out_file=args.out,
                              traces=args.traces, workers=args.workers)
        print(ablation_table(rep).to_string(index=False))
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _train(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("train", help="train the ACT policy (b1 / b2 / b3 / full) on an exported dataset (torchrun-ready)")
    p.add_argument("dataset", type=Path, help="a LeRobot v3.0 export")
    p.add_argument("--policy", choices=("b1", "b2", "b3", "full"), required=True, help="the variant (paper Table I)")
    p.add_argument("--pretrained", type=Path, default=None, help="touch encoder folder (save_touch_encoder): b3, full")
    p.add_argument("--out", type=Path, required=True, help="run folder (last/, best/, history.json)")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch-size", type=int, default=8, help="global batch (split over torchrun processes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=200, help="steps between validation + checkpoint")
    p.add_argument("--size", choices=("default", "paper", "tiny"), default="default", help="model sizes preset")
    p.add_argument("--chunk", type=int, default=None, help="chunk size H (default: the preset's)")
    p.add_argument("--loss", choices=("mse", "l1"), default="mse")
    p.add_argument("--freeze-touch", action="store_true", help="b3/full: keep the pretrained touch encoder frozen")
    p.add_argument("--tactile-tokens", choices=("one", "fingers"), default="one")
    p.add_argument("--action-keys", nargs="+", default=["action"], help="e.g. action action.force_target")
    p.add_argument("--no-ensemble", action="store_true", help="plain chunk execution instead of temporal ensembling")
    p.add_argument("--n-action-steps", type=int, default=1, help="with --no-ensemble: actions executed per chunk")
    p.add_argument("--task", default=None, help="train on this task's episodes only (a per-task policy)")
    p.add_argument("--visual-features", type=Path, default=None,
                   help="precomputed (total_frames, D) features (safetensors 'features'); default: the frozen encoder")
    p.add_argument("--resume", action="store_true", help="continue OUT/last (bit-exact)")
    p.add_argument("--threads", type=int, default=1, help="CPU intra-op threads per process (see train.run_cli)")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.train.train import run_cli

        return run_cli(args)

    p.set_defaults(run=run)
    return run


@subcommand
def _evaluate(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("evaluate", help="closed-loop trials of a policy on held-out scenes (Wilson 95 %% intervals)")
    p.add_argument("--policy", required=True, help="a checkpoint folder, 'hold' (does nothing) or 'oracle' (--demos)")
    p.add_argument("--task", choices=(*TASK_NAMES, "all"), required=True)
    p.add_argument("--trials", type=int, default=30, help="trials per task")
    p.add_argument("--seed-start", type=int, default=1_000_000, help="scene seed of trial 0 (held out from training)")
    p.add_argument("--out", type=Path, required=True, help="folder for trials.csv, summary.json, videos/")
    p.add_argument("--workers", type=int, default=1, help="rollouts in parallel (processes)")
    add_executor_options(p)
    p.add_argument("--video", action="store_true", help="an MP4 of each task's first trial (fisheye + tactile)")
    p.add_argument("--dataset", type=Path, default=None, help="a checkpoint's training export (its seeds are held out)")
    p.add_argument("--demos", type=Path, default=None, help="oracle: a processed folder with retargeted demos")
    p.add_argument("--visual-weights", type=Path, default=None, help="a checkpoint's visual encoder weights folder")
    p.add_argument("--robot", default="inspire_xarm6")
    p.add_argument("--layout", choices=("position", "force_target"), default="position", help="the env's action layout")
    p.add_argument("--max-duration", type=float, default=None, help="cut each rollout after this many seconds")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.eval.evaluate import run_cli

        return run_cli(args)

    p.set_defaults(run=run)
    return run


@subcommand
def _reproduce(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("reproduce", help="a paper result end to end: table1 (collect, pretrain, train, evaluate), "
                                         "fig9 (occlusion stand-in)")
    p.add_argument("what", choices=("table1", "fig9"))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--quick", action="store_true", help="tiny settings: every stage in minutes (numbers mean nothing)")
    p.add_argument("--session", default=None, help="table1: reuse this recorded session instead of collecting one; "
                                                   "fig9: the fruit episode (default data/sample/fruit_0000)")
    p.add_argument("--trials", type=int, default=None, help="trials per task and policy (default 30; quick 1)")
    p.add_argument("--workers", type=int, default=None, help="rollout processes (default 2)")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.reproduce import run_cli

        return run_cli(args)

    p.set_defaults(run=run)
    return run


def _sim_collect():
    """``sim.collect.collect_session`` (imported here: the simulator is heavy)."""
    from dexvitac_lib.sim.collect import collect_session

    return collect_session


@subcommand
def _pretrain_vision(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("pretrain-vision", help="train the offline visual anchor fisheye_cnn (self-supervised) on an export")
    p.add_argument("dataset", type=Path, help="a LeRobot v3.0 export")
    p.add_argument("--out", type=Path, required=True, help="folder for fisheye_cnn.safetensors + .json")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.train.pretrain_vision import VisionPretrainConfig, pretrain_vision

        kw = {"seed": args.seed} | ({"steps": args.steps} if args.steps else {})
        r = pretrain_vision(args.dataset, args.out, VisionPretrainConfig(**kw))
        print(f"fisheye_cnn -> {args.out}: loss {r['loss_first']:.3f} -> {r['loss_last_50']:.3f}, held-out pair top-1 "
              f"{r['val_pair_top1']:.3f} (chance {r['val_pair_chance']:.4f}), {r['wall_s']:.0f} s")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _pretrain(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("pretrain", help="stage 1: kinematics-grounded visuo-tactile pretraining of the touch encoder")
    p.add_argument("dataset", type=Path, help="a LeRobot v3.0 export")
    p.add_argument("--config", choices=("full", "b3", "no_kin", "no_temporal"), default="full")
    p.add_argument("--out", type=Path, required=True, help="output folder (the encoder for ACT: OUT/best/)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--visual", choices=("fisheye_cnn", "clip_vit_b16"), default=None)
    p.add_argument("--visual-weights", type=Path, default=None, help="safetensors weights of the visual encoder")
    p.add_argument("--visual-steps", type=int, default=None, help="fisheye_cnn self-supervised steps (no weights given)")
    p.add_argument("--cache-dir", type=Path, default=None, help="visual feature cache folder (default DATASET/cache)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.train.pretrain import PretrainConfig, pretrain, with_overrides

        cfg = with_overrides(PretrainConfig.from_preset(args.config), steps=args.steps, seed=args.seed,
                             visual=args.visual, visual_steps=args.visual_steps,
                             visual_weights=str(args.visual_weights) if args.visual_weights else None)
        r = pretrain(args.dataset, args.out, cfg, resume=args.resume, cache_dir=args.cache_dir)
        print(json.dumps({k: r[k] for k in ("steps", "best_step", "best_val_loss", "final_train_loss", "steps_per_s",
                                            "negatives")}, indent=1))
        print(f"touch encoder for ACT: load_touch_encoder('{args.out / 'best'}')")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _eval_representation(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("eval-representation", help="held-out representation metrics of pretrained touch encoders")
    p.add_argument("dataset", type=Path, help="the export the runs were trained on")
    p.add_argument("--runs", nargs="+", required=True, metavar="NAME=DIR", help="pretraining runs, e.g. full=out/full")
    p.add_argument("--out", type=Path, required=True, help="folder for representation.json + representation.png")
    p.add_argument("--cache-dir", type=Path, default=None, help="visual feature cache folder (default DATASET/cache)")

    def run(args: argparse.Namespace) -> int:
        from dexvitac_lib.eval.representation import evaluate_encoders, summary_table

        runs = dict(r.split("=", 1) for r in args.runs)
        report = evaluate_encoders(args.dataset, runs, args.out, cache_dir=args.cache_dir)
        for row in summary_table(report):
            print(json.dumps(row))
        return 0

    p.set_defaults(run=run)
    return run


class _Parser(argparse.ArgumentParser):
    """Subcommand parsers with the defaults shown in --help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m dexvitac_lib", description=__doc__.split("\n")[0],
                                     formatter_class=_HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        executor_from_args(args)  # --workers/--backend/--ray-address -> a parallel.Executor
        return int(args.run(args) or 0)
    except DexViTacError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
