"""The PPO update of one expert, and what a BC warm start needs around it.

The loss is PPO's clipped surrogate on the expert's joint log-probability (the Gaussian's plus each
discrete head's, ``HybridDistribution``), a value loss and an entropy bonus (paper Table I: clip 0.2,
value 0.5, entropy 0.01). Around it, the choices that BC-then-RL work found necessary so that the
first updates do not wreck a policy that already works:

- **critic warm-up**: for the first updates only the critic head learns (the actor's learning rate
  is 0 and its loss is not applied), because advantages from a random critic are noise that the
  actor would follow;
- **actor learning-rate ramp** from 0 to ``lr`` over ``actor_ramp_updates`` after the warm-up;
- **the critic learns on detached features** when warm-started (``value_grad_to_encoder=False``):
  the encoder is shared with the actor, and value gradients through it move the BC actor's features;
- **target KL**: an update stops its epochs once the approximate KL to the rollout policy exceeds
  ``target_kl``; **gradient clipping** at ``max_grad_norm``;
- observation normalisation stays at BC's statistics (buffers, never trained) and the initial std is
  small (``init_std``), never 1: noise that BC's precise experts never met fails them (``PPOConfig``).

With ``learn`` "decisions" the surrogate, the entropy bonus and the target-KL stop cover the discrete
choices alone (``PPOConfig.learn``); the anchor still covers the whole decision. With
"decision-heads" only the actor's output rows of those choices learn, so the continuous actions
stay BC's exactly.

Rewards are scaled per expert by the running std of its discounted return (no mean shift, which
would change what an episode's end is worth): :class:`ReturnScaler`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from hmer_data.policies.distributions import kl_from
from hmer_data.policies.policy import ExpertPolicy, PolicyEvaluation


@dataclass
class PPOConfig:
    """PPO hyper-parameters (paper Table I) and the warm-start safeguards."""

    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    lr: float = 1e-4
    actor_lr: float | None = 1e-5
    """The actor's learning rate (None: ``lr``; the critic always learns at ``lr``). A tenth of
    Table I's for a warm start, because its std is small (``init_std``): the KL of a shift d of a
    Gaussian's mean is d^2 / (2 std^2), so at std 0.01 a shift of 0.002 is already the target KL.
    At ``lr`` the first minibatch steps of an update passed it and the target-KL stop ended most
    updates inside their first epoch (the navigator's in 13 of 15 steady-state updates of a
    full-task run, the placer's in all 65 of a place sub-task run): PPO took one or two noisy Adam
    steps per update, and the placer's precision wandered (1.1 then 2.0 cm on the place sub-task,
    1.2-2.6 cm over four full-task runs). At 1e-5 no update stopped inside its first epoch and most ran
    all 10 (docs/results.md, "Why it moves at random"). From scratch: ``lr``."""
    epochs: int = 10
    """Passes over each update's transitions."""
    minibatch_size: int = 256
    max_grad_norm: float = 0.5
    target_kl: float | None = 0.02
    """Stop an update's epochs when the approximate KL to the rollout policy exceeds this (None: never)."""
    critic_warmup_updates: int = 5
    """Updates at the start in which only the critic learns (0 from scratch)."""
    actor_ramp_updates: int = 10
    """Updates over which the actor's learning rate ramps from 0 to lr, after the warm-up."""
    value_grad_to_encoder: bool = False
    """Let the value loss train the shared encoder (from scratch yes; warm-started no, see the module doc)."""
    normalize_advantages: bool = True
    init_std: float | None = 0.01
    """Std of the continuous actions at a warm start (None: the checkpoint's own). BC's std sits at
    its floor (0.135), far above BC's error (RMS of the mode 0.0035-0.04); sampled at it, the BC
    placer succeeded in 6 of 16 episodes against 100% by its mode (0.05: 10 of 14; 0.02: 13 of 14).
    At 0.01 sampled episodes on the full task succeed as often as BC's mode; without the KL anchor
    the modes still drift (docs/results.md, "PPO fine-tuning")."""
    train_encoder: bool = True
    """Train the encoder (scan/image CNN, vector MLP) with the heads. False: only the actor and
    critic heads and the std learn; the rollout keeps each decision's encoder features, so an
    update never runs the encoder (the picker's image CNN is most of a CPU update). Forced True
    from scratch."""
    min_std: float = 0.005
    """Floor of the std during PPO (the policy's ``log_std_min``)."""
    learn: Literal["all", "decisions", "decision-heads"] = "all"
    """What the PPO ratio covers. all: the whole decision, its continuous actions sampled at
    ``init_std`` and its discrete choices. decisions: the discrete choices alone, the manoeuvre
    (nav, pick) and the discrete actions (lift, clamp); in the rollouts the continuous actions are
    their mean, and the KL anchor holds them where BC left them. Why: of the KL that the target-KL
    stop reads after an update at the defaults, more than 99% is the continuous part's and it does not
    grow with the epochs (a random walk at std 0.01 that the anchor bounds), while the manoeuvres'
    KL after ten epochs is 1e-5 to 6e-5: PPO at "all" hardly moves a decision (docs/results.md,
    "Which part of a decision PPO moves"). decision-heads: as decisions, and only the rows of the
    actor's last layer that give the discrete choices' logits learn (the encoder, the actor's hidden
    layers and the continuous outputs are BC's): under decisions the shared layers carried the
    discrete updates into the continuous means, which no term of the loss steers (the placer's KL
    from BC, nearly all of it continuous, rose from 0.02 to 0.2-0.3 within a few updates at actor lr
    1e-4 while its training return fell, docs/results.md). Warm starts only."""
    bc_kl_coef: float = 1.0
    """Weight of the KL from the starting (BC) policy to the current one on each update's states, an
    anchor against the drift measured without it (docs/results.md: 89.5% on 200 scenarios without,
    98.0-99.5% in four runs with 1.0 at actor lr 1e-4, whose placement spread over 1.2-2.6 cm, and
    99.0-99.5% with 1.1-1.7 cm in five at ``actor_lr`` 1e-5); 0: off. Warm starts only (0 from
    scratch)."""


def set_std(policy: ExpertPolicy, std: float | None, min_std: float) -> None:
    """Set the continuous actions' std (None: keep it) and its floor, in the policy and its saved config."""
    policy.update_config(log_std_min=math.log(min_std))
    if std is not None:
        with torch.no_grad():
            policy.log_std_param.fill_(math.log(std))


def param_groups(policy: ExpertPolicy) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """The actor's parameters (encoder, actor head, log-std) and the critic head's."""
    critic = policy.critic_parameters()
    ids = {id(p) for p in critic}
    return [p for p in policy.parameters() if id(p) not in ids], critic


def encoder_trained(cfg: PPOConfig) -> bool:
    """Whether PPO trains the encoder (not with ``learn`` "decision-heads", which trains the decision rows alone)."""
    return cfg.train_encoder and cfg.learn != "decision-heads"


def make_optimizer(policy: ExpertPolicy, cfg: PPOConfig) -> torch.optim.Adam:
    actor, critic = param_groups(policy)
    if cfg.learn == "decision-heads":
        layer = policy.actor_output_layer()
        actor = [layer.weight, layer.bias]  # their continuous rows are zeroed in each step (_keep_decision_rows)
    elif not cfg.train_encoder:
        frozen = {id(p) for p in policy.encoder_parameters()}
        actor = [p for p in actor if id(p) not in frozen]
    return torch.optim.Adam(
        [{"params": actor, "lr": actor_lr(cfg), "name": "actor"}, {"params": critic, "lr": cfg.lr, "name": "critic"}], eps=1e-5
    )


def actor_lr(cfg: PPOConfig) -> float:
    return cfg.lr if cfg.actor_lr is None else cfg.actor_lr


def actor_lr_scale(update: int, cfg: PPOConfig) -> float:
    """The actor's share of ``lr`` at ``update`` (0-based): 0 during warm-up, then a linear ramp to 1."""
    k = update - cfg.critic_warmup_updates
    if k < 0:
        return 0.0
    return 1.0 if cfg.actor_ramp_updates <= 0 else min(1.0, (k + 1) / cfg.actor_ramp_updates)


def _evaluate(policy: ExpertPolicy, batch: dict[str, Any], cfg: PPOConfig) -> PolicyEvaluation:
    """The policy's view of a batch's decisions (of their discrete choices alone with ``cfg.learn`` "decisions").

    On the batch's ``features`` where it carries them (a frozen encoder's, kept by the rollout:
    ``PPOConfig.train_encoder``), else on its ``obs``.
    """
    return policy.evaluate(
        batch.get("obs"),
        batch["actions"],
        batch.get("manoeuvres"),
        features=batch.get("features"),
        value_grad_to_encoder=cfg.value_grad_to_encoder,
        decisions_only=cfg.learn != "all",
    )


def _value(policy: ExpertPolicy, batch: dict[str, Any]) -> torch.Tensor:
    return policy.value(batch.get("obs"), features=batch.get("features"))


def _reference_output(reference: ExpertPolicy, batch: dict[str, Any]) -> torch.Tensor:
    """The reference's actor output on a batch (``features`` of a frozen encoder are the same for both policies)."""
    f = batch["features"] if "features" in batch else reference.features(batch["obs"])
    return reference.actor_output(f)


def ppo_losses(
    policy: ExpertPolicy, batch: dict[str, Any], cfg: PPOConfig, reference: ExpertPolicy | None = None
) -> dict[str, torch.Tensor]:
    """The clipped surrogate, value and entropy losses on ``batch`` (and diagnostics).

    ``batch``: ``obs`` (feature key -> tensor), ``actions`` [B, 4] env actions as sampled, their
    ``manoeuvres`` [B] (``NO_MANOEUVRE`` for a policy without a manoeuvre head; optional there),
    ``log_probs``, ``advantages``, ``returns`` [B]. With ``reference`` (the starting policy) and
    ``cfg.bc_kl_coef`` > 0, also ``bc_kl``, the mean KL from the reference.
    """
    ev = _evaluate(policy, batch, cfg)
    log_ratio = ev.log_prob - batch["log_probs"]
    ratio = log_ratio.exp()
    adv = batch["advantages"]
    if cfg.normalize_advantages and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * adv)
    entropy = ev.entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()  # k3 estimator, >= 0
        clip_frac = ((ratio - 1).abs() > cfg.clip).float().mean()
    out = {
        "policy": -surrogate.mean(),
        "value": 0.5 * (ev.value - batch["returns"]).pow(2).mean(),
        "entropy": entropy,
        "approx_kl": approx_kl,
        "clip_frac": clip_frac,
        "bc_kl": torch.zeros(()),
    }
    if reference is not None and cfg.bc_kl_coef > 0:
        with torch.no_grad():  # ``ppo_update`` computes the reference's output once per update
            ref_out = batch["reference_out"] if "reference_out" in batch else _reference_output(reference, batch)
        out["bc_kl"] = kl_from(reference.distribution_from_output(ref_out), ev.distribution).mean()
    return out


def _keep_decision_rows(layer: nn.Linear, keep: torch.Tensor) -> None:
    """Zero the gradient of the actor's output rows outside ``keep`` (``ExpertPolicy.decision_rows``; ``learn`` "decision-heads").

    Adam's moments of those rows then stay zero, so they never move.
    """
    for p in (layer.weight, layer.bias):
        if p.grad is not None:
            p.grad[~keep] = 0.0


def _minibatch(batch: dict[str, Any], idx: torch.Tensor) -> dict[str, Any]:
    out = {k: v[idx] for k, v in batch.items() if k != "obs"}
    if "obs" in batch:
        out["obs"] = {k: v[idx] for k, v in batch["obs"].items()}
    return out


def _in_order(batch: dict[str, Any], size: int = 1024) -> list[dict[str, Any]]:
    """The batch in consecutive pieces of ``size`` (forward passes without gradients)."""
    n = len(batch["returns"])
    return [_minibatch(batch, torch.arange(i, min(i + size, n))) for i in range(0, n, size)]


def ppo_update(
    policy: ExpertPolicy,
    opt: torch.optim.Optimizer,
    batch: dict[str, Any],
    cfg: PPOConfig,
    update: int,
    generator: torch.Generator,
    reference: ExpertPolicy | None = None,
) -> dict[str, float]:
    """Epochs of minibatch PPO on one expert's transitions; the mean losses, KL and clip fraction.

    ``reference``: the starting policy, for the ``bc_kl_coef`` anchor.
    """
    scale = actor_lr_scale(update, cfg)
    train_actor = scale > 0
    for g in opt.param_groups:
        g["lr"] = actor_lr(cfg) * scale if g["name"] == "actor" else cfg.lr
    n = len(batch["returns"])
    if reference is not None and train_actor and cfg.bc_kl_coef > 0:
        # The reference is frozen: its actor output on each transition is the same in every epoch.
        with torch.no_grad():
            batch = {**batch, "reference_out": torch.cat([_reference_output(reference, c) for c in _in_order(batch)])}
    stats: dict[str, list[float]] = {"policy": [], "value": [], "entropy": [], "approx_kl": [], "clip_frac": [], "bc_kl": []}
    epochs_done = 0
    trained = [p for g in opt.param_groups for p in g["params"]]  # the norm of what steps (not of frozen layers' gradients)
    if cfg.learn == "decision-heads":
        out_layer = policy.actor_output_layer()
        keep = policy.decision_rows().to(out_layer.weight.device)
    policy.train()
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=generator)
        stop = False
        for i in range(0, n, cfg.minibatch_size):
            mb = _minibatch(batch, perm[i : i + cfg.minibatch_size])
            losses = ppo_losses(policy, mb, cfg, reference if train_actor else None)  # no anchor while the actor is frozen
            if train_actor and cfg.target_kl is not None and float(losses["approx_kl"]) > 1.5 * cfg.target_kl:
                stop = True  # this minibatch already measures the policy past the target: no step on it
                break
            loss = cfg.value_coef * losses["value"]
            if train_actor:
                loss = loss + losses["policy"] - cfg.entropy_coef * losses["entropy"] + cfg.bc_kl_coef * losses["bc_kl"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.learn == "decision-heads":
                _keep_decision_rows(out_layer, keep)
            nn.utils.clip_grad_norm_(trained, cfg.max_grad_norm)
            opt.step()
            for k in stats:
                stats[k].append(float(losses[k].detach()))
        if stop:
            break
        epochs_done += 1  # whole epochs only
    policy.eval()
    with torch.no_grad():
        v = torch.cat([_value(policy, c) for c in _in_order(batch)])
    ret = batch["returns"]
    var = float(ret.var()) if n > 1 else 0.0
    explained = float("nan") if var == 0 else 1.0 - float((ret - v).var()) / var
    out = {k: float(np.mean(s)) if s else float("nan") for k, s in stats.items()}
    out.update(epochs=float(epochs_done), explained_variance=explained, actor_lr=actor_lr(cfg) * scale, transitions=float(n))
    return out


class ReturnScaler:
    """Divides one expert's rewards by the running std of its discounted return (no mean shift).

    Each env keeps its own running return (``ret``), zeroed where the expert's segment ends.
    """

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8):
        self.gamma, self.eps = gamma, eps
        self.ret = np.zeros(num_envs)
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def _push(self, x: float) -> None:
        self.count += 1
        d = x - self.mean
        self.mean += d / self.count
        self.m2 += d * (x - self.mean)

    @property
    def std(self) -> float:
        return float(np.sqrt(self.m2 / self.count)) if self.count > 1 else 1.0

    def scale(self, env: int, reward: float) -> float:
        """``reward`` divided by the running std of the return (the caller zeroes ``ret[env]`` where a segment ends)."""
        self.ret[env] = self.ret[env] * self.gamma + reward
        self._push(float(self.ret[env]))
        return reward / max(self.std, self.eps)

    def state_dict(self) -> dict[str, Any]:
        return {"ret": self.ret.tolist(), "count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.ret = np.asarray(s["ret"], dtype=np.float64)
        self.count, self.mean, self.m2 = int(s["count"]), float(s["mean"]), float(s["m2"])
