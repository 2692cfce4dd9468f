"""Behavioural cloning of one expert (Phase 1 of the hybrid strategy, paper Sec. IV-C).

Minimises the NLL of the demonstrator's continuous actions under the policy's Gaussian plus the
class-weighted cross-entropy of its discrete ones (the lift's lower / hold / raise, the clamp's
level; Adam, lr 1e-3, 50 epochs by default). Validation frames come from held-out source
trajectories, so no frame of a validation trajectory is ever trained on. The policy is judged by the
error of its mode on the validation frames: the continuous actions' MSE against the best constant
predictor (the training actions' mean), since the NLL alone rewards a shrinking std as much as a
better mean, and each discrete action's balanced accuracy; the best epoch minimises their sum
(``val_score``). Only the actions the expert owns are cloned (``policy.OWNED_ACTIONS``: the
Navigation expert drives v and omega; the lift and clamp hold).

Writes to ``OUT``: ``best/`` (lowest ``val_score``) and ``last/`` checkpoints,
``metrics.csv`` (one row per epoch), ``curves.png``, ``config.json`` (the resolved config, the data
and provenance) and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hmer_data.keys import ACTION, ACTION_NAMES
from hmer_data.policies.policy import POLICY_KINDS, ExpertPolicy, policy_config
from hmer_data.progress import progress
from hmer_data.provenance import provenance, refuse_nonempty
from hmer_data.train.data import BCData, BCDataError, batches, load_bc_data


@dataclass
class BCConfig:
    """Train one expert by behavioural cloning on an hmer-collect run."""

    dataset: Path
    """Run folder of hmer-collect (holding nav/, pick/, place/, full/), or one dataset folder."""
    expert: str
    """nav, pick or place (their phase datasets), or flat (the monolithic policy, on full; needs images)."""
    out: Path
    """Output folder; refused if it exists and is not empty, unless --force."""
    epochs: int = 50
    lr: float = 1e-3
    batch_size: int = 256
    val_fraction: float = 0.1
    """Share of source trajectories held out for validation."""
    seed: int = 0
    log_std_min: float = -2.0
    """Floor of the Gaussian's log-std (keeps exploration for PPO later)."""
    log_std_init: float = -0.5
    include_recovery: bool | None = None
    """Also learn the planner's recovery motions (default: only for flat, which has no planner)."""
    max_trajectories: int | None = None
    """Use only the first N source trajectories (quick runs)."""
    image_cache_gb: float = 8.0
    """Decode all images up front when they fit in this much memory; else decode batch by batch."""
    threads: int = 1
    """Torch CPU threads (0: torch's default). One by default: on a small shared machine torch's own
    threads spin against every other process (50x slower in one measurement on 2 cores)."""
    device: str = "auto"
    """auto (cuda if available), cpu or cuda."""
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.expert not in POLICY_KINDS:
            raise BCDataError(f"--expert must be one of {', '.join(POLICY_KINDS)}, got {self.expert!r}")
        if self.epochs <= 0 or self.batch_size <= 0 or self.lr <= 0:
            raise BCDataError("--epochs, --batch-size and --lr must be positive")
        if not 0.0 <= self.val_fraction < 1.0:
            raise BCDataError("--val-fraction must be in [0, 1)")


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def class_weights(policy: ExpertPolicy, actions: np.ndarray, power: float = 0.5) -> list[torch.Tensor]:
    """Per-class weights of each discrete action's cross-entropy, ``(n / (K n_c)) ** power``.

    The lift's "lower" and "raise" and the clamp's change of level are a few frames an episode: at
    power 0.5 they are weighted up without letting a handful of frames dominate.
    """
    out = []
    for name, values in policy.discrete:
        col = actions[:, ACTION_NAMES.index(name)]
        k = np.abs(col[:, None] - np.asarray(values)[None]).argmin(1)
        n_c = np.bincount(k, minlength=len(values)).astype(np.float64)
        w = np.where(n_c > 0, (len(k) / (len(values) * np.maximum(n_c, 1.0))) ** power, 0.0)
        out.append(torch.tensor(w, dtype=torch.float32))
    return out


def bc_loss(policy: ExpertPolicy, batch: dict[str, torch.Tensor], weights: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian NLL of the continuous actions plus weighted cross-entropy of the discrete ones; and the mode's MSE."""
    dist, _ = policy.distribution(batch)
    a = batch[ACTION]
    g, parts = dist.log_prob_parts(a)
    loss = -g.mean()
    for lp, k, w in zip(parts, dist.classes(a), weights, strict=True):
        loss = loss - (w.to(lp.device)[k] * lp).mean()
    mse = ((dist.normal.mean.detach() - policy.continuous_part(a)) ** 2).mean() if policy.continuous else torch.zeros(())
    return loss, mse


@torch.no_grad()
def evaluate(
    policy: ExpertPolicy, data: BCData, idx: np.ndarray, batch_size: int, device: torch.device, const: np.ndarray
) -> dict[str, float]:
    """Validation NLL and the mode's error.

    The continuous actions' MSE (all, per dimension, and the constant predictor's); each discrete
    action's accuracy and balanced accuracy (mean per-class recall).
    """
    if len(idx) == 0:
        return {}
    policy.eval()
    nll = 0.0
    names = policy.continuous
    se = np.zeros(len(names))
    se_const = np.zeros(len(names))
    confusion = [np.zeros((len(v), len(v))) for _, v in policy.discrete]
    for b in batches(data, idx, batch_size * 4, None):
        b = {k: v.to(device) for k, v in b.items()}
        a = b[ACTION]
        dist, _ = policy.distribution(b)
        nll += float(-dist.log_prob(a).sum())
        cont = policy.continuous_part(a)
        se += ((dist.normal.mean - cont) ** 2).sum(0).cpu().numpy()
        se_const += ((cont.cpu().numpy() - const) ** 2).sum(0)
        for m, cat, k in zip(confusion, dist.cats, dist.classes(a), strict=True):
            np.add.at(m, (k.cpu().numpy(), cat.logits.argmax(-1).cpu().numpy()), 1)
    n = len(idx)
    out = {
        "val_nll": nll / n,
        "val_mse": float(se.sum() / (n * max(1, len(names)))),
        "val_mse_const": float(se_const.sum() / (n * max(1, len(names)))),
    }
    for i, name in enumerate(names):
        out[f"val_mse_{name}"] = float(se[i] / n)
    errors = []
    for (name, _), m in zip(policy.discrete, confusion, strict=True):
        seen = m.sum(1) > 0
        recall = np.diag(m)[seen] / m.sum(1)[seen]
        out[f"val_acc_{name}"] = float(np.trace(m) / m.sum())
        out[f"val_bacc_{name}"] = float(recall.mean())
        errors.append(1.0 - out[f"val_bacc_{name}"])
    # One number to pick the best epoch by: the continuous error plus the discrete heads' mean miss rate.
    out["val_score"] = out["val_mse"] + (float(np.mean(errors)) if errors else 0.0)
    return out


def plot_curves(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    a1.plot(ep, [r["train_nll"] for r in rows], label="train")
    if "val_nll" in rows[0]:
        a1.plot(ep, [r["val_nll"] for r in rows], label="validation")
    a1.set_xlabel("epoch")
    a1.set_ylabel("NLL of expert actions")
    a1.legend()
    a2.plot(ep, [r["train_mse"] for r in rows], label="train")
    if "val_mse" in rows[0]:
        a2.plot(ep, [r["val_mse"] for r in rows], label="validation")
        a2.axhline(rows[0]["val_mse_const"], color="grey", ls="--", label="constant predictor (val)")
    a2.set_yscale("log")
    a2.set_xlabel("epoch")
    a2.set_ylabel("mean-action MSE")
    a2.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def train(cfg: BCConfig) -> dict[str, Any]:
    """Run BC; returns the summary (also written to ``OUT/summary.json``)."""
    out = Path(cfg.out)
    refuse_nonempty(out, cfg.force)
    t_load = time.perf_counter()
    data = load_bc_data(cfg.dataset, cfg.expert, cfg.include_recovery, cfg.image_cache_gb, cfg.max_trajectories)
    t_load = time.perf_counter() - t_load
    train_idx, val_idx = data.split(cfg.val_fraction, cfg.seed)
    out.mkdir(parents=True, exist_ok=True)

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = _device(cfg.device)
    policy = ExpertPolicy(policy_config(cfg.expert, log_std_min=cfg.log_std_min, log_std_init=cfg.log_std_init))
    policy.set_normalisation(data.stats)
    policy.to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    const = policy.continuous_part(torch.from_numpy(data.actions[train_idx])).mean(0).numpy()
    weights = class_weights(policy, data.actions[train_idx])

    data_info = {
        "dataset": str(data.source),
        "frames": len(data),
        "train_frames": len(train_idx),
        "val_frames": len(val_idx),
        "trajectories": int(len(np.unique(data.trajectory))),
        "val_trajectories": sorted(int(t) for t in np.unique(data.trajectory[val_idx])),
        "dropped_frames": data.dropped,
        "images_decoded_up_front": data.images_decoded,
        "load_s": round(t_load, 2),
    }
    prov = provenance({"bc": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}, "data": data_info})
    (out / "config.json").write_text(json.dumps({"config": asdict(cfg), "data": data_info, "provenance": prov}, indent=2, default=str))

    rng = np.random.default_rng(cfg.seed)
    rows: list[dict[str, Any]] = []
    best = math.inf
    steps_per_epoch = math.ceil(len(train_idx) / cfg.batch_size)
    bar = progress(cfg.epochs * steps_per_epoch, desc=f"bc {cfg.expert}", unit="batch", disable=not cfg.progress)
    t0 = time.perf_counter()
    with (out / "metrics.csv").open("w", newline="") as fh:
        writer = None
        for epoch in range(1, cfg.epochs + 1):
            policy.train()
            te = time.perf_counter()
            tot_nll = tot_se = 0.0
            n = 0
            for b in batches(data, train_idx, cfg.batch_size, rng):
                b = {k: v.to(device, non_blocking=True) for k, v in b.items()}
                loss, mse = bc_loss(policy, b, weights)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                m = len(b[ACTION])
                tot_nll += float(loss.detach()) * m
                tot_se += float(mse) * m
                n += m
                bar.update(1)
            row: dict[str, Any] = {
                "epoch": epoch,
                "train_nll": tot_nll / n,
                "train_mse": tot_se / n,
                "epoch_s": time.perf_counter() - te,
                "samples_per_s": n / (time.perf_counter() - te),
            }
            row.update(evaluate(policy, data, val_idx, cfg.batch_size, device, const))
            row["log_std_mean"] = float(policy.log_std.detach().mean())
            if writer is None:
                writer = csv.DictWriter(fh, fieldnames=list(row))
                writer.writeheader()
            writer.writerow(row)
            fh.flush()
            rows.append(row)
            score = row.get("val_score", row["train_mse"])
            if score < best:
                best = score
                policy.save(out / "best", prov | {"epoch": epoch, "metrics": row})
            bar.set_postfix(nll=f"{row['train_nll']:.2f}", val_mse=f"{row.get('val_mse', float('nan')):.4f}")
    bar.close()
    policy.save(out / "last", prov | {"epoch": cfg.epochs, "metrics": rows[-1]})
    plot_curves(rows, out / "curves.png", f"BC {cfg.expert}: {len(train_idx)} train / {len(val_idx)} val frames")
    best_row = min(rows, key=lambda r: r.get("val_score", r["train_mse"]))
    summary = {
        "expert": cfg.expert,
        "epochs": cfg.epochs,
        "train_s": round(time.perf_counter() - t0, 1),
        "seconds_per_epoch": round((time.perf_counter() - t0) / cfg.epochs, 2),
        **data_info,
        "best_epoch": best_row["epoch"],
        "best": best_row,
        "last": rows[-1],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary
