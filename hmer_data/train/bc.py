"""Behavioural cloning of one expert (Phase 1 of the hybrid strategy, paper Sec. IV-C).

Minimises the NLL of the demonstrator's continuous actions under the policy's Gaussian (for binned
policies: the cross-entropy of the action's bin plus that bin's Gaussian, with the bins fitted to
the training actions by k-means first) plus the
class-weighted cross-entropy of its discrete ones (the lift's lower / hold / raise, the clamp's
level) and, for nav and pick, of its manoeuvre (the dataset's ``manoeuvre`` column; each
manoeuvre's action head learns on the frames where the demonstrator chose that manoeuvre). Adam,
lr 1e-3 with a cosine decay, 50 epochs by default, or fewer where 50 would pass more than
``SAMPLE_BUDGET`` training samples (``default_epochs``). Validation frames come from held-out source
trajectories, so no frame of a validation trajectory is ever trained on. The policy is judged by the
error of its mode on the validation frames: the continuous actions' MSE against the best constant
predictor (the training actions' mean), since the NLL alone rewards a shrinking std as much as a
better mean, and each discrete head's balanced accuracy; the best epoch minimises their sum
(``val_score``). The manoeuvre's balanced accuracy is also reported on the frames where the
demonstrator's manoeuvre changes (``val_bacc_manoeuvre_change``): a head that copies its
previous-manoeuvre input scores high overall and low there (the copycat failure of history
inputs). The mode's error is that of the manoeuvre the policy predicts, as it would act. Only the actions the expert owns are cloned (``policy.OWNED_ACTIONS``: the
Navigation expert drives v and omega; the lift and clamp hold).

Writes to ``OUT``: ``best/`` (lowest ``val_score``) and ``last/`` checkpoints, ``deployed/`` (a
copy of the one ``--deploy`` names, last by default: what ``--checkpoints`` loaders use),
``metrics.csv`` (one row per epoch), ``curves.png``, ``config.json`` (the resolved config, the data
and provenance) and ``summary.json``; after every epoch, and every ``--save-minutes`` within one,
``resume.pt`` (weights, optimiser, random state, the rows so far, the place in the epoch), from
which ``--resume`` continues exactly as an uninterrupted run would.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from hmer_data.keys import ACTION, ACTION_NAMES, MANOEUVRE, OBS_PREV_MANOEUVRE
from hmer_data.policies.bins import kmeans
from hmer_data.policies.policy import POLICY_KINDS, ExpertPolicy, policy_config, resolve_device
from hmer_data.progress import progress
from hmer_data.provenance import changed_settings, provenance, refuse_nonempty
from hmer_data.tables import append_csv, write_csv
from hmer_data.train.augment import GAP_SHARE, OTHER_PREVIOUS_SHARE, SPEED_SHARE, with_other_gap, with_other_previous, with_other_speed
from hmer_data.train.data import BCData, BCDataError, batches, load_bc_data

# hmer-train-bc's default change weight per kind. The navigator's (with its other-previous copies):
# its waits began about 0.2 m past the demonstrator's stop distance instead of 0.4 m, and HBC on 100
# tuning scenarios rose from 84% to 88%, the rule (1 or 10) fixed before either figure
# (docs/results.md, v8). The picker's is not measured.
CHANGE_WEIGHT = {"nav": 10.0, "pick": 1.0}

EPOCHS = 50
SAMPLE_BUDGET = 10_000_000
"""The most training samples (frames seen, copies included) the default epochs pass. The recipes were
tuned on 100 demonstrations (the navigator's 50 epochs: 4.5M samples); on 1,000 the same 50 epochs
would be 47M samples, about 6 h a run on one core, with ten times the data to fit. The cap, about
twice the tuned run's steps, was fixed before any run trained under it; 100 demonstrations (every
expert) and 1,000 (pick, place) keep their 50 epochs."""


def default_epochs(train_samples: int) -> int:
    """hmer-train-bc's default --epochs for a run of ``train_samples`` per epoch: EPOCHS, capped by SAMPLE_BUDGET."""
    return max(1, min(EPOCHS, math.ceil(SAMPLE_BUDGET / max(1, train_samples))))


@dataclass
class BCConfig:
    """Train one expert by behavioural cloning on an hmer-collect run."""

    dataset: tuple[Path, ...]
    """Run folders of hmer-collect (holding nav/, pick/, place/, full/) or dataset folders; several
    (``--dataset A B C``, e.g. a collection and hmer-dagger's rounds) are trained on together."""
    expert: str
    """nav, pick or place (their phase datasets), or flat (the monolithic policy, on full; needs images)."""
    out: Path
    """Output folder; refused if it exists and is not empty, unless --force."""
    epochs: int | None = None
    """Default: 50, or as many as pass ``SAMPLE_BUDGET`` (10M) training samples where 50 would pass
    more (1,000 trajectories of nav: 11); the resolved number is saved in config.json."""
    steps: int | None = None
    """Instead of --epochs: exactly this many gradient steps (batches), in as many epochs as they
    need, the last one cut short, with the cosine decay spread over the steps (each batch its own
    rate). For comparisons at equal compute, such as BC on 1,000 trajectories against 10,000."""
    lr: float = 1e-3
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    """``cosine`` decays the learning rate from --lr to 0 over --epochs (set at each epoch's start),
    so the last epochs settle instead of jittering at the full rate, and the last epoch is a
    checkpoint worth deploying (--deploy last); ``constant`` keeps --lr throughout."""
    deploy: Literal["last", "val"] = "last"
    """Which checkpoint the loaders use (``deployed/``): ``last``, the final epoch, or ``val``, the
    epoch of lowest validation score (``best/``). Fixed before training, never chosen on results. The
    validation error of one-step predictions does not rank closed-loop policies: on a second
    collection of 100 demonstrations the navigator of lowest ``val_score`` was epoch 2 of 50, and its
    HBC ran at 15% on tuning scenarios where the last epoch's reached 77% (docs/results.md)."""
    batch_size: int = 256
    val_fraction: float = 0.1
    """Share of source trajectories held out for validation."""
    seed: int = 0
    log_std_min: float = -2.0
    """Floor of the Gaussian's log-std (keeps exploration for PPO later)."""
    log_std_init: float = -0.5
    action_bins: int | None = None
    """Bins of the continuous actions (0: one Gaussian); default: the kind's (``policies.config.PolicyConfig.action_bins``)."""
    vector_embed: int | None = None
    """Width of the MLP that embeds the low-dimensional inputs before they meet the scan or image
    features (0: concatenated raw); default: the kind's (``policies.config.VECTOR_EMBED``)."""
    init: Path | None = None
    """Start from this saved policy (its weights, normalisation and action bins) instead of a fresh one:
    hmer-dagger continues each round's experts from the previous round's."""
    other_previous_share: float | None = None
    """Nav and pick: add this share of the training frames again with another previous manoeuvre,
    labelled by the demonstrator (``train.augment``), so that the manoeuvre head cannot score by
    copying its previous-manoeuvre input. 0 adds none; validation frames are never copied. Default:
    the kind's (``train.augment.OTHER_PREVIOUS_SHARE``: nav 0.5, the others 0)."""
    speed_share: float | None = None
    """Nav: add this share of the training frames again at another forward speed (drawn uniformly
    up to the fastest training frame's), labelled by the demonstrator (``train.augment.with_other_speed``):
    the states past the stop distance at speed that a late wait leads to. Default: the kind's
    (``train.augment.SPEED_SHARE``: nav 0.5)."""
    gap_share: float | None = None
    """Nav: add this share of the training frames again with a moving obstacle ahead at another gap
    (drawn uniformly in [0, 4] m), labelled by the demonstrator (``train.augment.with_other_gap``):
    both sides of the wait's boundary at every speed the data holds. Default: the kind's
    (``train.augment.GAP_SHARE``: nav 0.25)."""
    change_weight: float | None = None
    """Nav and pick: weight of the manoeuvre's cross-entropy on the frames where the demonstrated
    manoeuvre differs from the previous one, relative to the others (keyframe weighting, against the
    copycat pull of the previous-manoeuvre input: the onset of a wait is a few hundred of 45,000
    frames). 1 weighs every frame alike. Default: the kind's (``CHANGE_WEIGHT``: nav 10, the others 1)."""
    include_recovery: bool | None = None
    """Also learn the planner's recovery motions (default: only for flat, which has no planner)."""
    max_trajectories: int | None = None
    """Use only the first N trajectories of each demonstration source (quick runs, small-data
    studies); hmer-dagger's round datasets are always used whole."""
    image_cache_gb: float = 8.0
    """Decode all images up front when they fit in this much memory; else decode batch by batch."""
    threads: int = 1
    """Torch CPU threads (0: torch's default). One by default: on a small shared machine torch's own
    threads spin against every other process (50x slower in one measurement on 2 cores)."""
    device: str = "auto"
    """auto (cuda if available), cpu or cuda."""
    force: bool = False
    resume: bool = False
    """Continue the run in --out from its last save (the same settings; --epochs may grow)."""
    save_minutes: float = 10.0
    """Minutes between saves of the state within an epoch (``resume.pt``), so that an interrupted
    epoch goes on from its last save rather than its start; 0 saves at epoch ends only."""
    progress: bool = True

    def _check_budget(self) -> None:
        if (self.epochs is not None and self.epochs <= 0) or self.batch_size <= 0 or self.lr <= 0:
            raise BCDataError("--epochs, --batch-size and --lr must be positive")
        if self.steps is not None and (self.steps <= 0 or (self.epochs is not None and not self.resume)):
            raise BCDataError("--steps must be positive, and given instead of --epochs (they are resolved from it)")
        if self.save_minutes < 0:
            raise BCDataError("--save-minutes must be >= 0")

    def __post_init__(self) -> None:
        if isinstance(self.dataset, (str, Path)):
            self.dataset = (Path(self.dataset),)
        self.dataset = tuple(Path(d) for d in self.dataset)
        if not self.dataset:
            raise BCDataError("--dataset: give one or more run or dataset folders")
        if self.expert not in POLICY_KINDS:
            raise BCDataError(f"--expert must be one of {', '.join(POLICY_KINDS)}, got {self.expert!r}")
        self._check_budget()
        if not 0.0 <= self.val_fraction < 1.0:
            raise BCDataError("--val-fraction must be in [0, 1)")
        if self.change_weight is None:
            self.change_weight = CHANGE_WEIGHT.get(self.expert, 1.0)
        if self.change_weight <= 0:
            raise BCDataError("--change-weight must be > 0")
        if self.speed_share is None:
            self.speed_share = SPEED_SHARE.get(self.expert, 0.0)
        if self.speed_share < 0:
            raise BCDataError("--speed-share must be >= 0")
        if self.gap_share is None:
            self.gap_share = GAP_SHARE.get(self.expert, 0.0)
        if self.gap_share < 0:
            raise BCDataError("--gap-share must be >= 0")
        if self.other_previous_share is None:
            self.other_previous_share = OTHER_PREVIOUS_SHARE.get(self.expert, 0.0)
        if self.other_previous_share < 0:
            raise BCDataError("--other-previous-share must be >= 0")


DEPLOYED = "deployed"  # the checkpoint loaders use (policies.learned.policy_dir): a copy of last/ or best/


def _publish(src: Path, dst: Path) -> None:
    """Copy the checkpoint ``src`` to ``dst`` whole or not at all (a copy beside it, then a rename)."""
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)


def _weights(k: np.ndarray, n_classes: int, power: float) -> torch.Tensor:
    n_c = np.bincount(k, minlength=n_classes).astype(np.float64)
    w = np.where(n_c > 0, (len(k) / (n_classes * np.maximum(n_c, 1.0))) ** power, 0.0)
    return torch.tensor(w, dtype=torch.float32)


def class_weights(policy: ExpertPolicy, actions: np.ndarray, power: float = 0.5) -> list[torch.Tensor]:
    """Per-class weights of each discrete action's cross-entropy, ``(n / (K n_c)) ** power``.

    The lift's "lower" and "raise" and the clamp's change of level are a few frames an episode: at
    power 0.5 they are weighted up without letting a handful of frames dominate.
    """
    out = []
    for name, values in policy.discrete:
        col = actions[:, ACTION_NAMES.index(name)]
        k = np.abs(col[:, None] - np.asarray(values)[None]).argmin(1)
        out.append(_weights(k, len(values), power))
    return out


def manoeuvre_weights(policy: ExpertPolicy, manoeuvres: np.ndarray | None, power: float = 0.5) -> torch.Tensor | None:
    """Per-class weights of the manoeuvre's cross-entropy, as ``class_weights`` (a creep or a seat is rare)."""
    if not policy.manoeuvres or manoeuvres is None:
        return None
    return _weights(manoeuvres, len(policy.manoeuvres), power)


def bc_loss(
    policy: ExpertPolicy,
    batch: dict[str, torch.Tensor],
    weights: list[torch.Tensor],
    manoeuvre_w: torch.Tensor | None = None,
    change_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The BC loss of a batch and the mode's MSE.

    Gaussian NLL of the continuous actions plus the weighted cross-entropy of the discrete ones and
    of the manoeuvre (``change_weight`` times more where the manoeuvre changes from the previous
    one); the action heads are fitted under the demonstrated manoeuvre.
    """
    dist, _ = policy.distribution(batch)
    a, k_man = batch[ACTION], batch.get(MANOEUVRE)
    g, parts, man = dist.fit_log_prob_parts(a, k_man)
    loss = -g.mean()
    for lp, k, w in zip(parts, dist.classes(a), weights, strict=True):
        loss = loss - (w.to(lp.device)[k] * lp).mean()
    if man is not None:
        k = k_man.long().reshape(-1)
        w = manoeuvre_w.to(man.device)[k] if manoeuvre_w is not None else torch.ones_like(man)
        if change_weight != 1.0:
            changed = batch[OBS_PREV_MANOEUVRE].argmax(-1).reshape(-1) != k
            w = torch.where(changed, w * change_weight, w)
        loss = loss - (w * man).mean()
    mse = ((dist.cont_mode(k_man).detach() - policy.continuous_part(a)) ** 2).mean() if policy.continuous else torch.zeros(())
    return loss, mse


def _balanced(m: np.ndarray) -> float:
    """Mean per-class recall of a confusion matrix (rows: truth), over the classes that occur."""
    seen = m.sum(1) > 0
    return float((np.diag(m)[seen] / m.sum(1)[seen]).mean()) if seen.any() else math.nan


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
    n_man = len(policy.manoeuvres)
    man_all, man_change = np.zeros((n_man, n_man)), np.zeros((n_man, n_man))
    for b in batches(data, idx, batch_size * 4, None):
        b = {k: v.to(device) for k, v in b.items()}
        a, k_man = b[ACTION], b.get(MANOEUVRE)
        dist, _ = policy.distribution(b)
        nll += float(-dist.log_prob(a, k_man).sum())
        cont = policy.continuous_part(a)
        # The mode as the policy would act: under the manoeuvre it predicts.
        se += ((dist.cont_mode() - cont) ** 2).sum(0).cpu().numpy()
        se_const += ((cont.cpu().numpy() - const) ** 2).sum(0)
        for m, logits, k in zip(confusion, dist.discrete_logits(), dist.classes(a), strict=True):
            np.add.at(m, (k.cpu().numpy(), logits.argmax(-1).cpu().numpy()), 1)
        if n_man:
            truth = k_man.reshape(-1).cpu().numpy()
            pred = dist.manoeuvre.logits.argmax(-1).cpu().numpy()
            change = truth != b[OBS_PREV_MANOEUVRE].argmax(-1).cpu().numpy()
            np.add.at(man_all, (truth, pred), 1)
            np.add.at(man_change, (truth[change], pred[change]), 1)
    n = len(idx)
    out = {
        "val_nll": nll / n,
        "val_mse": float(se.sum() / (n * max(1, len(names)))),
        "val_mse_const": float(se_const.sum() / (n * max(1, len(names)))),
    }
    for i, name in enumerate(names):
        out[f"val_mse_{name}"] = float(se[i] / n)
    errors = []
    heads = [(name, m) for (name, _), m in zip(policy.discrete, confusion, strict=True)] + ([(MANOEUVRE, man_all)] if n_man else [])
    for name, m in heads:
        out[f"val_acc_{name}"] = float(np.trace(m) / m.sum())
        out[f"val_bacc_{name}"] = _balanced(m)
        errors.append(1.0 - out[f"val_bacc_{name}"])
    if n_man:
        out["val_change_frames"] = int(man_change.sum())
        out["val_acc_manoeuvre_change"] = float(np.trace(man_change) / man_change.sum()) if man_change.sum() else math.nan
        out["val_bacc_manoeuvre_change"] = _balanced(man_change)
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


# Settings a resumed run may change: they do not alter what it computes.
PREDATES = {"speed_share": 0.0, "gap_share": 0.0}
"""What a run saved before an option existed ran with (``provenance.changed_settings``)."""
RESUMABLE_CHANGES = ("epochs", "resume", "force", "progress", "threads", "device", "image_cache_gb", "deploy", "save_minutes")
RESUME_FILE = "resume.pt"


def _check_resumable(out: Path, cfg: BCConfig) -> dict[str, Any]:
    """The saved training state of ``out``, after checking that ``cfg`` continues the same run."""
    state_file, cfg_file = out / RESUME_FILE, out / "config.json"
    if not state_file.is_file() or not cfg_file.is_file():
        raise BCDataError(f"--resume: {out} holds no {RESUME_FILE} and config.json of an hmer-train-bc run")
    try:
        before = json.loads(cfg_file.read_text())["config"]
        if not isinstance(before, dict):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        raise BCDataError(f"--resume: {cfg_file} is not the config.json of an hmer-train-bc run") from None
    if cfg.epochs is None:  # the default resolves as it did when the run started (the data are checked below)
        cfg.epochs = before.get("epochs")
    diff = changed_settings(before, cfg, RESUMABLE_CHANGES, PREDATES)
    if cfg.lr_schedule != "constant" and before.get("epochs") != cfg.epochs:
        diff.append("epochs (the --lr-schedule depends on them)")
    if diff:
        raise BCDataError(f"--resume with settings that differ from the run in {out}: {', '.join(diff)}")
    try:
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        if not isinstance(state, dict) or "epoch" not in state:
            raise TypeError
    except Exception:  # torch raises several kinds on a truncated or foreign file
        raise BCDataError(f"--resume: {state_file} is not a training state of hmer-train-bc (truncated or foreign)") from None
    if state["epoch"] > cfg.epochs:
        raise BCDataError(f"--resume: {out} has already trained {state['epoch']} epochs, more than --epochs {cfg.epochs}")
    return state


def lr_at(cfg: BCConfig, epoch: int) -> float:
    """The learning rate of epoch ``epoch`` (1-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "cosine":
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * (epoch - 1) / cfg.epochs))
    return cfg.lr


def lr_at_step(cfg: BCConfig, step: int) -> float:
    """With --steps: the learning rate of gradient step ``step`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "cosine":
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * step / cfg.steps))
    return cfg.lr


def _train_epoch(
    cfg: BCConfig, policy: ExpertPolicy, opt, batch_iter, device, step: int, total_steps: int, bar, weights, manoeuvre_w, sums, save
):
    """One epoch's gradient steps (fewer where ``total_steps`` ends it); returns the sums and the steps so far.

    ``sums`` are the summed NLL and squared error and the samples so far (zeros, or those of a save
    within the epoch); ``save(step, sums)`` is called every ``cfg.save_minutes``.
    """
    policy.train()
    tot_nll, tot_se, n = sums
    last_save = time.monotonic()
    for b in batch_iter:
        if step >= total_steps:
            break
        if cfg.steps is not None:
            for g in opt.param_groups:
                g["lr"] = lr_at_step(cfg, step)
        b = {k: v.to(device, non_blocking=True) for k, v in b.items()}
        loss, mse = bc_loss(policy, b, weights, manoeuvre_w, cfg.change_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        m = len(b[ACTION])
        tot_nll += float(loss.detach()) * m
        tot_se += float(mse) * m
        n += m
        bar.update(1)
        if cfg.save_minutes > 0 and time.monotonic() - last_save >= 60 * cfg.save_minutes and step < total_steps:
            save(step, (tot_nll, tot_se, n))
            last_save = time.monotonic()
    return tot_nll, tot_se, n, step


def _save_state(out: Path, state: dict[str, Any]) -> None:
    tmp = out / (RESUME_FILE + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, out / RESUME_FILE)


def _training_data(cfg: BCConfig) -> tuple[BCData, np.ndarray, np.ndarray]:
    """The data with its copies, the train and validation frames; resolves the default --epochs from them."""
    data = load_bc_data(cfg.dataset, cfg.expert, cfg.include_recovery, cfg.image_cache_gb, cfg.max_trajectories)
    train_idx, val_idx = data.split(cfg.val_fraction, cfg.seed)
    data, train_idx = with_other_previous(data, train_idx, cfg.other_previous_share, cfg.seed)
    data, train_idx = with_other_speed(data, train_idx, cfg.speed_share, cfg.seed)
    data, train_idx = with_other_gap(data, train_idx, cfg.gap_share, cfg.seed)
    if cfg.steps is not None:
        cfg.epochs = math.ceil(cfg.steps / math.ceil(len(train_idx) / cfg.batch_size))
    elif cfg.epochs is None:
        cfg.epochs = default_epochs(len(train_idx))
    return data, train_idx, val_idx


def train(cfg: BCConfig, extra_provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run BC; returns the summary (also written to ``OUT/summary.json``).

    ``extra_provenance`` is added to the provenance saved with the config and every checkpoint.
    """
    out = Path(cfg.out)
    state = _check_resumable(out, cfg) if cfg.resume else None
    if state is None:
        refuse_nonempty(out, cfg.force)
    t_load = time.perf_counter()
    data, train_idx, val_idx = _training_data(cfg)
    t_load = time.perf_counter() - t_load
    out.mkdir(parents=True, exist_ok=True)

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    if cfg.init is not None:
        policy = ExpertPolicy.load(cfg.init)
        if policy.kind != cfg.expert:
            raise BCDataError(f"--init {cfg.init} holds a {policy.kind} policy, not {cfg.expert}")
    else:
        policy = ExpertPolicy(
            policy_config(
                cfg.expert,
                log_std_min=cfg.log_std_min,
                log_std_init=cfg.log_std_init,
                action_bins=cfg.action_bins,
                vector_embed=cfg.vector_embed,
            )
        )
        policy.set_normalisation(data.stats)
        if policy.n_bins:
            cont = policy.continuous_part(torch.from_numpy(data.actions[train_idx])).numpy()
            policy.set_action_bins(kmeans(cont, policy.n_bins, cfg.seed))
    policy.to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    const = policy.continuous_part(torch.from_numpy(data.actions[train_idx])).mean(0).numpy()
    weights = class_weights(policy, data.actions[train_idx])
    manoeuvre_w = manoeuvre_weights(policy, None if data.manoeuvres is None else data.manoeuvres[train_idx])

    data_info = {
        "dataset": [str(d) for d in cfg.dataset],
        "frames": len(data),
        "train_frames": len(train_idx),
        "val_frames": len(val_idx),
        "trajectories": int(len(np.unique(data.trajectory))),
        "val_trajectories": sorted(int(t) for t in np.unique(data.trajectory[val_idx])),
        "dropped_frames": data.dropped,
        "added_frames": data.added,
        "images_decoded_up_front": data.images_decoded,
        "load_s": round(t_load, 2),
    }
    prov = provenance({"bc": json.loads(json.dumps(asdict(cfg), default=str)), "data": data_info, **(extra_provenance or {})})
    (out / "config.json").write_text(json.dumps({"config": asdict(cfg), "data": data_info, "provenance": prov}, indent=2, default=str))

    rng = np.random.default_rng(cfg.seed)
    rows: list[dict[str, Any]] = []
    best = math.inf
    first = 1
    if state is not None:
        policy.load_state_dict(state["policy"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        if state.get("frames") != (len(train_idx), len(val_idx)):
            raise BCDataError(
                f"--resume: the data changed since {out} was started "
                f"({state.get('frames')} train/val frames then, {(len(train_idx), len(val_idx))} now)"
            )
        rows, best, first = list(state["rows"]), float(state["best"]), int(state["epoch"]) + 1
    partial = state.get("partial") if state is not None else None  # an epoch saved part way
    steps_per_epoch = math.ceil(len(train_idx) / cfg.batch_size)
    total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * steps_per_epoch
    step = (first - 1) * steps_per_epoch  # gradient steps taken; epochs before the last are whole
    bar = progress(total_steps, desc=f"bc {cfg.expert}", unit="batch", disable=not cfg.progress)
    bar.update(step + (partial["steps"] if partial else 0))
    t0 = time.perf_counter() - sum(r["epoch_s"] for r in rows) - (partial["epoch_s"] if partial else 0.0)

    def state_now(epoch_done: int, partial_now: dict[str, Any] | None) -> dict[str, Any]:
        return {
            "epoch": epoch_done,
            "policy": policy.state_dict(),
            "optimizer": opt.state_dict(),
            "rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "rows": rows,
            "best": best,
            "frames": (len(train_idx), len(val_idx)),
            "partial": partial_now,
        }

    metrics_csv = out / "metrics.csv"
    if rows:  # a resumed run: its epochs so far, whole
        write_csv(metrics_csv, rows)
    else:
        metrics_csv.unlink(missing_ok=True)
    for epoch in range(first, cfg.epochs + 1):
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, epoch)
        # The order of an epoch is drawn from the generator's state at its start: a save within the
        # epoch keeps that state, so a resumed epoch draws the same order and skips what it trained.
        epoch_start_rng = partial["epoch_rng"] if partial else rng.bit_generator.state
        rng.bit_generator.state = epoch_start_rng
        done, sums, before_s = (partial["steps"], partial["sums"], partial["epoch_s"]) if partial else (0, (0.0, 0.0, 0), 0.0)
        te = time.perf_counter() - before_s
        step += done

        def save(at: int, sums_now, epoch=epoch, start=step - done, te=te, epoch_rng=epoch_start_rng) -> None:
            part = {"epoch_rng": epoch_rng, "steps": at - start, "sums": sums_now, "epoch_s": time.perf_counter() - te}
            _save_state(out, state_now(epoch - 1, part))

        it = batches(data, train_idx, cfg.batch_size, rng, skip=done)
        tot_nll, tot_se, n, step = _train_epoch(cfg, policy, opt, it, device, step, total_steps, bar, weights, manoeuvre_w, sums, save)
        partial = None
        row: dict[str, Any] = {
            "epoch": epoch,
            "train_nll": tot_nll / n,
            "train_mse": tot_se / n,
            "epoch_s": time.perf_counter() - te,
            "samples_per_s": n / (time.perf_counter() - te),
        }
        row.update(evaluate(policy, data, val_idx, cfg.batch_size, device, const))
        row["log_std_mean"] = float(policy.log_std.detach().mean())
        append_csv(metrics_csv, row)
        rows.append(row)
        score = row.get("val_score", row["train_mse"])
        if score < best:
            best = score
            policy.save(out / "best", prov | {"epoch": epoch, "metrics": row})
        _save_state(out, state_now(epoch, None))
        bar.set_postfix(nll=f"{row['train_nll']:.2f}", val_mse=f"{row.get('val_mse', float('nan')):.4f}")
    bar.close()
    policy.save(out / "last", prov | {"epoch": cfg.epochs, "metrics": rows[-1]})
    plot_curves(rows, out / "curves.png", f"BC {cfg.expert}: {len(train_idx)} train / {len(val_idx)} val frames")
    best_row = min(rows, key=lambda r: r.get("val_score", r["train_mse"]))
    deployed_row = rows[-1] if cfg.deploy == "last" else best_row
    _publish(out / ("last" if cfg.deploy == "last" else "best"), out / DEPLOYED)
    summary = {
        "expert": cfg.expert,
        "epochs": cfg.epochs,
        "gradient_steps": step,
        "train_s": round(time.perf_counter() - t0, 1),
        "seconds_per_epoch": round((time.perf_counter() - t0) / cfg.epochs, 2),
        **data_info,
        "best_epoch": best_row["epoch"],
        "best": best_row,
        "last": rows[-1],
        "deploy": cfg.deploy,
        "deployed_epoch": deployed_row["epoch"],
        "deployed": deployed_row,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary
