"""One command for the paper's Table I: ``python -m dexvitac_lib reproduce table1 --out DIR [--quick]``.

Stages, each skipped when its output exists (so an interrupted run continues):

1. data: collect a simulated session (``collect``; or reuse ``--session``) and process it
   (align -> denoise -> retarget -> export: ``DIR/processed/lerobot``);
2. pretrain the touch encoder twice (stage 1, :mod:`dexvitac_lib.train.pretrain`): ``full``
   (h_t and the temporal term) and ``b3`` (neither) -> ``DIR/pretrain_{full,b3}``; the
   ``full`` run also trains the frozen visual anchor (``DIR/pretrain_full/vision``) that
   every policy reads;
3. train the four ACT policies (stage 2, :mod:`dexvitac_lib.train.train`): B1 (vision
   only), B2 (touch encoder from scratch), B3 and Full (the pretrained encoders) ->
   ``DIR/train_<variant>``; one multi-task policy per variant (a task token);
4. evaluate each policy on N held-out trials per task (:mod:`.evaluate`) ->
   ``DIR/eval_<variant>``;
5. the table: ``DIR/table1.csv``, ``DIR/table1.md`` (ours with Wilson 95 % intervals
   beside the paper's) and ``DIR/table1.png``.

``--quick`` runs every stage with tiny settings (the bundled sample session, a few
optimisation steps, tiny models, 1 trial of 1 s per task and policy): a smoke test of the path in
minutes, whose numbers mean nothing. Everything here is simulated.
"""
from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.eval.evaluate import TASKS, EvalConfig, PolicySource, evaluate
from dexvitac_lib.eval.paper import TABLE1_AVG_PCT, TABLE1_PCT
from dexvitac_lib.eval.rollout import RolloutConfig

VARIANTS = ("b1", "b2", "b3", "full")
PRETRAINED = {"b3": "b3", "full": "full"}  # variant -> pretraining preset


@dataclass(frozen=True)
class Table1Config:
    """The Table I run.

    Attributes:
        session: a recorded session to reuse (None: collect ``episodes`` per task with
            ``collect_seed`` into ``DIR/session``).
        camera_size: (width, height) px of the collected fisheye (and of the rollouts).
        pretrain_steps / visual_steps: stage-1 steps (touch encoder / visual anchor;
            None: the pretraining defaults). train_steps, batch_size, size: stage 2 (ACT
            preset "tiny" / "default" / "paper").
        trials, seed_start, max_duration_s, workers: the evaluation.
    """

    session: str | None = None
    episodes: int = 25
    collect_seed: int = 0
    camera_size: tuple[int, int] = (80, 80)
    pretrain_steps: int | None = None
    visual_steps: int | None = None
    train_steps: int = 2000
    batch_size: int = 8
    size: str = "default"
    trials: int = 30
    seed_start: int = 1_000_000
    max_duration_s: float | None = None
    workers: int = 2

    def __post_init__(self) -> None:
        if self.episodes < 2 or self.trials < 1 or self.train_steps < 1 or self.workers < 1:
            raise ConfigError("Table1Config: episodes >= 2, trials, train_steps and workers >= 1")
        if self.size not in ("tiny", "default", "paper"):
            raise ConfigError(f"Table1Config.size must be tiny, default or paper, got {self.size!r}")


QUICK = Table1Config(session="data/sample", pretrain_steps=4, visual_steps=4, train_steps=4, batch_size=4,
                     size="tiny", trials=1, max_duration_s=1.0, workers=2)
"""Every stage in minutes (a smoke test: the numbers mean nothing)."""


def _done(path: Path) -> bool:
    return path.exists()


def stage_data(out: Path, cfg: Table1Config, progress: bool) -> Path:
    """The training export (collected and processed as needed)."""
    from dexvitac_lib.pipeline import process

    session = Path(cfg.session) if cfg.session else out / "session"
    if cfg.session is None and not (session / "session.json").exists():
        from dexvitac_lib.sim.collect import collect_session

        collect_session("all", cfg.episodes, cfg.collect_seed, session, camera_size=tuple(cfg.camera_size))
    process(session, out / "processed", progress=progress)
    return out / "processed" / "lerobot"


def stage_pretrain(dataset: Path, out: Path, cfg: Table1Config, progress: bool) -> dict[str, Path]:
    """The pretrained touch encoders {"full": DIR/pretrain_full, "b3": DIR/pretrain_b3}; the
    visual anchor is trained once (in the full run) and reused by b3."""
    try:
        from dexvitac_lib.train.pretrain import PretrainConfig, pretrain
    except ImportError:
        raise ConfigError("reproduce table1 needs the pretraining stage (dexvitac_lib/train/pretrain.py), "
                          "which is not in this checkout") from None
    dirs = {}
    vision = out / "pretrain_full" / "vision"
    for preset in ("full", "b3"):
        d = out / f"pretrain_{preset}"
        over = {k: v for k, v in (("steps", cfg.pretrain_steps), ("visual_steps", cfg.visual_steps)) if v is not None}
        if preset == "b3":
            over["visual_weights"] = str(vision)
        if not _done(d / "best"):
            pretrain(dataset, d, PretrainConfig.from_preset(preset, **over), progress=progress)
        dirs[preset] = d
    return dirs


def stage_train(dataset: Path, out: Path, pre: dict[str, Path], cfg: Table1Config, progress: bool) -> dict[str, Path]:
    """The four policies' checkpoints {variant: DIR/train_<variant>/best (or last)}."""
    from dexvitac_lib.models.feature_cache import cached_visual_features
    from dexvitac_lib.models.vision import build_visual_encoder
    from dexvitac_lib.models.act.configuration import ACTConfig, paper_config, tiny_config
    from dexvitac_lib.train.train import TrainConfig, touch_config_of, train

    vision = pre["full"] / "vision"
    enc = build_visual_encoder("fisheye_cnn", vision)
    visual = cached_visual_features(dataset, enc, progress=progress)
    ckpts = {}
    for v in VARIANTS:
        run = out / f"train_{v}"
        pretrained = pre[PRETRAINED[v]] / "best" if v in PRETRAINED else None
        if not _done(run / "last" / "policy.json"):
            preset = {"default": ACTConfig, "paper": paper_config, "tiny": tiny_config}[cfg.size]
            # a pretrained variant takes its encoder's architecture (b3's has no h_t branch)
            pcfg = preset(variant=v, **({"touch": touch_config_of(pretrained)} if pretrained else {}))
            tcfg = TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, eval_every=cfg.train_steps)
            ckpt_meta = {"visual_features": enc.fingerprint, "visual_encoder": "fisheye_cnn"}
            train(dataset, run, visual, pcfg, train_config=tcfg, pretrained=pretrained, progress=progress,
                  metadata=ckpt_meta)
        best = run / "best"
        ckpts[v] = best if (best / "policy.json").exists() else run / "last"
    return ckpts


def stage_evaluate(dataset: Path, out: Path, ckpts: dict[str, Path], vision: Path, cfg: Table1Config,
                   progress: bool) -> dict[str, dict[str, Any]]:
    """Each policy's evaluation summary (``DIR/eval_<variant>/summary.json``)."""
    sums = {}
    for v, ckpt in ckpts.items():
        d = out / f"eval_{v}"
        if not _done(d / "summary.json"):
            source = PolicySource(str(ckpt), dataset=str(dataset), visual_weights=str(vision))
            ecfg = EvalConfig(tasks=TASKS, trials=cfg.trials, seed_start=cfg.seed_start, workers=cfg.workers,
                              rollout=RolloutConfig(max_duration_s=cfg.max_duration_s))
            evaluate(source, d, ecfg, command=f"reproduce table1 (stage evaluate {v})", progress=progress)
        sums[v] = json.loads((d / "summary.json").read_text())
    return sums


def table_rows(summaries: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per policy: per task ours (%, Wilson 95 % interval, trials) and the paper's."""
    rows = []
    for v, s in summaries.items():
        row: dict[str, Any] = {"policy": v}
        for t in TASKS:
            r = s["per_task"].get(t)
            row[f"{t}_pct"] = None if r is None else round(100 * r["rate"], 1)
            row[f"{t}_ci95"] = None if r is None else [round(100 * x, 1) for x in r["ci95"]]
            row[f"{t}_trials"] = None if r is None else r["trials"]
            row[f"{t}_errors"] = None if r is None else r["errors"]
            row[f"{t}_paper_pct"] = TABLE1_PCT.get(v, {}).get(t)
        row["avg_pct"] = round(100 * s["mean_rate"], 1)
        row["avg_paper_pct"] = TABLE1_AVG_PCT.get(v)
        rows.append(row)
    return rows


def write_table(out: Path, summaries: dict[str, dict[str, Any]], note: str) -> dict[str, Path]:
    """``table1.csv``, ``table1.md`` and ``table1.png`` from the evaluation summaries."""
    from dexvitac_lib.eval.figures import table1_figure

    rows = table_rows(summaries)
    csv_path = out / "table1.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    lines = [f"# Table I - success rates (%), SIMULATED ({note})", "",
             "Ours: successes / trials on held-out simulated scenes, Wilson 95 % interval in brackets; "
             "paper: the real robot (30 trials per task).", "",
             "| policy | " + " | ".join(TASKS) + " | avg. |", "|---" * (len(TASKS) + 2) + "|"]
    for r in rows:
        cells = []
        for t in TASKS:
            if r[f"{t}_pct"] is None:
                cells.append("-")
                continue
            lo, hi = r[f"{t}_ci95"]
            cells.append(f"{r[f'{t}_pct']:.1f} [{lo:.0f}, {hi:.0f}] (paper {r[f'{t}_paper_pct']})")
        lines.append(f"| {r['policy']} | " + " | ".join(cells) + f" | {r['avg_pct']:.1f} (paper {r['avg_paper_pct']}) |")
    md_path = out / "table1.md"
    md_path.write_text("\n".join(lines) + "\n")
    fig = table1_figure({v: s["per_task"] for v, s in summaries.items()}, title=f"Table I - SIMULATED ({note})")
    png = out / "table1.png"
    fig.savefig(png, dpi=90)
    return {"csv": csv_path, "md": md_path, "png": png}


def reproduce_table1(out: str | Path, cfg: Table1Config = Table1Config(), *, quick: bool = False,
                     progress: bool = True) -> dict[str, Any]:
    """Run every stage (module doc) into ``out``; returns {"summaries", "files", "wall_s"}."""
    from dexvitac_lib.eval.evaluate import git_commit

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    timings: dict[str, float] = {}

    def timed(name: str, fn, *a):
        t0 = time.perf_counter()
        res = fn(*a)
        timings[name] = round(time.perf_counter() - t0, 1)
        return res

    dataset = timed("data", stage_data, out, cfg, progress)
    pre = timed("pretrain", stage_pretrain, dataset, out, cfg, progress)
    ckpts = timed("train", stage_train, dataset, out, pre, cfg, progress)
    sums = timed("evaluate", stage_evaluate, dataset, out, ckpts, pre["full"] / "vision", cfg, progress)
    files = write_table(out, sums, "quick config: numbers mean nothing" if quick else f"{cfg.trials} trials per task")
    run = {"config": asdict(cfg), "quick": quick, "stage_wall_s": timings, "wall_s": round(time.perf_counter() - wall0, 1),
           "git_commit": git_commit(), "simulated": True,
           "command": "python -m dexvitac_lib reproduce table1 --out " + os.path.relpath(out) + (" --quick" if quick else "")}
    (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    return {"summaries": sums, "files": files, **run}


def reproduce_fig9(out: str | Path, episode: str | Path = "data/sample/fruit_0000") -> dict[str, Any]:
    """Fig. 9's simulated stand-in (:mod:`.occlusion`) for a recorded fruit episode ->
    ``out/occlusion.{npz,json}`` and ``out/fig9.png``."""
    from dexvitac_lib.eval.occlusion import fig9, occlusion_study, save_study

    study = occlusion_study(episode)
    save_study(study, out)
    fig9(study).savefig(Path(out) / "fig9.png", dpi=90)
    return study


def run_cli(args) -> int:
    """``python -m dexvitac_lib reproduce table1|fig9`` (arguments: see ``__main__``)."""
    if args.what == "fig9":
        study = reproduce_fig9(args.out, args.session or "data/sample/fruit_0000")
        for f, d in study["fingers"].items():
            e = d["errors"]
            print(f"{d['joint']:12s} occluded {100 * d['occluded_share']:3.0f} %  RMS glove {e['glove']['rms_deg']:.1f} deg, "
                  f"tracker stand-in {e['tracker']['rms_deg']:.1f} deg")
        return 0
    cfg = QUICK if args.quick else Table1Config()
    over = {k: v for k, v in (("trials", args.trials), ("workers", args.workers), ("session", args.session)) if v is not None}
    cfg = replace(cfg, **over)
    res = reproduce_table1(args.out, cfg, quick=args.quick)
    print(Path(res["files"]["md"]).read_text())
    print(f"wall {res['wall_s']:.0f} s ({res['stage_wall_s']}) -> {args.out}")
    return 0
