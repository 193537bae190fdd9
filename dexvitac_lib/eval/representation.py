"""Representation metrics of touch encoders on held-out episodes (a report JSON + a figure).

Encoders compared: pretrained runs (``full``, ``b3``, ... : ``DIR/best``), a ``random``-init
model of the same architecture (seeded, untrained touch encoder and head), and ``raw`` touch
(the flattened 5x8x16 forces ⊕ h_t, no learning). Validation episodes are the pretraining
run's own held-out episodes (config.json), so no metric frame was trained on.

Metrics:
- ``infonce``: held-out Eq. 7 (symmetric, the model's tau) on batches drawn as in training.
- ``retrieval``: top-1 / top-5, v->x and x->v, by cosine similarity; ``across``: one pool of
  held-out frames of every validation episode (chance k / pool); ``within``: each episode's
  frames only (the nearest timestep must be the query's own; plus the median |Δt| of the top-1
  in frames), averaged over episodes. In the model's shared space (``native``), and, for every
  encoder including raw touch, after a ridge map z_x -> z_v fitted on training frames (``ridge``).
- linear probes from the frozen z_x, fitted on training-episode frames, scored on held-out ones:
  per-finger contact AUC (logistic regression; contact = pad force > ``CONTACT_N``; a finger with
  fewer than ``MIN_PROBE_CLASS`` training contacts gets none), total normal
  force R² (ridge); and one hidden quantity per task from the simulator's sidecar
  ``sim_episode.json`` (pipetting: bulb stiffness N/m; erasing: board height m; fruit: stiffness
  N/m of the fruit being handled, and its firm/medium/soft class): these are constant over an
  episode, so they are scored by leave-one-episode-out over all episodes of the task, on
  contact frames (the encoder saw those frames in pretraining, never the quantity).
- a 2-D t-SNE (our own exact implementation) of held-out z_x coloured by task and by contact.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dexvitac_lib.errors import ConfigError
from dexvitac_lib.models.contrastive import info_nce

CONTACT_N = 0.2  # N per pad: above the denoised noise floor (denoising zeroes sub-threshold taxels)
MIN_PROBE_CLASS = 10  # training frames of each class a contact probe needs
FRUIT_CLASSES = (2000.0, 3000.0)  # N/m: fruit stiffness 4000 - 3000 * softness, softness ~ U(0, 1): tertiles
HIDDEN = {"pipetting": ("stiffness_n_m", "bulb stiffness, N/m"), "erasing": ("board_height_m", "board height, m"),
          "fruit": ("stiffness_n_m", "held fruit stiffness, N/m")}


# =========================================================================== embeddings
def embed(folder: str | Path | None, data, visual: torch.Tensor, rows: np.ndarray, *, model=None,
          batch: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """(z_v, z_x), each (len(rows), embed_dim): the head's projection of the frozen visual features
    and the touch embedding, of the model in ``folder`` (or ``model``)."""
    from dexvitac_lib.train.pretrain import load_pretrained

    if model is None:
        model, _ = load_pretrained(folder)
    hand = data.hand * model.hand_scale
    zv, zx = [], []
    with torch.no_grad():
        for s in range(0, len(rows), batch):
            r = torch.from_numpy(np.asarray(rows[s:s + batch]))
            zv.append(model.head(visual[r]))
            zx.append(model.touch(data.tactile[r], hand[r] if model.touch.cfg.use_kinematics else None))
    return torch.cat(zv), torch.cat(zx)


def raw_features(data, rows: np.ndarray) -> np.ndarray:
    """The raw-touch baseline: flattened forces (640) ⊕ hand state, (len(rows), 640 + hand_dim)."""
    r = np.asarray(rows)
    return np.concatenate([data.tactile[r].reshape(len(r), -1).numpy(), data.hand[r].numpy()], 1)


# =========================================================================== metrics
def _cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / (np.linalg.norm(a, axis=1, keepdims=True) + 1e-12)
    b = b / (np.linalg.norm(b, axis=1, keepdims=True) + 1e-12)
    return a @ b.T


def _topk(sim: np.ndarray, ks=(1, 5)) -> dict[str, float]:
    """Fraction of rows whose own column is among the k most similar; ties count against
    (frames without contact share one touch embedding: a tie must not pass as a hit)."""
    own = np.diag(sim)[:, None]
    rank = (sim >= own).sum(1) - 1
    return {f"top{k}": float((rank < k).mean()) for k in ks}


def retrieval(z_v, z_x, episode: np.ndarray, ks=(1, 5)) -> dict[str, Any]:
    """Top-k retrieval v->x and x->v, across episodes (one pool) and within each episode."""
    v, x = np.asarray(z_v, np.float64), np.asarray(z_x, np.float64)
    sim = _cos(v, x)                                    # rows: visual queries, cols: touch keys
    out: dict[str, Any] = {"across": {"pool": int(len(v)), "chance_top1": 1 / len(v)}}
    for name, s in (("v2x", sim), ("x2v", sim.T)):
        out["across"].update({f"{name}_{k}": val for k, val in _topk(s, ks).items()})
    within: dict[str, list[float]] = {}
    for e in np.unique(episode):
        m = episode == e
        if m.sum() < 2:
            continue
        s = sim[np.ix_(m, m)]
        for name, ss in (("v2x", s), ("x2v", s.T)):
            for k, val in _topk(ss, ks).items():
                within.setdefault(f"{name}_{k}", []).append(val)
            within.setdefault(f"{name}_median_dt_rows", []).append(float(np.median(np.abs(ss.argmax(1) - np.arange(len(ss))))))
        within.setdefault("chance_top1", []).append(1 / m.sum())
    out["within"] = {k: float(np.mean(v_)) for k, v_ in within.items()}
    return out


def heldout_infonce(z_v, z_x, rows: np.ndarray, episode: np.ndarray, tau: float, *, batches: int = 20,
                    per_episode: int = 16, episodes: int = 8, seed: int = 0) -> float:
    """Mean symmetric InfoNCE over batches of ``episodes`` x ``per_episode`` held-out frames."""
    rng = np.random.default_rng(seed)
    eps = np.unique(episode)
    z_v, z_x = torch.as_tensor(np.asarray(z_v), dtype=torch.float32), torch.as_tensor(np.asarray(z_x), dtype=torch.float32)
    vals = []
    for _ in range(batches):
        pick = rng.choice(eps, size=min(episodes, len(eps)), replace=False)
        idx = np.concatenate([rng.choice(np.flatnonzero(episode == e), size=min(per_episode, int((episode == e).sum())),
                                         replace=False) for e in pick])
        vals.append(float(info_nce(z_v[idx], z_x[idx], tau)))
    return float(np.mean(vals))


def _standardize(train: np.ndarray, *others: np.ndarray):
    mu, sd = train.mean(0), train.std(0)
    sd = np.where(sd < 1e-6, 1.0, sd)  # a taxel never pressed in training must not blow up when pressed later
    return [(a - mu) / sd for a in (train, *others)]


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    """Closed-form ridge with an intercept column: returns W, (D + 1, K)."""
    xa = np.concatenate([x, np.ones((len(x), 1))], 1)
    reg = alpha * np.eye(xa.shape[1])
    reg[-1, -1] = 0.0
    return np.linalg.solve(xa.T @ xa + reg, xa.T @ y)


def ridge_predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], 1) @ w


def r2(y: np.ndarray, pred: np.ndarray) -> float | None:
    y, pred = np.asarray(y, np.float64).ravel(), np.asarray(pred, np.float64).ravel()
    ss = ((y - y.mean()) ** 2).sum()
    return None if ss == 0 else float(1 - ((y - pred) ** 2).sum() / ss)


def auc(y: np.ndarray, score: np.ndarray) -> float | None:
    """Area under the ROC curve (Mann-Whitney U with mid-ranks); None with one class only."""
    y = np.asarray(y, bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return None
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    s = np.asarray(score)[order]
    i = 0
    while i < len(s):  # mid-ranks for ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def logistic_fit(x: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 100) -> tuple[np.ndarray, float]:
    """Binary logistic regression (L-BFGS, L2 on the weights); returns (w, b)."""
    xt, yt = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), float(b.detach())


def probes(feats_tr: np.ndarray, feats_va: np.ndarray, force_tr: np.ndarray, force_va: np.ndarray) -> dict[str, Any]:
    """Contact AUC per finger and total-force R² of linear probes (train -> held-out).

    force_*: (n, 5) per-pad total force, N.
    """
    xtr, xva = _standardize(feats_tr, feats_va)
    out: dict[str, Any] = {"contact_auc": [], "contact_train_frames": []}
    for f in range(force_tr.shape[1]):
        ytr, yva = force_tr[:, f] > CONTACT_N, force_va[:, f] > CONTACT_N
        out["contact_train_frames"].append(int(ytr.sum()))
        if min(ytr.sum(), (~ytr).sum()) < MIN_PROBE_CLASS:   # too few contacts to fit a probe on
            out["contact_auc"].append(None)
            continue
        w, b = logistic_fit(xtr, ytr)
        out["contact_auc"].append(auc(yva, xva @ w + b))
    w = ridge_fit(xtr, force_tr.sum(1), alpha=10.0)
    out["force_r2"] = r2(force_va.sum(1), ridge_predict(w, xva))
    valid = [a for a in out["contact_auc"] if a is not None]
    out["contact_auc_mean"] = float(np.mean(valid)) if valid else None
    return out


# =========================================================================== hidden task quantities
def session_dir(dataset_root: str | Path) -> Path | None:
    """The session the export came from (meta/dexvitac.json's relative session_dir), if it exists."""
    from dexvitac_lib.train.pretrain_data import read_provenance

    rel = read_provenance(dataset_root).get("session_dir")
    if rel is None:
        return None
    p = (Path(dataset_root) / rel).resolve()
    return p if p.is_dir() else None


def hidden_targets(data, session: Path | None) -> dict[str, np.ndarray]:
    """task -> (N,) per-frame hidden quantity (NaN off-task or unknown), from each episode's sim_episode.json."""
    out: dict[str, np.ndarray] = {}
    if session is None:
        return out
    fps = 60.0
    for e, (a, b) in data.bounds.items():
        eid = data.episode_ids.get(e)
        side = session / str(eid) / "sim_episode.json" if eid else None
        if side is None or not side.exists():
            continue
        doc = json.loads(side.read_text())
        task = doc.get("task")
        if task not in HIDDEN:
            continue
        key = HIDDEN[task][0]
        val = doc.get("hidden", {}).get(key)
        arr = out.setdefault(task, np.full(len(data), np.nan))
        if isinstance(val, list):  # fruit: the one being handled, fruit i during [i, i+1) * duration / n
            per = float(doc["duration_s"]) / len(val)
            i = np.minimum((data.frame_index[a:b] / fps // per).astype(int), len(val) - 1)
            arr[a:b] = np.asarray(val)[i]
        elif val is not None:
            arr[a:b] = float(val)
    return out


def hidden_probe(feats: np.ndarray, target: np.ndarray, episode: np.ndarray, contact: np.ndarray,
                 task: str, alpha: float = 10.0) -> dict[str, Any] | None:
    """Leave-one-episode-out ridge from z_x to a per-episode hidden quantity, on contact frames."""
    m = np.isfinite(target) & contact
    eps = np.unique(episode[m])
    if len(eps) < 3:
        return None
    pred = np.full(m.sum(), np.nan)
    x, y, ep = feats[m], target[m], episode[m]
    for e in eps:
        tr, te = ep != e, ep == e
        xtr, xte = _standardize(x[tr], x[te])
        pred[te] = ridge_predict(ridge_fit(xtr, y[tr], alpha), xte)
    res: dict[str, Any] = {"quantity": HIDDEN[task][1], "episodes": int(len(eps)), "frames": int(m.sum()),
                           "r2": r2(y, pred)}
    if task == "fruit":
        cls = lambda v: np.digitize(v, FRUIT_CLASSES)  # noqa: E731 - 0 soft, 1 medium, 2 firm
        res["class_accuracy"] = float((cls(pred) == cls(y)).mean())
        res["class_chance"] = float(np.max(np.bincount(cls(y), minlength=3)) / len(y))
    return res


# =========================================================================== t-SNE
def tsne(x: np.ndarray, dim: int = 2, perplexity: float = 30.0, iters: int = 400, seed: int = 0) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton 2008): binary-searched Gaussian affinities, early
    exaggeration (x4 for the first 100 iterations), gradient descent with momentum. O(N²): N <~ 2000."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float64)
    x = (x - x.mean(0)) / (x.std(0) + 1e-8)
    n = len(x)
    d2 = np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0)
    p = np.zeros((n, n))
    target = math.log(min(perplexity, (n - 1) / 3))
    for i in range(n):
        lo, hi, beta = 0.0, np.inf, 1.0
        di = np.delete(d2[i], i)
        for _ in range(50):
            w = np.exp(-(di - di.min()) * beta)
            pi = w / w.sum()
            h = -(pi * np.log(pi + 1e-12)).sum()
            if abs(h - target) < 1e-4:
                break
            if h > target:
                lo, beta = beta, beta * 2 if hi == np.inf else (beta + hi) / 2
            else:
                hi, beta = beta, (beta + lo) / 2
        p[i, np.arange(n) != i] = pi
    p = np.maximum((p + p.T) / (2 * n), 1e-12)
    y = rng.normal(0, 1e-4, (n, dim))
    vel = np.zeros_like(y)
    for it in range(iters):
        sq = (y ** 2).sum(1)
        num = 1 / (1 + sq[:, None] + sq[None, :] - 2 * y @ y.T)
        np.fill_diagonal(num, 0)
        q = np.maximum(num / num.sum(), 1e-12)
        pp = p * (4.0 if it < 100 else 1.0)
        g = 4 * (((pp - q) * num)[:, :, None] * (y[:, None, :] - y[None, :, :])).sum(1)
        vel = (0.5 if it < 250 else 0.8) * vel - 200.0 * g
        y = y + vel
        y -= y.mean(0)
    return y


# =========================================================================== report
def evaluate_encoders(dataset: str | Path, runs: dict[str, str | Path], out: str | Path, *,
                      cache_dir: str | Path | None = None, stride: int = 6, probe_stride: int = 10,
                      tsne_points: int = 600, seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """Metrics of every pretraining run in ``runs`` (name -> DIR) + random-init + raw touch.

    The first run fixes the validation episodes, the visual encoder (from its config.json) and
    the random-init architecture. stride / probe_stride: held-out frames used for retrieval and
    probes (every stride-th: 60 Hz frames a few ms apart are near duplicates). Writes
    ``out/representation.json`` and ``out/representation.png``; returns the report.
    """
    from dexvitac_lib.models.feature_cache import cached_visual_features
    from dexvitac_lib.models.vision import build_visual_encoder
    from dexvitac_lib.train.pretrain import PretrainConfig, PretrainModel, load_pretrained
    from dexvitac_lib.train.pretrain_data import load_pretrain_data

    if not runs:
        raise ConfigError("evaluate_encoders: give at least one pretraining run")
    out = Path(out)
    first = Path(next(iter(runs.values())))
    run_cfg = json.loads((first / "config.json").read_text())
    cfg = PretrainConfig.from_dict(run_cfg["config"])
    data = load_pretrain_data(dataset, cfg.hand_source)
    weights = cfg.visual_weights or (first / "vision" if cfg.visual == "fisheye_cnn" else None)
    encoder = build_visual_encoder(cfg.visual, weights)
    if encoder.fingerprint != run_cfg.get("visual_fingerprint"):
        raise ConfigError(f"{first / 'config.json'}: was trained with visual encoder {run_cfg.get('visual_fingerprint')}, "
                          f"{weights} is {encoder.fingerprint}")
    visual = cached_visual_features(dataset, encoder, progress=progress, cache_dir=cache_dir)
    train_eps, val_eps = run_cfg["train_episodes"], run_cfg["val_episodes"]
    rows_of = lambda eps, st: np.concatenate([np.arange(*data.bounds[e])[::st] for e in eps])  # noqa: E731
    val_rows, tr_probe, va_probe = rows_of(val_eps, stride), rows_of(train_eps, probe_stride), rows_of(val_eps, probe_stride)
    all_rows = np.arange(len(data))[::probe_stride]
    pad_force = data.tactile.sum((2, 3)).numpy()            # (N, 5) N
    hidden = hidden_targets(data, session_dir(dataset))
    vis_np = visual.numpy()

    models: dict[str, Any] = {}
    for name, d in runs.items():
        models[name], _ = load_pretrained(Path(d) / "best")
    torch.manual_seed(seed)
    models["random"] = PretrainModel(cfg, data.hand.shape[1], visual.shape[1]).eval()

    def zx_of(name: str, rows: np.ndarray) -> np.ndarray:
        if name == "raw":
            return raw_features(data, rows)
        return embed(None, data, visual, rows, model=models[name])[1].numpy()

    report: dict[str, Any] = {"dataset": str(Path(dataset).name), "val_episodes": val_eps, "train_episodes": train_eps,
                              "visual_encoder": encoder.name, "visual_fingerprint": encoder.fingerprint,
                              "stride": stride, "probe_stride": probe_stride, "contact_threshold_n": CONTACT_N,
                              "encoders": {}}
    ep = data.episode_index
    tsne_sel = np.random.default_rng(seed).choice(val_rows, size=min(tsne_points, len(val_rows)), replace=False)
    embeddings: dict[str, np.ndarray] = {}
    names = [*runs, "random", "raw"]
    from tqdm.auto import tqdm

    for name in tqdm(names, desc="representation", disable=not progress):
        res: dict[str, Any] = {}
        if name != "raw":
            z_v, z_x = embed(None, data, visual, val_rows, model=models[name])
            tau = float(models[name].temperature().detach())
            res["tau"] = tau
            res["infonce"] = heldout_infonce(z_v, z_x, val_rows, ep[val_rows], tau, seed=seed)
            res["infonce_chance"] = math.log(min(8, len(val_eps)) * 16)
            res["native"] = retrieval(z_v, z_x, ep[val_rows])
        ztr, zva = zx_of(name, tr_probe), zx_of(name, val_rows)
        xtr, xva = _standardize(ztr, zva)
        vtr, vva = _standardize(vis_np[tr_probe], vis_np[val_rows])
        w = ridge_fit(xtr, vtr, alpha=10.0)
        res["ridge"] = retrieval(vva, ridge_predict(w, xva), ep[val_rows])
        res["probes"] = probes(ztr, zx_of(name, va_probe), pad_force[tr_probe], pad_force[va_probe])
        za = zx_of(name, all_rows)
        contact = (pad_force[all_rows] > CONTACT_N).any(1)
        res["hidden"] = {t: hidden_probe(za, y[all_rows], ep[all_rows], contact, t) for t, y in hidden.items()}
        report["encoders"][name] = res
        embeddings[name] = zx_of(name, tsne_sel)
    out.mkdir(parents=True, exist_ok=True)
    (out / "representation.json").write_text(json.dumps(report, indent=2))
    figure(embeddings, data, tsne_sel, pad_force, out / "representation.png", seed=seed)
    return report


def summary_table(report: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per encoder: the headline numbers (rounded)."""
    rows = []
    rnd = lambda v, n=3: None if v is None else round(float(v), n)  # noqa: E731
    for name, r in report["encoders"].items():
        nat = r.get("native", {})
        hid = {t: rnd((h or {}).get("r2")) for t, h in r.get("hidden", {}).items()}
        rows.append({"encoder": name, "heldout_infonce": rnd(r.get("infonce")),
                     "x2v_top1_across": rnd(nat.get("across", {}).get("x2v_top1")),
                     "v2x_top1_across": rnd(nat.get("across", {}).get("v2x_top1")),
                     "x2v_top5_within": rnd(nat.get("within", {}).get("x2v_top5")),
                     "ridge_x2v_top1_across": rnd(r["ridge"]["across"]["x2v_top1"]),
                     "contact_auc": rnd(r["probes"]["contact_auc_mean"]), "force_r2": rnd(r["probes"]["force_r2"]),
                     **{f"hidden_r2_{t}": v for t, v in hid.items()}})
    return rows


def figure(embeddings: dict[str, np.ndarray], data, rows: np.ndarray, pad_force: np.ndarray, path: Path,
           seed: int = 0) -> Path:
    """t-SNE of each encoder's held-out z_x: top row coloured by task, bottom by contact."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    names = list(embeddings)
    fig, axes = plt.subplots(2, len(names), figsize=(3.0 * len(names), 6.0), squeeze=False)
    task = data.task_index[rows]
    contact = (pad_force[rows] > CONTACT_N).sum(1)
    for j, name in enumerate(names):
        y = tsne(embeddings[name], seed=seed)
        for t in np.unique(task):
            m = task == t
            axes[0, j].scatter(y[m, 0], y[m, 1], s=4, label=data.tasks.get(int(t), str(t)))
        sc = axes[1, j].scatter(y[:, 0], y[:, 1], s=4, c=contact, cmap="viridis", vmin=0, vmax=5)
        axes[0, j].set_title(name)
        for a in axes[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    axes[0, 0].legend(fontsize=7, markerscale=3, loc="best")
    axes[0, 0].set_ylabel("task")
    axes[1, 0].set_ylabel("fingers in contact")
    fig.colorbar(sc, ax=axes[1, -1], fraction=0.05)
    fig.suptitle("t-SNE of held-out touch embeddings z_x")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
