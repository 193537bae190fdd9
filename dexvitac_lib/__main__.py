"""The command line: ``python -m dexvitac_lib <stage> ...``, one subcommand per stage.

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

from .errors import DexViTacError

TASK_NAMES = ("pipetting", "erasing", "insertion", "fruit")
"""The four task scenes (sim/tasks); listed here so the CLI need not import the simulator."""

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
        from .info import format_summary, summarize

        summary = summarize(args.path)
        print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _collect(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("collect", help="record a session of episodes (simulated rig, or synthetic sources)")
    p.add_argument("--task", choices=(*TASK_NAMES, "all"), required=True, help="a task, or all four")
    p.add_argument("--episodes", type=int, required=True, help="number of episodes (per task)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="new session folder")
    p.add_argument("--synthetic", action="store_true", help="synthetic sources instead of the simulated rig")
    p.add_argument("--duration", type=float, default=None, help="episode length, s (synthetic: default 5)")
    p.add_argument("--no-camera", action="store_true", help="simulated rig: no fisheye rendering (much faster)")
    p.add_argument("--camera-size", type=int, nargs=2, metavar=("W", "H"), default=None,
                   help="simulated rig: fisheye image size in pixels (default 224 224)")
    p.add_argument("--jpeg-quality", type=int, default=None, help="simulated rig: camera JPEG quality 1-100 (default 90)")
    p.add_argument("--operators", nargs="+", default=None, help="simulated rig: operator names, taking turns")

    def run(args: argparse.Namespace) -> int:
        from .session import demos_per_hour

        collect_session = None if args.synthetic else _sim_collect()
        if collect_session is not None:
            kw = {} if args.duration is None else {"duration_s": args.duration}
            if args.camera_size:
                kw["camera_size"] = tuple(args.camera_size)
            if args.operators:
                kw["operators"] = tuple(args.operators)
            if args.jpeg_quality is not None:
                from .sim.rig import RigConfig

                kw["config"] = RigConfig(jpeg_quality=args.jpeg_quality)
            session = collect_session(args.task, args.episodes, args.seed, args.out, camera=not args.no_camera, **kw)
        else:
            from .record import collect_synthetic

            if not args.synthetic:
                print("simulated rig not available yet: recording synthetic episodes", file=sys.stderr)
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
    p.add_argument("--method", choices=("paper", "offset"), default="paper",
                   help="paper: nearest host stamps (the paper's rule); offset: clock-offset corrected")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")

    def run(args: argparse.Namespace) -> int:
        from .sync import align_session

        report = align_session(args.session, args.out, method=args.method, workers=args.workers)
        n_ok, failed = len(report["training_episodes"]), report["failed"]
        print(f"aligned {len(report['episodes'])} episodes ({args.method}) -> {args.out}: "
              f"{n_ok} pass the quality gate, {len(failed)} excluded")
        for episode_id, reasons in sorted(failed.items()):
            print(f"  excluded {episode_id}: {'; '.join(map(str, reasons))}")
        return 0

    p.set_defaults(run=run)
    return run


@subcommand
def _denoise(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("denoise", help="tactile denoising (Eq. 4, dynamic baseline) of aligned episodes")
    p.add_argument("aligned", type=Path, help="output folder of `align`")
    p.add_argument("--out", type=Path, required=True, help="output folder: <episode_id>/denoised.npz")
    p.add_argument("--variant", choices=("dynamic", "static"), default="dynamic", help="baseline estimate")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")

    def run(args: argparse.Namespace) -> int:
        from .denoise import denoise_aligned

        report = denoise_aligned(args.aligned, args.out, variant=args.variant, workers=args.workers)
        print(f"denoised {len(report['episodes'])} episodes -> {args.out} ({len(report['failed'])} failed)")
        for episode_id, error in sorted(report["failed"].items()):
            print(f"  failed {episode_id}: {error}")
        return 0 if not report["failed"] else 1

    p.set_defaults(run=run)
    return run


@subcommand
def _export(sub: argparse._SubParsersAction) -> Runner:
    p = sub.add_parser("export", help="write the processed episodes that passed the quality gate as a training dataset")
    p.add_argument("processed", type=Path, help="output folder of `process` (aligned/, denoised/, retargeted/)")
    p.add_argument("--format", choices=("lerobot",), default="lerobot", help="dataset format (LeRobotDataset v3.0)")
    p.add_argument("--out", type=Path, required=True, help="new dataset folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset (once the new one is complete)")

    def run(args: argparse.Namespace) -> int:
        from .dataset_export import export_lerobot

        info = export_lerobot(args.processed, args.out, overwrite=args.overwrite, progress=True)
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
        from .viewer import view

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
    p.add_argument("--robot", default="inspire_xarm6", help="embodiment to retarget to")
    p.add_argument("--method", choices=("paper", "offset"), default="paper", help="alignment method")
    p.add_argument("--workers", type=int, default=2, help="episodes processed in parallel")
    p.add_argument("--force", action="store_true", help="redo every stage")
    p.add_argument("--allow", action="append", default=[], choices=("recovered", "truncated", "index_mismatch"),
                   help="let episodes whose bag was recovered / is truncated / disagrees with its index into training")

    def run(args: argparse.Namespace) -> int:
        from .pipeline import ProcessConfig, process
        from .quality import QualityConfig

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
    p.add_argument("--robot", default="inspire_xarm6", help="embodiment, e.g. inspire_xarm6, inspire_panda, allegro_xarm6")
    p.add_argument("--out", type=Path, required=True, help="output root (<episode_id>/retargeted.parquet)")
    p.add_argument("--calibration", type=Path, default=None, help="R_c2b calibration JSON (default: see retarget.stage)")
    p.add_argument("--workers", type=int, default=1, help="episodes retargeted in parallel")
    p.add_argument("--replay", action="store_true", help="then replay each episode on the simulated robot (success per task)")

    def run(args: argparse.Namespace) -> int:
        from .retarget.stage import retarget_session

        rep = retarget_session(args.aligned, args.session, args.robot, args.out, progress=True,
                               calibration=args.calibration, workers=args.workers)
        t = rep["totals"]
        print(f"retargeted {len(rep['episodes']) - len(rep['failed'])} episodes ({t['frames']} frames) to {args.robot}: "
              f"glove held {t['glove_held']}, pose held {t['pose_held']}, clamped {t['ee_clamped']}, "
              f"unreachable {t['unreachable']} -> {args.out}")
        for episode_id, reason in sorted(rep["failed"].items()):
            print(f"  failed {episode_id}: {reason}")
        if args.replay:
            from .sim.replay import replay_session

            session = args.session or rep["session_dir"]
            table = replay_session(args.out, session, robot=args.robot, workers=args.workers,
                                   progress=True)["per_task"]
            for task, row in table.items():
                print(f"  replay {task}: robot {row['robot_success']}/{row['episodes']}, "
                      f"human {row['human_success']}/{row['episodes']}")
        return 0

    p.set_defaults(run=run)
    return run


def _sim_collect():
    """``sim.collect.collect_session`` if the simulated rig is installed, else None."""
    try:
        from .sim.collect import collect_session
    except ModuleNotFoundError as exc:
        if exc.name in ("dexvitac_lib.sim.collect", "dexvitac_lib.sim"):
            return None
        raise
    return collect_session


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m dexvitac_lib", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except DexViTacError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
